//! The daemon's edge between the wire and the engine. The core ↔ wire
//! conversions live in `e3pose_proto::convert`; this module adds what needs
//! the engine's or the session's rules: a navigator decoded under the
//! pipeline's limits, and the session's tracking option.

use e3pose_core::Volume;
use e3pose_engine::pipeline::MAX_AXIS_SKEW;
use e3pose_proto::convert::{NavigatorLimits, WireError};
use e3pose_proto::v1;

use crate::session::TrackingMode;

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
