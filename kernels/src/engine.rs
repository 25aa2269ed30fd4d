//! The backend chosen at run time ([`Engine`]), and the per-model factory
//! that builds one for each worker of a process ([`EngineFactory`]).

use std::sync::{Arc, OnceLock};

use ndarray::Array3;

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::cpu::CpuBackend;
use crate::fallback::GpuWithFallback;
use crate::gpu::{AdapterPolicy, AdapterSummary, DeviceSlot, GpuDevice};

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

    /// The GPU backend on the best adapter `policy` allows, the CPU behind
    /// it, on a device of its own (tools, tests; workers share one through
    /// [`EngineFactory`]).
    pub fn gpu(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Ok(Self::Gpu(Box::new(GpuWithFallback::new(bundle, policy)?)))
    }

    /// The GPU backend on a shared `device`, the CPU behind it.
    pub fn gpu_on(bundle: &Bundle, device: &GpuDevice) -> Result<Self, KernelError> {
        Ok(Self::Gpu(Box::new(GpuWithFallback::on_device(
            bundle, device,
        )?)))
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

/// Builds one [`Engine`] per worker for one model, sharing what need not be
/// per worker: the GPU device, opened once for the process on the first
/// engine that needs it ([`DeviceSlot`]: opened afresh after a loss), and
/// the CPU networks' packed weights (each engine's CPU networks are a copy
/// with their own activation buffers). Each engine still owns its GPU
/// weight and activation buffers, because workers run at once.
#[derive(Debug)]
pub struct EngineFactory {
    bundle: Arc<Bundle>,
    /// `None` for a CPU-only factory.
    device: Option<DeviceSlot>,
    /// The CPU networks engines copy; built on the first engine.
    cpu: OnceLock<CpuBackend>,
}

impl EngineFactory {
    /// Engines of `kind`; `Gpu` takes any adapter, a software one included
    /// (as [`Engine::new`]).
    pub fn new(kind: BackendKind, bundle: Arc<Bundle>) -> Self {
        match kind {
            BackendKind::Cpu => Self::cpu(bundle),
            BackendKind::Gpu => Self::gpu(bundle, AdapterPolicy::Any),
        }
    }

    /// CPU engines.
    pub fn cpu(bundle: Arc<Bundle>) -> Self {
        Self {
            bundle,
            device: None,
            cpu: OnceLock::new(),
        }
    }

    /// GPU engines (the CPU behind each) on one device of the best adapter `policy` allows.
    pub fn gpu(bundle: Arc<Bundle>, policy: AdapterPolicy) -> Self {
        Self {
            bundle,
            device: Some(DeviceSlot::new(policy)),
            cpu: OnceLock::new(),
        }
    }

    /// A new engine for one worker.
    pub fn engine(&self) -> Result<Engine, KernelError> {
        let cpu = self
            .cpu
            .get_or_init(|| CpuBackend::new(&self.bundle))
            .clone();
        match &self.device {
            None => Ok(Engine::Cpu(Box::new(cpu))),
            Some(slot) => Ok(Engine::Gpu(Box::new(GpuWithFallback::with_cpu(
                &self.bundle,
                &slot.device()?,
                cpu,
            )?))),
        }
    }

    /// The process's device slot (`None` for CPU engines).
    pub fn device_slot(&self) -> Option<&DeviceSlot> {
        self.device.as_ref()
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
