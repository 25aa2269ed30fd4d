//! The two networks, compiled from a validated bundle for the CPU: packed
//! convolutions, per-op parameters, and buffers allocated once. The
//! schedule and the buffer plan come from [`crate::plan`] (the lowering the
//! GPU shares); this backend fuses everything the plan offers.

use std::sync::Arc;

use crate::bundle::{Bundle, Weights};
use crate::conv::{Algorithm, ConvOp, ConvOpScratch, ConvSpec, Epilogue};
use crate::graph::{E3Graph, E3Node, Graph, MAX_INPUTS, Node, UnetGraph, UnetNode, ValueInfo};
use crate::manifest::HeadPool;
use crate::ops::{self, GateChan, IrrepCopy, NormCopy};
use crate::plan::{self, E3Step, Fusions, UnetStep};

/// Called after every op with the value it defined.
pub type Observer<'a> = &'a mut dyn FnMut(&ValueInfo, &[f32]);

/// The CPU kernels implement every fusion the plan knows.
const CPU_FUSIONS: Fusions = Fusions {
    concat_into_conv: true,
    conv_elu: true,
    elu_affine: true,
    norm_into_gate: true,
};

/// The buffers of a [`plan::SlotPlan`]: value → slot, one buffer per slot.
#[derive(Debug, Clone)]
struct Slots {
    of_value: Vec<usize>,
    bufs: Vec<Vec<f32>>,
}

impl Slots {
    /// Copies the network input into its slot. Panics if it is not the
    /// input value's length (the backends check shapes first).
    fn load_input<K>(&mut self, g: &Graph<K>, input: &[f32]) {
        let want = g.values[g.input].len();
        assert_eq!(
            input.len(),
            want,
            "network input has {} values, expected {want} (the backend checks shapes first)",
            input.len()
        );
        let is = self.of_value[g.input];
        self.bufs[is][..want].copy_from_slice(input);
    }

    /// The current data of value `v`.
    fn value(&self, info: &ValueInfo, v: usize) -> &[f32] {
        &self.bufs[self.of_value[v]][..info.len()]
    }
}

/// The algorithm of every conv of `graph`: (output value, family name);
/// `conv(i)` is node `i`'s conv, if it is one.
fn conv_algorithms<'a, K>(
    graph: &Graph<K>,
    conv: impl Fn(usize) -> Option<&'a ConvOp>,
) -> Vec<(String, &'static str)> {
    graph
        .nodes
        .iter()
        .enumerate()
        .filter_map(|(i, n)| {
            conv(i).map(|c| (graph.values[n.output].name.clone(), c.algorithm().family()))
        })
        .collect()
}

impl From<plan::SlotPlan> for Slots {
    fn from(p: plan::SlotPlan) -> Self {
        Self {
            of_value: p.of_value,
            bufs: p.sizes.into_iter().map(|s| vec![0.0; s]).collect(),
        }
    }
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
    /// Packed weights and op parameters: immutable once built, so clones
    /// (one per worker) share them and own only their buffers.
    ops: Arc<[UnetOpC]>,
    /// The fused schedule run without an observer (see [`UnetStep`]).
    steps: Vec<UnetStep>,
    slots: Slots,
    scratch: ConvOpScratch,
    upsample_scratch: Vec<f32>,
    probs: usize,
    macs: f64,
}

impl UNet {
    /// The algorithm of every convolution: (output value, "direct" | "winograd" | "tapwise").
    pub fn conv_algorithms(&self) -> Vec<(String, &'static str)> {
        conv_algorithms(&self.graph, |i| match &self.ops[i] {
            UnetOpC::Conv(c) => Some(&**c),
            _ => None,
        })
    }

    pub fn new(bundle: &Bundle) -> Self {
        Self::with_algorithm(bundle, None)
    }

    /// As [`Self::new`], with every convolution's algorithm forced (tests).
    pub fn with_algorithm(bundle: &Bundle, algorithm: Option<Algorithm>) -> Self {
        Self::build(&bundle.unet, &bundle.weights, algorithm)
    }

    /// The U-Net of a second-stage eye model ([`crate::EyeStage`]).
    pub fn for_eye_stage(stage: &crate::EyeStage) -> Self {
        Self::build(&stage.unet, &stage.weights, None)
    }

    fn build(net: &UnetGraph, weights: &Weights, algorithm: Option<Algorithm>) -> Self {
        let graph = net.graph.clone();
        let tensor = |name: &str| weights.data(name);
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
                    let spec = ConvSpec {
                        bias: bias.as_deref().map(tensor),
                        ..ConvSpec::new(tensor(weight), *c_out, *c_in, *k)
                    };
                    let conv = ConvOp::new(&spec, graph.values[n.inputs[0]].dims, algorithm);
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
        let schedule = plan::unet_schedule(&graph, &[net.logits, net.probs], CPU_FUSIONS);
        Self {
            graph,
            ops,
            steps: schedule.steps,
            slots: schedule.slots.into(),
            scratch: ConvOpScratch::default(),
            upsample_scratch: Vec::new(),
            probs: net.probs,
            macs,
        }
    }

    pub fn input_dims(&self) -> [usize; 3] {
        self.graph.input_dims()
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
        self.slots.load_input(g, input);
        // With an observer every node runs on its own, so each value exists.
        let unfused: Vec<UnetStep>;
        let steps = if observe.is_some() {
            unfused = plan::unet_unfused(g);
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
                obs(ov, self.slots.value(ov, node.output));
            }
        }
        self.slots.value(&g.values[self.probs], self.probs)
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
    /// Shared by clones, as the U-Net's.
    ops: Arc<[E3OpC]>,
    /// The fused schedule run without an observer (see [`E3Step`]).
    steps: Vec<E3Step>,
    slots: Slots,
    scratch: ConvOpScratch,
    /// Per-channel `(a, b)` of the instance norm a gate applies on the fly.
    norm_affine: Vec<(f32, f32)>,
    macs: f64,
    macs_dense: f64,
}

/// For every value of the E3CNN, which channels are exactly zero whatever
/// the input. Parity selection makes some vanish: a `0e` input has no
/// tensor-product path to `0o`, `1e` or `2o` outputs, and the instance norm
/// (no bias off `0e`), the gate (ReLU(0) = tanh(0) = 0, a zero irrep stays
/// zero whatever its gate) and the pool keep a zero channel zero. A
/// convolution that reads such a channel can leave its weights out: in the
/// light and paper networks that is half the input of the first block's
/// second convolution, the largest one.
pub(crate) fn structurally_zero(weights: &Weights, graph: &Graph<E3Node>) -> Vec<Vec<bool>> {
    let tensor = |name: &str| weights.data(name);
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
                let (w, sc) = (tensor(kernel), tensor(self_connection));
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
                let b = tensor(bias);
                let mut out = input.clone();
                let mut ib = 0;
                for copy in plan::irrep_copies(irreps) {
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
            } => plan::gate_chans(*c_out, segments)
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
    let graph = &bundle.e3cnn.graph;
    graph
        .values
        .iter()
        .map(|v| v.name.clone())
        .zip(structurally_zero(&bundle.weights, graph))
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
        conv_algorithms(&self.graph, |i| match &self.ops[i] {
            E3OpC::Conv(c) => Some(&**c),
            _ => None,
        })
    }

    pub fn new(bundle: &Bundle) -> Self {
        Self::with_algorithm(bundle, None)
    }

    /// As [`Self::new`], with every convolution's algorithm forced (tests).
    pub fn with_algorithm(bundle: &Bundle, algorithm: Option<Algorithm>) -> Self {
        Self::build(&bundle.e3cnn, &bundle.weights, algorithm)
    }

    fn build(net: &E3Graph, weights: &Weights, algorithm: Option<Algorithm>) -> Self {
        let graph = net.graph.clone();
        let tensor = |name: &str| weights.data(name);
        let zero = structurally_zero(weights, &graph);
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
                    let (ki, ko) = (plan::class_keys(irreps_in), plan::class_keys(irreps_out));
                    let zero_in = &zero[n.inputs[0]];
                    let weight = without_zero_inputs(tensor(kernel), irreps_out.dim(), zero_in);
                    let centre =
                        without_zero_inputs(tensor(self_connection), irreps_out.dim(), zero_in);
                    let spec = ConvSpec {
                        centre: Some(&centre),
                        classes: Some((&ki, &ko)),
                        ..ConvSpec::new(&weight, irreps_out.dim(), irreps_in.dim(), *k)
                    };
                    let conv = ConvOp::new(&spec, graph.values[n.inputs[0]].dims, algorithm);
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
                    let copies = plan::norm_copies(irreps, tensor(weight), tensor(bias));
                    E3OpC::Norm(copies, *eps)
                }
                E3Node::Gate {
                    c_out,
                    segments,
                    consts,
                } => E3OpC::Gate(plan::gate_chans(*c_out, segments), *consts),
                E3Node::Pool { irreps } => E3OpC::Pool(plan::irrep_copies(irreps)),
                E3Node::Heads { pools, eps } => E3OpC::Heads(*pools, *eps),
            })
            .collect();
        let schedule = plan::e3_schedule(&graph, &[net.output], CPU_FUSIONS);
        let widest = graph.values.iter().map(|v| v.channels).max().unwrap_or(0);
        Self {
            graph,
            ops,
            steps: schedule.steps,
            slots: schedule.slots.into(),
            scratch: ConvOpScratch::default(),
            norm_affine: vec![(1.0, 0.0); widest],
            macs,
            macs_dense,
        }
    }

    pub fn input_size(&self) -> usize {
        self.graph.input_dims()[0]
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
        self.slots.load_input(g, input);
        let mut result = [[0.0f32; 3]; 3];
        // With an observer every node runs on its own, so each value exists.
        let unfused: Vec<E3Step>;
        let steps = if observe.is_some() {
            unfused = plan::e3_unfused(g);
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
                obs(ov, self.slots.value(ov, node.output));
            }
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn copies_share_the_packed_weights_and_not_the_buffers() {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden/tiny");
        let bundle = Bundle::load(&dir).expect("golden tiny bundle loads");
        let (unet, e3) = (UNet::new(&bundle), E3Cnn::new(&bundle));
        let (mut unet2, mut e32) = (unet.clone(), e3.clone());
        assert!(Arc::ptr_eq(&unet.ops, &unet2.ops));
        assert!(Arc::ptr_eq(&e3.ops, &e32.ops));
        // Running a copy leaves the original's buffers alone.
        let n: usize = unet.input_dims().iter().product();
        unet2.forward(&vec![0.5; n], None);
        let s = e3.input_size();
        e32.forward(&vec![0.5; s * s * s], None);
        assert!(unet.slots.bufs.iter().flatten().all(|&v| v == 0.0));
        assert!(e3.slots.bufs.iter().flatten().all(|&v| v == 0.0));
        assert!(unet2.slots.bufs.iter().flatten().any(|&v| v != 0.0));
    }
}
