//! The pipeline's geometry, checked with a stand-in backend whose "networks"
//! read the answer off a synthetic head: a bright brain ellipsoid carrying an
//! anterior marker (+e_y) and a superior marker (+e_z). Whatever the
//! navigator's affine (oblique, left-handed voxel axes), the recovered pose
//! must be the construction's, which pins the tensor-axis → world mapping.

use e3pose_core::metrics::rotation_error;
mod support;

use e3pose_core::nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose, Volume};
use e3pose_engine::pipeline::{PipelineError, StageTimings, estimate_pose, estimate_pose_timed};
use ndarray::Array3;
use support::{Oracle, config, navigator};

fn grid(direction: Matrix3<f64>) -> Grid {
    Grid::centred(
        [80, 80, 48],
        &direction,
        [3.0; 3],
        Point3::new(12.0, -30.0, 40.0),
    )
    .expect("grid")
}

#[test]
fn recovers_the_constructed_pose_on_oblique_and_left_handed_grids() {
    let directions = [
        Matrix3::identity(),
        Rotation3::from_euler_angles(0.5, -0.3, 1.2).into_inner(),
        // Left-handed voxel axes, as a NIfTI written in RAS order often has in LPS.
        Rotation3::from_euler_angles(-0.2, 0.7, 0.1).into_inner()
            * Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0)),
    ];
    let heads = [
        Pose::new(
            Rotation3::from_euler_angles(0.0, 0.0, 0.0),
            Vector3::new(10.0, -25.0, 45.0),
        ),
        Pose::new(
            Rotation3::from_euler_angles(1.0, 0.4, -2.0),
            Vector3::new(20.0, -40.0, 30.0),
        ),
        Pose::new(
            Rotation3::from_euler_angles(-2.5, 1.1, 0.7),
            Vector3::new(-5.0, -30.0, 50.0),
        ),
    ];
    for dir in directions {
        for head in &heads {
            let nav = navigator(&grid(dir), head);
            let mut oracle = Oracle {
                unet: config().unet_dims,
                crop: config().e3cnn_size,
            };
            let est = estimate_pose(&mut oracle, &config(), &nav).expect("pose");
            let rot_err = rotation_error(&est.pose.rotation, &head.rotation).to_degrees();
            let t_err = (est.pose.translation - head.translation).norm();
            assert!(
                rot_err < 4.0,
                "rotation error {rot_err:.2}° for direction {dir}"
            );
            assert!(t_err < 2.0, "translation error {t_err:.2} mm");
            assert!((est.pose.rotation.matrix().determinant() - 1.0).abs() < 1e-9);
            let expected_ml = 4.0 / 3.0 * std::f64::consts::PI * 34.0 * 40.0 * 30.0 / 1000.0;
            assert!(
                (est.brain_volume_ml / expected_ml - 1.0).abs() < 0.25,
                "{} ml",
                est.brain_volume_ml
            );
        }
    }
}

#[test]
fn empty_volume_reports_no_brain() {
    let nav = Volume::zeros(grid(Matrix3::identity()));
    let mut oracle = Oracle {
        unet: config().unet_dims,
        crop: config().e3cnn_size,
    };
    assert!(matches!(
        estimate_pose(&mut oracle, &config(), &nav),
        Err(PipelineError::NoBrain(_))
    ));
}

/// A failed estimate still says where its time went: "no brain" comes after
/// the segmentation, so preprocess and segment have run and crop and rotate
/// have not; a success fills every stage and returns the same timings.
#[test]
fn a_failed_estimate_keeps_the_times_of_the_stages_that_ran() {
    let mut oracle = Oracle {
        unet: config().unet_dims,
        crop: config().e3cnn_size,
    };
    let mut t = StageTimings::default();
    let empty = Volume::zeros(grid(Matrix3::identity()));
    let r = estimate_pose_timed(&mut oracle, &config(), &empty, &mut t);
    assert!(matches!(r, Err(PipelineError::NoBrain(_))));
    assert!(!t.preprocess.is_zero() && !t.segment.is_zero(), "{t:?}");
    assert!(t.crop.is_zero() && t.rotate.is_zero(), "{t:?}");
    assert!(t.total >= t.preprocess + t.segment, "{t:?}");

    let head = Pose::new(Rotation3::identity(), Vector3::new(10.0, -25.0, 45.0));
    let nav = navigator(&grid(Matrix3::identity()), &head);
    let est = estimate_pose_timed(&mut oracle, &config(), &nav, &mut t).expect("estimates");
    assert_eq!(est.timings, t, "the estimate carries the timings written");
    assert!(!t.crop.is_zero() && !t.rotate.is_zero(), "{t:?}");
    assert!(
        t.total >= t.preprocess + t.segment + t.crop + t.rotate,
        "{t:?}"
    );
}

#[test]
fn sheared_affine_is_refused() {
    let mut a = *grid(Matrix3::identity()).affine();
    a[(0, 1)] = 0.5;
    let nav = Volume::new(Array3::zeros((8, 8, 8)), a).expect("valid but sheared");
    let mut oracle = Oracle {
        unet: config().unet_dims,
        crop: config().e3cnn_size,
    };
    assert!(matches!(
        estimate_pose(&mut oracle, &config(), &nav),
        Err(PipelineError::SkewedAxes(_))
    ));
}

#[test]
fn grid_mismatch_is_refused() {
    let nav = navigator(&grid(Matrix3::identity()), &Pose::identity());
    let mut oracle = Oracle {
        unet: [16, 16, 16],
        crop: 32,
    };
    assert!(matches!(
        estimate_pose(&mut oracle, &config(), &nav),
        Err(PipelineError::GridMismatch { .. })
    ));
}
