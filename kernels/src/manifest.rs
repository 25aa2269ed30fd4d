//! `manifest.json` of a model bundle, format versions 1 and 2
//! (`train/BUNDLE.md`). Unknown extra keys are ignored; unknown op types are
//! refused.

use serde::{Deserialize, Serialize};

pub const FORMAT: &str = "e3pose-bundle";
/// The newest version this engine reads (and the exporter writes).
pub const VERSION: u32 = 2;
/// The oldest version this engine still reads.
pub const OLDEST_VERSION: u32 = 1;
/// The one compact e3conv kernel encoding of version 2 (`BUNDLE.md` §5.5).
pub const KERNEL_ENCODING: &str = "e3nn_radial_tp";
/// Prefix of the shared float64 kernel basis tensors (version 2).
pub const BASIS_PREFIX: &str = "e3cnn.basis.";
/// The radial basis tensor `[R, k, k, k]` (version 2).
pub const RADIAL_BASIS: &str = "e3cnn.basis.radial";

/// The angular basis tensor `[2 l_out + 1, 2 l_in + 1, k, k, k]` of one degree triple.
pub fn angular_basis_name(l_in: u32, l_sh: u32, l_out: u32) -> String {
    format!("{BASIS_PREFIX}angular.{l_in}.{l_sh}.{l_out}")
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub model_id: String,
    pub weights: String,
    #[serde(default = "default_dtype")]
    pub dtype: String,
    #[serde(default)]
    pub provenance: serde_json::Value,
    pub preprocessing: Preprocessing,
    pub unet: UnetSpec,
    pub e3cnn: E3cnnSpec,
}

fn default_dtype() -> String {
    "f32".to_owned()
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IntensityRescale {
    pub method: String,
    pub out_min: f64,
    pub out_max: f64,
}

/// Pipeline parameters (the networks do not apply them).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Preprocessing {
    pub unet_grid: [usize; 3],
    pub unet_spacing_mm: f64,
    pub intensity_rescale: IntensityRescale,
    pub rescale_before_resample: bool,
    pub rescale_after_resample: bool,
    pub brain_class: usize,
    pub eye_class: usize,
    pub brain_threshold: f64,
    pub eye_threshold: f64,
    pub brain_largest_component: bool,
    pub component_connectivity: u32,
    pub crop_fraction: f64,
    pub e3cnn_input: [usize; 3],
    pub e3cnn_rescale_after_crop: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UnetOutputs {
    pub logits: String,
    pub probs: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UnetSpec {
    pub in_channels: usize,
    pub classes: Vec<String>,
    pub levels: usize,
    pub features: Vec<usize>,
    pub input_grid: [usize; 3],
    #[serde(default)]
    pub batchnorm_folded_eps: Option<f64>,
    pub input: String,
    pub outputs: UnetOutputs,
    pub ops: Vec<UnetOp>,
}

/// One U-Net op: reads `inputs`, defines `output`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UnetOp {
    pub inputs: Vec<String>,
    pub output: String,
    #[serde(flatten)]
    pub kind: UnetOpKind,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum UnetOpKind {
    Conv3d {
        weight: String,
        #[serde(default)]
        bias: Option<String>,
        kernel_size: usize,
        padding: usize,
    },
    Elu {
        alpha: f64,
    },
    ChannelAffine {
        scale: String,
        shift: String,
    },
    Maxpool {
        size: usize,
    },
    Upsample {
        mode: String,
        scale: usize,
        align_corners: bool,
    },
    Concat,
    Softmax,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ActConstants {
    pub relu: f64,
    pub tanh: f64,
    pub sigmoid: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct E3cnnSpec {
    pub input_grid: [usize; 3],
    pub irreps_in: String,
    pub levels: usize,
    #[serde(default)]
    pub hidden_irreps: Vec<String>,
    pub sh_lmax: u32,
    pub kernel_size: usize,
    /// Radial basis size; required by compact e3conv ops (version 2).
    #[serde(default)]
    pub num_radial_basis: Option<usize>,
    pub act_constants: ActConstants,
    pub input: String,
    pub output: String,
    /// What the heads mean and how they become a rotation (`BUNDLE.md`
    /// §5.4); absent or `null` means the defaults.
    #[serde(default)]
    pub output_convention: OutputConvention,
    pub ops: Vec<E3Op>,
}

/// The rows the E3CNN's output heads produce, in order, and their irreps.
pub const CONVENTION_ROWS: [&str; 3] = ["e_x", "e_y", "e_z"];
pub const CONVENTION_ROW_IRREPS: [&str; 3] = ["1e", "1o", "1o"];

/// The rule that turns the three output axes into a rotation (`BUNDLE.md`
/// §5.4), by its manifest name; a bundle naming another is refused at load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum RotationRuleName {
    /// `svd_pseudovector_sign`: the method's rule (the default).
    #[default]
    SvdPseudovectorSign,
    /// `svd_cross_vectors`: the pseudovector row replaced by `e_y × e_z`.
    SvdCrossVectors,
}

impl RotationRuleName {
    pub const ALL: [Self; 2] = [Self::SvdPseudovectorSign, Self::SvdCrossVectors];

    /// The name the manifest uses.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::SvdPseudovectorSign => "svd_pseudovector_sign",
            Self::SvdCrossVectors => "svd_cross_vectors",
        }
    }
}

/// `e3cnn.output_convention` (`BUNDLE.md` §5.4), validated when the
/// manifest is read: an object (or absent / `null`), whose `rows` and
/// `row_irreps`, when given, are the heads' ([`CONVENTION_ROWS`],
/// [`CONVENTION_ROW_IRREPS`]), and whose `rotation`, when given, is a rule
/// this engine knows. The descriptive keys are kept as written; unknown
/// keys are ignored.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(try_from = "serde_json::Value", into = "serde_json::Value")]
pub struct OutputConvention {
    /// The rotation rule (the default when the manifest names none).
    pub rotation: RotationRuleName,
    /// `value`, `rows`, `row_irreps`, `component_axis` as written (descriptive).
    pub value: Option<String>,
    pub rows: Option<Vec<String>>,
    pub row_irreps: Option<Vec<String>>,
    pub component_axis: Option<String>,
    /// The convention as the manifest wrote it (`null` when absent).
    raw: serde_json::Value,
}

/// Why an `output_convention` was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConventionError(String);

impl std::fmt::Display for ConventionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "e3cnn.output_convention: {}", self.0)
    }
}

impl std::error::Error for ConventionError {}

impl TryFrom<serde_json::Value> for OutputConvention {
    type Error = ConventionError;

    fn try_from(raw: serde_json::Value) -> Result<Self, Self::Error> {
        use serde_json::Value;
        let fail = |why: String| Err(ConventionError(why));
        let obj = match &raw {
            Value::Null => return Ok(Self::default()),
            Value::Object(o) => o,
            other => return fail(format!("{other} is not an object")),
        };
        let text = |key: &str| -> Result<Option<String>, ConventionError> {
            match obj.get(key) {
                None | Some(Value::Null) => Ok(None),
                Some(Value::String(s)) => Ok(Some(s.clone())),
                Some(other) => Err(ConventionError(format!("{key} {other} is not a string"))),
            }
        };
        let list = |key: &str, want: [&str; 3]| -> Result<Option<Vec<String>>, ConventionError> {
            match obj.get(key) {
                None | Some(Value::Null) => Ok(None),
                Some(v) if v.as_array().is_some_and(|a| a.iter().eq(want.iter())) => {
                    Ok(Some(want.iter().map(|s| (*s).to_owned()).collect()))
                }
                Some(other) => Err(ConventionError(format!(
                    "{key} {other} differs from the heads' {want:?}"
                ))),
            }
        };
        let rotation = match obj.get("rotation") {
            None => RotationRuleName::default(),
            Some(Value::String(name)) => {
                match RotationRuleName::ALL
                    .into_iter()
                    .find(|r| r.as_str() == name)
                {
                    Some(r) => r,
                    None => {
                        let known: Vec<&str> =
                            RotationRuleName::ALL.iter().map(|r| r.as_str()).collect();
                        return fail(format!(
                            "rotation rule {name:?} is not known (known: {})",
                            known.join(", ")
                        ));
                    }
                }
            }
            Some(other) => return fail(format!("rotation rule {other} is not a name")),
        };
        Ok(Self {
            rotation,
            value: text("value")?,
            rows: list("rows", CONVENTION_ROWS)?,
            row_irreps: list("row_irreps", CONVENTION_ROW_IRREPS)?,
            component_axis: text("component_axis")?,
            raw,
        })
    }
}

impl From<OutputConvention> for serde_json::Value {
    fn from(c: OutputConvention) -> Self {
        c.raw
    }
}

impl OutputConvention {
    /// The convention as the manifest wrote it (`null` when absent).
    pub fn as_json(&self) -> &serde_json::Value {
        &self.raw
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct E3Op {
    pub inputs: Vec<String>,
    pub output: String,
    #[serde(flatten)]
    pub kind: E3OpKind,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum E3OpKind {
    /// Exactly one of `kernel` (dense) and `radial_weights` + `instructions`
    /// (compact, version 2) is given; [`crate::graph`] checks which.
    E3conv {
        #[serde(default)]
        kernel: Option<String>,
        #[serde(default)]
        kernel_encoding: Option<String>,
        #[serde(default)]
        radial_weights: Option<String>,
        #[serde(default)]
        instructions: Option<Vec<TpInstruction>>,
        self_connection: String,
        kernel_size: usize,
        padding: usize,
        irreps_in: String,
        irreps_out: String,
        #[serde(default)]
        nonzero_blocks: Option<Vec<[usize; 2]>>,
    },
    E3norm {
        irreps: String,
        eps: f64,
        #[serde(default)]
        normalization: Option<String>,
        #[serde(default)]
        reduce: Option<String>,
        weight: String,
        bias: String,
    },
    Gate {
        irreps_in: String,
        irreps_out: String,
        segments: Vec<GateSegment>,
    },
    E3pool {
        irreps: String,
        size: usize,
    },
    OutputHeads {
        irreps: String,
        heads: Vec<Head>,
        eps: f64,
    },
}

/// One path of the e3nn tensor product behind a compact e3conv kernel:
/// input block `i_in` times the spherical harmonics of degree `l_sh` into
/// output block `i_out`, scaled by `path_weight` (`BUNDLE.md` §5.5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TpInstruction {
    pub i_in: usize,
    pub l_sh: u32,
    pub i_out: usize,
    pub path_weight: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GateSegment {
    Scalar {
        act: ScalarAct,
        in_start: usize,
        out_start: usize,
        count: usize,
    },
    Gated {
        l: u32,
        mul: usize,
        in_start: usize,
        gate_start: usize,
        out_start: usize,
    },
}

/// One output channel of a gate segment, decoded: where it comes from and
/// how it is made. [`GateSegment::channels`] is the one decoding of the
/// segment encoding; the graph check and both backends' lowering read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GateChannel {
    /// The output channel written.
    pub out: usize,
    /// The input channel it reads.
    pub src: usize,
    pub role: GateRole,
}

/// How a [`GateChannel`] is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateRole {
    /// A scalar through its activation.
    Scalar(ScalarAct),
    /// Component `m` of an `l` irrep, times the sigmoid of scalar channel `gate`.
    Gated { l: u32, m: usize, gate: usize },
}

impl GateSegment {
    /// Every output channel the segment writes, in order (for a gated
    /// segment: copy by copy, component by component). Indices are as the
    /// manifest states them, unchecked ([`crate::graph`] checks them).
    pub fn channels(&self) -> impl Iterator<Item = GateChannel> + '_ {
        let (count, dim) = match *self {
            GateSegment::Scalar { count, .. } => (count, 1),
            GateSegment::Gated { l, mul, .. } => (mul, 2 * l as usize + 1),
        };
        (0..count.saturating_mul(dim)).map(move |j| match *self {
            GateSegment::Scalar {
                act,
                in_start,
                out_start,
                ..
            } => GateChannel {
                out: out_start + j,
                src: in_start + j,
                role: GateRole::Scalar(act),
            },
            GateSegment::Gated {
                l,
                in_start,
                gate_start,
                out_start,
                ..
            } => GateChannel {
                out: out_start + j,
                src: in_start + j,
                role: GateRole::Gated {
                    l,
                    m: j % dim,
                    gate: gate_start + j / dim,
                },
            },
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScalarAct {
    Relu,
    Tanh,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Head {
    pub name: String,
    pub irrep: String,
    pub pool: HeadPool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadPool {
    NormMax,
    MeanUnit,
}
