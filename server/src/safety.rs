//! Whether a pose is fit to steer the scanner, and what to do when it is not.
//!
//! A prescription is only as good as its pose. Each estimate is checked for
//! plausibility (brain volume, agreement of the network's outputs, frame
//! consistency) and against the previous good pose (a physiological motion
//! limit). The decision table:
//!
//! | situation                                         | status          | pose used        |
//! |---------------------------------------------------|-----------------|------------------|
//! | every check passes                                | OK              | new              |
//! | jump beyond the motion limit, otherwise plausible | LOW_CONFIDENCE  | new              |
//! | implausible estimate, a good pose exists          | FALLBACK        | last good        |
//! | implausible estimate, no good pose yet            | LOW_CONFIDENCE  | new              |
//! | pipeline failed, a good pose exists               | FALLBACK        | last good        |
//! | pipeline failed, no good pose yet                 | ERROR           | none             |
//!
//! A jump is not a failure: fetuses do turn suddenly by tens of degrees, so
//! the new pose is followed but flagged, and becomes the reference for the next.

use e3pose_core::Pose;
use e3pose_core::metrics::rotation_error;
use serde::Deserialize;

use crate::pipeline::PoseEstimate;

/// Thresholds; every one is configurable (`[safety]` in the config file).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyLimits {
    /// Plausible segmented brain volume, ml. Fetal brains run from about 40 ml
    /// (18 weeks) to about 450 ml (38 weeks); the margins allow for the
    /// coarse navigator grid and for partial segmentations.
    pub min_brain_ml: f64,
    pub max_brain_ml: f64,
    /// Minimum norm of the pooled e_y and e_z outputs. They are means of unit
    /// vectors, so the norm (0..1) measures how much the voxels agree.
    pub min_axis_agreement: f64,
    /// Maximum Frobenius distance between the normalised raw axes and the
    /// rotation made from them (0 for orthogonal outputs, 2√3 at worst).
    pub max_orthogonality_residual: f64,
    /// Largest plausible change between consecutive navigators.
    pub max_rotation_jump_deg: f64,
    pub max_translation_jump_mm: f64,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        Self {
            min_brain_ml: 15.0,
            max_brain_ml: 900.0,
            min_axis_agreement: 0.05,
            max_orthogonality_residual: 0.8,
            max_rotation_jump_deg: 60.0,
            max_translation_jump_mm: 30.0,
        }
    }
}

/// The verdict on one estimate.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    Ok,
    /// Use the new pose, but flag it.
    LowConfidence(Vec<String>),
    /// Reuse the last good pose.
    Fallback(Vec<String>),
}

/// Why an estimate is implausible in itself (empty when it is plausible).
pub fn implausibilities(limits: &SafetyLimits, est: &PoseEstimate) -> Vec<String> {
    let mut why = Vec::new();
    if !(limits.min_brain_ml..=limits.max_brain_ml).contains(&est.brain_volume_ml) {
        why.push(format!(
            "brain volume {:.0} ml outside {:.0}–{:.0} ml",
            est.brain_volume_ml, limits.min_brain_ml, limits.max_brain_ml
        ));
    }
    let agreement = est.axes.norms[1].min(est.axes.norms[2]);
    if agreement < limits.min_axis_agreement {
        why.push(format!(
            "weak network output (axis agreement {agreement:.3} < {})",
            limits.min_axis_agreement
        ));
    }
    if est.axes.orthogonality_residual > limits.max_orthogonality_residual {
        why.push(format!(
            "inconsistent head axes (residual {:.2} > {})",
            est.axes.orthogonality_residual, limits.max_orthogonality_residual
        ));
    }
    why
}

/// Why the step from the previous good pose is beyond physiological motion.
pub fn jumps(limits: &SafetyLimits, previous: &Pose, new: &Pose) -> Vec<String> {
    let mut why = Vec::new();
    let rot = rotation_error(&previous.rotation, &new.rotation).to_degrees();
    if rot > limits.max_rotation_jump_deg {
        why.push(format!(
            "rotation jump {rot:.0}° > {}°",
            limits.max_rotation_jump_deg
        ));
    }
    let shift = (previous.translation - new.translation).norm();
    if shift > limits.max_translation_jump_mm {
        why.push(format!(
            "translation jump {shift:.0} mm > {} mm",
            limits.max_translation_jump_mm
        ));
    }
    why
}

/// Applies the decision table for a successful pipeline run.
pub fn judge(limits: &SafetyLimits, est: &PoseEstimate, last_good: Option<&Pose>) -> Verdict {
    let bad = implausibilities(limits, est);
    match (bad.is_empty(), last_good) {
        (false, Some(_)) => Verdict::Fallback(bad),
        (false, None) => Verdict::LowConfidence(bad),
        (true, Some(prev)) => {
            let j = jumps(limits, prev, &est.pose);
            if j.is_empty() {
                Verdict::Ok
            } else {
                Verdict::LowConfidence(j)
            }
        }
        (true, None) => Verdict::Ok,
    }
}
