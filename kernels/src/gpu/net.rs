//! Both networks compiled for the GPU: every op becomes one or a few
//! dispatches recorded once (pipeline + bind group + workgroup counts), over
//! activation buffers shared by values whose lifetimes do not overlap. A run
//! uploads the input, replays every dispatch in one compute pass, copies the
//! one output the pipeline needs into a staging buffer, and submits once.

use std::collections::HashMap;

use crate::backend::KernelError;
use crate::bundle::Bundle;
use crate::gpu::context::{Context, shaders};
use crate::gpu::conv::{ConvWeights, PackedConvGpu};
use crate::graph::{E3Node, Graph, Node, UnetNode, ValueInfo};
use crate::manifest::{GateSegment, HeadPool, ScalarAct};

/// Elementwise shaders loop over their range: this many workgroups at most.
const MAX_GROUPS: usize = 16384;
/// Threads per workgroup of the non-conv shaders.
const WG: usize = 256;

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

/// Buffer assignment by liveness: value → slot and slot sizes. `fused[i]`:
/// node `i` writes node `i + 1`'s output, so its inputs live through `i + 1`.
fn plan_slots<K>(g: &Graph<K>, keep: &[usize], fused: &[bool]) -> (Vec<usize>, Vec<usize>) {
    let nv = g.values.len();
    let mut last_use = vec![0usize; nv];
    for (i, node) in g.nodes.iter().enumerate() {
        last_use[node.output] = last_use[node.output].max(i);
        let until = if fused.get(i).copied().unwrap_or(false) {
            i + 1
        } else {
            i
        };
        for &v in &node.inputs {
            last_use[v] = last_use[v].max(until);
        }
    }
    for &v in keep {
        last_use[v] = usize::MAX;
    }
    let mut of_value = vec![usize::MAX; nv];
    let mut sizes: Vec<usize> = Vec::new();
    let mut free: Vec<usize> = Vec::new();
    let mut take = |len: usize, free: &mut Vec<usize>| {
        let best = free
            .iter()
            .enumerate()
            .min_by_key(|&(_, &s)| sizes[s].abs_diff(len))
            .map(|(k, _)| k);
        let s = match best {
            Some(k) => free.swap_remove(k),
            None => {
                sizes.push(0);
                sizes.len() - 1
            }
        };
        sizes[s] = sizes[s].max(len);
        s
    };
    of_value[g.input] = take(g.values[g.input].len(), &mut free);
    for (i, node) in g.nodes.iter().enumerate() {
        // Taken before the inputs are released: an op never writes over its inputs.
        if of_value[node.output] == usize::MAX {
            of_value[node.output] = take(g.values[node.output].len(), &mut free);
        }
        let mut done = node.inputs.clone();
        done.push(node.output);
        done.sort_unstable();
        done.dedup();
        for v in done {
            if last_use[v] == i {
                free.push(of_value[v]);
            }
        }
    }
    (of_value, sizes)
}

fn groups_for(items: usize) -> u32 {
    items.div_ceil(WG).clamp(1, MAX_GROUPS) as u32
}

fn tensor<'a>(b: &'a Bundle, name: &str) -> &'a [f32] {
    // Bundle::load has checked that every tensor a graph names exists.
    b.tensor(name).map_or(&[], |t| &t.data[..])
}

fn voxels(v: &ValueInfo) -> usize {
    v.dims.iter().product()
}

struct Builder<'c> {
    ctx: &'c mut Context,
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
        w: ConvWeights<'_>,
        order: Option<&[usize]>,
        input: usize,
        output: usize,
        dims: [usize; 3],
        elu: Option<f32>,
    ) -> Result<(), KernelError> {
        let p = PackedConvGpu::new(w, order, dims);
        let s = p.shape;
        let tiles = [
            dims[0].div_ceil(s.tx),
            dims[1].div_ceil(s.ty),
            dims[2].div_ceil(s.tz),
        ];
        let spatial = tiles[0] * tiles[1] * tiles[2];
        if spatial > 65535 || p.tiles.len() > 65535 {
            return Err(KernelError::Device {
                backend: "gpu",
                reason: format!(
                    "a {dims:?} convolution needs more workgroups than a dispatch allows"
                ),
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

fn builder<'c, K>(
    ctx: &'c mut Context,
    g: &Graph<K>,
    keep: &[usize],
    fused: &[bool],
) -> Builder<'c> {
    let (of_value, sizes) = plan_slots(g, keep, fused);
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
    pub fn unet(ctx: &mut Context, bundle: &Bundle, keep_all: bool) -> Result<Self, KernelError> {
        let g = &bundle.unet;
        let probs = bundle.unet_probs;
        let keep: Vec<usize> = if keep_all {
            (0..g.values.len()).collect()
        } else {
            vec![probs]
        };
        // A conv whose only reader is the next op, an ELU, writes the ELU's value.
        let fuse: Vec<bool> = (0..g.nodes.len())
            .map(|i| {
                let n = &g.nodes[i];
                !keep_all
                    && matches!(n.kind, UnetNode::Conv { .. })
                    && g.nodes.get(i + 1).is_some_and(|m| {
                        matches!(m.kind, UnetNode::Elu { .. }) && m.inputs == [n.output]
                    })
                    && n.output != probs
                    && g.nodes
                        .iter()
                        .filter(|m| m.inputs.contains(&n.output))
                        .count()
                        == 1
            })
            .collect();
        let mut b = builder(ctx, g, &keep, &fuse);
        let mut skip = false;
        for (i, node) in g.nodes.iter().enumerate() {
            if std::mem::take(&mut skip) {
                continue;
            }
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
                    let (out, elu) =
                        match (fuse[i], g.nodes.get(i + 1).map(|m| (&m.kind, m.output))) {
                            (true, Some((UnetNode::Elu { alpha }, next))) => {
                                skip = true;
                                (next, Some(*alpha))
                            }
                            _ => (y, None),
                        };
                    let w = ConvWeights {
                        weight: tensor(bundle, weight),
                        self_connection: None,
                        bias: bias.as_deref().map(|n| tensor(bundle, n)),
                        c_out: *c_out,
                        c_in: *c_in,
                        k: *k,
                    };
                    b.conv(w, None, x, out, iv.dims, elu)?;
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
                    let mut a = tensor(bundle, scale).to_vec();
                    a.extend_from_slice(tensor(bundle, shift));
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
    pub fn e3cnn(ctx: &mut Context, bundle: &Bundle, keep_all: bool) -> Result<Self, KernelError> {
        let g = &bundle.e3cnn;
        let out = bundle.e3cnn_output;
        let keep: Vec<usize> = if keep_all {
            (0..g.values.len()).collect()
        } else {
            vec![out]
        };
        let mut b = builder(ctx, g, &keep, &[]);
        for node in &g.nodes {
            let Node { inputs, output, .. } = node;
            let (x, y) = (inputs[0], *output);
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
                    let keys = crate::net::class_keys(irreps_out);
                    let mut order: Vec<usize> = (0..irreps_out.dim()).collect();
                    order.sort_by_key(|&c| keys[c]);
                    let w = ConvWeights {
                        weight: tensor(bundle, kernel),
                        self_connection: Some(tensor(bundle, self_connection)),
                        bias: None,
                        c_out: irreps_out.dim(),
                        c_in: irreps_in.dim(),
                        k: *k,
                    };
                    b.conv(w, Some(&order), x, y, iv.dims, None)?;
                }
                E3Node::Norm {
                    irreps,
                    eps,
                    weight,
                    bias,
                } => {
                    let (w, bs) = (tensor(bundle, weight), tensor(bundle, bias));
                    let mut table: Vec<u32> = Vec::new();
                    let mut ib = 0;
                    let copies: Vec<_> = irreps.copies().collect();
                    for (u, (offset, ir)) in copies.iter().enumerate() {
                        let bias = if ir.is_scalar() {
                            ib += 1;
                            bs[ib - 1]
                        } else {
                            0.0
                        };
                        table.extend([
                            *offset as u32,
                            ir.dim() as u32,
                            u32::from(ir.is_scalar()),
                            0,
                            w[u].to_bits(),
                            bias.to_bits(),
                            0,
                            0,
                        ]);
                    }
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
                    let max_dim = copies.iter().map(|(_, r)| r.dim()).max().unwrap_or(1);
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
                    let table: Vec<u32> = irreps
                        .copies()
                        .flat_map(|(o, r)| [o as u32, r.dim() as u32, u32::from(r.is_scalar()), 0])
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
            return Err(KernelError::Device {
                backend: "gpu",
                reason: "this program reuses buffers; build it with keep_all".into(),
            });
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
fn gate_table(c_out: usize, segments: &[GateSegment]) -> Vec<u32> {
    let mut t = vec![[0u32; 4]; c_out];
    for seg in segments {
        match *seg {
            GateSegment::Scalar {
                act,
                in_start,
                out_start,
                count,
            } => {
                for j in 0..count {
                    let kind = match act {
                        ScalarAct::Relu => 0,
                        ScalarAct::Tanh => 1,
                    };
                    t[out_start + j] = [kind, (in_start + j) as u32, 0, 0];
                }
            }
            GateSegment::Gated {
                l,
                mul,
                in_start,
                gate_start,
                out_start,
            } => {
                let d = 2 * l as usize + 1;
                for u in 0..mul {
                    for m in 0..d {
                        t[out_start + u * d + m] =
                            [2, (in_start + u * d + m) as u32, (gate_start + u) as u32, 0];
                    }
                }
            }
        }
    }
    t.into_iter().flatten().collect()
}

/// One convolution as its own program (tests against the CPU conv).
pub(crate) fn conv_once(
    ctx: &mut Context,
    w: ConvWeights<'_>,
    input: &[f32],
    dims: [usize; 3],
    elu: Option<f32>,
) -> Result<Vec<f32>, KernelError> {
    let values = vec![
        ValueInfo {
            name: "input".into(),
            channels: w.c_in,
            dims,
        },
        ValueInfo {
            name: "output".into(),
            channels: w.c_out,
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
    b.conv(w, None, 0, 1, dims, elu)?;
    let program = b.finish(values, 0, 1, false)?;
    let mut out = Vec::new();
    program.run(ctx, input, &mut out)?;
    Ok(out)
}
