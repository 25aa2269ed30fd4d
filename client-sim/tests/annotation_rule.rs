//! The paper's annotation rule recovers the constructed head pose from the labels.

use e3pose_client_sim::annotation::{annotate_labels, annotate_labels_with_hint};
use e3pose_client_sim::rng::{rng_from_seed, uniform, uniform_rotation};
use e3pose_client_sim::{NavigatorSpec, Phantom, Psf, RenderOptions, render};
use e3pose_core::metrics::rotation_error;

#[test]
fn annotation_rule_recovers_the_pose_within_two_degrees() {
    let mut rng = rng_from_seed(2024);
    for (case, ga) in [19.0, 24.5, 29.0, 33.0, 37.5].into_iter().enumerate() {
        let phantom = Phantom::sample(ga, 100 + case as u64).expect("phantom");
        let pose = phantom.random_pose(&mut rng);
        // A head-centred 1.5 mm grid with an arbitrary orientation.
        let side = 2.0 * phantom.head_radius_mm();
        let spec = NavigatorSpec::new(nalgebra::Point3::from(pose.translation))
            .with_size_mm([side; 3])
            .with_voxel_mm(1.5)
            .with_orientation(uniform_rotation(&mut rng));
        let grid = spec.grid().expect("grid");
        let r = render(
            &phantom,
            &pose,
            &grid,
            &RenderOptions::uniform(Psf::Point),
            None,
        )
        .expect("render");
        let truth_x = pose.rotation.matrix().column(0).into_owned();
        for (how, a) in [
            (
                "shape",
                annotate_labels(&r.labels, &grid).expect("annotates"),
            ),
            (
                "hint",
                annotate_labels_with_hint(&r.labels, &grid, &truth_x).expect("annotates"),
            ),
        ] {
            let rot = rotation_error(&a.pose.rotation, &pose.rotation).to_degrees();
            let trans = (a.pose.translation - pose.translation).norm();
            eprintln!("GA {ga:4.1} ({how}): rotation error {rot:.3}°, origin {trans:.3} mm");
            assert!(rot < 2.0, "GA {ga} ({how}): rotation error {rot:.3}°");
            assert!(trans < 0.75, "GA {ga} ({how}): origin off by {trans:.3} mm");
        }
        let _ = uniform(&mut rng, 0.0, 1.0);
    }
}
