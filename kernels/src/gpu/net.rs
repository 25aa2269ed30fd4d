//! Both networks compiled for the GPU: every op becomes one or a few
//! dispatches recorded once (pipeline + bind group + workgroup counts), over
//! activation buffers shared by values whose lifetimes do not overlap. A run
//! uploads the input, replays every dispatch in one compute pass, copies the
//! one output the pipeline needs into a staging buffer, and submits once.

use std::collections::HashMap;

use crate::backend::KernelError;
use crate::bundle::Bundle;
use crate::conv::ConvSpec;
use crate::gpu::context::{Context, shaders};
use crate::gpu::conv::PackedConvGpu;
use crate::graph::{E3Node, UnetNode, ValueInfo};
use crate::manifest::HeadPool;
use crate::ops::GateChan;
use crate::plan::{self, Fusions, SlotPlan};

/// The fusions the GPU shaders implement: the conv shader's ELU epilogue.
const GPU_FUSIONS: Fusions = Fusions {
    conv_elu: true,
    ..Fusions::NONE
};

/// Elementwise shaders loop over their range: this many workgroups at most.
const MAX_GROUPS: usize = 16384;
/// Threads per workgroup of the non-conv shaders.
const WG: usize = 256;
/// Most workgroups along one dimension of a dispatch (the WebGPU limit).
const MAX_DISPATCH: usize = 65535;

struct Dispatch {
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    groups: [u32; 3],
}

/// One network on the GPU.
pub(crate) struct Program {
    dispatches: Vec<Dispatch>,
    /// Parameters, weights and tables the bind groups refer to.
    _owned: Vec<wgpu::Buffer>,
    slots: Vec<wgpu::Buffer>,
    of_value: Vec<usize>,
    values: Vec<ValueInfo>,
    input: usize,
    output: usize,
    staging: wgpu::Buffer,
    /// Multiply-adds issued per forward (zero blocks skipped).
    pub macs: f64,
    keep_all: bool,
}

impl std::fmt::Debug for Program {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Program")
            .field("dispatches", &self.dispatches.len())
            .field("buffers", &self.slots.len())
            .field("macs", &self.macs)
            .finish_non_exhaustive()
    }
}

/// The values a program keeps readable after a run: every one (`keep_all`,
/// tests; nothing is then fused or shares a buffer) or just its output.
fn kept(values: usize, keep_all: bool, output: usize) -> Vec<usize> {
    if keep_all {
        (0..values).collect()
    } else {
        vec![output]
    }
}

fn groups_for(items: usize) -> u32 {
    items.div_ceil(WG).clamp(1, MAX_GROUPS) as u32
}

fn voxels(v: &ValueInfo) -> usize {
    v.dims.iter().product()
}

struct Builder<'c> {
    ctx: &'c Context,
    dispatches: Vec<Dispatch>,
    owned: Vec<wgpu::Buffer>,
    slots: Vec<wgpu::Buffer>,
    of_value: Vec<usize>,
    macs: f64,
}

/// Where a binding comes from.
#[derive(Clone, Copy)]
enum Src {
    Value(usize),
    Owned(usize),
}

impl Builder<'_> {
    fn own(&mut self, b: wgpu::Buffer) -> Src {
        self.owned.push(b);
        Src::Owned(self.owned.len() - 1)
    }

    fn buf(&self, s: Src) -> &wgpu::Buffer {
        match s {
            Src::Value(v) => &self.slots[self.of_value[v]],
            Src::Owned(i) => &self.owned[i],
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        source: &str,
        prefix: &str,
        entry: &'static str,
        params: &[u32],
        io: [Option<Src>; 4],
        groups: [u32; 3],
    ) -> Result<(), KernelError> {
        let pipeline = self.ctx.pipeline(source, prefix, entry)?;
        let p = self.ctx.uniform(entry, params);
        self.owned.push(p);
        let pi = self.owned.len() - 1;
        let bind = {
            let b = io.map(|s| s.map(|s| self.buf(s)));
            self.ctx
                .bind(entry, [Some(&self.owned[pi]), b[0], b[1], b[2], b[3]])
        };
        self.dispatches.push(Dispatch {
            pipeline,
            bind,
            groups,
        });
        Ok(())
    }

    fn conv(
        &mut self,
        spec: &ConvSpec<'_>,
        input: usize,
        output: usize,
        dims: [usize; 3],
        elu: Option<f32>,
    ) -> Result<(), KernelError> {
        let p = PackedConvGpu::new(spec, dims);
        let s = p.shape;
        let tiles = [
            dims[0].div_ceil(s.tx),
            dims[1].div_ceil(s.ty),
            dims[2].div_ceil(s.tz),
        ];
        let spatial = tiles[0] * tiles[1] * tiles[2];
        if spatial > MAX_DISPATCH || p.tiles.len() > MAX_DISPATCH {
            return Err(KernelError::DispatchLimit {
                dims,
                limit: MAX_DISPATCH,
            });
        }
        self.macs += p.macs_per_voxel as f64 * dims.iter().product::<usize>() as f64;
        let (meta, cis_at, comap_at) = p.meta();
        let wb = self.ctx.storage("conv weights", &p.weights);
        let mb = self.ctx.storage("conv tables", &meta);
        let (wb, mb) = (self.own(wb), self.own(mb));
        let params = [
            dims[0] as u32,
            dims[1] as u32,
            dims[2] as u32,
            tiles[1] as u32,
            tiles[2] as u32,
            0,
            cis_at,
            comap_at,
            p.bias_offset as u32,
            u32::from(elu.is_some()),
            elu.unwrap_or(0.0).to_bits(),
            0,
        ];
        self.push(
            shaders::CONV,
            &s.wgsl_prefix(),
            "conv3d",
            &params,
            [
                Some(Src::Value(input)),
                Some(Src::Value(output)),
                Some(wb),
                Some(mb),
            ],
            [spatial as u32, p.tiles.len() as u32, 1],
        )
    }

    fn finish(
        self,
        values: Vec<ValueInfo>,
        input: usize,
        output: usize,
        keep_all: bool,
    ) -> Result<Program, KernelError> {
        let staging = self.ctx.readback("readback", values[output].len());
        Ok(Program {
            dispatches: self.dispatches,
            _owned: self.owned,
            slots: self.slots,
            of_value: self.of_value,
            values,
            input,
            output,
            staging,
            macs: self.macs,
            keep_all,
        })
    }
}

fn builder(ctx: &Context, plan: SlotPlan) -> Builder<'_> {
    let SlotPlan { of_value, sizes } = plan;
    let slots = sizes
        .iter()
        .enumerate()
        .map(|(i, &n)| ctx.activation(&format!("activation {i}"), n))
        .collect();
    Builder {
        ctx,
        dispatches: Vec::new(),
        owned: Vec::new(),
        slots,
        of_value,
        macs: 0.0,
    }
}

impl Program {
    /// The U-Net. `keep_all` keeps every value readable (tests), unfused.
    pub fn unet(ctx: &Context, bundle: &Bundle, keep_all: bool) -> Result<Self, KernelError> {
        let g = &bundle.unet.graph;
        let probs = bundle.unet.probs;
        let keep = kept(g.values.len(), keep_all, probs);
        let tensor = |name: &str| bundle.weights.data(name);
        let schedule = plan::unet_schedule(g, &keep, GPU_FUSIONS);
        let mut b = builder(ctx, schedule.slots);
        for step in &schedule.steps {
            let node = &step.node;
            let iv = &g.values[node.inputs[0]];
            let ov = &g.values[node.output];
            let (x, y) = (node.inputs[0], node.output);
            match &node.kind {
                UnetNode::Conv {
                    weight,
                    bias,
                    k,
                    c_in,
                    c_out,
                } => {
                    let spec = ConvSpec {
                        bias: bias.as_deref().map(tensor),
                        ..ConvSpec::new(tensor(weight), *c_out, *c_in, *k)
                    };
                    b.conv(&spec, x, y, iv.dims, step.elu)?;
                }
                UnetNode::Elu { alpha } => {
                    let n = ov.len() as u32;
                    b.push(
                        shaders::ELEMENTWISE,
                        "",
                        "elu",
                        &[n, voxels(ov) as u32, 0, alpha.to_bits()],
                        [Some(Src::Value(x)), Some(Src::Value(y)), None, None],
                        [groups_for(ov.len()), 1, 1],
                    )?;
                }
                UnetNode::Affine { scale, shift } => {
                    let mut a = tensor(scale).to_vec();
                    a.extend_from_slice(tensor(shift));
                    let ab = b.ctx.storage("affine", &a);
                    let ab = b.own(ab);
                    b.push(
                        shaders::ELEMENTWISE,
                        "",
                        "affine",
                        &[ov.len() as u32, voxels(ov) as u32, 0, 0],
                        [Some(Src::Value(x)), Some(Src::Value(y)), Some(ab), None],
                        [groups_for(ov.len()), 1, 1],
                    )?;
                }
                UnetNode::MaxPool | UnetNode::Upsample => {
                    let d = iv.dims.map(|v| v as u32);
                    let entry = if matches!(node.kind, UnetNode::MaxPool) {
                        "maxpool2"
                    } else {
                        "upsample2"
                    };
                    b.push(
                        shaders::POOL,
                        "",
                        entry,
                        &[ov.len() as u32, d[0], d[1], d[2], 0, 0, 0, 0],
                        [Some(Src::Value(x)), Some(Src::Value(y)), None, None],
                        [groups_for(ov.len()), 1, 1],
                    )?;
                }
                UnetNode::Concat => {
                    let mut at = 0usize;
                    for &v in &node.inputs {
                        let len = g.values[v].len();
                        b.push(
                            shaders::ELEMENTWISE,
                            "",
                            "copy_at",
                            &[len as u32, 0, at as u32, 0],
                            [Some(Src::Value(v)), Some(Src::Value(y)), None, None],
                            [groups_for(len), 1, 1],
                        )?;
                        at += len;
                    }
                }
                UnetNode::Softmax => {
                    let n = voxels(iv);
                    b.push(
                        shaders::ELEMENTWISE,
                        "",
                        "softmax",
                        &[n as u32, n as u32, iv.channels as u32, 0],
                        [Some(Src::Value(x)), Some(Src::Value(y)), None, None],
                        [groups_for(n), 1, 1],
                    )?;
                }
            }
        }
        b.finish(g.values.clone(), g.input, probs, keep_all)
    }

    /// The E3CNN. `keep_all` keeps every value readable (tests).
    pub fn e3cnn(ctx: &Context, bundle: &Bundle, keep_all: bool) -> Result<Self, KernelError> {
        let g = &bundle.e3cnn.graph;
        let out = bundle.e3cnn.output;
        let keep = kept(g.values.len(), keep_all, out);
        let tensor = |name: &str| bundle.weights.data(name);
        let schedule = plan::e3_schedule(g, &keep, GPU_FUSIONS);
        let mut b = builder(ctx, schedule.slots);
        for step in &schedule.steps {
            let node = &step.node;
            let (x, y) = (node.inputs[0], node.output);
            let iv = &g.values[x];
            let n = voxels(iv);
            match &node.kind {
                E3Node::Conv {
                    kernel,
                    self_connection,
                    k,
                    irreps_in,
                    irreps_out,
                    // a compact (v2) kernel is assembled at load under `kernel`
                    ..
                } => {
                    // Parity classes contiguous, so a channel tile shares its zero blocks.
                    let (ki, ko) = (plan::class_keys(irreps_in), plan::class_keys(irreps_out));
                    let spec = ConvSpec {
                        centre: Some(tensor(self_connection)),
                        classes: Some((&ki, &ko)),
                        ..ConvSpec::new(tensor(kernel), irreps_out.dim(), irreps_in.dim(), *k)
                    };
                    b.conv(&spec, x, y, iv.dims, None)?;
                }
                E3Node::Norm {
                    irreps,
                    eps,
                    weight,
                    bias,
                } => {
                    let copies = plan::norm_copies(irreps, tensor(weight), tensor(bias));
                    let table: Vec<u32> = copies
                        .iter()
                        .flat_map(|c| {
                            [
                                c.copy.offset as u32,
                                c.copy.dim as u32,
                                u32::from(c.copy.scalar),
                                0,
                                c.weight.to_bits(),
                                c.bias.unwrap_or(0.0).to_bits(),
                                0,
                                0,
                            ]
                        })
                        .collect();
                    let nc = copies.len();
                    let nch = (n / 4096).clamp(1, 64);
                    let tb = b.ctx.storage("norm table", &table);
                    let tb = b.own(tb);
                    let scratch = b.ctx.activation("norm partials", 2 * nc * nch + 2 * nc);
                    let sb = b.own(scratch);
                    let params = [n as u32, nch as u32, nc as u32, eps.to_bits(), 0, 0, 0, 0];
                    let vx = Some(Src::Value(x));
                    b.push(
                        shaders::E3,
                        "",
                        "norm_sum",
                        &params,
                        [vx, Some(sb), None, Some(tb)],
                        [nch as u32, nc as u32, 1],
                    )?;
                    b.push(
                        shaders::E3,
                        "",
                        "norm_sq",
                        &params,
                        [vx, Some(sb), None, Some(tb)],
                        [nch as u32, nc as u32, 1],
                    )?;
                    b.push(
                        shaders::E3,
                        "",
                        "norm_finalize",
                        &params,
                        [vx, Some(sb), None, Some(tb)],
                        [nc.div_ceil(64) as u32, 1, 1],
                    )?;
                    let max_dim = copies.iter().map(|c| c.copy.dim).max().unwrap_or(1);
                    b.push(
                        shaders::E3,
                        "",
                        "norm_apply",
                        &params,
                        [vx, Some(Src::Value(y)), Some(sb), Some(tb)],
                        [groups_for(max_dim * n), nc as u32, 1],
                    )?;
                }
                E3Node::Gate {
                    c_out,
                    segments,
                    consts,
                } => {
                    let table = gate_table(*c_out, segments);
                    let tb = b.ctx.storage("gate table", &table);
                    let tb = b.own(tb);
                    let params = [
                        n as u32,
                        0,
                        *c_out as u32,
                        0,
                        consts[0].to_bits(),
                        consts[1].to_bits(),
                        consts[2].to_bits(),
                        0,
                    ];
                    b.push(
                        shaders::E3,
                        "",
                        "gate",
                        &params,
                        [Some(Src::Value(x)), Some(Src::Value(y)), None, Some(tb)],
                        [groups_for(c_out * n), 1, 1],
                    )?;
                }
                E3Node::Pool { irreps } => {
                    let table: Vec<u32> = plan::irrep_copies(irreps)
                        .iter()
                        .flat_map(|c| [c.offset as u32, c.dim as u32, u32::from(c.scalar), 0])
                        .collect();
                    let nc = table.len() / 4;
                    let tb = b.ctx.storage("pool table", &table);
                    let tb = b.own(tb);
                    let d = iv.dims.map(|v| v as u32);
                    let items = nc * n / 8;
                    b.push(
                        shaders::POOL,
                        "",
                        "e3pool",
                        &[items as u32, d[0], d[1], d[2], nc as u32, 0, 0, 0],
                        [Some(Src::Value(x)), Some(Src::Value(y)), None, Some(tb)],
                        [groups_for(items), 1, 1],
                    )?;
                }
                E3Node::Heads { pools, eps } => {
                    let bits = pools
                        .iter()
                        .enumerate()
                        .map(|(r, p)| u32::from(*p == HeadPool::MeanUnit) << r)
                        .sum::<u32>();
                    let nch = (n / 4096).clamp(1, 64);
                    let scratch = b.ctx.activation("head partials", 4 * 3 * nch);
                    let sb = b.own(scratch);
                    let params = [n as u32, nch as u32, bits, eps.to_bits(), 0, 0, 0, 0];
                    b.push(
                        shaders::E3,
                        "",
                        "heads_partial",
                        &params,
                        [Some(Src::Value(x)), Some(sb), None, None],
                        [nch as u32, 3, 1],
                    )?;
                    b.push(
                        shaders::E3,
                        "",
                        "heads_final",
                        &params,
                        [Some(Src::Value(x)), Some(Src::Value(y)), Some(sb), None],
                        [1, 1, 1],
                    )?;
                }
            }
        }
        b.finish(g.values.clone(), g.input, out, keep_all)
    }

    fn encode(&self, ctx: &Context, input: &[f32]) -> wgpu::CommandEncoder {
        let bytes: Vec<u8> = input.iter().flat_map(|v| v.to_le_bytes()).collect();
        ctx.queue
            .write_buffer(&self.slots[self.of_value[self.input]], 0, &bytes);
        let mut enc = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("network"),
            });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("network"),
                timestamp_writes: None,
            });
            for d in &self.dispatches {
                pass.set_pipeline(&d.pipeline);
                pass.set_bind_group(0, &d.bind, &[]);
                pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
            }
        }
        enc
    }

    /// Runs the network; `out` receives the output value (probabilities or the 9 head values).
    pub fn run(&self, ctx: &Context, input: &[f32], out: &mut Vec<f32>) -> Result<(), KernelError> {
        let mut enc = self.encode(ctx, input);
        let len = self.values[self.output].len();
        enc.copy_buffer_to_buffer(
            &self.slots[self.of_value[self.output]],
            0,
            &self.staging,
            0,
            (4 * len) as u64,
        );
        ctx.finish_and_read(enc, &self.staging, len, out)
    }

    /// Runs the network and reads every value back, by name (a `keep_all` program).
    pub fn run_all(
        &self,
        ctx: &Context,
        input: &[f32],
    ) -> Result<HashMap<String, Vec<f32>>, KernelError> {
        if !self.keep_all {
            return Err(KernelError::ValuesNotKept);
        }
        let mut out = Vec::new();
        self.run(ctx, input, &mut out)?;
        let mut all = HashMap::new();
        for (v, info) in self.values.iter().enumerate() {
            let len = info.len();
            let staging = ctx.readback("value", len);
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("value"),
                });
            enc.copy_buffer_to_buffer(
                &self.slots[self.of_value[v]],
                0,
                &staging,
                0,
                (4 * len) as u64,
            );
            let mut data = Vec::new();
            ctx.finish_and_read(enc, &staging, len, &mut data)?;
            all.insert(info.name.clone(), data);
        }
        Ok(all)
    }
}

/// Per output channel of a gate: (kind 0 relu / 1 tanh / 2 gated, source, gate, 0).
fn gate_table(c_out: usize, segments: &[crate::manifest::GateSegment]) -> Vec<u32> {
    plan::gate_chans(c_out, segments)
        .into_iter()
        .flat_map(|c| match c {
            GateChan::Relu { src } => [0, src as u32, 0, 0],
            GateChan::Tanh { src } => [1, src as u32, 0, 0],
            GateChan::Gated { src, gate } => [2, src as u32, gate as u32, 0],
        })
        .collect()
}

/// One convolution as its own program (tests against the CPU conv).
pub(crate) fn conv_once(
    ctx: &Context,
    spec: &ConvSpec<'_>,
    input: &[f32],
    dims: [usize; 3],
    elu: Option<f32>,
) -> Result<Vec<f32>, KernelError> {
    let values = vec![
        ValueInfo {
            name: "input".into(),
            channels: spec.c_in,
            dims,
        },
        ValueInfo {
            name: "output".into(),
            channels: spec.c_out,
            dims,
        },
    ];
    let slots = values
        .iter()
        .map(|v| ctx.activation(&v.name, v.len()))
        .collect();
    let mut b = Builder {
        ctx,
        dispatches: Vec::new(),
        owned: Vec::new(),
        slots,
        of_value: vec![0, 1],
        macs: 0.0,
    };
    b.conv(spec, 0, 1, dims, elu)?;
    let program = b.finish(values, 0, 1, false)?;
    let mut out = Vec::new();
    program.run(ctx, input, &mut out)?;
    Ok(out)
}
