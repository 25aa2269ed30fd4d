//! Validated network graphs: the manifest's op lists with every value's
//! shape inferred, every weight's shape implied, and every irreps layout
//! checked. Built by [`crate::Bundle::load`]; backends compile them.

use std::collections::HashMap;

use crate::bundle::{BundleError, InstructionFault};
use crate::irreps::{Irrep, Irreps};
use crate::manifest::{
    self, E3OpKind, E3cnnSpec, GateRole, GateSegment, HeadPool, ScalarAct, TpInstruction,
    UnetOpKind, UnetSpec,
};

/// Largest grid side a bundle may ask for.
pub const MAX_SIDE: usize = 512;
/// Most channels one value may have.
pub const MAX_CHANNELS: usize = 1 << 14;
/// Most inputs one op reads (a U-Net concat; the others read one).
pub const MAX_INPUTS: usize = 4;

/// A value of a network: channels on a spatial grid (batch 1).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ValueInfo {
    pub name: String,
    pub channels: usize,
    pub dims: [usize; 3],
}

impl ValueInfo {
    pub fn len(&self) -> usize {
        self.channels * self.dims.iter().product::<usize>()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One op of a graph: reads `inputs`, writes `output` (indices into `values`).
#[derive(Debug, Clone)]
pub struct Node<K> {
    pub inputs: Vec<usize>,
    pub output: usize,
    pub kind: K,
}

/// A topologically ordered op list with every value's shape known.
#[derive(Debug, Clone)]
pub struct Graph<K> {
    pub values: Vec<ValueInfo>,
    pub nodes: Vec<Node<K>>,
    pub input: usize,
}

impl<K> Graph<K> {
    pub fn value_index(&self, name: &str) -> Option<usize> {
        self.values.iter().position(|v| v.name == name)
    }

    /// The input value's grid.
    pub fn input_dims(&self) -> [usize; 3] {
        self.values[self.input].dims
    }
}

/// A validated segmentation U-Net: its graph and the values read out of it.
#[derive(Debug, Clone)]
pub struct UnetGraph {
    pub graph: Graph<UnetNode>,
    /// The logits and the softmax probabilities (the network's result).
    pub logits: usize,
    pub probs: usize,
}

/// A validated E3CNN: its graph and the output-heads value.
#[derive(Debug, Clone)]
pub struct E3Graph {
    pub graph: Graph<E3Node>,
    pub output: usize,
}

/// Element type of a stored tensor: `F32`, except the version-2 kernel basis (`F64`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StoredDtype {
    F32,
    F64,
}

/// A tensor the graph needs, with the shape and dtype the spec implies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorReq {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: StoredDtype,
}

/// The compact (version-2) encoding of an e3conv kernel, validated: the
/// loader assembles the dense kernel from it (`crate::assemble`).
#[derive(Debug, Clone)]
pub struct CompactKernel {
    /// `[num_radial, weight_numel]` f32.
    pub radial_weights: String,
    pub num_radial: usize,
    pub instructions: Vec<TpInstruction>,
    /// Per instruction, the name of its angular basis tensor.
    pub angular: Vec<String>,
}

#[derive(Debug, Clone)]
pub enum UnetNode {
    Conv {
        weight: String,
        bias: Option<String>,
        k: usize,
        c_in: usize,
        c_out: usize,
    },
    Elu {
        alpha: f32,
    },
    Affine {
        scale: String,
        shift: String,
    },
    MaxPool,
    Upsample,
    Concat,
    Softmax,
}

#[derive(Debug, Clone)]
pub enum E3Node {
    Conv {
        /// The dense kernel's tensor name: stored (dense encoding) or
        /// assembled at load under `e3cnn.<output>.kernel` (compact).
        kernel: String,
        self_connection: String,
        k: usize,
        irreps_in: Irreps,
        irreps_out: Irreps,
        compact: Option<CompactKernel>,
    },
    Norm {
        irreps: Irreps,
        eps: f32,
        weight: String,
        bias: String,
    },
    Gate {
        c_out: usize,
        segments: Vec<GateSegment>,
        consts: [f32; 3],
    },
    Pool {
        irreps: Irreps,
    },
    Heads {
        pools: [HeadPool; 3],
        eps: f32,
    },
}

struct Builder<'a> {
    net: &'static str,
    values: Vec<ValueInfo>,
    by_name: HashMap<String, usize>,
    reqs: &'a mut Vec<TensorReq>,
    shapes: &'a dyn Fn(&str) -> Option<Vec<usize>>,
}

impl Builder<'_> {
    fn err(&self, op: usize, reason: impl Into<String>) -> BundleError {
        BundleError::Graph {
            net: self.net,
            op,
            reason: reason.into(),
        }
    }

    fn define(
        &mut self,
        op: usize,
        name: &str,
        channels: usize,
        dims: [usize; 3],
    ) -> Result<usize, BundleError> {
        // A bundle is outside input: refuse sizes that would exhaust memory
        // instead of trying to allocate them.
        if dims.iter().any(|&d| d > MAX_SIDE) || channels > MAX_CHANNELS {
            return Err(self.err(op, format!("value {name:?} of {channels} x {dims:?} exceeds the supported size ({MAX_CHANNELS} channels, side {MAX_SIDE})")));
        }
        if self.by_name.contains_key(name) {
            return Err(self.err(op, format!("value {name:?} is defined twice")));
        }
        if channels == 0 || dims.contains(&0) {
            return Err(self.err(op, format!("value {name:?} would be empty")));
        }
        let id = self.values.len();
        self.values.push(ValueInfo {
            name: name.to_owned(),
            channels,
            dims,
        });
        self.by_name.insert(name.to_owned(), id);
        Ok(id)
    }

    fn inputs(
        &self,
        op: usize,
        names: &[String],
        count: Option<usize>,
    ) -> Result<Vec<usize>, BundleError> {
        if let Some(n) = count
            && names.len() != n
        {
            return Err(self.err(op, format!("expects {n} input(s), has {}", names.len())));
        }
        if names.is_empty() {
            return Err(self.err(op, "has no inputs"));
        }
        names
            .iter()
            .map(|n| {
                self.by_name.get(n).copied().ok_or_else(|| {
                    self.err(op, format!("reads {n:?}, which no earlier op defines"))
                })
            })
            .collect()
    }

    fn require(&mut self, name: &str, shape: Vec<usize>) {
        self.reqs.push(TensorReq {
            name: name.to_owned(),
            shape,
            dtype: StoredDtype::F32,
        });
    }

    fn require_f64(&mut self, name: &str, shape: Vec<usize>) {
        self.reqs.push(TensorReq {
            name: name.to_owned(),
            shape,
            dtype: StoredDtype::F64,
        });
    }

    /// The stored shape of a tensor, for sizes the manifest does not state.
    fn stored_shape(&self, name: &str) -> Result<Vec<usize>, BundleError> {
        (self.shapes)(name).ok_or_else(|| BundleError::MissingTensor {
            name: name.to_owned(),
        })
    }
}

fn finite_f32(x: f64, what: &str, b: &Builder<'_>, op: usize) -> Result<f32, BundleError> {
    let v = x as f32;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(b.err(op, format!("{what} = {x} is not a finite f32")))
    }
}

/// Validates the U-Net op list; pushes the tensors it needs onto `reqs`.
pub fn build_unet(
    spec: &UnetSpec,
    reqs: &mut Vec<TensorReq>,
    shapes: &dyn Fn(&str) -> Option<Vec<usize>>,
) -> Result<UnetGraph, BundleError> {
    let mut b = Builder {
        net: "unet",
        values: Vec::new(),
        by_name: HashMap::new(),
        reqs,
        shapes,
    };
    if spec.in_channels != 1 {
        return Err(b.err(0, format!("in_channels must be 1, is {}", spec.in_channels)));
    }
    let input = b.define(0, &spec.input, spec.in_channels, spec.input_grid)?;
    let mut nodes = Vec::with_capacity(spec.ops.len());
    for (i, op) in spec.ops.iter().enumerate() {
        let (inputs, channels, dims, kind) = match &op.kind {
            UnetOpKind::Conv3d {
                weight,
                bias,
                kernel_size,
                padding,
            } => {
                let ins = b.inputs(i, &op.inputs, Some(1))?;
                let src = &b.values[ins[0]];
                let (c_in, dims) = (src.channels, src.dims);
                let k = *kernel_size;
                if k % 2 == 0 || k > 7 || 2 * padding + 1 != k {
                    return Err(b.err(i, format!("conv3d kernel_size {k} with padding {padding} is not a supported 'same' convolution")));
                }
                let stored = b.stored_shape(weight)?;
                let c_out = stored.first().copied().unwrap_or(0);
                b.require(weight, vec![c_out, c_in, k, k, k]);
                if let Some(bias) = bias {
                    b.require(bias, vec![c_out]);
                }
                (
                    ins,
                    c_out,
                    dims,
                    UnetNode::Conv {
                        weight: weight.clone(),
                        bias: bias.clone(),
                        k,
                        c_in,
                        c_out,
                    },
                )
            }
            UnetOpKind::Elu { alpha } => {
                let ins = b.inputs(i, &op.inputs, Some(1))?;
                let alpha = finite_f32(*alpha, "alpha", &b, i)?;
                let v = &b.values[ins[0]];
                (ins.clone(), v.channels, v.dims, UnetNode::Elu { alpha })
            }
            UnetOpKind::ChannelAffine { scale, shift } => {
                let ins = b.inputs(i, &op.inputs, Some(1))?;
                let v = b.values[ins[0]].clone();
                b.require(scale, vec![v.channels]);
                b.require(shift, vec![v.channels]);
                (
                    ins,
                    v.channels,
                    v.dims,
                    UnetNode::Affine {
                        scale: scale.clone(),
                        shift: shift.clone(),
                    },
                )
            }
            UnetOpKind::Maxpool { size } => {
                let ins = b.inputs(i, &op.inputs, Some(1))?;
                let v = &b.values[ins[0]];
                if *size != 2 {
                    return Err(b.err(i, format!("maxpool size {size} is not supported (only 2)")));
                }
                if v.dims.iter().any(|d| d % 2 != 0) {
                    return Err(b.err(
                        i,
                        format!("maxpool needs even sizes, input is {:?}", v.dims),
                    ));
                }
                let dims = v.dims.map(|d| d / 2);
                (ins.clone(), v.channels, dims, UnetNode::MaxPool)
            }
            UnetOpKind::Upsample {
                mode,
                scale,
                align_corners,
            } => {
                let ins = b.inputs(i, &op.inputs, Some(1))?;
                if mode != "trilinear" || *scale != 2 || *align_corners {
                    return Err(b.err(i, format!("upsample {mode} x{scale} align_corners={align_corners} is not supported (only trilinear x2, align_corners=false)")));
                }
                let v = &b.values[ins[0]];
                (
                    ins.clone(),
                    v.channels,
                    v.dims.map(|d| 2 * d),
                    UnetNode::Upsample,
                )
            }
            UnetOpKind::Concat => {
                let ins = b.inputs(i, &op.inputs, None)?;
                if ins.len() > MAX_INPUTS {
                    return Err(b.err(
                        i,
                        format!(
                            "concat of {} values is not supported (at most {})",
                            ins.len(),
                            MAX_INPUTS
                        ),
                    ));
                }
                let dims = b.values[ins[0]].dims;
                if ins.iter().any(|&v| b.values[v].dims != dims) {
                    return Err(b.err(i, "concat inputs have different spatial sizes"));
                }
                let c = ins.iter().map(|&v| b.values[v].channels).sum();
                (ins, c, dims, UnetNode::Concat)
            }
            UnetOpKind::Softmax => {
                let ins = b.inputs(i, &op.inputs, Some(1))?;
                let v = &b.values[ins[0]];
                (ins.clone(), v.channels, v.dims, UnetNode::Softmax)
            }
        };
        let output = b.define(i, &op.output, channels, dims)?;
        nodes.push(Node {
            inputs,
            output,
            kind,
        });
    }
    let find = |name: &str, b: &Builder<'_>| {
        b.by_name
            .get(name)
            .copied()
            .ok_or_else(|| b.err(spec.ops.len(), format!("output {name:?} is never defined")))
    };
    let logits = find(&spec.outputs.logits, &b)?;
    let probs = find(&spec.outputs.probs, &b)?;
    let pv = &b.values[probs];
    if pv.channels != spec.classes.len() || pv.dims != spec.input_grid {
        return Err(b.err(
            spec.ops.len(),
            format!(
                "probs is {} x {:?}, expected {} classes on {:?}",
                pv.channels,
                pv.dims,
                spec.classes.len(),
                spec.input_grid
            ),
        ));
    }
    if !matches!(
        nodes.iter().find(|n| n.output == probs).map(|n| &n.kind),
        Some(UnetNode::Softmax)
    ) {
        return Err(b.err(spec.ops.len(), "probs is not the output of a softmax"));
    }
    Ok(UnetGraph {
        graph: Graph {
            values: b.values,
            nodes,
            input,
        },
        logits,
        probs,
    })
}

fn parse_irreps(s: &str) -> Result<Irreps, BundleError> {
    Irreps::parse(s).map_err(BundleError::Irreps)
}

/// Irrep and component of every channel.
fn channel_irreps(ir: &Irreps) -> Vec<(Irrep, usize)> {
    let mut out = Vec::with_capacity(ir.dim());
    for blk in ir.blocks() {
        for _ in 0..blk.mul {
            for m in 0..blk.ir.dim() {
                out.push((blk.ir, m));
            }
        }
    }
    out
}

fn check_gate(
    b: &Builder<'_>,
    op: usize,
    irreps_in: &Irreps,
    irreps_out: &Irreps,
    segments: &[GateSegment],
) -> Result<(), BundleError> {
    let cin = channel_irreps(irreps_in);
    let cout = channel_irreps(irreps_out);
    let mut written = vec![false; cout.len()];
    let claim =
        |o: usize, src: (Irrep, usize), written: &mut Vec<bool>| -> Result<(), BundleError> {
            let Some(&dst) = cout.get(o) else {
                return Err(b.err(op, format!("gate writes channel {o}, past irreps_out")));
            };
            if written[o] {
                return Err(b.err(op, format!("gate writes channel {o} twice")));
            }
            if dst != src {
                return Err(b.err(
                    op,
                    format!(
                        "gate puts a {}[{}] into a {}[{}] channel ({o})",
                        src.0, src.1, dst.0, dst.1
                    ),
                ));
            }
            written[o] = true;
            Ok(())
        };
    for ch in segments.iter().flat_map(GateSegment::channels) {
        match ch.role {
            GateRole::Scalar(act) => {
                let Some(&(ir, m)) = cin.get(ch.src) else {
                    return Err(b.err(op, "scalar segment reads past irreps_in"));
                };
                if ir.l != 0 || (act == ScalarAct::Relu && ir.p != 1) {
                    return Err(b.err(
                        op,
                        format!("{act:?} applied to a {ir} channel breaks equivariance"),
                    ));
                }
                claim(ch.out, (ir, m), &mut written)?;
            }
            GateRole::Gated { l, m, gate } => {
                match cin.get(gate) {
                    Some((g, _)) if g.is_scalar() => {}
                    _ => {
                        return Err(b.err(op, format!("gate channel {gate} is not a 0e scalar")));
                    }
                }
                let Some(&(ir, mm)) = cin.get(ch.src) else {
                    return Err(b.err(op, "gated segment reads past irreps_in"));
                };
                if ir.l != l || mm != m {
                    return Err(b.err(
                        op,
                        format!("gated segment l={l} reads channel {}, a {ir}[{mm}]", ch.src),
                    ));
                }
                claim(ch.out, (ir, m), &mut written)?;
            }
        }
    }
    if let Some(o) = written.iter().position(|w| !w) {
        return Err(b.err(op, format!("gate never writes output channel {o}")));
    }
    Ok(())
}

/// Validates a compact e3conv's instruction list (`BUNDLE.md` §5.5) against
/// its irreps; returns the number of radial weight columns it implies.
fn check_instructions(
    op: &str,
    list: &[TpInstruction],
    ir_in: &Irreps,
    ir_out: &Irreps,
    sh_lmax: u32,
    nonzero_blocks: Option<&[[usize; 2]]>,
) -> Result<usize, BundleError> {
    let fail = |index: usize, fault: InstructionFault| BundleError::Instruction {
        op: op.to_owned(),
        index,
        fault,
    };
    if list.is_empty() {
        return Err(BundleError::KernelEncoding {
            op: op.to_owned(),
            reason: "the instruction list is empty".to_owned(),
        });
    }
    let (nb_in, nb_out) = (ir_in.blocks().len(), ir_out.blocks().len());
    let mut numel = 0usize;
    for (n, ins) in list.iter().enumerate() {
        if ins.i_in >= nb_in || ins.i_out >= nb_out {
            return Err(fail(
                n,
                InstructionFault::BlockOutOfRange {
                    i_in: ins.i_in,
                    i_out: ins.i_out,
                    blocks_in: nb_in,
                    blocks_out: nb_out,
                },
            ));
        }
        if ins.l_sh > sh_lmax {
            return Err(fail(
                n,
                InstructionFault::ShDegree {
                    l_sh: ins.l_sh,
                    sh_lmax,
                },
            ));
        }
        let (bi, bo) = (ir_in.blocks()[ins.i_in], ir_out.blocks()[ins.i_out]);
        let (a, c) = (bi.ir, bo.ir);
        if ins.l_sh < a.l.abs_diff(c.l) || ins.l_sh > a.l + c.l {
            return Err(fail(
                n,
                InstructionFault::Triangle {
                    ir_in: a.to_string(),
                    l_sh: ins.l_sh,
                    ir_out: c.to_string(),
                },
            ));
        }
        let p_sh: i8 = if ins.l_sh.is_multiple_of(2) { 1 } else { -1 };
        if a.p * p_sh != c.p {
            return Err(fail(
                n,
                InstructionFault::Parity {
                    ir_in: a.to_string(),
                    l_sh: ins.l_sh,
                    ir_out: c.to_string(),
                },
            ));
        }
        if !ins.path_weight.is_finite() {
            return Err(fail(n, InstructionFault::PathWeight(ins.path_weight)));
        }
        if list[..n]
            .iter()
            .any(|p| (p.i_in, p.l_sh, p.i_out) == (ins.i_in, ins.l_sh, ins.i_out))
        {
            return Err(fail(n, InstructionFault::Duplicate));
        }
        if nonzero_blocks.is_some_and(|nz| !nz.contains(&[ins.i_in, ins.i_out])) {
            return Err(fail(n, InstructionFault::NotInNonzeroBlocks));
        }
        numel += bi.mul * bo.mul;
    }
    Ok(numel)
}

/// Validates the E3CNN op list of a bundle of format `version`; pushes the
/// tensors it needs onto `reqs`.
pub fn build_e3cnn(
    spec: &E3cnnSpec,
    version: u32,
    reqs: &mut Vec<TensorReq>,
    shapes: &dyn Fn(&str) -> Option<Vec<usize>>,
) -> Result<E3Graph, BundleError> {
    let mut b = Builder {
        net: "e3cnn",
        values: Vec::new(),
        by_name: HashMap::new(),
        reqs,
        shapes,
    };
    let irreps_in = parse_irreps(&spec.irreps_in)?;
    if irreps_in.dim() != 1 || !irreps_in.blocks()[0].ir.is_scalar() {
        return Err(b.err(0, format!("irreps_in must be 1x0e, is {irreps_in}")));
    }
    let g = spec.input_grid;
    if g[0] != g[1] || g[1] != g[2] {
        return Err(b.err(0, format!("input_grid must be a cube, is {g:?}")));
    }
    let c = &spec.act_constants;
    let consts = [
        finite_f32(c.relu, "act_constants.relu", &b, 0)?,
        finite_f32(c.tanh, "act_constants.tanh", &b, 0)?,
        finite_f32(c.sigmoid, "act_constants.sigmoid", &b, 0)?,
    ];
    let input = b.define(0, &spec.input, 1, g)?;
    let mut layouts: Vec<Option<Irreps>> = vec![Some(irreps_in.clone())];
    let mut nodes = Vec::with_capacity(spec.ops.len());
    let mut heads_out = None;
    for (i, op) in spec.ops.iter().enumerate() {
        let ins = b.inputs(i, &op.inputs, Some(1))?;
        let src = b.values[ins[0]].clone();
        // The op's irreps must be the input's layout channel by channel
        // (same irreps in the same order; block splits may differ).
        let src_layout = layouts[ins[0]].clone();
        let check_dim = |ir: &Irreps, b: &Builder<'_>| {
            if ir.dim() != src.channels {
                return Err(b.err(
                    i,
                    format!(
                        "irreps {ir} have {} channels, the input {:?} has {}",
                        ir.dim(),
                        src.name,
                        src.channels
                    ),
                ));
            }
            match &src_layout {
                Some(l) if channel_irreps(l) != channel_irreps(ir) => Err(b.err(
                    i,
                    format!(
                        "irreps {ir} do not match the layout {l} of the input {:?}",
                        src.name
                    ),
                )),
                _ => Ok(()),
            }
        };
        let (channels, dims, kind) = match &op.kind {
            E3OpKind::E3conv {
                kernel,
                kernel_encoding,
                radial_weights,
                instructions,
                self_connection,
                kernel_size,
                padding,
                irreps_in,
                irreps_out,
                nonzero_blocks,
            } => {
                let ir_in = parse_irreps(irreps_in)?;
                let ir_out = parse_irreps(irreps_out)?;
                check_dim(&ir_in, &b)?;
                let k = *kernel_size;
                if k % 2 == 0 || k > 7 || 2 * padding + 1 != k {
                    return Err(b.err(i, format!("e3conv kernel_size {k} with padding {padding} is not a supported 'same' convolution")));
                }
                if let Some(nz) = nonzero_blocks {
                    let (ni, no) = (ir_in.blocks().len(), ir_out.blocks().len());
                    if let Some(p) = nz.iter().find(|p| p[0] >= ni || p[1] >= no) {
                        return Err(b.err(
                            i,
                            format!("nonzero_blocks names block pair {p:?}, out of range"),
                        ));
                    }
                }
                let (ci, co) = (ir_in.dim(), ir_out.dim());
                let encoding_err = |reason: String| BundleError::KernelEncoding {
                    op: op.output.clone(),
                    reason,
                };
                let (kernel, compact) = match (kernel, radial_weights, instructions) {
                    (Some(kernel), None, None) => {
                        b.require(kernel, vec![co, ci, k, k, k]);
                        (kernel.clone(), None)
                    }
                    (None, Some(rw), Some(list)) => {
                        if version < 2 {
                            return Err(encoding_err(format!(
                                "the compact encoding needs format version 2, the bundle is version {version}"
                            )));
                        }
                        if kernel_encoding.as_deref() != Some(manifest::KERNEL_ENCODING) {
                            return Err(encoding_err(format!(
                                "kernel_encoding {kernel_encoding:?} is not {:?}",
                                manifest::KERNEL_ENCODING
                            )));
                        }
                        if k != spec.kernel_size {
                            return Err(encoding_err(format!(
                                "kernel_size {k} differs from the basis' {}",
                                spec.kernel_size
                            )));
                        }
                        let num_radial = match spec.num_radial_basis {
                            Some(r) if (1..=64).contains(&r) => r,
                            other => {
                                return Err(encoding_err(format!(
                                    "e3cnn.num_radial_basis {other:?} must be given, 1..=64"
                                )));
                            }
                        };
                        let numel = check_instructions(
                            &op.output,
                            list,
                            &ir_in,
                            &ir_out,
                            spec.sh_lmax,
                            nonzero_blocks.as_deref(),
                        )?;
                        b.require(rw, vec![num_radial, numel]);
                        b.require_f64(manifest::RADIAL_BASIS, vec![num_radial, k, k, k]);
                        let mut angular = Vec::with_capacity(list.len());
                        for ins in list {
                            let (li, lo) = (
                                ir_in.blocks()[ins.i_in].ir.l,
                                ir_out.blocks()[ins.i_out].ir.l,
                            );
                            let name = manifest::angular_basis_name(li, ins.l_sh, lo);
                            let (di, d_o) = (2 * li as usize + 1, 2 * lo as usize + 1);
                            b.require_f64(&name, vec![d_o, di, k, k, k]);
                            angular.push(name);
                        }
                        (
                            format!("e3cnn.{}.kernel", op.output),
                            Some(CompactKernel {
                                radial_weights: rw.clone(),
                                num_radial,
                                instructions: list.clone(),
                                angular,
                            }),
                        )
                    }
                    _ => {
                        return Err(encoding_err(
                            "needs exactly one of 'kernel' (dense) or 'radial_weights' with 'instructions' (compact)"
                                .to_owned(),
                        ));
                    }
                };
                b.require(self_connection, vec![co, ci]);
                (
                    co,
                    src.dims,
                    E3Node::Conv {
                        kernel,
                        self_connection: self_connection.clone(),
                        k,
                        irreps_in: ir_in,
                        irreps_out: ir_out,
                        compact,
                    },
                )
            }
            E3OpKind::E3norm {
                irreps,
                eps,
                weight,
                bias,
                normalization,
                reduce,
            } => {
                if normalization.as_deref().is_some_and(|n| n != "component")
                    || reduce.as_deref().is_some_and(|r| r != "mean")
                {
                    return Err(b.err(i, format!("e3norm normalization {normalization:?} / reduce {reduce:?} is not supported (only component / mean)")));
                }
                let ir = parse_irreps(irreps)?;
                check_dim(&ir, &b)?;
                let eps = finite_f32(*eps, "eps", &b, i)?;
                if eps <= 0.0 {
                    return Err(b.err(i, "e3norm eps must be positive"));
                }
                b.require(weight, vec![ir.num_irreps()]);
                b.require(bias, vec![ir.num_scalars()]);
                (
                    src.channels,
                    src.dims,
                    E3Node::Norm {
                        irreps: ir,
                        eps,
                        weight: weight.clone(),
                        bias: bias.clone(),
                    },
                )
            }
            E3OpKind::Gate {
                irreps_in,
                irreps_out,
                segments,
            } => {
                let ir_in = parse_irreps(irreps_in)?;
                let ir_out = parse_irreps(irreps_out)?;
                check_dim(&ir_in, &b)?;
                check_gate(&b, i, &ir_in, &ir_out, segments)?;
                (
                    ir_out.dim(),
                    src.dims,
                    E3Node::Gate {
                        c_out: ir_out.dim(),
                        segments: segments.clone(),
                        consts,
                    },
                )
            }
            E3OpKind::E3pool { irreps, size } => {
                let ir = parse_irreps(irreps)?;
                check_dim(&ir, &b)?;
                if *size != 2 {
                    return Err(b.err(i, format!("e3pool size {size} is not supported (only 2)")));
                }
                if src.dims.iter().any(|d| d % 2 != 0) {
                    return Err(b.err(
                        i,
                        format!("e3pool needs even sizes, input is {:?}", src.dims),
                    ));
                }
                (
                    src.channels,
                    src.dims.map(|d| d / 2),
                    E3Node::Pool { irreps: ir },
                )
            }
            E3OpKind::OutputHeads { irreps, heads, eps } => {
                let ir = parse_irreps(irreps)?;
                check_dim(&ir, &b)?;
                let eps = finite_f32(*eps, "eps", &b, i)?;
                let copies: Vec<Irrep> = ir.copies().map(|(_, r)| r).collect();
                let names = ["e_x", "e_y", "e_z"];
                if heads.len() != 3 || copies.len() != 3 || copies.iter().any(|r| r.l != 1) {
                    return Err(b.err(
                        i,
                        format!(
                            "output_heads needs three l=1 heads, has {} over {ir}",
                            heads.len()
                        ),
                    ));
                }
                let mut pools = [HeadPool::NormMax; 3];
                for (r, h) in heads.iter().enumerate() {
                    let hir = parse_irreps(&h.irrep)?;
                    let expect_p = if r == 0 { 1 } else { -1 };
                    if h.name != names[r]
                        || hir.dim() != 3
                        || hir.blocks()[0].ir != copies[r]
                        || copies[r].p != expect_p
                    {
                        return Err(b.err(
                            i,
                            format!(
                                "head {r} is {} ({}) over {}, expected {} ({})",
                                h.name,
                                h.irrep,
                                copies[r],
                                names[r],
                                if r == 0 { "1e" } else { "1o" }
                            ),
                        ));
                    }
                    pools[r] = h.pool;
                }
                heads_out = Some(i);
                (3, [3, 1, 1], E3Node::Heads { pools, eps })
            }
        };
        let output = b.define(i, &op.output, channels, dims)?;
        let layout = match &op.kind {
            E3OpKind::E3conv { irreps_out, .. } | E3OpKind::Gate { irreps_out, .. } => {
                Some(parse_irreps(irreps_out)?)
            }
            E3OpKind::E3norm { irreps, .. } | E3OpKind::E3pool { irreps, .. } => {
                Some(parse_irreps(irreps)?)
            }
            E3OpKind::OutputHeads { .. } => None,
        };
        layouts.push(layout);
        nodes.push(Node {
            inputs: ins,
            output,
            kind,
        });
    }
    let out = b.by_name.get(&spec.output).copied().ok_or_else(|| {
        b.err(
            spec.ops.len(),
            format!("output {:?} is never defined", spec.output),
        )
    })?;
    if heads_out.map(|i| nodes[i].output) != Some(out) {
        return Err(b.err(
            spec.ops.len(),
            "the e3cnn output is not produced by output_heads",
        ));
    }
    // An assembled kernel must not shadow a stored tensor some op reads.
    for node in &nodes {
        if let E3Node::Conv {
            kernel,
            compact: Some(_),
            ..
        } = &node.kind
            && b.reqs.iter().any(|r| &r.name == kernel)
        {
            return Err(b.err(
                spec.ops.len(),
                format!("{kernel:?} is both a stored tensor and the name of an assembled kernel"),
            ));
        }
    }
    Ok(E3Graph {
        graph: Graph {
            values: b.values,
            nodes,
            input,
        },
        output: out,
    })
}
