//! A second-stage eye model (`train/BUNDLE.md` §8): one U-Net that segments
//! background / brain / eyes on a fine crop centred on the first stage's
//! brain centre of mass.
//!
//! Why it exists: the pose bundle's U-Net runs at 6 mm, where a fetal eye is
//! one or two voxels and goes unsegmented. E(3)-Pose never needs the eyes;
//! the landmark baseline of `e3pose sensitivity` does, and takes them from
//! this stage. It is a directory of its own (`manifest.json` of format
//! [`FORMAT`], a safetensors weights file) so the served pose bundle, and
//! the model id that recordings name, stay as they are.
//!
//! [`EyeStage::load`] checks it the way [`crate::Bundle::load`] checks a pose
//! bundle (the same U-Net op graph and tensor checks) plus the crop rule,
//! and refuses it whole on any problem.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::bundle::{
    BundleError, Tensor, Weights, load_tensors, parse_safetensors, read_manifest_head, read_weights,
};
use crate::graph::{self, TensorReq, UnetGraph};
use crate::manifest::{IntensityRescale, UnetSpec};

pub const FORMAT: &str = "e3pose-eye-stage";
pub const VERSION: u32 = 1;
/// The one crop-centre rule: the first stage's kept brain component.
pub const CENTRE_BRAIN_COM: &str = "brain_centre_of_mass";

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EyeStageManifest {
    pub format: String,
    pub version: u32,
    pub model_id: String,
    pub weights: String,
    pub dtype: String,
    #[serde(default)]
    pub provenance: serde_json::Value,
    pub crop: EyeCrop,
    pub unet: UnetSpec,
}

/// How the stage's input is cut from the navigator.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EyeCrop {
    /// Where the crop is centred ([`CENTRE_BRAIN_COM`]).
    pub centre: String,
    /// Crop grid (voxels; the U-Net's input grid) and isotropic spacing (mm).
    /// The crop's axes are the navigator's.
    pub grid: [usize; 3],
    pub spacing_mm: f64,
    pub intensity_rescale: IntensityRescale,
    pub rescale_before_resample: bool,
    pub rescale_after_resample: bool,
    /// The eye class of the U-Net's output and the posterior above which a
    /// voxel is an eye.
    pub eye_class: usize,
    pub eye_threshold: f64,
}

/// A loaded, fully validated eye stage.
#[derive(Debug, Clone)]
pub struct EyeStage {
    dir: PathBuf,
    manifest: EyeStageManifest,
    pub(crate) weights: Weights,
    pub(crate) unet: UnetGraph,
}

fn crop_error(reason: String) -> BundleError {
    BundleError::Graph {
        net: "eye stage crop",
        op: 0,
        reason,
    }
}

impl EyeStage {
    /// Loads the eye stage in directory `dir`, refusing it whole on any problem.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self, BundleError> {
        let dir = dir.as_ref().to_owned();
        let (mpath, head) = read_manifest_head(&dir, FORMAT, VERSION..=VERSION)?;
        let manifest: EyeStageManifest =
            serde_json::from_value(head).map_err(|source| BundleError::Json {
                path: mpath.clone(),
                source,
            })?;
        if manifest.dtype != "f32" {
            return Err(BundleError::Dtype {
                found: manifest.dtype.clone(),
            });
        }
        check_crop(&manifest)?;
        let bytes = read_weights(&dir, &manifest.weights)?;
        let st = parse_safetensors(&bytes, &dir.join(&manifest.weights))?;
        let shapes = |name: &str| st.tensor(name).ok().map(|t| t.shape().to_vec());
        let mut reqs: Vec<TensorReq> = Vec::new();
        let unet = graph::build_unet(&manifest.unet, &mut reqs, &shapes)?;
        let (weights, basis) = load_tensors(&st, &reqs)?;
        debug_assert!(basis.is_empty(), "a U-Net asks for no f64 tensors");
        Ok(Self {
            dir,
            manifest,
            weights,
            unet,
        })
    }

    pub fn manifest(&self) -> &EyeStageManifest {
        &self.manifest
    }

    pub fn crop(&self) -> &EyeCrop {
        &self.manifest.crop
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn model_id(&self) -> &str {
        &self.manifest.model_id
    }

    /// A validated tensor by name.
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.weights.get(name)
    }
}

fn check_crop(m: &EyeStageManifest) -> Result<(), BundleError> {
    let c = &m.crop;
    if c.centre != CENTRE_BRAIN_COM {
        return Err(crop_error(format!(
            "centre {:?} is not a known rule (only {CENTRE_BRAIN_COM:?})",
            c.centre
        )));
    }
    if c.grid != m.unet.input_grid {
        return Err(crop_error(format!(
            "grid {:?} differs from the U-Net's input grid {:?}",
            c.grid, m.unet.input_grid
        )));
    }
    if !(c.spacing_mm.is_finite() && c.spacing_mm > 0.0 && c.spacing_mm <= 100.0) {
        return Err(crop_error(format!(
            "spacing {} mm is not in (0, 100]",
            c.spacing_mm
        )));
    }
    let r = &c.intensity_rescale;
    if r.method != "minmax"
        || r.out_min != 0.0
        || r.out_max != 1.0
        || !c.rescale_before_resample
        || !c.rescale_after_resample
    {
        return Err(crop_error(format!(
            "intensity rescale {r:?} (before {}, after {}): only min-max to [0, 1] before and after resampling is supported",
            c.rescale_before_resample, c.rescale_after_resample
        )));
    }
    if c.eye_class == 0 || c.eye_class >= m.unet.classes.len() {
        return Err(crop_error(format!(
            "eye class {} is not a foreground class of {:?}",
            c.eye_class, m.unet.classes
        )));
    }
    if !(c.eye_threshold > 0.0 && c.eye_threshold < 1.0) {
        return Err(crop_error(format!(
            "eye threshold {} is not in (0, 1)",
            c.eye_threshold
        )));
    }
    Ok(())
}
