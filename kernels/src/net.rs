//! The two networks, compiled from a validated bundle for the CPU: packed
//! convolutions, per-op parameters, and buffers allocated once (values share
//! buffers when their lifetimes do not overlap).

use crate::bundle::Bundle;
use crate::conv::Epilogue;
use crate::graph::{E3Node, Graph, Node, UnetNode, ValueInfo};
use crate::irreps::Irreps;
use crate::manifest::{GateSegment, HeadPool, ScalarAct};
use crate::ops::{self, GateChan, IrrepCopy, NormCopy};
use crate::winograd::{Algorithm, ConvOp, ConvOpScratch};

/// Most inputs one op reads.
pub const MAX_INPUTS: usize = 4;

/// Called after every op with the value it defined.
pub type Observer<'a> = &'a mut dyn FnMut(&ValueInfo, &[f32]);

/// Buffer assignment: value → slot, slots sized for their largest value.
#[derive(Debug, Clone)]
struct Slots {
    of_value: Vec<usize>,
    bufs: Vec<Vec<f32>>,
}

impl Slots {
    /// `reads_until[i]`: node `i` runs as part of a fused step that writes
    /// the output of node `reads_until[i]` (≥ `i`) while still reading node
    /// `i`'s inputs, so those inputs must live through that node. Missing
    /// entries mean `i` (no fusion).
    fn plan<K>(g: &Graph<K>, keep: &[usize], reads_until: &[usize]) -> Self {
        let nv = g.values.len();
        // Last op that touches each value (its definition if nothing reads it).
        let mut last_use = vec![0usize; nv];
        for (i, node) in g.nodes.iter().enumerate() {
            last_use[node.output] = i;
            let until = reads_until.get(i).copied().unwrap_or(i).max(i);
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
        let take = |len: usize, free: &mut Vec<usize>, sizes: &mut Vec<usize>| {
            // Prefer the free slot whose size is closest to what is needed.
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
        of_value[g.input] = take(g.values[g.input].len(), &mut free, &mut sizes);
        for (i, node) in g.nodes.iter().enumerate() {
            // Taken before the inputs are released: an op never writes over its inputs.
            of_value[node.output] = take(g.values[node.output].len(), &mut free, &mut sizes);
            let mut done: Vec<usize> = node.inputs.clone();
            done.push(node.output);
            done.sort_unstable();
            done.dedup();
            for v in done {
                if last_use[v] == i {
                    free.push(of_value[v]);
                }
            }
        }
        Self {
            of_value,
            bufs: sizes.into_iter().map(|s| vec![0.0; s]).collect(),
        }
    }
}

fn copies_of(ir: &Irreps) -> Vec<IrrepCopy> {
    ir.copies()
        .map(|(offset, r)| IrrepCopy {
            offset,
            dim: r.dim(),
            scalar: r.is_scalar(),
        })
        .collect()
}

/// The parity class of an irrep for packing convolutions: kernels from
/// spherical harmonics of parity `(-1)^l` connect `0e` only to {0e, 1o, 2e…},
/// `0o` only to {0o, 1e, 2o…}; ordering channels [0e | natural l>0 |
/// unnatural l>0 | 0o] makes every output group read one contiguous range.
pub(crate) fn class_keys(ir: &Irreps) -> Vec<u8> {
    let mut keys = Vec::with_capacity(ir.dim());
    for b in ir.blocks() {
        let key = match (b.ir.l, b.ir.p == b.ir.sh_parity()) {
            (0, true) => 0,
            (_, true) => 1,
            (0, false) => 3,
            (_, false) => 2,
        };
        keys.extend(std::iter::repeat_n(key, b.dim()));
    }
    keys
}

/// Runs `node` with inputs read from their slots and the output slot taken out.
fn with_io<K, R>(
    slots: &mut Slots,
    node: &Node<K>,
    f: impl FnOnce(&[&[f32]], &mut [f32]) -> R,
    out_len: usize,
) -> R {
    let os = slots.of_value[node.output];
    let mut out = std::mem::take(&mut slots.bufs[os]);
    // Ops read at most MAX_INPUTS values (checked when the graph is built).
    let mut ins: [&[f32]; MAX_INPUTS] = [&[]; MAX_INPUTS];
    for (slot, &v) in ins.iter_mut().zip(&node.inputs) {
        *slot = &slots.bufs[slots.of_value[v]][..];
    }
    let r = f(
        &ins[..node.inputs.len().min(MAX_INPUTS)],
        &mut out[..out_len],
    );
    slots.bufs[os] = out;
    r
}

#[derive(Debug, Clone)]
enum UnetOpC {
    Conv(Box<ConvOp>),
    Elu(f32),
    Affine(Vec<f32>, Vec<f32>),
    MaxPool,
    Upsample,
    Concat,
    Softmax,
}

/// The segmentation U-Net on the CPU.
#[derive(Debug, Clone)]
pub struct UNet {
    graph: Graph<UnetNode>,
    ops: Vec<UnetOpC>,
    /// The fused schedule run without an observer (see [`UnetStep`]).
    steps: Vec<UnetStep>,
    slots: Slots,
    scratch: ConvOpScratch,
    upsample_scratch: Vec<f32>,
    probs: usize,
    macs: f64,
}

/// One pass of the fused U-Net schedule: op `op` (an index into the graph's
/// nodes) reading `node.inputs` and writing `node.output`. A conv whose only
/// reader is an ELU writes the ELU's value (or the value of the channel
/// affine that alone reads the ELU), both applied as results leave the
/// register tile; a concat whose only reader is a conv is never built,
/// the conv padding its operands straight into its scratch.
#[derive(Debug, Clone)]
struct UnetStep {
    op: usize,
    node: Node<UnetNode>,
    elu: Option<f32>,
    /// The channel affine (folded BatchNorm) node applied after the ELU.
    affine: Option<usize>,
}

/// The fused schedule of `graph` and, per node, the last node of the step
/// that contains it (for [`Slots::plan`]).
fn unet_schedule(graph: &Graph<UnetNode>, keep: &[usize]) -> (Vec<UnetStep>, Vec<usize>) {
    let nodes = &graph.nodes;
    let sole_reader = |i: usize, want: &dyn Fn(&UnetNode) -> bool| -> bool {
        let v = nodes[i].output;
        nodes
            .get(i + 1)
            .is_some_and(|m| want(&m.kind) && m.inputs == [v])
            && !keep.contains(&v)
            && nodes.iter().filter(|m| m.inputs.contains(&v)).count() == 1
    };
    let is_conv = |k: &UnetNode| matches!(k, UnetNode::Conv { .. });
    let is_elu = |k: &UnetNode| matches!(k, UnetNode::Elu { .. });
    let mut steps = Vec::new();
    let mut reads_until: Vec<usize> = (0..nodes.len()).collect();
    let mut i = 0;
    while i < nodes.len() {
        let concat_folded = matches!(nodes[i].kind, UnetNode::Concat) && sole_reader(i, &is_conv);
        let conv = if concat_folded { i + 1 } else { i };
        let elu = match (&nodes[conv].kind, nodes.get(conv + 1).map(|n| &n.kind)) {
            (UnetNode::Conv { .. }, Some(UnetNode::Elu { alpha }))
                if sole_reader(conv, &is_elu) =>
            {
                Some(*alpha)
            }
            _ => None,
        };
        let is_affine = |k: &UnetNode| matches!(k, UnetNode::Affine { .. });
        let affine = (elu.is_some() && sole_reader(conv + 1, &is_affine)).then_some(conv + 2);
        let last = affine.unwrap_or(conv + usize::from(elu.is_some()));
        steps.push(UnetStep {
            op: conv,
            node: Node {
                inputs: nodes[i].inputs.clone(),
                output: nodes[last].output,
                kind: nodes[conv].kind.clone(),
            },
            elu,
            affine,
        });
        for r in &mut reads_until[i..=last] {
            *r = last;
        }
        i = last + 1;
    }
    (steps, reads_until)
}

fn tensor<'a>(b: &'a Bundle, name: &str) -> &'a [f32] {
    // Bundle::load has checked that every tensor a graph names exists.
    b.tensor(name).map_or(&[], |t| &t.data[..])
}

impl UNet {
    /// The algorithm of every convolution: (output value, "direct" | "winograd" | "tapwise").
    pub fn conv_algorithms(&self) -> Vec<(String, &'static str)> {
        self.graph
            .nodes
            .iter()
            .zip(&self.ops)
            .filter_map(|(n, op)| match op {
                UnetOpC::Conv(c) => Some((
                    self.graph.values[n.output].name.clone(),
                    c.algorithm().family(),
                )),
                _ => None,
            })
            .collect()
    }

    pub fn new(bundle: &Bundle) -> Self {
        Self::with_algorithm(bundle, None)
    }

    /// As [`Self::new`], with every convolution's algorithm forced (tests).
    pub fn with_algorithm(bundle: &Bundle, algorithm: Option<Algorithm>) -> Self {
        Self::build(
            bundle.unet.clone(),
            bundle.unet_logits,
            bundle.unet_probs,
            &|name| tensor(bundle, name),
            algorithm,
        )
    }

    /// The U-Net of a second-stage eye model ([`crate::EyeStage`]).
    pub fn for_eye_stage(stage: &crate::EyeStage) -> Self {
        Self::build(
            stage.unet.clone(),
            stage.unet_logits,
            stage.unet_probs,
            &|name| stage.tensor(name).map_or(&[], |t| &t.data[..]),
            None,
        )
    }

    fn build<'a>(
        graph: Graph<UnetNode>,
        logits: usize,
        probs: usize,
        tensor: &dyn Fn(&str) -> &'a [f32],
        algorithm: Option<Algorithm>,
    ) -> Self {
        let mut macs = 0.0;
        let ops = graph
            .nodes
            .iter()
            .map(|n| match &n.kind {
                UnetNode::Conv {
                    weight,
                    bias,
                    k,
                    c_in,
                    c_out,
                } => {
                    let conv = ConvOp::new(
                        tensor(weight),
                        None,
                        bias.as_deref().map(tensor),
                        *c_out,
                        *c_in,
                        *k,
                        None,
                        graph.values[n.inputs[0]].dims,
                        algorithm,
                    );
                    macs += conv.macs();
                    UnetOpC::Conv(Box::new(conv))
                }
                UnetNode::Elu { alpha } => UnetOpC::Elu(*alpha),
                UnetNode::Affine { scale, shift } => {
                    UnetOpC::Affine(tensor(scale).to_vec(), tensor(shift).to_vec())
                }
                UnetNode::MaxPool => UnetOpC::MaxPool,
                UnetNode::Upsample => UnetOpC::Upsample,
                UnetNode::Concat => UnetOpC::Concat,
                UnetNode::Softmax => UnetOpC::Softmax,
            })
            .collect();
        let keep = [logits, probs];
        let (steps, reads_until) = unet_schedule(&graph, &keep);
        let slots = Slots::plan(&graph, &keep, &reads_until);
        Self {
            graph,
            ops,
            steps,
            slots,
            scratch: ConvOpScratch::default(),
            upsample_scratch: Vec::new(),
            probs,
            macs,
        }
    }

    pub fn input_dims(&self) -> [usize; 3] {
        self.graph.values[self.graph.input].dims
    }

    /// Multiply-adds issued per forward.
    pub fn macs(&self) -> f64 {
        self.macs
    }

    /// Runs the network on `input` (`[X, Y, Z]`, C-order); returns the
    /// softmax probabilities `[classes, X, Y, Z]`. Panics if `input` is not
    /// `X·Y·Z` long ([`crate::CpuBackend`] checks shapes and returns errors).
    pub fn forward(&mut self, input: &[f32], mut observe: Option<Observer<'_>>) -> &[f32] {
        let g = &self.graph;
        let is = self.slots.of_value[g.input];
        let want = g.values[g.input].len();
        assert_eq!(
            input.len(),
            want,
            "network input has {} values, expected {want} (the backend checks shapes first)",
            input.len()
        );
        self.slots.bufs[is][..want].copy_from_slice(input);
        // With an observer every node runs on its own, so each value exists.
        let unfused: Vec<UnetStep>;
        let steps = if observe.is_some() {
            unfused = (0..g.nodes.len())
                .map(|i| UnetStep {
                    op: i,
                    node: g.nodes[i].clone(),
                    elu: None,
                    affine: None,
                })
                .collect();
            &unfused
        } else {
            &self.steps
        };
        for step in steps {
            let node = &step.node;
            let ops_all = &self.ops;
            let op = &ops_all[step.op];
            let ov = &g.values[node.output];
            let iv = &g.values[node.inputs[0]];
            let n_in: usize = iv.dims.iter().product();
            let scratch = &mut self.scratch;
            let upsample_scratch = &mut self.upsample_scratch;
            with_io(
                &mut self.slots,
                node,
                |ins, out| match op {
                    UnetOpC::Conv(c) => {
                        // The operands of a folded concat, each cut to its value's length.
                        let mut parts: [&[f32]; MAX_INPUTS] = [&[]; MAX_INPUTS];
                        for ((part, buf), &v) in parts.iter_mut().zip(ins).zip(&node.inputs) {
                            *part = &buf[..g.values[v].len()];
                        }
                        let affine = match step.affine.map(|a| &ops_all[a]) {
                            Some(UnetOpC::Affine(scale, shift)) => Some((&scale[..], &shift[..])),
                            _ => None,
                        };
                        let epi = Epilogue {
                            elu: step.elu,
                            affine,
                        };
                        c.forward_parts(&parts[..ins.len()], iv.dims, out, scratch, epi)
                    }
                    UnetOpC::Elu(a) => ops::elu(&ins[0][..iv.len()], *a, out),
                    UnetOpC::Affine(s, t) => {
                        ops::channel_affine(&ins[0][..iv.len()], n_in, s, t, out)
                    }
                    UnetOpC::MaxPool => ops::maxpool2(&ins[0][..iv.len()], iv.dims, out),
                    UnetOpC::Upsample => {
                        ops::upsample2(&ins[0][..iv.len()], iv.dims, out, upsample_scratch)
                    }
                    UnetOpC::Concat => {
                        let mut at = 0;
                        for (k, &v) in node.inputs.iter().enumerate() {
                            let len = g.values[v].len();
                            out[at..at + len].copy_from_slice(&ins[k][..len]);
                            at += len;
                        }
                    }
                    UnetOpC::Softmax => {
                        ops::softmax_channels(&ins[0][..iv.len()], iv.channels, n_in, out)
                    }
                },
                ov.len(),
            );
            if let Some(obs) = observe.as_mut() {
                obs(
                    ov,
                    &self.slots.bufs[self.slots.of_value[node.output]][..ov.len()],
                );
            }
        }
        let pv = &g.values[self.probs];
        &self.slots.bufs[self.slots.of_value[self.probs]][..pv.len()]
    }
}

#[derive(Debug, Clone)]
enum E3OpC {
    Conv(Box<ConvOp>),
    Norm(Vec<NormCopy>, f32),
    Gate(Vec<GateChan>, [f32; 3]),
    Pool(Vec<IrrepCopy>),
    Heads([HeadPool; 3], f32),
}

/// The E(3)-equivariant CNN on the CPU.
#[derive(Debug, Clone)]
pub struct E3Cnn {
    graph: Graph<E3Node>,
    ops: Vec<E3OpC>,
    /// The fused schedule run without an observer (see [`E3Step`]).
    steps: Vec<E3Step>,
    slots: Slots,
    scratch: ConvOpScratch,
    /// Per-channel `(a, b)` of the instance norm a gate applies on the fly.
    norm_affine: Vec<(f32, f32)>,
    macs: f64,
    macs_dense: f64,
}

/// One pass of the fused E3CNN schedule: op `op` reading `node.inputs` and
/// writing `node.output`. An instance norm whose only reader is a gate is
/// folded into it (`norm`: the norm's op): the gate reads the conv output
/// and applies the norm's per-channel map itself.
#[derive(Debug, Clone)]
struct E3Step {
    op: usize,
    node: Node<E3Node>,
    norm: Option<usize>,
}

fn e3_schedule(graph: &Graph<E3Node>, keep: &[usize]) -> (Vec<E3Step>, Vec<usize>) {
    let nodes = &graph.nodes;
    let mut steps = Vec::new();
    let mut reads_until: Vec<usize> = (0..nodes.len()).collect();
    let mut i = 0;
    while i < nodes.len() {
        let v = nodes[i].output;
        let fold = matches!(nodes[i].kind, E3Node::Norm { .. })
            && nodes
                .get(i + 1)
                .is_some_and(|m| matches!(m.kind, E3Node::Gate { .. }) && m.inputs == [v])
            && !keep.contains(&v)
            && nodes.iter().filter(|m| m.inputs.contains(&v)).count() == 1;
        if fold {
            steps.push(E3Step {
                op: i + 1,
                node: Node {
                    inputs: nodes[i].inputs.clone(),
                    output: nodes[i + 1].output,
                    kind: nodes[i + 1].kind.clone(),
                },
                norm: Some(i),
            });
            reads_until[i] = i + 1;
            i += 2;
        } else {
            steps.push(E3Step {
                op: i,
                node: nodes[i].clone(),
                norm: None,
            });
            i += 1;
        }
    }
    (steps, reads_until)
}

fn gate_chans(c_out: usize, segments: &[GateSegment]) -> Vec<GateChan> {
    let mut chans = vec![GateChan::Relu { src: 0 }; c_out];
    for seg in segments {
        match *seg {
            GateSegment::Scalar {
                act,
                in_start,
                out_start,
                count,
            } => {
                for j in 0..count {
                    chans[out_start + j] = match act {
                        ScalarAct::Relu => GateChan::Relu { src: in_start + j },
                        ScalarAct::Tanh => GateChan::Tanh { src: in_start + j },
                    };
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
                        chans[out_start + u * d + m] = GateChan::Gated {
                            src: in_start + u * d + m,
                            gate: gate_start + u,
                        };
                    }
                }
            }
        }
    }
    chans
}

/// For every value of the E3CNN, which channels are exactly zero whatever
/// the input. Parity selection makes some vanish: a `0e` input has no
/// tensor-product path to `0o`, `1e` or `2o` outputs, and the instance norm
/// (no bias off `0e`), the gate (ReLU(0) = tanh(0) = 0, a zero irrep stays
/// zero whatever its gate) and the pool keep a zero channel zero. A
/// convolution that reads such a channel can leave its weights out: in the
/// light and paper networks that is half the input of the first block's
/// second convolution, the largest one.
pub(crate) fn structurally_zero(bundle: &Bundle, graph: &Graph<E3Node>) -> Vec<Vec<bool>> {
    let mut zero: Vec<Vec<bool>> = graph
        .values
        .iter()
        .map(|v| vec![false; v.channels])
        .collect();
    for node in &graph.nodes {
        let input = &zero[node.inputs[0]];
        let out_channels = graph.values[node.output].channels;
        let out: Vec<bool> = match &node.kind {
            E3Node::Conv {
                kernel,
                self_connection,
                k,
                irreps_in,
                irreps_out,
                ..
            } => {
                let (w, sc) = (tensor(bundle, kernel), tensor(bundle, self_connection));
                let (c_in, c_out, taps) = (irreps_in.dim(), irreps_out.dim(), k * k * k);
                if w.len() != c_out * c_in * taps || sc.len() != c_out * c_in || input.len() != c_in
                {
                    vec![false; out_channels]
                } else {
                    (0..c_out)
                        .map(|o| {
                            (0..c_in).all(|i| {
                                input[i]
                                    || (sc[o * c_in + i] == 0.0
                                        && w[(o * c_in + i) * taps..][..taps]
                                            .iter()
                                            .all(|&v| v == 0.0))
                            })
                        })
                        .collect()
                }
            }
            E3Node::Norm { irreps, bias, .. } => {
                let b = tensor(bundle, bias);
                let mut out = input.clone();
                let mut ib = 0;
                for copy in copies_of(irreps) {
                    if copy.scalar {
                        // A zero 0e channel is centred to 0, then gets its bias.
                        let has_bias = b.get(ib).is_none_or(|&v| v != 0.0);
                        ib += 1;
                        if has_bias {
                            out[copy.offset..copy.offset + copy.dim].fill(false);
                        }
                    }
                }
                out
            }
            E3Node::Gate {
                c_out, segments, ..
            } => gate_chans(*c_out, segments)
                .iter()
                .map(|c| match *c {
                    GateChan::Relu { src }
                    | GateChan::Tanh { src }
                    | GateChan::Gated { src, .. } => input.get(src).copied().unwrap_or(false),
                })
                .collect(),
            E3Node::Pool { .. } => input.clone(),
            E3Node::Heads { .. } => vec![false; out_channels],
        };
        zero[node.output] = if out.len() == out_channels {
            out
        } else {
            vec![false; out_channels]
        };
    }
    zero
}

/// [`structurally_zero`] of a bundle's E3CNN, by value name (graph order).
pub fn structurally_zero_channels(bundle: &Bundle) -> Vec<(String, Vec<bool>)> {
    let graph = &bundle.e3cnn;
    graph
        .values
        .iter()
        .map(|v| v.name.clone())
        .zip(structurally_zero(bundle, graph))
        .collect()
}

/// `weight` `[c_out, c_in, …]` with the blocks of the `zero` input channels cleared.
fn without_zero_inputs(weight: &[f32], c_out: usize, zero: &[bool]) -> Vec<f32> {
    let mut w = weight.to_vec();
    let c_in = zero.len();
    if c_in == 0 || c_out == 0 || !w.len().is_multiple_of(c_out * c_in) {
        return w;
    }
    let per = w.len() / (c_out * c_in);
    for o in 0..c_out {
        for (i, _) in zero.iter().enumerate().filter(|(_, z)| **z) {
            w[(o * c_in + i) * per..][..per].fill(0.0);
        }
    }
    w
}

impl E3Cnn {
    /// The algorithm of every convolution: (output value, "direct" | "winograd" | "tapwise").
    pub fn conv_algorithms(&self) -> Vec<(String, &'static str)> {
        self.graph
            .nodes
            .iter()
            .zip(&self.ops)
            .filter_map(|(n, op)| match op {
                E3OpC::Conv(c) => Some((
                    self.graph.values[n.output].name.clone(),
                    c.algorithm().family(),
                )),
                _ => None,
            })
            .collect()
    }

    pub fn new(bundle: &Bundle) -> Self {
        Self::with_algorithm(bundle, None)
    }

    /// As [`Self::new`], with every convolution's algorithm forced (tests).
    pub fn with_algorithm(bundle: &Bundle, algorithm: Option<Algorithm>) -> Self {
        let graph = bundle.e3cnn.clone();
        let zero = structurally_zero(bundle, &graph);
        let (mut macs, mut macs_dense) = (0.0, 0.0);
        let ops = graph
            .nodes
            .iter()
            .map(|n| match &n.kind {
                E3Node::Conv {
                    kernel,
                    self_connection,
                    k,
                    irreps_in,
                    irreps_out,
                    ..
                } => {
                    let (ki, ko) = (class_keys(irreps_in), class_keys(irreps_out));
                    let zero_in = &zero[n.inputs[0]];
                    let weight =
                        without_zero_inputs(tensor(bundle, kernel), irreps_out.dim(), zero_in);
                    let centre = without_zero_inputs(
                        tensor(bundle, self_connection),
                        irreps_out.dim(),
                        zero_in,
                    );
                    let conv = ConvOp::new(
                        &weight,
                        Some(&centre),
                        None,
                        irreps_out.dim(),
                        irreps_in.dim(),
                        *k,
                        Some((&ki, &ko)),
                        graph.values[n.inputs[0]].dims,
                        algorithm,
                    );
                    macs += conv.macs();
                    macs_dense += conv.dense_macs();
                    E3OpC::Conv(Box::new(conv))
                }
                E3Node::Norm {
                    irreps,
                    eps,
                    weight,
                    bias,
                } => {
                    let (w, b) = (tensor(bundle, weight), tensor(bundle, bias));
                    let mut ib = 0;
                    let copies = copies_of(irreps)
                        .into_iter()
                        .enumerate()
                        .map(|(u, copy)| {
                            let bias = copy.scalar.then(|| {
                                ib += 1;
                                b[ib - 1]
                            });
                            NormCopy {
                                copy,
                                weight: w[u],
                                bias,
                            }
                        })
                        .collect();
                    E3OpC::Norm(copies, *eps)
                }
                E3Node::Gate {
                    c_out,
                    segments,
                    consts,
                } => E3OpC::Gate(gate_chans(*c_out, segments), *consts),
                E3Node::Pool { irreps } => E3OpC::Pool(copies_of(irreps)),
                E3Node::Heads { pools, eps } => E3OpC::Heads(*pools, *eps),
            })
            .collect();
        let keep = [bundle.e3cnn_output];
        let (steps, reads_until) = e3_schedule(&graph, &keep);
        let slots = Slots::plan(&graph, &keep, &reads_until);
        let widest = graph.values.iter().map(|v| v.channels).max().unwrap_or(0);
        Self {
            graph,
            ops,
            steps,
            slots,
            scratch: ConvOpScratch::default(),
            norm_affine: vec![(1.0, 0.0); widest],
            macs,
            macs_dense,
        }
    }

    pub fn input_size(&self) -> usize {
        self.graph.values[self.graph.input].dims[0]
    }

    /// Multiply-adds issued per forward (zero blocks skipped), and the dense count.
    pub fn macs(&self) -> (f64, f64) {
        (self.macs, self.macs_dense)
    }

    /// Runs the network on a cube `[S, S, S]`; returns the rows
    /// `e_x, e_y, e_z`, component `k` along input axis `k`. Panics if
    /// `input` is not `S³` long ([`crate::CpuBackend`] checks first).
    pub fn forward(&mut self, input: &[f32], mut observe: Option<Observer<'_>>) -> [[f32; 3]; 3] {
        let g = &self.graph;
        let is = self.slots.of_value[g.input];
        let want = g.values[g.input].len();
        assert_eq!(
            input.len(),
            want,
            "network input has {} values, expected {want} (the backend checks shapes first)",
            input.len()
        );
        self.slots.bufs[is][..want].copy_from_slice(input);
        let mut result = [[0.0f32; 3]; 3];
        // With an observer every node runs on its own, so each value exists.
        let unfused: Vec<E3Step>;
        let steps = if observe.is_some() {
            unfused = (0..g.nodes.len())
                .map(|i| E3Step {
                    op: i,
                    node: g.nodes[i].clone(),
                    norm: None,
                })
                .collect();
            &unfused
        } else {
            &self.steps
        };
        for step in steps {
            let node = &step.node;
            let op = &self.ops[step.op];
            let ov = &g.values[node.output];
            let iv = &g.values[node.inputs[0]];
            let n_in: usize = iv.dims.iter().product();
            let scratch = &mut self.scratch;
            let affine = &mut self.norm_affine[..iv.channels];
            let norm = step.norm.map(|i| &self.ops[i]);
            with_io(
                &mut self.slots,
                node,
                |ins, out| {
                    let x = &ins[0][..iv.len()];
                    match op {
                        E3OpC::Conv(c) => c.forward(x, iv.dims, out, scratch),
                        E3OpC::Norm(copies, eps) => ops::e3norm(x, n_in, copies, *eps, out),
                        E3OpC::Gate(chans, consts) => {
                            let pre = match norm {
                                Some(E3OpC::Norm(copies, eps)) => {
                                    ops::e3norm_affine(x, n_in, copies, *eps, affine);
                                    Some(&affine[..])
                                }
                                _ => None,
                            };
                            ops::gate_after(x, n_in, pre, chans, *consts, out)
                        }
                        E3OpC::Pool(copies) => ops::e3pool(x, iv.dims, copies, out),
                        E3OpC::Heads(pools, eps) => {
                            result = ops::output_heads(x, n_in, *pools, *eps);
                            for (o, v) in out.iter_mut().zip(result.iter().flatten()) {
                                *o = *v;
                            }
                        }
                    }
                },
                ov.len(),
            );
            if let Some(obs) = observe.as_mut() {
                obs(
                    ov,
                    &self.slots.bufs[self.slots.of_value[node.output]][..ov.len()],
                );
            }
        }
        result
    }
}
