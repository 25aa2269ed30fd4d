//! Whether a pose is fit to steer the scanner, and what to do when it is not.
//!
//! A prescription is only as good as its pose. Each estimate is checked for
//! plausibility (brain volume, agreement of the network's outputs, frame
//! consistency) and against the session's *last confirmed pose* (a
//! physiological motion limit between consecutive navigators). Only a pose
//! that passes every check, or a jump that the next navigator confirms,
//! becomes the reference: the pose later estimates are judged against and
//! the one replies fall back to. Nothing else ever does, so one bad
//! estimate (an implausible first one, a front/back flip) cannot latch.
//!
//! The decision table ("confirmed" is the last confirmed pose; "pending" an
//! unconfirmed jump waiting for the next navigator):
//!
//! | situation | status | pose sent | reference afterwards |
//! |---|---|---|---|
//! | every check passes: plausible, and within the motion limit of the confirmed pose | OK, no reason | new | new; a pending jump is dropped |
//! | the session's first plausible estimate (no confirmed pose, none pending or the pending one disagrees; `confirm_first_estimate`, on by default) | LOW_CONFIDENCE, "the session's first estimate: sent flagged, unconfirmed until the next navigator agrees" | new, flagged | still none; the new pose becomes the pending estimate |
//! | the next estimate agrees with the pending first estimate | OK, "confirms the jump at navigator 0 (the session's first estimate); this pose is the new reference" | new | new |
//! | unconfirmed jump: plausible, beyond the motion limit of the confirmed pose, not confirming a pending jump | LOW_CONFIDENCE, "rotation jump 180° > 60° from the last confirmed pose (navigator 1); unconfirmed: keeping the last confirmed pose until the next navigator agrees" | confirmed | unchanged; the new pose becomes the pending jump (replacing an older one) |
//! | jump confirmed: plausible, beyond the limit of the confirmed pose but within it of the pending jump, from a later navigator | OK, "confirms the jump at navigator 2 (rotation jump 90° > 60°); this pose is the new reference" | new (the confirming estimate) | new |
//! | a large turn agreed with, not yet confirmed: as above, but the turn from the confirmed pose exceeds `large_turn_deg` (120°) and fewer than `large_turn_confirmations` (2) later navigators have agreed | LOW_CONFIDENCE, "agrees with the turn at navigator 2 (rotation jump 180° > 60°): 1 of 2 agreeing navigators a turn over 120° needs; keeping the last confirmed pose (navigator 1)" | confirmed | unchanged; the new pose becomes the pending turn, one more agreement counted |
//! | implausible estimate, a confirmed pose exists | FALLBACK, "brain volume 5 ml outside 15–900 ml; keeping the last confirmed pose (navigator 1)" | confirmed | unchanged; a pending jump is dropped |
//! | implausible estimate, no confirmed pose yet | LOW_CONFIDENCE, "…; no confirmed pose yet: sent flagged, not kept as the reference" | new, flagged | still none |
//! | pipeline failed, a confirmed pose exists | FALLBACK, "no brain found: …; keeping the last confirmed pose (navigator 1)" | confirmed | unchanged; a pending jump is dropped |
//! | pipeline failed, no confirmed pose yet | ERROR, the failure | none | still none |
//! | not estimated (superseded, server overloaded, deadline, shutting down, internal error), a confirmed pose exists | FALLBACK, "superseded by a newer navigator; keeping the last confirmed pose (navigator 1)" | confirmed | unchanged; a pending jump stays pending |
//! | not estimated, no confirmed pose yet | ERROR, the cause | none | still none |
//!
//! The single flip follows from it: good, good, the head's estimate turned
//! by 180° about e_z, good gives OK, OK, LOW_CONFIDENCE with the second
//! good pose, OK; the flip is never sent and never the reference. A head
//! that really turned is followed one navigator late: its second navigator
//! confirms the jump. A turn of more than `large_turn_deg` (120°, front/back
//! flips are 180°) needs `large_turn_confirmations` (2) agreeing navigators
//! after it, so two flips in a row that agree with each other, which look
//! exactly like a real turn, are not confirmed either: good, good, flip,
//! flip, good gives OK, OK, LOW_CONFIDENCE, LOW_CONFIDENCE, OK with the
//! reference on the head throughout. A head that really turned that far
//! (no fetal head does within one TR; a wrong reference does) is followed
//! two navigators late. Three flips in a row are confirmed. A session's
//! first plausible estimate has nothing to be judged against, so it is held
//! (`confirm_first_estimate`, on by default): sent flagged, confirmed by the
//! next agreeing navigator; a flip there is replaced by the next true
//! estimate, and two flips at the start agree and are confirmed.
//!
//! A jump is confirmed only by the next navigator that reaches the pipeline:
//! an implausible or failed estimate drops it, and a navigator answered
//! without an estimate (superseded, overloaded, deadline) leaves it pending,
//! since it says nothing about the head. The confirming navigator's index
//! must be later than the jump's, so a re-sent navigator cannot confirm
//! itself. An implausible first estimate is still sent (LOW_CONFIDENCE,
//! flagged) because without a confirmed pose there is nothing safer to
//! send; it never becomes the reference, so the next plausible estimate is
//! judged on its own.
//!
//! When the GPU fails while estimating a navigator and the CPU answers it,
//! the worker turns the reply's status into FALLBACK and puts the GPU's
//! failure first in the reason; the pose and the reference are as the
//! table decides for the CPU's estimate.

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
    /// Largest calibrated P(rotation error > 30°) an OK estimate may have;
    /// unset, the model bundle's own threshold (`confidence.json`). Without
    /// a calibration in the bundle there is no such check.
    pub max_miss_probability: Option<f64>,
    /// Hold a session's first plausible estimate as unconfirmed until the
    /// next estimated navigator agrees with it (within the motion limits),
    /// instead of taking it as the reference at once. On by default: a
    /// first estimate has nothing to be judged against, and a front/back
    /// flip there would otherwise be sent as OK and become the reference.
    /// Held, it is sent flagged (LOW_CONFIDENCE, its own pose), and the next
    /// agreeing estimate confirms it (OK); one that disagrees takes its
    /// place. Off restores taking the first plausible estimate at once.
    pub confirm_first_estimate: bool,
    /// A jump whose rotation from the confirmed pose exceeds this many
    /// degrees is a large turn (a front/back flip is 180°), which one
    /// agreeing navigator does not confirm.
    pub large_turn_deg: f64,
    /// How many later navigators must agree with a large turn, each within
    /// the motion limits of the one before, before it becomes the reference
    /// (1: like any other jump). Two flips in a row agree with each other;
    /// with 2, they are still not confirmed.
    pub large_turn_confirmations: u32,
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
            max_miss_probability: None,
            confirm_first_estimate: true,
            large_turn_deg: 120.0,
            large_turn_confirmations: 2,
        }
    }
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
    let c = &est.confidence;
    if c.is_calibrated() {
        let limit = limits
            .max_miss_probability
            .unwrap_or(c.max_miss_probability);
        if c.p_error_over_30 > limit {
            why.push(format!(
                "low confidence: P(error > 30°) = {:.2} > {limit:.2} ({})",
                c.p_error_over_30,
                describe_signals(&c.signals)
            ));
        }
    }
    why
}

/// The signals behind a low confidence, in words for the operator.
fn describe_signals(s: &crate::confidence::Signals) -> String {
    let mut parts = Vec::new();
    if s.views > 0 {
        parts.push(format!(
            "rotated views disagree by {:.0}° (median of {})",
            s.view_spread_median_deg, s.views
        ));
    }
    if s.eyes_found {
        parts.push(format!(
            "eyes {:.0}° from where the pose puts them",
            s.eye_direction_error_deg
        ));
    } else {
        parts.push("no eyes found".into());
    }
    parts.push(format!("weakest axis agreement {:.2}", s.min_vector_norm));
    parts.join(", ")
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

/// A pose and the navigator that gave it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavigatorPose {
    pub index: u32,
    pub pose: Pose,
}

/// What the safety rules remember of a session.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reference {
    /// The last confirmed pose: what estimates are judged against and what
    /// replies fall back to.
    pub confirmed: Option<NavigatorPose>,
    /// A plausible estimate beyond the motion limit of the confirmed pose,
    /// waiting for the next navigator to confirm it.
    pub pending: Option<NavigatorPose>,
    /// How many navigators have agreed with the pending large turn so far.
    pub agreements: u32,
}

impl Reference {
    /// Updates the reference after `judge` gave `verdict` on the estimate
    /// `pose` of navigator `index`.
    pub fn update(&mut self, index: u32, pose: Pose, verdict: &Verdict) {
        let new = NavigatorPose { index, pose };
        match verdict {
            Verdict::Ok | Verdict::ConfirmsJump { .. } => {
                self.confirmed = Some(new);
                self.pending = None;
                self.agreements = 0;
            }
            Verdict::Jump { .. } | Verdict::FirstUnconfirmed => {
                self.pending = Some(new);
                self.agreements = 0;
            }
            // The newest agreeing pose is what the next navigator is held to:
            // the head goes on moving while a turn waits.
            Verdict::AgreesWithTurn { agreed, .. } => {
                self.pending = Some(new);
                self.agreements = *agreed;
            }
            Verdict::Implausible { .. } => {
                self.pending = None;
                self.agreements = 0;
            }
        }
    }

    /// The pipeline failed on a navigator: it confirms nothing.
    pub fn failed(&mut self) {
        self.pending = None;
        self.agreements = 0;
    }
}

/// The verdict on one estimate.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Every check passes: send the new pose (OK); it becomes the reference.
    Ok,
    /// Beyond the motion limit of the confirmed pose (`why`), but within it
    /// of the pending `jump`, which an earlier navigator made: the jump is
    /// confirmed. Send the new pose (OK); it becomes the reference.
    ConfirmsJump {
        jump: NavigatorPose,
        why: Vec<String>,
    },
    /// Beyond the motion limit of the confirmed pose `keep` (`why`) by a
    /// large turn, within it of the pending turn `jump`, but only the
    /// `agreed`-th of the `needed` later navigators a large turn needs: keep
    /// sending `keep` (LOW_CONFIDENCE); the new pose becomes the pending turn.
    AgreesWithTurn {
        jump: NavigatorPose,
        why: Vec<String>,
        agreed: u32,
        needed: u32,
        keep: NavigatorPose,
    },
    /// Plausible, but beyond the motion limit of the confirmed pose `keep`
    /// (`why`) and confirming no pending jump: keep sending `keep`
    /// (LOW_CONFIDENCE); the new pose becomes the pending jump.
    Jump {
        why: Vec<String>,
        keep: NavigatorPose,
    },
    /// Plausible, with no confirmed pose yet, under
    /// [`SafetyLimits::confirm_first_estimate`]: send it flagged
    /// (LOW_CONFIDENCE); it becomes the pending estimate that the next
    /// navigator must agree with.
    FirstUnconfirmed,
    /// Implausible in itself (`why`): never OK, never the reference. Send
    /// the confirmed pose `keep` (FALLBACK), or without one the new pose,
    /// flagged (LOW_CONFIDENCE).
    Implausible {
        why: Vec<String>,
        keep: Option<NavigatorPose>,
    },
}

/// Applies the decision table to the estimate of navigator `index`, a
/// successful pipeline run.
pub fn judge(
    limits: &SafetyLimits,
    est: &PoseEstimate,
    index: u32,
    reference: &Reference,
) -> Verdict {
    let bad = implausibilities(limits, est);
    if !bad.is_empty() {
        return Verdict::Implausible {
            why: bad,
            keep: reference.confirmed,
        };
    }
    let Some(confirmed) = reference.confirmed else {
        if !limits.confirm_first_estimate {
            return Verdict::Ok;
        }
        return match reference.pending {
            Some(first)
                if first.index < index && jumps(limits, &first.pose, &est.pose).is_empty() =>
            {
                Verdict::ConfirmsJump {
                    jump: first,
                    why: vec!["the session's first estimate".into()],
                }
            }
            _ => Verdict::FirstUnconfirmed,
        };
    };
    let why = jumps(limits, &confirmed.pose, &est.pose);
    if why.is_empty() {
        return Verdict::Ok;
    }
    match reference.pending {
        Some(jump) if jump.index < index && jumps(limits, &jump.pose, &est.pose).is_empty() => {
            let turn = rotation_error(&confirmed.pose.rotation, &est.pose.rotation).to_degrees();
            let needed = if turn > limits.large_turn_deg {
                limits.large_turn_confirmations.max(1)
            } else {
                1
            };
            let agreed = reference.agreements + 1;
            if agreed >= needed {
                Verdict::ConfirmsJump { jump, why }
            } else {
                Verdict::AgreesWithTurn {
                    jump,
                    why,
                    agreed,
                    needed,
                    keep: confirmed,
                }
            }
        }
        _ => Verdict::Jump {
            why,
            keep: confirmed,
        },
    }
}

/// A stand-in estimate for tests: `pose`, with the diagnostics of a
/// plausible one (200 ml, axis agreement 0.9, residual 0.01). Built with the
/// `test-support` feature for the daemon's session tests.
#[cfg(any(test, feature = "test-support"))]
pub fn test_estimate(pose: Pose) -> PoseEstimate {
    use e3pose_core::Grid;
    use e3pose_core::axes::AxisEstimate;
    use e3pose_core::mask::Mask;
    use e3pose_core::nalgebra::Matrix4;
    let grid = Grid::new([1, 1, 1], Matrix4::identity()).expect("grid");
    let mask = Mask::new(ndarray::Array3::from_elem((1, 1, 1), true));
    PoseEstimate {
        pose,
        brain_voxels: 1,
        brain_volume_ml: 200.0,
        eye_voxels: 0,
        eye_mask: mask.clone(),
        axes: AxisEstimate {
            rotation: pose.rotation,
            norms: [0.9; 3],
            flipped_pseudovector: false,
            orthogonality_residual: 0.01,
        },
        unet_grid: grid.clone(),
        brain_mask: mask,
        crop_grid: grid,
        confidence: crate::confidence::Confidence::uncalibrated(crate::confidence::Signals::new(
            &pose.rotation,
            [0.9; 3],
            0.01,
            &[],
            &e3pose_core::nalgebra::Point3::origin(),
            None,
            200.0,
            None,
        )),
        timings: Default::default(),
    }
}

#[cfg(test)]
mod tests {
    use e3pose_core::nalgebra::{Rotation3, Vector3};

    use super::*;

    fn pose(rx_deg: f64, t: [f64; 3]) -> Pose {
        Pose::new(
            Rotation3::from_euler_angles(rx_deg.to_radians(), -0.2, 1.0),
            Vector3::new(t[0], t[1], t[2]),
        )
    }

    /// The head of `base` turned by `deg` about its own e_z (a front/back
    /// flip at 180°).
    fn turned_about_ez(base: &Pose, deg: f64) -> Pose {
        Pose::new(
            base.rotation * Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
            base.translation,
        )
    }

    fn at(index: u32, pose: Pose) -> NavigatorPose {
        NavigatorPose { index, pose }
    }

    fn limits() -> SafetyLimits {
        SafetyLimits::default()
    }

    #[test]
    fn a_plausible_estimate_has_no_implausibilities() {
        assert!(implausibilities(&limits(), &test_estimate(pose(0.0, [0.0; 3]))).is_empty());
        // The volume range is inclusive.
        let mut e = test_estimate(pose(0.0, [0.0; 3]));
        e.brain_volume_ml = 15.0;
        assert!(implausibilities(&limits(), &e).is_empty());
        e.brain_volume_ml = 900.0;
        assert!(implausibilities(&limits(), &e).is_empty());
    }

    #[test]
    fn each_implausibility_is_named() {
        let base = test_estimate(pose(0.0, [0.0; 3]));
        let mut small = base.clone();
        small.brain_volume_ml = 5.0;
        assert_eq!(
            implausibilities(&limits(), &small),
            vec!["brain volume 5 ml outside 15–900 ml"]
        );
        let mut large = base.clone();
        large.brain_volume_ml = 1200.0;
        assert_eq!(
            implausibilities(&limits(), &large),
            vec!["brain volume 1200 ml outside 15–900 ml"]
        );
        // The weaker of e_y and e_z decides; e_x (the pseudovector) does not.
        let mut weak = base.clone();
        weak.axes.norms = [0.001, 0.9, 0.01];
        assert_eq!(
            implausibilities(&limits(), &weak),
            vec!["weak network output (axis agreement 0.010 < 0.05)"]
        );
        let mut skew = base.clone();
        skew.axes.orthogonality_residual = 1.25;
        assert_eq!(
            implausibilities(&limits(), &skew),
            vec!["inconsistent head axes (residual 1.25 > 0.8)"]
        );
        let mut all = base;
        all.brain_volume_ml = 5.0;
        all.axes.norms = [0.9, 0.01, 0.9];
        all.axes.orthogonality_residual = 1.25;
        assert_eq!(implausibilities(&limits(), &all).len(), 3);
    }

    #[test]
    fn jumps_name_rotation_and_translation_beyond_the_limits() {
        let a = pose(0.0, [10.0, -25.0, 40.0]);
        assert!(jumps(&limits(), &a, &a).is_empty());
        assert!(jumps(&limits(), &a, &turned_about_ez(&a, 55.0)).is_empty());
        // Exactly at the translation limit is still within it.
        let shifted = Pose::new(a.rotation, a.translation + Vector3::new(30.0, 0.0, 0.0));
        assert!(jumps(&limits(), &a, &shifted).is_empty());
        assert_eq!(
            jumps(&limits(), &a, &turned_about_ez(&a, 75.0)),
            vec!["rotation jump 75° > 60°"]
        );
        let far = Pose::new(a.rotation, a.translation + Vector3::new(0.0, 40.0, 0.0));
        assert_eq!(
            jumps(&limits(), &a, &far),
            vec!["translation jump 40 mm > 30 mm"]
        );
        let both = Pose::new(turned_about_ez(&a, 180.0).rotation, far.translation);
        assert_eq!(
            jumps(&limits(), &a, &both),
            vec!["rotation jump 180° > 60°", "translation jump 40 mm > 30 mm"]
        );
        // Configurable.
        let strict = SafetyLimits {
            max_rotation_jump_deg: 20.0,
            ..limits()
        };
        assert_eq!(
            jumps(&strict, &a, &turned_about_ez(&a, 30.0)),
            vec!["rotation jump 30° > 20°"]
        );
    }

    // judge: one test per row of the table.

    #[test]
    fn judge_every_check_passes() {
        let good = pose(0.0, [0.0; 3]);
        let r = Reference {
            confirmed: Some(at(0, good)),
            pending: None,
            agreements: 0,
        };
        let next = test_estimate(turned_about_ez(&good, 10.0));
        assert_eq!(judge(&limits(), &next, 1, &r), Verdict::Ok);
    }

    #[test]
    fn judge_the_first_plausible_estimate_passes_when_not_held() {
        let taken_at_once = SafetyLimits {
            confirm_first_estimate: false,
            ..limits()
        };
        let e = test_estimate(pose(0.0, [0.0; 3]));
        assert_eq!(
            judge(&taken_at_once, &e, 0, &Reference::default()),
            Verdict::Ok
        );
    }

    #[test]
    fn by_default_the_first_plausible_estimate_is_held() {
        assert!(SafetyLimits::default().confirm_first_estimate);
        let e = test_estimate(pose(0.0, [0.0; 3]));
        assert_eq!(
            judge(&SafetyLimits::default(), &e, 0, &Reference::default()),
            Verdict::FirstUnconfirmed
        );
    }

    #[test]
    fn judge_an_unconfirmed_jump_keeps_the_confirmed_pose() {
        let good = pose(0.0, [0.0; 3]);
        let r = Reference {
            confirmed: Some(at(1, good)),
            pending: None,
            agreements: 0,
        };
        let e = test_estimate(turned_about_ez(&good, 90.0));
        assert_eq!(
            judge(&limits(), &e, 2, &r),
            Verdict::Jump {
                why: vec!["rotation jump 90° > 60°".into()],
                keep: at(1, good),
            }
        );
    }

    #[test]
    fn judge_a_jump_agreeing_with_the_pending_one_confirms_it() {
        let good = pose(0.0, [0.0; 3]);
        let jumped = turned_about_ez(&good, 90.0);
        let r = Reference {
            confirmed: Some(at(1, good)),
            pending: Some(at(2, jumped)),
            agreements: 0,
        };
        let e = test_estimate(turned_about_ez(&jumped, 5.0));
        assert_eq!(
            judge(&limits(), &e, 3, &r),
            Verdict::ConfirmsJump {
                jump: at(2, jumped),
                why: vec!["rotation jump 95° > 60°".into()],
            }
        );
    }

    #[test]
    fn judge_a_jump_disagreeing_with_the_pending_one_is_a_new_jump() {
        let good = pose(0.0, [0.0; 3]);
        let r = Reference {
            confirmed: Some(at(1, good)),
            pending: Some(at(2, turned_about_ez(&good, 90.0))),
            agreements: 0,
        };
        let e = test_estimate(turned_about_ez(&good, -90.0));
        assert!(matches!(
            judge(&limits(), &e, 3, &r),
            Verdict::Jump { keep, .. } if keep == at(1, good)
        ));
    }

    #[test]
    fn judge_a_navigator_cannot_confirm_its_own_jump() {
        let good = pose(0.0, [0.0; 3]);
        let jumped = turned_about_ez(&good, 90.0);
        let r = Reference {
            confirmed: Some(at(1, good)),
            pending: Some(at(2, jumped)),
            agreements: 0,
        };
        // The same navigator sent again, or an older one arriving late.
        for index in [2, 1] {
            assert!(matches!(
                judge(&limits(), &test_estimate(jumped), index, &r),
                Verdict::Jump { .. }
            ));
        }
    }

    #[test]
    fn judge_a_pose_back_within_the_limit_passes_despite_a_pending_jump() {
        let good = pose(0.0, [0.0; 3]);
        let r = Reference {
            confirmed: Some(at(1, good)),
            pending: Some(at(2, turned_about_ez(&good, 180.0))),
            agreements: 0,
        };
        let e = test_estimate(turned_about_ez(&good, 3.0));
        assert_eq!(judge(&limits(), &e, 3, &r), Verdict::Ok);
    }

    #[test]
    fn judge_an_implausible_estimate_with_a_confirmed_pose_keeps_it() {
        let good = pose(0.0, [0.0; 3]);
        let r = Reference {
            confirmed: Some(at(0, good)),
            pending: None,
            agreements: 0,
        };
        let mut e = test_estimate(good);
        e.brain_volume_ml = 5.0;
        assert_eq!(
            judge(&limits(), &e, 1, &r),
            Verdict::Implausible {
                why: vec!["brain volume 5 ml outside 15–900 ml".into()],
                keep: Some(at(0, good)),
            }
        );
        // Implausibility is checked first: an implausible jump is implausible.
        let mut far = test_estimate(turned_about_ez(&good, 180.0));
        far.axes.orthogonality_residual = 1.5;
        assert!(matches!(
            judge(&limits(), &far, 1, &r),
            Verdict::Implausible { keep: Some(_), .. }
        ));
    }

    #[test]
    fn judge_an_implausible_first_estimate_has_nothing_to_keep() {
        let mut e = test_estimate(pose(0.0, [0.0; 3]));
        e.axes.norms = [0.9, 0.01, 0.9];
        assert_eq!(
            judge(&limits(), &e, 0, &Reference::default()),
            Verdict::Implausible {
                why: vec!["weak network output (axis agreement 0.010 < 0.05)".into()],
                keep: None,
            }
        );
    }

    #[test]
    fn judge_holds_the_first_estimate_until_the_next_agrees() {
        let held = SafetyLimits {
            confirm_first_estimate: true,
            ..limits()
        };
        let taken_at_once = SafetyLimits {
            confirm_first_estimate: false,
            ..limits()
        };
        let good = pose(0.0, [0.0; 3]);
        let e = test_estimate(good);
        let mut r = Reference::default();
        assert_eq!(judge(&held, &e, 0, &r), Verdict::FirstUnconfirmed);
        r.update(0, good, &Verdict::FirstUnconfirmed);
        assert_eq!((r.confirmed, r.pending), (None, Some(at(0, good))));
        // The next estimate agrees: confirmed, and the reference.
        let next = test_estimate(turned_about_ez(&good, 5.0));
        let v = judge(&held, &next, 1, &r);
        assert_eq!(
            v,
            Verdict::ConfirmsJump {
                jump: at(0, good),
                why: vec!["the session's first estimate".into()],
            }
        );
        // A flip as the first estimate: the true head after it does not
        // agree, so it is held in its place; the head's second estimate confirms.
        let mut f = Reference::default();
        let flip = turned_about_ez(&good, 180.0);
        f.update(0, flip, &judge(&held, &test_estimate(flip), 0, &f));
        assert_eq!(
            judge(&held, &test_estimate(good), 1, &f),
            Verdict::FirstUnconfirmed
        );
        f.update(1, good, &Verdict::FirstUnconfirmed);
        assert!(matches!(
            judge(&held, &test_estimate(good), 2, &f),
            Verdict::ConfirmsJump { jump, .. } if jump == at(1, good)
        ));
        // A navigator cannot confirm itself; not held, the first estimate passes.
        assert_eq!(judge(&held, &e, 0, &r), Verdict::FirstUnconfirmed);
        assert_eq!(
            judge(&taken_at_once, &e, 0, &Reference::default()),
            Verdict::Ok
        );
    }

    #[test]
    fn update_moves_the_reference_only_on_ok_and_confirmed_jumps() {
        let a = pose(0.0, [0.0; 3]);
        let b = turned_about_ez(&a, 90.0);
        let mut r = Reference::default();
        r.update(0, a, &Verdict::Ok);
        assert_eq!(r.confirmed, Some(at(0, a)));
        let jump = Verdict::Jump {
            why: vec![],
            keep: at(0, a),
        };
        r.update(1, b, &jump);
        assert_eq!((r.confirmed, r.pending), (Some(at(0, a)), Some(at(1, b))));
        r.update(
            2,
            b,
            &Verdict::ConfirmsJump {
                jump: at(1, b),
                why: vec![],
            },
        );
        assert_eq!((r.confirmed, r.pending), (Some(at(2, b)), None));
        r.update(3, a, &jump);
        let implausible = Verdict::Implausible {
            why: vec![],
            keep: Some(at(2, b)),
        };
        r.update(4, a, &implausible);
        assert_eq!((r.confirmed, r.pending), (Some(at(2, b)), None));
        r.update(5, a, &jump);
        r.failed();
        assert_eq!((r.confirmed, r.pending), (Some(at(2, b)), None));
    }
}
