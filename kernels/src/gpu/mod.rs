//! The GPU backend: both networks as wgpu compute shaders (WGSL, one file
//! per op family under `shaders/`), checked against the CPU reference.
//!
//! A [`GpuDevice`] is one wgpu device with what every model on it shares:
//! the queue, the bind-group layout and the compiled pipelines. A process
//! opens one ([`DeviceSlot`]) and every worker's [`GpuBackend`] holds a clone
//! of it, plus what is its own: the weights laid out for the shaders and the
//! activation buffers (workers run at once, so they never share those,
//! though values within one network whose lifetimes do not overlap do). A
//! call uploads the input, records the whole network into one compute pass,
//! submits once and reads back only what the pipeline needs (the U-Net's
//! probabilities, the E3CNN's 9 pooled values). Device errors and device
//! loss come back as their own [`KernelError`] variants
//! ([`KernelError::DeviceFault`], [`KernelError::DeviceLost`],
//! [`KernelError::Timeout`], …); [`crate::Engine`] then carries on with the CPU.
//!
//! Convolutions ([`conv`]) are direct, tiled in workgroup memory (a halo'd
//! input block and the weights of a chunk of input channels per stage),
//! register-blocked (4 output channels × 4 voxels per invocation), f32
//! accumulation, and each channel tile skips the input channels its kernel
//! slice never touches (the E3CNN's parity-zero blocks).

mod context;
pub mod conv;
mod net;

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use ndarray::{Array3, Array4};

pub use context::{AdapterPolicy, AdapterSummary, hardware_adapter, list_adapters, shaders};

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::plan::check_input;
use context::Context;
use net::Program;

/// One open GPU device, shared: clones are the same device (an `Arc`), and
/// any number of [`GpuBackend`]s, on any threads, may run on it at once.
#[derive(Debug, Clone)]
pub struct GpuDevice {
    ctx: Arc<Context>,
}

impl GpuDevice {
    /// Opens the best adapter `policy` allows.
    pub fn open(policy: AdapterPolicy) -> Result<Self, KernelError> {
        Ok(Self {
            ctx: Arc::new(Context::new(policy)?),
        })
    }

    pub fn adapter(&self) -> &AdapterSummary {
        &self.ctx.adapter
    }

    /// Whether wgpu has reported the device lost. Every backend on it
    /// fails over on its next call without touching it.
    pub fn is_lost(&self) -> bool {
        self.ctx.is_lost()
    }

    /// Whether `self` and `other` are the same device (not two devices on one adapter).
    pub fn same_device(&self, other: &GpuDevice) -> bool {
        Arc::ptr_eq(&self.ctx, &other.ctx)
    }

    /// Compute pipelines compiled on this device so far, by every backend on it.
    pub fn pipelines_compiled(&self) -> usize {
        self.ctx.pipelines_compiled()
    }

    /// Loses the device on purpose, as a driver reset would (fallback tests):
    /// every backend on it then falls back.
    pub fn simulate_loss(&self) {
        self.ctx.destroy_device();
    }
}

/// The process's GPU device: opened on the first [`Self::device`] call and
/// the same device for every later one, so the workers of a process share
/// one device and one pipeline cache. After the device is lost the next
/// call opens a fresh one: the backends on the lost device have fallen back
/// to the CPU for good, but a backend built later (a worker rebuilt after a
/// panic, a tool) gets a working GPU, as it did when each opened its own.
#[derive(Debug)]
pub struct DeviceSlot {
    policy: AdapterPolicy,
    current: Mutex<Option<GpuDevice>>,
    opened: AtomicUsize,
}

impl DeviceSlot {
    pub fn new(policy: AdapterPolicy) -> Self {
        Self {
            policy,
            current: Mutex::new(None),
            opened: AtomicUsize::new(0),
        }
    }

    /// The shared device, opened now if there is none yet or it was lost.
    pub fn device(&self) -> Result<GpuDevice, KernelError> {
        // Held while opening, so workers starting together open one device.
        // A panic while opening leaves `None`: the next call opens again.
        let mut current = self.current.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(d) = current.as_ref().filter(|d| !d.is_lost()) {
            return Ok(d.clone());
        }
        let d = GpuDevice::open(self.policy)?;
        self.opened.fetch_add(1, Ordering::Relaxed);
        *current = Some(d.clone());
        Ok(d)
    }

    /// The device last opened, if any (lost or not); opens nothing.
    pub fn current(&self) -> Option<GpuDevice> {
        self.current
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// How many devices this slot has opened.
    pub fn opened(&self) -> usize {
        self.opened.load(Ordering::Relaxed)
    }
}

/// Both networks compiled for one GPU device.
#[derive(Debug)]
pub struct GpuBackend {
    device: GpuDevice,
    unet: Program,
    e3cnn: Program,
    unet_dims: [usize; 3],
    e3_size: usize,
    classes: usize,
    out: Vec<f32>,
}

impl GpuBackend {
    /// Opens a device of its own on the best adapter `policy` allows and
    /// compiles both networks (a one-off; a server shares one [`GpuDevice`]).
    pub fn new(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Self::on_device(bundle, &GpuDevice::open(policy)?)
    }

    /// Both networks on `device`, with weight and activation buffers of
    /// their own; pipelines come from the device's cache.
    pub fn on_device(bundle: &Bundle, device: &GpuDevice) -> Result<Self, KernelError> {
        Self::build(bundle, device, false)
    }

    /// As [`Self::new`], with every intermediate value kept readable for
    /// [`Self::unet_values`] / [`Self::e3cnn_values`] (tests; no buffer reuse, no fusion).
    pub fn with_all_values(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Self::build(bundle, &GpuDevice::open(policy)?, true)
    }

    fn build(bundle: &Bundle, device: &GpuDevice, keep_all: bool) -> Result<Self, KernelError> {
        let ctx = &device.ctx;
        let (unet, e3cnn) = ctx.scoped(|| {
            Ok((
                Program::unet(ctx, bundle, keep_all)?,
                Program::e3cnn(ctx, bundle, keep_all)?,
            ))
        })?;
        Ok(Self {
            device: device.clone(),
            unet,
            e3cnn,
            unet_dims: bundle.unet_input_dims(),
            e3_size: bundle.e3cnn_input_size(),
            classes: bundle.manifest().unet.classes.len(),
            out: Vec::new(),
        })
    }

    pub fn adapter(&self) -> &AdapterSummary {
        self.device.adapter()
    }

    /// The device this backend runs on (shared with the other backends built on it).
    pub fn device(&self) -> &GpuDevice {
        &self.device
    }

    /// Multiply-adds each network issues per forward: `(unet, e3cnn)`.
    pub fn macs(&self) -> (f64, f64) {
        (self.unet.macs, self.e3cnn.macs)
    }

    /// Every U-Net value by name after one run (a [`Self::with_all_values`] backend).
    pub fn unet_values(
        &mut self,
        input: &Array3<f32>,
    ) -> Result<HashMap<String, Vec<f32>>, KernelError> {
        check_input(input, self.unet_dims)?;
        let x = input.as_standard_layout();
        let ctx = &self.device.ctx;
        ctx.scoped(|| self.unet.run_all(ctx, x.as_slice().unwrap_or_default()))
    }

    /// Every E3CNN value by name after one run (a [`Self::with_all_values`] backend).
    pub fn e3cnn_values(
        &mut self,
        input: &Array3<f32>,
    ) -> Result<HashMap<String, Vec<f32>>, KernelError> {
        check_input(input, [self.e3_size; 3])?;
        let x = input.as_standard_layout();
        let ctx = &self.device.ctx;
        ctx.scoped(|| self.e3cnn.run_all(ctx, x.as_slice().unwrap_or_default()))
    }

    /// Loses the device on purpose, as a driver reset would (fallback tests).
    /// The device is shared: every backend on it loses it.
    pub fn simulate_device_loss(&self) {
        self.device.simulate_loss();
    }
}

/// Runs one convolution on a fresh device (tests against the CPU conv):
/// `input` is `[c_in, X, Y, Z]`, the result `[c_out, X, Y, Z]`.
pub fn conv3d_once(
    policy: AdapterPolicy,
    spec: &crate::conv::ConvSpec<'_>,
    input: &[f32],
    dims: [usize; 3],
    elu: Option<f32>,
) -> Result<Vec<f32>, KernelError> {
    let ctx = Context::new(policy)?;
    ctx.scoped(|| net::conv_once(&ctx, spec, input, dims, elu))
}

impl Backend for GpuBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Gpu
    }

    fn describe(&self) -> String {
        format!("gpu {}", self.device.adapter())
    }

    fn unet_input_dims(&self) -> [usize; 3] {
        self.unet_dims
    }

    fn e3cnn_input_size(&self) -> usize {
        self.e3_size
    }

    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        check_input(input, self.unet_dims)?;
        let x = input.as_standard_layout();
        let ctx = &self.device.ctx;
        ctx.scoped(|| {
            self.unet
                .run(ctx, x.as_slice().unwrap_or_default(), &mut self.out)
        })?;
        let [a, b, c] = self.unet_dims;
        let expected = self.classes * a * b * c;
        if self.out.len() != expected {
            return Err(KernelError::OutputSize {
                net: "U-Net",
                expected,
                got: self.out.len(),
            });
        }
        let probabilities = Array4::from_shape_vec((self.classes, a, b, c), self.out.clone())
            .expect("the length was checked");
        Ok(Segmentation { probabilities })
    }

    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        check_input(input, [self.e3_size; 3])?;
        let x = input.as_standard_layout();
        let ctx = &self.device.ctx;
        ctx.scoped(|| {
            self.e3cnn
                .run(ctx, x.as_slice().unwrap_or_default(), &mut self.out)
        })?;
        let o = &self.out;
        if o.len() != 9 {
            return Err(KernelError::OutputSize {
                net: "E3CNN",
                expected: 9,
                got: o.len(),
            });
        }
        Ok(RawAxes {
            e_x: [o[0], o[1], o[2]],
            e_y: [o[3], o[4], o[5]],
            e_z: [o[6], o[7], o[8]],
        })
    }
}
