//! Loading and validating a model bundle (`train/BUNDLE.md`, versions 1 and 2).
//!
//! [`Bundle::load`] checks everything before anything runs: format and
//! version, every op and irreps string, channel chaining, every named tensor
//! (present, `F32` — or `F64` for the version-2 kernel basis —, the shape the
//! spec implies, finite), every tensor-product instruction of a compact
//! e3conv (indices, triangle and parity rules, path weight), and that
//! equivariant kernels are zero wherever the selection rules say so.
//! Compact kernels are assembled to dense f32 here, once. A bundle that
//! fails any check is refused whole.

use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

use thiserror::Error;

use crate::assemble::{CompactParts, assemble_kernel};
use crate::graph::{self, E3Graph, E3Node, Graph, StoredDtype, TensorReq, UnetGraph, UnetNode};
use crate::irreps::{IrrepsParseError, conv_path_allowed};
use crate::manifest::{self, E3OpKind, Manifest};

/// Why a bundle was refused.
#[derive(Debug, Error)]
pub enum BundleError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a valid manifest: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("format is {found:?}, expected {expected:?}")]
    Format {
        found: String,
        expected: &'static str,
    },
    #[error(
        "bundle version {found} is not supported (this engine reads versions {} to {})",
        manifest::OLDEST_VERSION,
        manifest::VERSION
    )]
    Version { found: u32 },
    #[error("dtype {found:?} is not supported (only f32)")]
    Dtype { found: String },
    #[error("weights path {path:?} must be a plain file name inside the bundle")]
    WeightsPath { path: String },
    #[error("{path} is not a valid safetensors file: {reason}")]
    Safetensors { path: PathBuf, reason: String },
    #[error("tensor {name:?} is missing from the weights file")]
    MissingTensor { name: String },
    #[error("tensor {name:?} has dtype {dtype}, expected {expected}")]
    TensorDtype {
        name: String,
        dtype: String,
        expected: &'static str,
    },
    #[error("tensor {name:?} has shape {found:?}, expected {expected:?}")]
    TensorShape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("tensor {name:?} holds a non-finite value at flat index {index}")]
    NonFinite { name: String, index: usize },
    #[error(transparent)]
    Irreps(#[from] IrrepsParseError),
    #[error("e3conv {op:?}: {reason}")]
    KernelEncoding { op: String, reason: String },
    #[error("e3conv {op:?}, instruction {index}: {fault}")]
    Instruction {
        op: String,
        index: usize,
        fault: InstructionFault,
    },
    #[error("{net} op {op}: {reason}")]
    Graph {
        net: &'static str,
        op: usize,
        reason: String,
    },
    #[error(
        "{tensor}: block {block_in} ({ir_in}) -> block {block_out} ({ir_out}) is non-zero, but {why}"
    )]
    SelectionRule {
        tensor: String,
        block_in: usize,
        block_out: usize,
        ir_in: String,
        ir_out: String,
        why: &'static str,
    },
}

/// What is wrong with one tensor-product instruction of a compact e3conv.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum InstructionFault {
    #[error(
        "block index out of range (i_in {i_in} of {blocks_in} input blocks, i_out {i_out} of {blocks_out} output blocks)"
    )]
    BlockOutOfRange {
        i_in: usize,
        i_out: usize,
        blocks_in: usize,
        blocks_out: usize,
    },
    #[error("l_sh {l_sh} exceeds sh_lmax {sh_lmax}")]
    ShDegree { l_sh: u32, sh_lmax: u32 },
    #[error(
        "{ir_in} x Y{l_sh} -> {ir_out} violates the triangle rule |l_in - l_out| <= l_sh <= l_in + l_out"
    )]
    Triangle {
        ir_in: String,
        l_sh: u32,
        ir_out: String,
    },
    #[error("{ir_in} x Y{l_sh} -> {ir_out} violates parity (p_in * (-1)^l_sh must be p_out)")]
    Parity {
        ir_in: String,
        l_sh: u32,
        ir_out: String,
    },
    #[error("path_weight {0} is not finite")]
    PathWeight(f64),
    #[error("repeats an earlier instruction's (i_in, l_sh, i_out)")]
    Duplicate,
    #[error("its block pair is not listed in nonzero_blocks")]
    NotInNonzeroBlocks,
}

/// A dense f32 tensor from the weights file, C-order.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The validated f32 tensors of one weights file, by name: what a
/// [`Bundle`]'s and an [`crate::EyeStage`]'s graphs read their weights from.
#[derive(Debug, Clone, Default)]
pub struct Weights(HashMap<String, Tensor>);

impl Weights {
    /// A validated tensor by name.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.0.get(name)
    }

    /// The data of a tensor a validated graph names (every such tensor
    /// exists: the loader checked; an unknown name reads as empty).
    pub(crate) fn data(&self, name: &str) -> &[f32] {
        self.0.get(name).map_or(&[], |t| &t.data[..])
    }
}

/// Assembles every compact e3conv kernel (all tensors validated) and adds it
/// to `tensors` under the node's kernel name.
fn assemble_compact_kernels(
    e3cnn: &Graph<E3Node>,
    basis: &HashMap<String, Vec<f64>>,
    weights: &mut Weights,
) -> Result<(), BundleError> {
    let tensors = &mut weights.0;
    for node in &e3cnn.nodes {
        let E3Node::Conv {
            kernel,
            k,
            irreps_in,
            irreps_out,
            compact: Some(c),
            ..
        } = &node.kind
        else {
            continue;
        };
        let parts = CompactParts {
            irreps_in,
            irreps_out,
            k: *k,
            instructions: &c.instructions,
            radial_weights: &tensors[&c.radial_weights].data,
            num_radial: c.num_radial,
            radial_basis: &basis[manifest::RADIAL_BASIS],
            angular: c.angular.iter().map(|n| basis[n].as_slice()).collect(),
        };
        let data = assemble_kernel(&parts);
        // Finite inputs can still overflow f32.
        if let Some(index) = data.iter().position(|v| !v.is_finite()) {
            return Err(BundleError::NonFinite {
                name: kernel.clone(),
                index,
            });
        }
        let shape = vec![irreps_out.dim(), irreps_in.dim(), *k, *k, *k];
        tensors.insert(kernel.clone(), Tensor { shape, data });
    }
    Ok(())
}

/// A loaded, fully validated model bundle.
#[derive(Debug, Clone)]
pub struct Bundle {
    dir: PathBuf,
    manifest: Manifest,
    pub(crate) weights: Weights,
    pub(crate) unet: UnetGraph,
    pub(crate) e3cnn: E3Graph,
}

fn read(path: &Path) -> Result<Vec<u8>, BundleError> {
    std::fs::read(path).map_err(|source| BundleError::Io {
        path: path.to_owned(),
        source,
    })
}

/// `dir/manifest.json` as JSON, its format and version checked before the
/// full schema, so an old or foreign file gets the message that explains it.
pub(crate) fn read_manifest_head(
    dir: &Path,
    format: &'static str,
    versions: std::ops::RangeInclusive<u32>,
) -> Result<(PathBuf, serde_json::Value), BundleError> {
    let mpath = dir.join("manifest.json");
    let text = read(&mpath)?;
    let head: serde_json::Value =
        serde_json::from_slice(&text).map_err(|source| BundleError::Json {
            path: mpath.clone(),
            source,
        })?;
    let found = head
        .get("format")
        .and_then(|v| v.as_str())
        .unwrap_or_default();
    if found != format {
        return Err(BundleError::Format {
            found: found.to_owned(),
            expected: format,
        });
    }
    let version = head
        .get("version")
        .and_then(serde_json::Value::as_u64)
        .and_then(|v| u32::try_from(v).ok());
    match version {
        Some(v) if versions.contains(&v) => Ok((mpath, head)),
        other => Err(BundleError::Version {
            found: other.unwrap_or(0),
        }),
    }
}

/// The weights file named by a manifest: a plain file name inside `dir`.
pub(crate) fn read_weights(dir: &Path, weights: &str) -> Result<Vec<u8>, BundleError> {
    let wname = Path::new(weights);
    let mut comps = wname.components();
    if !matches!(
        (comps.next(), comps.next()),
        (Some(Component::Normal(_)), None)
    ) {
        return Err(BundleError::WeightsPath {
            path: weights.to_owned(),
        });
    }
    read(&dir.join(wname))
}

pub(crate) fn parse_safetensors<'a>(
    bytes: &'a [u8],
    path: &Path,
) -> Result<safetensors::SafeTensors<'a>, BundleError> {
    safetensors::SafeTensors::deserialize(bytes).map_err(|e| BundleError::Safetensors {
        path: path.to_owned(),
        reason: e.to_string(),
    })
}

/// Every tensor the graphs asked for, checked (present, the dtype and shape
/// asked, finite, one shape per name): the f32 tensors by name, and the f64
/// kernel-basis tensors apart (they only serve to assemble kernels).
#[allow(clippy::type_complexity)]
pub(crate) fn load_tensors(
    st: &safetensors::SafeTensors<'_>,
    reqs: &[TensorReq],
) -> Result<(Weights, HashMap<String, Vec<f64>>), BundleError> {
    let mut tensors = HashMap::with_capacity(reqs.len());
    // The version-2 kernel basis: needed only to assemble kernels below.
    let mut basis: HashMap<String, Vec<f64>> = HashMap::new();
    let mut seen: HashMap<&str, &TensorReq> = HashMap::with_capacity(reqs.len());
    for req in reqs {
        if let Some(prev) = seen.get(req.name.as_str()) {
            if prev.shape != req.shape || prev.dtype != req.dtype {
                return Err(BundleError::TensorShape {
                    name: req.name.clone(),
                    expected: req.shape.clone(),
                    found: prev.shape.clone(),
                });
            }
            continue;
        }
        seen.insert(&req.name, req);
        let view = st
            .tensor(&req.name)
            .map_err(|_| BundleError::MissingTensor {
                name: req.name.clone(),
            })?;
        let (want, expected) = match req.dtype {
            StoredDtype::F32 => (safetensors::Dtype::F32, "F32"),
            StoredDtype::F64 => (safetensors::Dtype::F64, "F64"),
        };
        if view.dtype() != want {
            return Err(BundleError::TensorDtype {
                name: req.name.clone(),
                dtype: format!("{:?}", view.dtype()),
                expected,
            });
        }
        if view.shape() != req.shape.as_slice() {
            return Err(BundleError::TensorShape {
                name: req.name.clone(),
                expected: req.shape.clone(),
                found: view.shape().to_vec(),
            });
        }
        if req.dtype == StoredDtype::F64 {
            let data: Vec<f64> = view
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect();
            if let Some(index) = data.iter().position(|v| !v.is_finite()) {
                return Err(BundleError::NonFinite {
                    name: req.name.clone(),
                    index,
                });
            }
            basis.insert(req.name.clone(), data);
            continue;
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(index) = data.iter().position(|v| !v.is_finite()) {
            return Err(BundleError::NonFinite {
                name: req.name.clone(),
                index,
            });
        }
        tensors.insert(
            req.name.clone(),
            Tensor {
                shape: req.shape.clone(),
                data,
            },
        );
    }
    Ok((Weights(tensors), basis))
}

impl Bundle {
    /// Loads the bundle in directory `dir`, refusing it whole on any problem.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self, BundleError> {
        let dir = dir.as_ref().to_owned();
        let (mpath, head) = read_manifest_head(
            &dir,
            manifest::FORMAT,
            manifest::OLDEST_VERSION..=manifest::VERSION,
        )?;
        let manifest: Manifest =
            serde_json::from_value(head).map_err(|source| BundleError::Json {
                path: mpath.clone(),
                source,
            })?;
        Self::from_manifest(dir, manifest)
    }

    fn from_manifest(dir: PathBuf, manifest: Manifest) -> Result<Self, BundleError> {
        if manifest.dtype != "f32" {
            return Err(BundleError::Dtype {
                found: manifest.dtype.clone(),
            });
        }
        // The pipeline grids restate the networks' input grids; they must agree.
        let pre = &manifest.preprocessing;
        if pre.unet_grid != manifest.unet.input_grid || pre.e3cnn_input != manifest.e3cnn.input_grid
        {
            return Err(BundleError::Graph {
                net: "preprocessing",
                op: 0,
                reason: format!(
                    "unet_grid {:?} / e3cnn_input {:?} differ from the networks' input grids {:?} / {:?}",
                    pre.unet_grid,
                    pre.e3cnn_input,
                    manifest.unet.input_grid,
                    manifest.e3cnn.input_grid
                ),
            });
        }
        let bytes = read_weights(&dir, &manifest.weights)?;
        let wpath = dir.join(&manifest.weights);
        let st = parse_safetensors(&bytes, &wpath)?;
        let shapes = |name: &str| st.tensor(name).ok().map(|t| t.shape().to_vec());

        let mut reqs: Vec<TensorReq> = Vec::new();
        let unet = graph::build_unet(&manifest.unet, &mut reqs, &shapes)?;
        let e3cnn = graph::build_e3cnn(&manifest.e3cnn, manifest.version, &mut reqs, &shapes)?;
        let (mut weights, basis) = load_tensors(&st, &reqs)?;
        assemble_compact_kernels(&e3cnn.graph, &basis, &mut weights)?;
        let bundle = Self {
            dir,
            manifest,
            weights,
            unet,
            e3cnn,
        };
        bundle.check_selection_rules()?;
        Ok(bundle)
    }

    /// Every e3conv kernel (and self-connection) block that is non-zero must
    /// be allowed by the tensor-product selection rule and listed in
    /// `nonzero_blocks` when the manifest gives it.
    fn check_selection_rules(&self) -> Result<(), BundleError> {
        let spec = &self.manifest.e3cnn;
        for (op, node) in spec.ops.iter().zip(&self.e3cnn.graph.nodes) {
            let (
                E3Node::Conv {
                    kernel,
                    self_connection,
                    k,
                    irreps_in,
                    irreps_out,
                    ..
                },
                E3OpKind::E3conv { nonzero_blocks, .. },
            ) = (&node.kind, &op.kind)
            else {
                continue;
            };
            let taps = k * k * k;
            let (ci, co) = (irreps_in.dim(), irreps_out.dim());
            for (name, t, per) in [
                (kernel, self.weights.data(kernel), taps),
                (self_connection, self.weights.data(self_connection), 1),
            ] {
                for (jo, bo) in irreps_out.blocks().iter().enumerate() {
                    for (ji, bi) in irreps_in.blocks().iter().enumerate() {
                        let nonzero = (bo.offset..bo.offset + bo.dim()).any(|o| {
                            let row = &t[o * ci * per..(o + 1) * ci * per];
                            row[bi.offset * per..(bi.offset + bi.dim()) * per]
                                .iter()
                                .any(|&v| v != 0.0)
                        });
                        if !nonzero {
                            continue;
                        }
                        let why = if !conv_path_allowed(bi.ir, bo.ir, spec.sh_lmax) {
                            Some("the selection rules forbid it")
                        } else if per == 1 && bi.ir != bo.ir {
                            Some("a self-connection only joins equal irreps")
                        } else if nonzero_blocks
                            .as_ref()
                            .is_some_and(|nz| !nz.contains(&[ji, jo]))
                        {
                            Some("nonzero_blocks does not list it")
                        } else {
                            None
                        };
                        if let Some(why) = why {
                            return Err(BundleError::SelectionRule {
                                tensor: name.clone(),
                                block_in: ji,
                                block_out: jo,
                                ir_in: bi.ir.to_string(),
                                ir_out: bo.ir.to_string(),
                                why,
                            });
                        }
                    }
                }
            }
            debug_assert_eq!(self.weights.data(kernel).len(), co * ci * taps);
        }
        Ok(())
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// A validated tensor by name. A compact (version-2) e3conv's dense
    /// kernel, assembled at load, is there under `e3cnn.<output>.kernel`
    /// (the name a version-1 bundle gives it); the f64 basis tensors are not
    /// kept.
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.weights.get(name)
    }

    /// The format version the bundle was read as.
    pub fn version(&self) -> u32 {
        self.manifest.version
    }

    /// The U-Net input grid.
    pub fn unet_input_dims(&self) -> [usize; 3] {
        self.unet.graph.input_dims()
    }

    /// The E3CNN input cube side.
    pub fn e3cnn_input_size(&self) -> usize {
        self.e3cnn.graph.input_dims()[0]
    }

    /// Rough multiply-accumulate count of one forward of each network
    /// (dense kernels, all taps): `(unet, e3cnn)`.
    pub fn dense_macs(&self) -> (f64, f64) {
        let (u, e) = (&self.unet.graph, &self.e3cnn.graph);
        let unet = u
            .nodes
            .iter()
            .map(|n| match &n.kind {
                UnetNode::Conv { k, c_in, c_out, .. } => {
                    (k * k * k * c_in * c_out) as f64
                        * u.values[n.output].dims.iter().product::<usize>() as f64
                }
                _ => 0.0,
            })
            .sum();
        let e3 = e
            .nodes
            .iter()
            .map(|n| match &n.kind {
                E3Node::Conv {
                    k,
                    irreps_in,
                    irreps_out,
                    ..
                } => {
                    (k * k * k * irreps_in.dim() * irreps_out.dim()) as f64
                        * e.values[n.output].dims.iter().product::<usize>() as f64
                }
                _ => 0.0,
            })
            .sum();
        (unet, e3)
    }
}
