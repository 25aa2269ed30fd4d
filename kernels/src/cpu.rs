//! The native CPU backend and the run-time [`Engine`] choice.

use std::panic::AssertUnwindSafe;

use ndarray::{Array3, Array4};

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::conv::Isa;
use crate::gpu::{AdapterPolicy, AdapterSummary, GpuBackend};
use crate::net::{E3Cnn, UNet};
use crate::plan::check_input;

/// Both networks compiled for the CPU, with their buffers.
#[derive(Debug, Clone)]
pub struct CpuBackend {
    unet: UNet,
    e3cnn: E3Cnn,
    classes: usize,
    isa: Isa,
}

impl CpuBackend {
    pub fn new(bundle: &Bundle) -> Self {
        Self {
            unet: UNet::new(bundle),
            e3cnn: E3Cnn::new(bundle),
            classes: bundle.manifest().unet.classes.len(),
            isa: Isa::detect(),
        }
    }

    pub fn unet(&mut self) -> &mut UNet {
        &mut self.unet
    }

    pub fn e3cnn(&mut self) -> &mut E3Cnn {
        &mut self.e3cnn
    }
}

impl Backend for CpuBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Cpu
    }

    fn describe(&self) -> String {
        format!(
            "cpu ({:?} microkernel, {} threads)",
            self.isa,
            rayon::current_num_threads()
        )
    }

    fn unet_input_dims(&self) -> [usize; 3] {
        self.unet.input_dims()
    }

    fn e3cnn_input_size(&self) -> usize {
        self.e3cnn.input_size()
    }

    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        let dims = self.unet.input_dims();
        check_input(input, dims)?;
        let x = input.as_standard_layout();
        let probs = self.unet.forward(x.as_slice().unwrap_or_default(), None);
        let expected = self.classes * dims.iter().product::<usize>();
        if probs.len() != expected {
            return Err(KernelError::OutputSize {
                net: "U-Net",
                expected,
                got: probs.len(),
            });
        }
        let probabilities =
            Array4::from_shape_vec((self.classes, dims[0], dims[1], dims[2]), probs.to_vec())
                .expect("the length was checked");
        Ok(Segmentation { probabilities })
    }

    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        let s = self.e3cnn.input_size();
        check_input(input, [s; 3])?;
        let x = input.as_standard_layout();
        let [e_x, e_y, e_z] = self.e3cnn.forward(x.as_slice().unwrap_or_default(), None);
        Ok(RawAxes { e_x, e_y, e_z })
    }
}

/// The GPU backend with the CPU behind it: a device error, device loss or
/// panic inside the GPU path at run time answers that call (and every later
/// one) on the CPU, and leaves a notice for the caller to flag the reply.
/// Input errors (shape, non-finite values) are not device failures.
#[derive(Debug)]
pub struct GpuWithFallback {
    gpu: Option<Box<GpuBackend>>,
    cpu: CpuBackend,
    failure: Option<String>,
    notice: Option<String>,
}

impl GpuWithFallback {
    pub fn new(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Ok(Self {
            gpu: Some(Box::new(GpuBackend::new(bundle, policy)?)),
            cpu: CpuBackend::new(bundle),
            failure: None,
            notice: None,
        })
    }

    /// The GPU backend, while it is still in use.
    pub fn gpu(&mut self) -> Option<&mut GpuBackend> {
        self.gpu.as_deref_mut()
    }

    fn run<T>(
        &mut self,
        on_gpu: impl FnOnce(&mut GpuBackend) -> Result<T, KernelError>,
        on_cpu: impl FnOnce(&mut CpuBackend) -> Result<T, KernelError>,
    ) -> Result<T, KernelError> {
        if let Some(gpu) = self.gpu.as_deref_mut() {
            let reason = match std::panic::catch_unwind(AssertUnwindSafe(|| on_gpu(gpu))) {
                Ok(Ok(v)) => return Ok(v),
                Ok(Err(e)) if e.is_input_error() => return Err(e),
                Ok(Err(e)) => e.to_string(),
                Err(p) => format!(
                    "the GPU path panicked: {}",
                    p.downcast_ref::<String>()
                        .map(String::as_str)
                        .or_else(|| p.downcast_ref::<&str>().copied())
                        .unwrap_or("(no message)")
                ),
            };
            let adapter = gpu.adapter().to_string();
            self.gpu = None;
            self.notice = Some(format!(
                "GPU backend on {adapter} failed ({reason}); answered by the CPU backend, which serves from now on"
            ));
            self.failure = Some(format!("{adapter}: {reason}"));
        }
        on_cpu(&mut self.cpu)
    }
}

impl Backend for GpuWithFallback {
    fn kind(&self) -> BackendKind {
        if self.gpu.is_some() {
            BackendKind::Gpu
        } else {
            BackendKind::Cpu
        }
    }

    fn describe(&self) -> String {
        match (&self.gpu, &self.failure) {
            (Some(g), _) => g.describe(),
            (None, Some(why)) => format!(
                "{} (fallback after GPU failure: {why})",
                self.cpu.describe()
            ),
            (None, None) => self.cpu.describe(),
        }
    }

    fn unet_input_dims(&self) -> [usize; 3] {
        self.cpu.unet_input_dims()
    }

    fn e3cnn_input_size(&self) -> usize {
        self.cpu.e3cnn_input_size()
    }

    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        self.run(|g| g.segment(input), |c| c.segment(input))
    }

    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        self.run(|g| g.rotation_axes(input), |c| c.rotation_axes(input))
    }

    fn adapter(&self) -> Option<AdapterSummary> {
        self.gpu.as_ref().map(|g| g.adapter().clone())
    }

    fn take_fallback_notice(&mut self) -> Option<String> {
        self.notice.take()
    }
}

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
