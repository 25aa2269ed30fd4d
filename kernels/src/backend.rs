//! The one interface every compute backend implements.

use ndarray::{Array3, Array4};
use thiserror::Error;

/// Why a network could not run.
#[derive(Debug, Error)]
pub enum KernelError {
    #[error("input has shape {got:?}, the network expects {expected:?}")]
    InputShape {
        expected: [usize; 3],
        got: [usize; 3],
    },
    #[error("input holds a non-finite value")]
    NonFiniteInput,
    #[error("model bundle is invalid: {0}")]
    Bundle(#[from] crate::bundle::BundleError),
    #[error("backend {backend} failed: {reason}")]
    Device {
        backend: &'static str,
        reason: String,
    },
}

/// Per-class softmax probabilities, shape `[classes, X, Y, Z]`
/// (class 0 background, 1 brain, 2 eyes), on the U-Net's input grid.
#[derive(Debug, Clone)]
pub struct Segmentation {
    pub probabilities: Array4<f32>,
}

/// The E3CNN's pooled outputs, in the input tensor's axis frame: component
/// `c` of each vector lies along tensor axis `c` (the `[i, j, k]` of the input
/// array). `e_x` is the pseudovector (`1e`), `e_y` and `e_z` vectors (`1o`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawAxes {
    pub e_x: [f32; 3],
    pub e_y: [f32; 3],
    pub e_z: [f32; 3],
}

/// Which implementation runs the networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BackendKind {
    Cpu,
    Gpu,
}

/// A backend owns everything made once per model (weights laid out for its
/// kernels, pipelines, scratch buffers) and reuses it on every call, so
/// calls take `&mut self`: one backend instance serves one worker at a time.
pub trait Backend: Send {
    fn kind(&self) -> BackendKind;

    /// Human-readable description (e.g. the adapter name for a GPU).
    fn describe(&self) -> String;

    /// Input grid the U-Net expects.
    fn unet_input_dims(&self) -> [usize; 3];

    /// Input cube side the E3CNN expects.
    fn e3cnn_input_size(&self) -> usize;

    /// Segments an intensity volume already on the U-Net grid, rescaled to [0, 1].
    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError>;

    /// Runs the E3CNN on a cubic crop already rescaled to [0, 1].
    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError>;

    /// The GPU adapter doing the work, if any.
    fn adapter(&self) -> Option<crate::gpu::AdapterSummary> {
        None
    }

    /// Why the last call was answered by a fallback backend (once per
    /// switch; `None` when nothing changed). A caller flags that reply.
    fn take_fallback_notice(&mut self) -> Option<String> {
        None
    }
}
