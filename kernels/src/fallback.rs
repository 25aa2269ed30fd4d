//! The GPU backend with the CPU behind it ([`GpuWithFallback`]).

use std::panic::AssertUnwindSafe;

use ndarray::Array3;

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::cpu::CpuBackend;
use crate::gpu::{AdapterPolicy, AdapterSummary, GpuBackend, GpuDevice};

/// The GPU backend with the CPU behind it: a device error, device loss or
/// panic inside the GPU path at run time answers that call (and every later
/// one) on the CPU, and leaves a notice for the caller to flag the reply.
/// Input errors (shape, non-finite values) are not device failures.
///
/// The GPU device may be shared with other workers' backends: when it is
/// lost, each of them falls back on its own next call (the loss is the
/// device's, so every one sees [`KernelError::DeviceLost`]) and none touches
/// the dead device again.
#[derive(Debug)]
pub struct GpuWithFallback {
    gpu: Option<Box<GpuBackend>>,
    cpu: CpuBackend,
    failure: Option<String>,
    notice: Option<String>,
}

impl GpuWithFallback {
    /// On a device of its own (a one-off; a server shares one, see [`Self::on_device`]).
    pub fn new(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Self::on_device(bundle, &GpuDevice::open(policy)?)
    }

    /// On a shared `device`.
    pub fn on_device(bundle: &Bundle, device: &GpuDevice) -> Result<Self, KernelError> {
        Self::with_cpu(bundle, device, CpuBackend::new(bundle))
    }

    /// On `device`, with `cpu`, which must be built from the same `bundle`
    /// (a copy sharing its weights, see [`crate::EngineFactory`]).
    pub(crate) fn with_cpu(
        bundle: &Bundle,
        device: &GpuDevice,
        cpu: CpuBackend,
    ) -> Result<Self, KernelError> {
        Ok(Self {
            gpu: Some(Box::new(GpuBackend::on_device(bundle, device)?)),
            cpu,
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
