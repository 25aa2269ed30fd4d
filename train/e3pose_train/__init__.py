"""e3pose training side: networks (U-Net, E3CNN), bundle export, goldens."""

__version__ = "0.1.0"
