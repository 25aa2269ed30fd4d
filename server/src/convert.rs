//! The daemon's edge between the wire and the engine. The core ↔ wire
//! conversions live in `e3pose_proto::convert`; this module adds the
//! engine's types: a navigator decoded under the pipeline's limits, the
//! session's tracking option, and the reply as a `Prescription`.

use e3pose_core::Volume;
use e3pose_engine::coverage::{ReacquireReason, ReacquisitionList};
use e3pose_engine::pipeline::MAX_AXIS_SKEW;
use e3pose_engine::prescription::{PoseSource, Reply, ReplyStatus, ReplyTimings, TrackingMode};
use e3pose_proto::convert::{NavigatorLimits, WireError, plane_to_wire, point3, pose_to_wire};
use e3pose_proto::v1;

/// Decodes and validates a navigator's volume: at most `max_voxels`, and
/// voxel axes as orthogonal as the pipeline needs.
pub fn navigator_volume(nav: &v1::Navigator, max_voxels: u64) -> Result<Volume, WireError> {
    e3pose_proto::convert::navigator_volume(
        nav,
        NavigatorLimits {
            max_voxels,
            max_axis_skew: MAX_AXIS_SKEW,
        },
    )
}

/// A session's tracking option from the wire (`None`: unspecified or
/// unknown, so the server's configuration decides).
pub fn tracking_mode_from_wire(value: i32) -> Option<TrackingMode> {
    match v1::Tracking::try_from(value).ok()? {
        v1::Tracking::Unspecified => None,
        v1::Tracking::Raw => Some(TrackingMode::Raw),
        v1::Tracking::Tracked => Some(TrackingMode::Tracked),
        v1::Tracking::Predicted => Some(TrackingMode::Predicted),
    }
}

pub fn tracking_mode_to_wire(mode: TrackingMode) -> v1::Tracking {
    match mode {
        TrackingMode::Raw => v1::Tracking::Raw,
        TrackingMode::Tracked => v1::Tracking::Tracked,
        TrackingMode::Predicted => v1::Tracking::Predicted,
    }
}

pub fn status_to_wire(status: ReplyStatus) -> v1::Status {
    match status {
        ReplyStatus::Ok => v1::Status::Ok,
        ReplyStatus::LowConfidence => v1::Status::LowConfidence,
        ReplyStatus::Fallback => v1::Status::Fallback,
        ReplyStatus::Error => v1::Status::Error,
    }
}

pub fn pose_source_to_wire(source: PoseSource) -> v1::PoseSource {
    match source {
        PoseSource::Estimate => v1::PoseSource::Estimate,
        PoseSource::Confirmed => v1::PoseSource::Confirmed,
        PoseSource::Tracked => v1::PoseSource::Tracked,
        PoseSource::Predicted => v1::PoseSource::Predicted,
    }
}

pub fn timings_to_wire(t: &ReplyTimings) -> v1::StageTimings {
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    v1::StageTimings {
        queue_ms: ms(t.queue),
        decode_ms: ms(t.decode),
        preprocess_ms: ms(t.stages.preprocess),
        segment_ms: ms(t.stages.segment),
        crop_ms: ms(t.stages.crop),
        rotate_ms: ms(t.stages.rotate),
        confidence_ms: ms(t.stages.confidence),
        total_ms: ms(t.total),
    }
}

/// The reply as session `session_id`'s prescription from model `model_id`.
pub fn prescription_to_wire(session_id: &str, model_id: &str, reply: &Reply) -> v1::Prescription {
    let mut p = v1::Prescription {
        session_id: session_id.to_string(),
        index: reply.index,
        status: status_to_wire(reply.status) as i32,
        reason: reply.reason.clone(),
        timings: reply.timings.as_ref().map(timings_to_wire),
        model_id: model_id.to_string(),
        ..Default::default()
    };
    if let Some(f) = &reply.followed {
        p.pose = Some(pose_to_wire(&f.pose));
        p.next_plane = Some(plane_to_wire(&f.next_plane));
        p.next_fov_centre = Some(point3(&f.fov_centre));
        p.pose_source = pose_source_to_wire(f.source) as i32;
        p.predicted_ahead_s = f.predicted_ahead_s;
    }
    if let Some(e) = &reply.estimate {
        p.estimated_pose = Some(pose_to_wire(&e.pose));
        p.brain_volume_ml = e.brain_volume_ml;
        p.axis_norms = e.axis_norms.to_vec();
        p.p_error_over_30 = e.p_error_over_30;
        p.p_error_over_15 = e.p_error_over_15;
    }
    p
}

pub fn reacquire_reason_to_wire(reason: ReacquireReason) -> v1::ReacquireReason {
    match reason {
        ReacquireReason::CoverageGap => v1::ReacquireReason::CoverageGap,
        ReacquireReason::LowConfidence => v1::ReacquireReason::LowConfidence,
        ReacquireReason::Motion => v1::ReacquireReason::Motion,
        ReacquireReason::Misplaced => v1::ReacquireReason::Misplaced,
    }
}

pub fn reacquisition_to_wire(
    session_id: &str,
    list: &ReacquisitionList,
    unix_s: f64,
) -> v1::ReacquisitionList {
    v1::ReacquisitionList {
        session_id: session_id.to_string(),
        coverage_gap: list.coverage_gap,
        gap_after: list.gap_after,
        brain_voxels: list.brain_voxels as u32,
        grid_mm: list.grid_mm,
        slices_acquired: list.slices_acquired as u32,
        slices: list
            .slices
            .iter()
            .map(|s| v1::SliceToReacquire {
                slice_index: s.slice_index,
                reason: reacquire_reason_to_wire(s.reason) as i32,
                restores_fraction: s.restores_fraction,
                motion_deg: s.motion_deg,
                motion_mm: s.motion_mm,
                misplaced_mm: s.misplaced_mm,
            })
            .collect(),
        note: list.note.clone(),
        unix_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_proto::convert::{DEFAULT_MAX_VOXELS, affine_to_wire, navigator_from_volume};

    #[test]
    fn a_sheared_navigator_is_refused_under_the_pipelines_limit() {
        let v = Volume::new(
            ndarray::Array3::from_elem((3, 3, 3), 1.0),
            e3pose_core::nalgebra::Matrix4::identity(),
        )
        .expect("volume");
        let mut nav = navigator_from_volume("s", 0, 0.0, &v);
        assert!(navigator_volume(&nav, DEFAULT_MAX_VOXELS).is_ok());
        let mut sheared = *v.affine();
        sheared[(0, 1)] = 10.0 * MAX_AXIS_SKEW;
        nav.affine = affine_to_wire(&sheared);
        assert!(matches!(
            navigator_volume(&nav, DEFAULT_MAX_VOXELS),
            Err(WireError::SkewedAffine(_))
        ));
    }

    #[test]
    fn every_status_has_one_name_on_both_sides_of_the_wire() {
        for s in ReplyStatus::ALL {
            assert_eq!(
                e3pose_proto::convert::status_name(status_to_wire(s) as i32),
                s.name()
            );
        }
        assert_eq!(e3pose_proto::convert::status_name(0), "UNSPECIFIED");
        assert_eq!(e3pose_proto::convert::status_name(99), "UNSPECIFIED");
    }

    #[test]
    fn tracking_modes_round_trip() {
        for m in [
            TrackingMode::Raw,
            TrackingMode::Tracked,
            TrackingMode::Predicted,
        ] {
            assert_eq!(
                tracking_mode_from_wire(tracking_mode_to_wire(m) as i32),
                Some(m)
            );
        }
        assert_eq!(tracking_mode_from_wire(0), None);
        assert_eq!(tracking_mode_from_wire(99), None);
    }
}
