//! The lowering both backends share: from a validated [`Graph`] to the
//! schedule a backend emits code for. Written once, consumed by the CPU
//! networks ([`crate::net`]) and the GPU programs (`crate::gpu`):
//!
//! - the fused schedule ([`unet_schedule`], [`e3_schedule`]): which ops run
//!   as one step, each backend declaring the fusions its kernels implement
//!   ([`Fusions`]);
//! - the buffer plan ([`SlotPlan`]): values share a buffer ("slot") when
//!   their lifetimes do not overlap, the fused steps taken into account;
//! - the per-op tables: gate channels ([`gate_chans`]), norm and pool irrep
//!   copies ([`norm_copies`], [`irrep_copies`]), the parity classes that
//!   order a conv's channels ([`class_keys`]);
//! - the input check every backend makes before it runs ([`check_input`]).

use ndarray::Array3;

use crate::backend::KernelError;
use crate::graph::{E3Node, Graph, Node, UnetNode};
use crate::irreps::Irreps;
use crate::manifest::{GateRole, GateSegment, ScalarAct};
use crate::ops::{GateChan, IrrepCopy, NormCopy};

/// Refuses an input of the wrong shape or holding a non-finite value.
pub(crate) fn check_input(input: &Array3<f32>, expected: [usize; 3]) -> Result<(), KernelError> {
    let got = [input.dim().0, input.dim().1, input.dim().2];
    if got != expected {
        return Err(KernelError::InputShape { expected, got });
    }
    if input.iter().any(|v| !v.is_finite()) {
        return Err(KernelError::NonFiniteInput);
    }
    Ok(())
}

/// The fusions a backend's kernels implement. A fusion applies only where
/// the fused-away value has exactly one reader, the next op, and is not kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct Fusions {
    /// A concat whose only reader is a conv is never built: the conv reads
    /// its operands (U-Net).
    pub concat_into_conv: bool,
    /// A conv whose only reader is an ELU writes the ELU's value (U-Net).
    pub conv_elu: bool,
    /// ... and, after the ELU, the channel affine (folded BatchNorm) that
    /// alone reads it (U-Net; needs `conv_elu`).
    pub elu_affine: bool,
    /// An instance norm whose only reader is a gate is applied by the gate
    /// on the fly (E3CNN).
    pub norm_into_gate: bool,
}

impl Fusions {
    /// Every op on its own (every value exists).
    pub const NONE: Self = Self {
        concat_into_conv: false,
        conv_elu: false,
        elu_affine: false,
        norm_into_gate: false,
    };
}

/// One step of the U-Net schedule: op `op` (an index into the graph's
/// nodes) reading `node.inputs` and writing `node.output`, with `node.kind`
/// the op's kind. A fused conv writes the ELU's value (or the value of the
/// channel affine that alone reads the ELU), both applied as results leave
/// the conv; a folded concat's operands are the conv's inputs.
#[derive(Debug, Clone)]
pub(crate) struct UnetStep {
    pub op: usize,
    pub node: Node<UnetNode>,
    pub elu: Option<f32>,
    /// The channel affine node applied after the ELU.
    pub affine: Option<usize>,
}

/// One step of the E3CNN schedule: op `op` reading `node.inputs` and
/// writing `node.output`. With `norm`, the instance norm of that node is
/// folded into the gate `op`: the gate reads the norm's input and applies
/// the norm's per-channel map itself.
#[derive(Debug, Clone)]
pub(crate) struct E3Step {
    pub op: usize,
    pub node: Node<E3Node>,
    pub norm: Option<usize>,
}

/// A network's steps and the buffer plan that goes with them.
#[derive(Debug, Clone)]
pub(crate) struct Schedule<S> {
    pub steps: Vec<S>,
    pub slots: SlotPlan,
}

/// Whether node `i`'s output is read by node `i + 1` alone, as its only
/// input, that node is of the kind `want` accepts, and the value is not kept.
fn sole_reader<K>(g: &Graph<K>, keep: &[usize], i: usize, want: impl Fn(&K) -> bool) -> bool {
    let nodes = &g.nodes;
    let v = nodes[i].output;
    nodes
        .get(i + 1)
        .is_some_and(|m| want(&m.kind) && m.inputs == [v])
        && !keep.contains(&v)
        && nodes.iter().filter(|m| m.inputs.contains(&v)).count() == 1
}

/// The U-Net's schedule with the fusions `fusions` allows; `keep` are the
/// values that must stay readable after a run.
pub(crate) fn unet_schedule(
    g: &Graph<UnetNode>,
    keep: &[usize],
    fusions: Fusions,
) -> Schedule<UnetStep> {
    let nodes = &g.nodes;
    let is_conv = |k: &UnetNode| matches!(k, UnetNode::Conv { .. });
    let is_elu = |k: &UnetNode| matches!(k, UnetNode::Elu { .. });
    let is_affine = |k: &UnetNode| matches!(k, UnetNode::Affine { .. });
    let mut steps = Vec::new();
    let mut reads_until: Vec<usize> = (0..nodes.len()).collect();
    let mut i = 0;
    while i < nodes.len() {
        let concat_folded = fusions.concat_into_conv
            && matches!(nodes[i].kind, UnetNode::Concat)
            && sole_reader(g, keep, i, is_conv);
        let conv = if concat_folded { i + 1 } else { i };
        let elu = match (&nodes[conv].kind, nodes.get(conv + 1).map(|n| &n.kind)) {
            (UnetNode::Conv { .. }, Some(UnetNode::Elu { alpha }))
                if fusions.conv_elu && sole_reader(g, keep, conv, is_elu) =>
            {
                Some(*alpha)
            }
            _ => None,
        };
        let affine =
            (fusions.elu_affine && elu.is_some() && sole_reader(g, keep, conv + 1, is_affine))
                .then_some(conv + 2);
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
    let slots = SlotPlan::new(g, keep, &reads_until);
    Schedule { steps, slots }
}

/// Every U-Net node as its own step (each value exists: observers, tests).
pub(crate) fn unet_unfused(g: &Graph<UnetNode>) -> Vec<UnetStep> {
    (0..g.nodes.len())
        .map(|i| UnetStep {
            op: i,
            node: g.nodes[i].clone(),
            elu: None,
            affine: None,
        })
        .collect()
}

/// The E3CNN's schedule with the fusions `fusions` allows.
pub(crate) fn e3_schedule(g: &Graph<E3Node>, keep: &[usize], fusions: Fusions) -> Schedule<E3Step> {
    let nodes = &g.nodes;
    let is_gate = |k: &E3Node| matches!(k, E3Node::Gate { .. });
    let mut steps = Vec::new();
    let mut reads_until: Vec<usize> = (0..nodes.len()).collect();
    let mut i = 0;
    while i < nodes.len() {
        let fold = fusions.norm_into_gate
            && matches!(nodes[i].kind, E3Node::Norm { .. })
            && sole_reader(g, keep, i, is_gate);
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
    let slots = SlotPlan::new(g, keep, &reads_until);
    Schedule { steps, slots }
}

/// Every E3CNN node as its own step.
pub(crate) fn e3_unfused(g: &Graph<E3Node>) -> Vec<E3Step> {
    (0..g.nodes.len())
        .map(|i| E3Step {
            op: i,
            node: g.nodes[i].clone(),
            norm: None,
        })
        .collect()
}

/// Buffer assignment by liveness: value → slot, and each slot's size (its
/// largest value, in f32 elements).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SlotPlan {
    pub of_value: Vec<usize>,
    pub sizes: Vec<usize>,
}

impl SlotPlan {
    /// `reads_until[i]`: node `i` runs as part of a fused step that writes
    /// the output of node `reads_until[i]` (≥ `i`) while still reading node
    /// `i`'s inputs, so those inputs must live through that node. Missing
    /// entries mean `i` (no fusion). The `keep` values live to the end.
    pub fn new<K>(g: &Graph<K>, keep: &[usize], reads_until: &[usize]) -> Self {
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
        Self { of_value, sizes }
    }
}

/// How each of a gate's `c_out` output channels is made.
pub(crate) fn gate_chans(c_out: usize, segments: &[GateSegment]) -> Vec<GateChan> {
    let mut chans = vec![GateChan::Relu { src: 0 }; c_out];
    for ch in segments.iter().flat_map(GateSegment::channels) {
        chans[ch.out] = match ch.role {
            GateRole::Scalar(ScalarAct::Relu) => GateChan::Relu { src: ch.src },
            GateRole::Scalar(ScalarAct::Tanh) => GateChan::Tanh { src: ch.src },
            GateRole::Gated { gate, .. } => GateChan::Gated { src: ch.src, gate },
        };
    }
    chans
}

/// The irrep copies of `ir`, in channel order.
pub(crate) fn irrep_copies(ir: &Irreps) -> Vec<IrrepCopy> {
    ir.copies()
        .map(|(offset, r)| IrrepCopy {
            offset,
            dim: r.dim(),
            scalar: r.is_scalar(),
        })
        .collect()
}

/// The per-copy parameters of an instance norm over `ir`: `weight` has one
/// entry per copy, `bias` one per `0e` copy.
pub(crate) fn norm_copies(ir: &Irreps, weight: &[f32], bias: &[f32]) -> Vec<NormCopy> {
    let mut ib = 0;
    irrep_copies(ir)
        .into_iter()
        .enumerate()
        .map(|(u, copy)| {
            let bias = copy.scalar.then(|| {
                ib += 1;
                bias[ib - 1]
            });
            NormCopy {
                copy,
                weight: weight[u],
                bias,
            }
        })
        .collect()
}

/// The parity class of each channel of `ir`, for ordering a conv's
/// channels: kernels from spherical harmonics of parity `(-1)^l` connect
/// `0e` only to {0e, 1o, 2e…}, `0o` only to {0o, 1e, 2o…}; ordering
/// channels [0e | natural l>0 | unnatural l>0 | 0o] makes every output
/// group read one contiguous range, and keeps a GPU channel tile within one
/// class.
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::ValueInfo;

    fn value(name: &str, len: usize) -> ValueInfo {
        ValueInfo {
            name: name.into(),
            channels: len,
            dims: [1, 1, 1],
        }
    }

    /// conv → elu → affine → softmax: the CPU fuses the first three, the GPU two.
    fn chain() -> Graph<UnetNode> {
        let conv = UnetNode::Conv {
            weight: "w".into(),
            bias: None,
            k: 1,
            c_in: 1,
            c_out: 2,
        };
        let kinds = [
            conv,
            UnetNode::Elu { alpha: 1.0 },
            UnetNode::Affine {
                scale: "s".into(),
                shift: "t".into(),
            },
            UnetNode::Softmax,
        ];
        Graph {
            values: (0..5).map(|i| value(&format!("v{i}"), 1 + i)).collect(),
            nodes: kinds
                .into_iter()
                .enumerate()
                .map(|(i, kind)| Node {
                    inputs: vec![i],
                    output: i + 1,
                    kind,
                })
                .collect(),
            input: 0,
        }
    }

    #[test]
    fn fusions_follow_what_the_backend_declares() {
        let g = chain();
        let all = Fusions {
            concat_into_conv: true,
            conv_elu: true,
            elu_affine: true,
            norm_into_gate: true,
        };
        let s = unet_schedule(&g, &[4], all);
        let ops: Vec<_> = s.steps.iter().map(|s| (s.op, s.node.output)).collect();
        assert_eq!(ops, [(0, 3), (3, 4)]);
        assert_eq!(s.steps[0].affine, Some(2));
        let elu_only = Fusions {
            conv_elu: true,
            ..Fusions::NONE
        };
        let s = unet_schedule(&g, &[4], elu_only);
        let ops: Vec<_> = s.steps.iter().map(|s| (s.op, s.node.output)).collect();
        assert_eq!(ops, [(0, 2), (2, 3), (3, 4)]);
        // A kept value is never fused away.
        let s = unet_schedule(&g, &[1, 4], all);
        assert_eq!(s.steps.len(), 4);
    }

    #[test]
    fn slots_are_shared_only_between_disjoint_lifetimes() {
        let g = chain();
        let s = SlotPlan::new(&g, &[4], &[]);
        // v0 dies at node 0, v1 at node 1: v2 reuses v0's slot, v3 v1's.
        assert_eq!(s.of_value[0], s.of_value[2]);
        assert_eq!(s.of_value[1], s.of_value[3]);
        assert_ne!(s.of_value[0], s.of_value[1]);
        // Fused through node 1, v0 lives on: v2 gets a slot of its own.
        let f = SlotPlan::new(&g, &[4], &[1, 1]);
        assert_ne!(f.of_value[0], f.of_value[2]);
        for (v, &slot) in f.of_value.iter().enumerate() {
            assert!(f.sizes[slot] >= g.values[v].len());
        }
    }
}
