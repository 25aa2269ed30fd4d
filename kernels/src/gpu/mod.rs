//! The GPU backend: both networks as wgpu compute shaders (WGSL, one file
//! per op family under `shaders/`), checked against the CPU reference.
//!
//! A [`GpuBackend`] owns one device and everything made once per model:
//! pipelines, weights laid out for the shaders, activation buffers shared by
//! values whose lifetimes do not overlap. A call uploads the input, records
//! the whole network into one compute pass, submits once and reads back only
//! what the pipeline needs (the U-Net's probabilities, the E3CNN's 9 pooled
//! values). Device errors and device loss come back as their own
//! [`KernelError`] variants ([`KernelError::DeviceFault`],
//! [`KernelError::DeviceLost`], [`KernelError::Timeout`], …);
//! [`crate::Engine`] then carries on with the CPU.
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

use ndarray::{Array3, Array4};

pub use context::{AdapterPolicy, AdapterSummary, hardware_adapter, list_adapters, shaders};

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::plan::check_input;
use context::Context;
use net::Program;

/// Both networks compiled for one GPU device.
#[derive(Debug)]
pub struct GpuBackend {
    ctx: Context,
    unet: Program,
    e3cnn: Program,
    unet_dims: [usize; 3],
    e3_size: usize,
    classes: usize,
    out: Vec<f32>,
}

impl GpuBackend {
    /// Opens the best adapter `policy` allows and compiles both networks.
    pub fn new(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Self::build(bundle, policy, false)
    }

    /// As [`Self::new`], with every intermediate value kept readable for
    /// [`Self::unet_values`] / [`Self::e3cnn_values`] (tests; no buffer reuse, no fusion).
    pub fn with_all_values(bundle: &Bundle, policy: AdapterPolicy) -> Result<Self, KernelError> {
        Self::build(bundle, policy, true)
    }

    fn build(bundle: &Bundle, policy: AdapterPolicy, keep_all: bool) -> Result<Self, KernelError> {
        let mut ctx = Context::new(policy)?;
        let unet = Program::unet(&mut ctx, bundle, keep_all)?;
        let e3cnn = Program::e3cnn(&mut ctx, bundle, keep_all)?;
        ctx.check()?;
        Ok(Self {
            ctx,
            unet,
            e3cnn,
            unet_dims: bundle.unet_input_dims(),
            e3_size: bundle.e3cnn_input_size(),
            classes: bundle.manifest().unet.classes.len(),
            out: Vec::new(),
        })
    }

    pub fn adapter(&self) -> &AdapterSummary {
        &self.ctx.adapter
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
        self.unet
            .run_all(&self.ctx, x.as_slice().unwrap_or_default())
    }

    /// Every E3CNN value by name after one run (a [`Self::with_all_values`] backend).
    pub fn e3cnn_values(
        &mut self,
        input: &Array3<f32>,
    ) -> Result<HashMap<String, Vec<f32>>, KernelError> {
        check_input(input, [self.e3_size; 3])?;
        let x = input.as_standard_layout();
        self.e3cnn
            .run_all(&self.ctx, x.as_slice().unwrap_or_default())
    }

    /// Loses the device on purpose, as a driver reset would (fallback tests).
    pub fn simulate_device_loss(&self) {
        self.ctx.destroy_device();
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
    let mut ctx = Context::new(policy)?;
    let out = net::conv_once(&mut ctx, spec, input, dims, elu)?;
    ctx.check()?;
    Ok(out)
}

impl Backend for GpuBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Gpu
    }

    fn describe(&self) -> String {
        format!("gpu {}", self.ctx.adapter)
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
        self.unet
            .run(&self.ctx, x.as_slice().unwrap_or_default(), &mut self.out)?;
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
        self.e3cnn
            .run(&self.ctx, x.as_slice().unwrap_or_default(), &mut self.out)?;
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
