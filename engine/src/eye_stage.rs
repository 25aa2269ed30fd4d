//! The eye stage: a second U-Net ([`e3pose_kernels::EyeStage`]) that looks
//! for the eyes on a fine crop about the first stage's brain centre, where
//! the pose bundle's 6 mm U-Net cannot see them. The confidence uses it as a
//! front/back check independent of the E3CNN (when the bundle's calibration
//! names one), and `e3pose sensitivity`'s landmark baseline takes its eyes.
//!
//! The crop is built exactly as the trainer builds it
//! (`train/e3pose_train/train_eye_unet.py`, `eye_crop`): the navigator
//! min-max scaled to [0, 1], antialiased and resampled trilinearly onto the
//! stage's grid (its spacing, the navigator's axes) centred on the brain
//! centre of mass, scaled again. The stage runs on the CPU, on the worker's
//! own thread, with its network planned once per worker.

use e3pose_core::nalgebra::Point3;
use e3pose_core::{Connectivity, Grid, Mask, Volume, VolumeError};
use e3pose_kernels::{EyeStage, UNet};
use ndarray::{Array3, ArrayView4};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum EyeStageError {
    #[error("eye stage crop: {0}")]
    Geometry(#[from] VolumeError),
    #[error("eye stage input has shape {got:?}, the stage expects {expected:?}")]
    InputShape {
        expected: [usize; 3],
        got: [usize; 3],
    },
    #[error("eye stage input holds a non-finite value")]
    NonFiniteInput,
    #[error("eye stage output has {len} values, expected {classes} classes on {dims:?}")]
    Output {
        len: usize,
        classes: usize,
        dims: [usize; 3],
    },
}

/// A second eye component is kept when it has at least this share of the
/// largest one's voxels: two eyes are the same size, and a fluid pocket
/// that passes the threshold is mostly a speck. (Both eyes in one blob, at
/// coarse resolution, are split later by the landmark method's 2-means.)
pub const SECOND_EYE_MIN_SHARE: f64 = 0.25;

/// What the eye stage found on one navigator.
#[derive(Debug, Clone)]
pub struct EyeStageOutput {
    /// The crop's grid (world mm) and the eye mask on it: the largest
    /// 26-connected component of the thresholded posterior, and the second
    /// largest when it holds [`SECOND_EYE_MIN_SHARE`] of the largest's voxels.
    pub grid: Grid,
    pub eyes: Mask,
    /// Voxels above the threshold before the components were chosen.
    pub thresholded_voxels: usize,
    /// Highest eye posterior anywhere in the crop (how close it came).
    pub peak_posterior: f32,
}

/// One stage, its network planned once and reused for every navigator.
#[derive(Debug)]
pub struct EyeSegmenter {
    unet: UNet,
    dims: [usize; 3],
    spacing_mm: f64,
    eye_class: usize,
    threshold: f32,
    classes: usize,
    id: String,
}

impl EyeSegmenter {
    pub fn new(stage: &EyeStage) -> Self {
        let crop = stage.crop();
        Self {
            unet: UNet::for_eye_stage(stage),
            dims: crop.grid,
            spacing_mm: crop.spacing_mm,
            eye_class: crop.eye_class,
            threshold: crop.eye_threshold as f32,
            classes: stage.manifest().unet.classes.len(),
            id: stage.model_id().to_owned(),
        }
    }

    pub fn model_id(&self) -> &str {
        &self.id
    }

    /// The stage's grid about `centre` (world mm), with `navigator`'s axes.
    pub fn crop_grid(&self, navigator: &Volume, centre: Point3<f64>) -> Result<Grid, VolumeError> {
        Grid::centred(
            self.dims,
            &navigator.direction(),
            [self.spacing_mm; 3],
            centre,
        )
    }

    /// The stage's input: `navigator` min-max scaled, resampled onto
    /// `grid`, scaled again (the pipeline's rule for every network input).
    pub fn crop(navigator: &Volume, grid: &Grid) -> Volume {
        crate::pipeline::unit_resample(&crate::pipeline::normalised(navigator), grid)
    }

    /// The softmax `[classes, X, Y, Z]` on a crop already on the stage's grid.
    pub fn probabilities(
        &mut self,
        crop: &Array3<f32>,
    ) -> Result<ArrayView4<'_, f32>, EyeStageError> {
        let [x, y, z] = self.dims;
        let got = crop.dim();
        if got != (x, y, z) {
            return Err(EyeStageError::InputShape {
                expected: self.dims,
                got: [got.0, got.1, got.2],
            });
        }
        if crop.iter().any(|v| !v.is_finite()) {
            return Err(EyeStageError::NonFiniteInput);
        }
        let input = crop.as_standard_layout();
        let input = input.as_slice().unwrap_or(&[]);
        let (classes, dims) = (self.classes, self.dims);
        let probs = self.unet.forward(input, None);
        let len = probs.len();
        ArrayView4::from_shape((classes, x, y, z), probs).map_err(|_| EyeStageError::Output {
            len,
            classes,
            dims,
        })
    }

    /// One pass on an empty crop, so the first navigator does not pay for
    /// first-touch costs.
    pub fn warm_up(&mut self) {
        let [x, y, z] = self.dims;
        let _ = self.probabilities(&Array3::zeros((x, y, z)));
    }

    /// The eye mask about `brain_centre` (world mm) on `navigator`.
    pub fn segment(
        &mut self,
        navigator: &Volume,
        brain_centre: Point3<f64>,
    ) -> Result<EyeStageOutput, EyeStageError> {
        self.segment_normalised(&crate::pipeline::normalised(navigator), brain_centre)
    }

    /// [`Self::segment`] on a navigator already min-max scaled (the
    /// pipeline's own copy, so it is not scaled twice).
    pub fn segment_normalised(
        &mut self,
        normalised: &Volume,
        brain_centre: Point3<f64>,
    ) -> Result<EyeStageOutput, EyeStageError> {
        let grid = self.crop_grid(normalised, brain_centre)?;
        let crop = crate::pipeline::unit_resample(normalised, &grid);
        let (class, threshold) = (self.eye_class, self.threshold);
        let probs = self.probabilities(crop.data())?;
        let eye_p = probs.index_axis(ndarray::Axis(0), class);
        let peak_posterior = eye_p.iter().copied().fold(0.0, f32::max);
        let raw = Mask::new(eye_p.mapv(|p| p > threshold));
        Ok(EyeStageOutput {
            grid,
            thresholded_voxels: raw.count(),
            eyes: two_eye_components(&raw),
            peak_posterior,
        })
    }
}

/// The largest component of `mask`, with the second largest when it is at
/// least [`SECOND_EYE_MIN_SHARE`] of the first.
pub fn two_eye_components(mask: &Mask) -> Mask {
    let first = mask.largest_component_with(Connectivity::TwentySix);
    let rest = Mask::new(
        ndarray::Zip::from(mask.bits())
            .and(first.bits())
            .map_collect(|&m, &f| m && !f),
    );
    let second = rest.largest_component_with(Connectivity::TwentySix);
    if (second.count() as f64) < SECOND_EYE_MIN_SHARE * first.count() as f64 {
        return first;
    }
    Mask::new(
        ndarray::Zip::from(first.bits())
            .and(second.bits())
            .map_collect(|&a, &b| a || b),
    )
}
