//! The networks of E(3)-Pose and the compute behind them.
//!
//! A model bundle (see `train/BUNDLE.md`) holds a segmentation U-Net and an
//! E(3)-equivariant CNN. Each backend implements [`Backend`]; the
//! [`Engine`] enum picks one at run time, in the manner of candle's
//! backend split. Every backend is checked against the CPU reference.

pub mod backend;
pub mod bundle;
pub mod conv;
pub mod cpu;
pub mod graph;
pub mod irreps;
pub mod manifest;
pub mod net;
pub mod ops;
pub mod winograd;

pub use backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
pub use bundle::{Bundle, BundleError, Tensor};
pub use cpu::{CpuBackend, Engine};
pub use net::{E3Cnn, UNet};
