//! The networks of E(3)-Pose and the compute behind them.
//!
//! A model bundle (see `train/BUNDLE.md`) holds a segmentation U-Net and an
//! E(3)-equivariant CNN. Each backend implements [`Backend`]; the
//! [`Engine`] enum picks one at run time, in the manner of candle's
//! backend split. Every backend is checked against the CPU reference.
//!
//! ```no_run
//! use e3pose_kernels::{Backend, Bundle, Engine};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let bundle = Bundle::load("models/default")?; // refuses a bad bundle whole
//! let mut engine = Engine::cpu(&bundle)?;
//! let grid = engine.unet_input_dims();
//! let volume = ndarray::Array3::<f32>::zeros((grid[0], grid[1], grid[2]));
//! let seg = engine.segment(&volume)?; // softmax [3, X, Y, Z]
//! let s = engine.e3cnn_input_size();
//! let crop = ndarray::Array3::<f32>::zeros((s, s, s));
//! let axes = engine.rotation_axes(&crop)?; // e_x (1e), e_y, e_z (1o), input axis frame
//! let _threshold = bundle.manifest().preprocessing.brain_threshold;
//! # let _ = (seg, axes); Ok(()) }
//! ```
//!
//! CPU compute: convolutions are a blocked GEMM over (C_out × C_in·k³)
//! ([`conv`]): weights packed once per model into 12-, 8- or 4-row register
//! tiles, input read straight from a zero-padded copy (large planes) or
//! through small packed im2col strips (small planes), both cores splitting
//! the output planes, AVX-512/AVX2 microkernels chosen at run time. In the
//! E3CNN the channel pairs that the parity selection rules zero are never
//! multiplied (72% of the dense work is issued), and the 5-tap convs on
//! planes of 16² and up run as Winograd F(2×2, 5×5) in (x, y) with the same
//! register tiles along z ([`conv::Winograd2d`], 45 instead of 125
//! multiply-adds per voxel and channel pair). A full 3D Winograd is there
//! too, opt-in (memory-bound on 2 cores). Norms, gates, pools, the heads and
//! the U-Net ops are in [`ops`]; conv+ELU pairs of the U-Net are fused. All
//! buffers are planned once per network, by the lowering both backends share
//! (`plan`), and the CPU networks are in [`net`].

pub mod assemble;
pub mod backend;
pub mod bundle;
pub mod conv;
pub mod cpu;
pub mod engine;
pub mod fallback;
pub mod gpu;
pub mod graph;
pub mod irreps;
pub mod manifest;
pub mod net;
pub mod ops;
pub(crate) mod plan;
pub mod stage;

pub use backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
pub use bundle::{Bundle, BundleError, InstructionFault, Tensor};
pub use cpu::CpuBackend;
pub use engine::{Engine, EngineFactory};
pub use gpu::{AdapterPolicy, AdapterSummary, DeviceSlot, GpuBackend, GpuDevice};
pub use net::{E3Cnn, UNet};
pub use stage::{EyeCrop, EyeStage, EyeStageManifest};
