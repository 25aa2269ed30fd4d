//! The closed loop against a stand-in server that knows the true head pose:
//! prescriptions must follow the moving head (far better than motion-blind),
//! the FOV must follow the returned centre, and the bookkeeping must hold.

mod support;

use e3pose_client_sim::scan::{Pace, ScanConfig, run_scan, scene};
use e3pose_core::geometry::{Orientation, StackPlan};
use support::Oracle;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prescriptions_from_true_poses_beat_motion_blind() {
    let config = ScanConfig {
        slices: 6,
        seed: 5,
        pace: Pace::Fast,
        orientation: Orientation::Coronal,
        ..Default::default()
    };
    let (phantom, trajectory) = scene(&config).expect("scene");
    let plan = StackPlan::parallel(Orientation::Coronal, 6, 3.0, 3.5).expect("plan");
    let mut link = Oracle {
        trajectory,
        plan,
        fov_centres: Vec::new(),
    };
    let mut seen = 0;
    let report = run_scan(&mut link, &config, |_| seen += 1)
        .await
        .expect("scan");
    assert_eq!(seen, 6);
    let s = &report.summary;
    assert_eq!((s.slices, s.unprescribed), (6, 1));
    assert_eq!(s.status_counts.get("ERROR"), Some(&1));
    assert_eq!(report.slices[0].prescription, None);
    assert_eq!(report.slices[0].obliqueness_deg, None);
    // Poses are exact at navigator time.
    let pose_err = s.pose_error_deg.expect("poses");
    // (acos near 1 and the SVD on the wire leave ~1e-5° of rounding)
    assert!(pose_err.max < 1e-3, "{pose_err:?}");
    // The only closed-loop error is the motion within the 1 s slice delay;
    // motion-blind carries everything since slice 1.
    let closed = s.obliqueness_deg.expect("closed");
    let blind = s.blind_obliqueness_deg.expect("blind");
    assert_eq!(closed.n, blind.n);
    let moved = report.slices.last().expect("slices").motion_deg;
    assert!(
        moved > 3.0,
        "the active trajectory must move (moved {moved}°)"
    );
    assert!(
        closed.mean < blind.mean,
        "closed {closed:?} blind {blind:?}"
    );
    // The first navigator is centred on the uterus, later ones where the server said.
    let u = phantom.uterus_centre();
    let d0 = ((link.fov_centres[0][0] - u.x).powi(2)
        + (link.fov_centres[0][1] - u.y).powi(2)
        + (link.fov_centres[0][2] - u.z).powi(2))
    .sqrt();
    assert!(d0 < 6.0, "first FOV {:.1} mm from the uterus centre", d0);
    let t1 = link.trajectory.pose_at(3.0).expect("pose").translation;
    let c2 = link.fov_centres[2];
    let d2 = ((c2[0] - t1.x).powi(2) + (c2[1] - t1.y).powi(2) + (c2[2] - t1.z).powi(2)).sqrt();
    assert!(
        d2 < 6.0,
        "navigator 2 is {d2:.1} mm from the centre returned for 1"
    );
}
