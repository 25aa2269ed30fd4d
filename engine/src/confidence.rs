//! How far to trust one estimate: signals that separate good poses from
//! misses, and a calibrated probability that the rotation error exceeds 30°
//! (and 15°).
//!
//! The E3CNN is exactly equivariant only under the 48 symmetries of the
//! cube. A crop resampled under a rotation *between* them is a partly
//! independent view of the same head: a network that has really found the
//! head gives the same pose on every view (once de-rotated), one that is
//! guessing does not. The signals:
//!
//! - the spread of the de-rotated views about the pose (median and largest);
//! - the raw output norms (means of unit vectors: how much the voxels agree),
//!   on the main crop and the weakest over the views;
//! - the orthogonality residual of the three axes;
//! - the eyes: where the U-Net found them, against where the pose puts them
//!   (25° below e_y, DESIGN.md). A front/back flip that every view repeats
//!   still points its face away from the eyes;
//! - the segmented brain volume.
//!
//! They are combined by two logistic models fitted on simulated navigators of
//! the training family (`train/e3pose_train/confidence.py`) and shipped in
//! the bundle as `confidence.json`. The bundle also names the threshold on
//! P(error > 30°) above which an estimate is not OK.

use std::path::Path;

use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Point3, Rotation3, Unit, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The eyes' midpoint lies this far below e_y (towards −e_z), seen from the
/// brain centre: the head frame's own definition.
pub const EYE_DEPRESSION_DEG: f64 = 25.0;

/// Eye posterior below this is ignored in the eyes' centre (the mask's 0.8
/// is rarely reached on a 6 mm navigator, where an eye is a voxel or two).
pub const EYE_SOFT_THRESHOLD: f32 = 0.2;

/// Least summed eye posterior (in voxels) for the eye signal to count as found.
pub const MIN_EYE_MASS: f64 = 1.0;

/// Most views a bundle may ask for (each costs one E3CNN pass).
pub const MAX_VIEWS: usize = 8;

/// The file a bundle's calibration lives in.
pub const CALIBRATION_FILE: &str = "confidence.json";

/// The folder in a bundle that holds the eye stage its calibration names.
pub const EYE_STAGE_DIR: &str = "eye-stage";

/// The calibration file's format name.
pub const CALIBRATION_FORMAT: &str = "e3pose-confidence/1";

/// The rotation of view `k` (crop axes → view axes). Each lies as far as it
/// can from the cube's symmetries (45° from the nearest, or 60° for the body
/// diagonal), about a different axis, so no two views are related by a
/// symmetry that the network sees exactly.
pub fn view_rotation(k: usize) -> Rotation3<f64> {
    const VIEWS: [([f64; 3], f64); MAX_VIEWS] = [
        ([1.0, 1.0, 1.0], 60.0),
        ([1.0, 0.0, 0.0], 45.0),
        ([0.0, 1.0, 0.0], 45.0),
        ([0.0, 0.0, 1.0], 45.0),
        ([1.0, -1.0, 1.0], -60.0),
        ([1.0, 1.0, 0.0], 45.0),
        ([0.0, 1.0, 1.0], -45.0),
        ([1.0, 0.0, -1.0], 45.0),
    ];
    let (axis, deg) = VIEWS[k % MAX_VIEWS];
    Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::from(axis)), deg.to_radians())
}

/// One view's result: its pose rotation (world) and its weakest vector norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewEstimate {
    pub rotation: Rotation3<f64>,
    pub min_vector_norm: f64,
}

/// Where the U-Net put the eyes: the posterior-weighted centre (world) of
/// the voxels over [`EYE_SOFT_THRESHOLD`], and their summed posterior.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EyeEvidence {
    pub centre: Point3<f64>,
    pub mass: f64,
}

/// The signals of one estimate, as computed by the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Signals {
    /// Views run (0: no view signal).
    pub views: usize,
    /// Median and largest angle between a de-rotated view and the pose, degrees.
    pub view_spread_median_deg: f64,
    pub view_spread_max_deg: f64,
    /// Raw output norms of e_x, e_y, e_z on the main crop.
    pub norms: [f64; 3],
    /// The weakest e_y / e_z norm over the main crop and every view.
    pub min_vector_norm: f64,
    pub orthogonality_residual: f64,
    /// Whether the U-Net found eyes (summed posterior over
    /// [`EYE_SOFT_THRESHOLD`] of at least [`MIN_EYE_MASS`]), and the angle
    /// between where they are (their posterior-weighted centre, seen from
    /// the brain centre) and where the pose puts them, degrees (0 when not
    /// found).
    pub eyes_found: bool,
    pub eye_direction_error_deg: f64,
    pub brain_volume_ml: f64,
    /// The segmented brain's own shape, independent of the E3CNN: the angle
    /// between e_y and the mask's longest principal axis (sign-blind, 0–90°;
    /// a fetal brain is longest front to back), and how elongated the mask
    /// is (√ of the largest over the middle second moment; near 1 the axis
    /// means little).
    pub brain_axis_angle_deg: f64,
    pub brain_elongation: f64,
}

/// The brain mask's shape: its longest principal axis (world, unit) and its
/// elongation (√ of the largest over the middle eigenvalue of the second
/// moments about the centre of mass).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrainShape {
    pub long_axis: Vector3<f64>,
    pub elongation: f64,
}

impl Signals {
    /// The signals of the main estimate and its views.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        rotation: &Rotation3<f64>,
        norms: [f64; 3],
        orthogonality_residual: f64,
        views: &[ViewEstimate],
        brain_centre: &Point3<f64>,
        eyes: Option<EyeEvidence>,
        brain_volume_ml: f64,
        shape: Option<BrainShape>,
    ) -> Self {
        let mut spreads: Vec<f64> = views
            .iter()
            .map(|v| rotation_error(rotation, &v.rotation).to_degrees())
            .collect();
        spreads.sort_by(f64::total_cmp);
        let median = match spreads.len() {
            0 => 0.0,
            n if n % 2 == 1 => spreads[n / 2],
            n => 0.5 * (spreads[n / 2 - 1] + spreads[n / 2]),
        };
        let min_vector_norm = views
            .iter()
            .map(|v| v.min_vector_norm)
            .fold(norms[1].min(norms[2]), f64::min);
        let eye = eyes
            .filter(|e| e.mass >= MIN_EYE_MASS)
            .and_then(|e| Unit::try_new(e.centre - brain_centre, 1e-6))
            .map(|seen| {
                let a = EYE_DEPRESSION_DEG.to_radians();
                let expected = rotation * Vector3::new(0.0, a.cos(), -a.sin());
                seen.dot(&expected).clamp(-1.0, 1.0).acos().to_degrees()
            });
        Self {
            views: views.len(),
            view_spread_median_deg: median,
            view_spread_max_deg: spreads.last().copied().unwrap_or(0.0),
            norms,
            min_vector_norm,
            orthogonality_residual,
            eyes_found: eye.is_some(),
            eye_direction_error_deg: eye.unwrap_or(0.0),
            brain_volume_ml,
            brain_axis_angle_deg: shape.map_or(0.0, |b| {
                let ey = rotation * Vector3::y();
                ey.dot(&b.long_axis)
                    .abs()
                    .clamp(0.0, 1.0)
                    .acos()
                    .to_degrees()
            }),
            brain_elongation: shape.map_or(1.0, |b| b.elongation),
        }
    }

    /// The value of one model input.
    pub fn value(&self, feature: Feature) -> f64 {
        let log = |x: f64| x.max(1e-6).ln();
        match feature {
            Feature::ViewSpreadMedianDeg => self.view_spread_median_deg,
            Feature::ViewSpreadMaxDeg => self.view_spread_max_deg,
            Feature::LogNormEx => log(self.norms[0]),
            Feature::LogNormEy => log(self.norms[1]),
            Feature::LogNormEz => log(self.norms[2]),
            Feature::LogMinVectorNorm => log(self.min_vector_norm),
            Feature::OrthogonalityResidual => self.orthogonality_residual,
            Feature::EyesFound => f64::from(u8::from(self.eyes_found)),
            Feature::EyeDirectionErrorDeg => self.eye_direction_error_deg,
            Feature::LogBrainVolumeMl => log(self.brain_volume_ml),
            Feature::BrainAxisAngleDeg => self.brain_axis_angle_deg,
            Feature::BrainAxisAngleXElongation => {
                self.brain_axis_angle_deg * (self.brain_elongation - 1.0)
            }
            Feature::LogBrainElongation => log(self.brain_elongation),
        }
    }
}

/// An input of the calibrated models, named as in `confidence.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Feature {
    ViewSpreadMedianDeg,
    ViewSpreadMaxDeg,
    LogNormEx,
    LogNormEy,
    LogNormEz,
    LogMinVectorNorm,
    OrthogonalityResidual,
    EyesFound,
    EyeDirectionErrorDeg,
    LogBrainVolumeMl,
    BrainAxisAngleDeg,
    /// The angle weighted by how much the mask's shape says (elongation − 1).
    BrainAxisAngleXElongation,
    LogBrainElongation,
}

/// One standardised input of a logistic model.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Term {
    pub feature: Feature,
    pub mean: f64,
    pub scale: f64,
    pub weight: f64,
}

/// P = σ(intercept + Σ weight · (value − mean) / scale).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Logistic {
    pub intercept: f64,
    pub terms: Vec<Term>,
}

impl Logistic {
    pub fn probability(&self, signals: &Signals) -> f64 {
        let z = self.terms.iter().fold(self.intercept, |z, t| {
            z + t.weight * (signals.value(t.feature) - t.mean) / t.scale
        });
        1.0 / (1.0 + (-z).exp())
    }

    fn check(&self, name: &str) -> Result<(), CalibrationError> {
        let bad = |why: String| Err(CalibrationError::Invalid(format!("{name}: {why}")));
        if !self.intercept.is_finite() {
            return bad(format!("intercept {} is not finite", self.intercept));
        }
        for t in &self.terms {
            if !(t.mean.is_finite() && t.weight.is_finite() && t.scale.is_finite()) {
                return bad(format!("{:?} has a non-finite coefficient", t.feature));
            }
            if t.scale <= 0.0 {
                return bad(format!(
                    "{:?} has scale {} (must be > 0)",
                    t.feature, t.scale
                ));
            }
        }
        Ok(())
    }
}

/// A bundle's `confidence.json`: the views to run, the two models, and the
/// threshold the model ships with.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub format: String,
    /// E3CNN views per navigator besides the main crop (0..=MAX_VIEWS).
    pub views: usize,
    /// P(rotation error > 30°) and P(> 15°).
    pub miss_30: Logistic,
    pub miss_15: Logistic,
    /// An estimate whose P(error > 30°) exceeds this is not OK.
    pub max_miss_probability: f64,
    /// The model id of the eye stage whose eyes the eye signals were
    /// fitted on; it ships in the bundle's [`EYE_STAGE_DIR`]. Without one,
    /// the eye signals come from the pose U-Net's own eye posterior.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eye_stage: Option<String>,
    /// Where the models were fitted and the threshold chosen (free text).
    #[serde(default)]
    pub provenance: String,
}

#[derive(Debug, Error)]
pub enum CalibrationError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a confidence calibration: {source}")]
    Parse {
        path: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("confidence calibration is invalid: {0}")]
    Invalid(String),
}

impl Calibration {
    /// Reads `dir/confidence.json`; `Ok(None)` when the bundle has none.
    pub fn load_from_bundle(dir: &Path) -> Result<Option<Self>, CalibrationError> {
        let path = dir.join(CALIBRATION_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let p = path.display().to_string();
        let text = std::fs::read_to_string(&path).map_err(|source| CalibrationError::Read {
            path: p.clone(),
            source,
        })?;
        let cal: Self = serde_json::from_str(&text)
            .map_err(|source| CalibrationError::Parse { path: p, source })?;
        cal.validate()?;
        Ok(Some(cal))
    }

    pub fn validate(&self) -> Result<(), CalibrationError> {
        if self.format != CALIBRATION_FORMAT {
            return Err(CalibrationError::Invalid(format!(
                "format {:?}, this server reads {CALIBRATION_FORMAT:?}",
                self.format
            )));
        }
        if self.views > MAX_VIEWS {
            return Err(CalibrationError::Invalid(format!(
                "{} views asked for, at most {MAX_VIEWS}",
                self.views
            )));
        }
        if !(0.0..=1.0).contains(&self.max_miss_probability) {
            return Err(CalibrationError::Invalid(format!(
                "max_miss_probability {} outside 0..1",
                self.max_miss_probability
            )));
        }
        self.miss_30.check("miss_30")?;
        self.miss_15.check("miss_15")
    }

    pub fn assess(&self, signals: Signals) -> Confidence {
        Confidence {
            p_error_over_30: self.miss_30.probability(&signals),
            p_error_over_15: self.miss_15.probability(&signals),
            max_miss_probability: self.max_miss_probability,
            signals,
        }
    }
}

/// What the pipeline says about one estimate's trustworthiness.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Confidence {
    /// Calibrated P(rotation error > 30°) and P(> 15°); NaN without a calibration.
    pub p_error_over_30: f64,
    pub p_error_over_15: f64,
    /// The calibration's threshold on `p_error_over_30` (NaN without one).
    pub max_miss_probability: f64,
    pub signals: Signals,
}

impl Confidence {
    /// Signals only, for a bundle without a calibration (e.g. while fitting one).
    pub fn uncalibrated(signals: Signals) -> Self {
        Self {
            p_error_over_30: f64::NAN,
            p_error_over_15: f64::NAN,
            max_miss_probability: f64::NAN,
            signals,
        }
    }

    pub fn is_calibrated(&self) -> bool {
        self.p_error_over_30.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ident() -> Rotation3<f64> {
        Rotation3::identity()
    }

    #[test]
    fn views_are_not_cube_symmetries_and_differ_from_each_other() {
        let cube: Vec<Rotation3<f64>> = (0..24)
            .map(|i| {
                // The 24 proper cube rotations: signed permutation matrices with det +1.
                let perms = [
                    [0, 1, 2],
                    [0, 2, 1],
                    [1, 0, 2],
                    [1, 2, 0],
                    [2, 0, 1],
                    [2, 1, 0],
                ];
                let p = perms[i / 4];
                let signs = [[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]][i % 4];
                let mut m = e3pose_core::nalgebra::Matrix3::zeros();
                m[(p[0], 0)] = signs[0];
                m[(p[1], 1)] = signs[1];
                m[(p[2], 2)] = 1.0;
                if m.determinant() < 0.0 {
                    m[(p[2], 2)] = -1.0;
                }
                Rotation3::from_matrix_unchecked(m)
            })
            .collect();
        for k in 0..MAX_VIEWS {
            let v = view_rotation(k);
            let nearest = cube
                .iter()
                .map(|c| rotation_error(c, &v).to_degrees())
                .fold(f64::INFINITY, f64::min);
            assert!(
                nearest > 40.0,
                "view {k} is {nearest:.1}° from a cube symmetry"
            );
            for j in 0..k {
                let d = rotation_error(&view_rotation(j), &v).to_degrees();
                assert!(d > 30.0, "views {j} and {k} are {d:.1}° apart");
            }
        }
    }

    fn signals(views: &[ViewEstimate], eye: Option<Point3<f64>>) -> Signals {
        let eyes = eye.map(|centre| EyeEvidence { centre, mass: 3.0 });
        Signals::new(
            &ident(),
            [0.5, 0.6, 0.7],
            0.02,
            views,
            &Point3::origin(),
            eyes,
            200.0,
            None,
        )
    }

    #[test]
    fn the_spread_is_the_median_and_largest_view_angle() {
        let about_z = |deg: f64| ViewEstimate {
            rotation: Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
            min_vector_norm: 0.4,
        };
        let s = signals(&[about_z(10.0), about_z(-30.0), about_z(5.0)], None);
        assert_eq!(s.views, 3);
        assert!((s.view_spread_median_deg - 10.0).abs() < 1e-9);
        assert!((s.view_spread_max_deg - 30.0).abs() < 1e-9);
        assert!((s.min_vector_norm - 0.4).abs() < 1e-12);
        let even = signals(&[about_z(10.0), about_z(20.0)], None);
        assert!((even.view_spread_median_deg - 15.0).abs() < 1e-9);
        let none = signals(&[], None);
        assert_eq!(
            (none.view_spread_median_deg, none.view_spread_max_deg),
            (0.0, 0.0)
        );
        assert!((none.min_vector_norm - 0.6).abs() < 1e-12);
    }

    #[test]
    fn eyes_where_the_pose_puts_them_agree_and_a_flip_does_not() {
        let a = EYE_DEPRESSION_DEG.to_radians();
        let front = Point3::new(0.0, 40.0 * a.cos(), -40.0 * a.sin());
        let s = signals(&[], Some(front));
        assert!(s.eyes_found);
        assert!(s.eye_direction_error_deg < 1e-6);
        // The same eyes, judged by the pose turned 180° about e_z.
        let flipped = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
        let seen = |mass| {
            Some(EyeEvidence {
                centre: front,
                mass,
            })
        };
        let f = Signals::new(
            &flipped,
            [0.5; 3],
            0.0,
            &[],
            &Point3::origin(),
            seen(3.0),
            200.0,
            None,
        );
        assert!(
            (f.eye_direction_error_deg - 130.0).abs() < 1e-6,
            "{}",
            f.eye_direction_error_deg
        );
        // Too little eye posterior: not found.
        let few = Signals::new(
            &ident(),
            [0.5; 3],
            0.0,
            &[],
            &Point3::origin(),
            seen(0.5),
            200.0,
            None,
        );
        assert!(!few.eyes_found);
        assert_eq!(few.value(Feature::EyesFound), 0.0);
    }

    #[test]
    fn the_brain_axis_angle_is_sign_blind_and_zero_along_e_y() {
        let with_shape = |shape: Option<BrainShape>| {
            Signals::new(
                &ident(),
                [0.5; 3],
                0.0,
                &[],
                &Point3::origin(),
                None,
                200.0,
                shape,
            )
        };
        let along = |axis: Vector3<f64>| {
            with_shape(Some(BrainShape {
                long_axis: axis.normalize(),
                elongation: 1.3,
            }))
        };
        assert!(along(Vector3::y()).brain_axis_angle_deg < 1e-9);
        assert!(along(-Vector3::y()).brain_axis_angle_deg < 1e-9);
        assert!((along(Vector3::z()).brain_axis_angle_deg - 90.0).abs() < 1e-9);
        let tilted = along(Vector3::new(0.0, 1.0, 1.0));
        assert!((tilted.brain_axis_angle_deg - 45.0).abs() < 1e-9);
        assert!((tilted.value(Feature::BrainAxisAngleXElongation) - 45.0 * 0.3).abs() < 1e-9);
        let none = with_shape(None);
        assert_eq!(
            (none.brain_axis_angle_deg, none.brain_elongation),
            (0.0, 1.0)
        );
    }

    fn calibration() -> Calibration {
        Calibration {
            format: CALIBRATION_FORMAT.into(),
            views: 2,
            eye_stage: None,
            miss_30: Logistic {
                intercept: -2.0,
                terms: vec![Term {
                    feature: Feature::ViewSpreadMedianDeg,
                    mean: 10.0,
                    scale: 5.0,
                    weight: 1.0,
                }],
            },
            miss_15: Logistic {
                intercept: 0.0,
                terms: vec![],
            },
            max_miss_probability: 0.3,
            provenance: String::new(),
        }
    }

    #[test]
    fn the_logistic_model_standardises_and_squashes() {
        let cal = calibration();
        let mut s = signals(&[], None);
        s.view_spread_median_deg = 20.0; // z = -2 + (20 - 10) / 5 = 0
        let c = cal.assess(s);
        assert!((c.p_error_over_30 - 0.5).abs() < 1e-12);
        assert!((c.p_error_over_15 - 0.5).abs() < 1e-12);
        s.view_spread_median_deg = 10.0; // z = -2
        let p = cal.assess(s).p_error_over_30;
        assert!((p - 1.0 / (1.0 + 2f64.exp())).abs() < 1e-12);
        assert!(c.is_calibrated());
        assert!(!Confidence::uncalibrated(s).is_calibrated());
    }

    #[test]
    fn a_bad_calibration_is_refused_with_its_reason() {
        let mut c = calibration();
        c.views = MAX_VIEWS + 1;
        assert!(
            c.validate()
                .expect_err("refused")
                .to_string()
                .contains("9 views")
        );
        let mut c = calibration();
        c.miss_30.terms[0].scale = 0.0;
        assert!(
            c.validate()
                .expect_err("refused")
                .to_string()
                .contains("scale 0")
        );
        let mut c = calibration();
        c.max_miss_probability = 1.5;
        assert!(
            c.validate()
                .expect_err("refused")
                .to_string()
                .contains("1.5")
        );
        let mut c = calibration();
        c.format = "other".into();
        assert!(
            c.validate()
                .expect_err("refused")
                .to_string()
                .contains("format")
        );
        let unknown = r#"{"format":"e3pose-confidence/1","views":1,"miss_30":{"intercept":0,"terms":[{"feature":"magic","mean":0,"scale":1,"weight":1}]},"miss_15":{"intercept":0,"terms":[]},"max_miss_probability":0.5}"#;
        let err = serde_json::from_str::<Calibration>(unknown)
            .expect_err("refused")
            .to_string();
        assert!(err.contains("magic"), "{err}");
    }

    #[test]
    fn a_calibration_round_trips_through_its_file() {
        let dir = std::env::temp_dir().join(format!("e3pose-conf-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        assert!(Calibration::load_from_bundle(&dir).expect("none").is_none());
        let cal = calibration();
        std::fs::write(
            dir.join(CALIBRATION_FILE),
            serde_json::to_string(&cal).expect("json"),
        )
        .expect("write");
        assert_eq!(
            Calibration::load_from_bundle(&dir).expect("loads"),
            Some(cal)
        );
        std::fs::write(dir.join(CALIBRATION_FILE), "{").expect("write");
        let err = Calibration::load_from_bundle(&dir)
            .expect_err("refused")
            .to_string();
        assert!(err.contains("not a confidence calibration"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
