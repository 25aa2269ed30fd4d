//! The backend chosen at run time ([`Engine`]).

use ndarray::Array3;

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::cpu::CpuBackend;
use crate::fallback::GpuWithFallback;
use crate::gpu::{AdapterPolicy, AdapterSummary};

/// The backend chosen at run time.
#[derive(Debug)]
pub enum Engine {
    Cpu(Box<CpuBackend>),
    Gpu(Box<GpuWithFallback>),
}

impl Engine {
    /// The native CPU backend.
    pub fn cpu(bundle: &Bundle) -> Result<Self, KernelError> {
        Ok(Self::Cpu(Box::new(CpuBackend::new(bundle))))
    }

    /// The GPU backend on the best adapter `policy` allows, the CPU behind it.
    pub fn gpu(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Ok(Self::Gpu(Box::new(GpuWithFallback::new(bundle, policy)?)))
    }

    /// The backend of `kind`; `Gpu` takes any adapter, a software one included.
    pub fn new(kind: BackendKind, bundle: &Bundle) -> Result<Self, KernelError> {
        match kind {
            BackendKind::Cpu => Self::cpu(bundle),
            BackendKind::Gpu => Self::gpu(bundle, AdapterPolicy::Any),
        }
    }

    fn inner(&self) -> &dyn Backend {
        match self {
            Self::Cpu(b) => b.as_ref(),
            Self::Gpu(b) => b.as_ref(),
        }
    }

    fn inner_mut(&mut self) -> &mut dyn Backend {
        match self {
            Self::Cpu(b) => b.as_mut(),
            Self::Gpu(b) => b.as_mut(),
        }
    }
}

impl Backend for Engine {
    fn kind(&self) -> BackendKind {
        self.inner().kind()
    }

    fn describe(&self) -> String {
        self.inner().describe()
    }

    fn unet_input_dims(&self) -> [usize; 3] {
        self.inner().unet_input_dims()
    }

    fn e3cnn_input_size(&self) -> usize {
        self.inner().e3cnn_input_size()
    }

    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        self.inner_mut().segment(input)
    }

    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        self.inner_mut().rotation_axes(input)
    }

    fn adapter(&self) -> Option<AdapterSummary> {
        self.inner().adapter()
    }

    fn take_fallback_notice(&mut self) -> Option<String> {
        self.inner_mut().take_fallback_notice()
    }
}
