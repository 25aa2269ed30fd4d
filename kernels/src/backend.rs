//! The one interface every compute backend implements, and why a network
//! could not run ([`KernelError`]).

use std::time::Duration;

use ndarray::{Array3, Array4};
use thiserror::Error;

use crate::gpu::{AdapterPolicy, AdapterSummary};

/// Why a network could not run. The input variants ([`Self::InputShape`],
/// [`Self::NonFiniteInput`]) are the caller's; [`Self::is_input_error`]
/// tells them from a backend failure, which a fallback may answer instead.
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
    /// No Vulkan adapter that `policy` allows; `seen` lists every adapter
    /// there is, best first.
    #[error("{}", no_adapter_message(.seen))]
    NoAdapter {
        policy: AdapterPolicy,
        seen: Vec<AdapterSummary>,
    },
    /// The adapter was there but refused to open a device.
    #[error("cannot open {adapter}: {message}")]
    OpenDevice {
        adapter: Box<AdapterSummary>,
        message: String,
    },
    /// A compute shader entry point failed validation or compilation.
    #[error("shader {entry} does not compile: {message}")]
    ShaderCompile {
        entry: &'static str,
        message: String,
    },
    /// A convolution of `dims` needs more workgroups than one dispatch allows.
    #[error("a {dims:?} convolution needs more workgroups than a dispatch allows ({limit})")]
    DispatchLimit { dims: [usize; 3], limit: usize },
    /// The device reported an error (validation, out of memory) while the
    /// network was built or run.
    #[error("the GPU reported an error: {message}")]
    DeviceFault { message: String },
    /// The device was lost (driver reset, GPU unplugged, destroyed).
    #[error("device lost ({reason}): {message}")]
    DeviceLost { reason: String, message: String },
    /// The device did not finish a run within this time.
    #[error("the GPU did not finish a run within {0:?}")]
    Timeout(Duration),
    /// Waiting for the device failed for another reason than a timeout.
    #[error("waiting for the GPU: {message}")]
    Wait { message: String },
    /// Mapping or reading the results back to the host failed.
    #[error("reading results back from the GPU: {message}")]
    Readback { message: String },
    /// A network produced an output of the wrong size (a backend bug).
    #[error("the {net} returned {got} values, expected {expected}")]
    OutputSize {
        net: &'static str,
        expected: usize,
        got: usize,
    },
    /// Intermediate values were asked of a GPU program that reuses buffers.
    #[error("this GPU program reuses buffers; build it with every value kept")]
    ValuesNotKept,
    /// A worker thread could not be started.
    #[error("cannot spawn thread {name}: {source}")]
    ThreadSpawn {
        name: String,
        #[source]
        source: std::io::Error,
    },
}

impl KernelError {
    /// Whether the input was at fault (not the backend).
    pub fn is_input_error(&self) -> bool {
        matches!(self, Self::InputShape { .. } | Self::NonFiniteInput)
    }
}

fn no_adapter_message(seen: &[AdapterSummary]) -> String {
    if seen.is_empty() {
        "no Vulkan adapter found (install a Vulkan driver; for the software rasteriser, \
         Debian's mesa-vulkan-drivers)"
            .to_owned()
    } else {
        let seen: Vec<String> = seen.iter().map(ToString::to_string).collect();
        format!("no hardware GPU adapter among: {}", seen.join("; "))
    }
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
