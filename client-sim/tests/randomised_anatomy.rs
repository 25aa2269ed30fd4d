//! Domain-randomised anatomy (`AnatomyRange::Randomised`): wide variation,
//! yet the head frame is still where the pose says it is.

use e3pose_client_sim::annotation::head_frame_from_landmarks;
use e3pose_client_sim::phantom::{AnatomyRange, LABEL_BRAIN, LABEL_EYES};
use e3pose_client_sim::{Phantom, PhantomOptions, Tissue};
use nalgebra::{Point3, Rotation3, Vector3};

fn randomised(ga: f64, seed: u64) -> Phantom {
    let options = PhantomOptions {
        anatomy: AnatomyRange::Randomised,
        ..PhantomOptions::default()
    };
    Phantom::sample_with(ga, seed, &options).expect("valid phantom")
}

/// Brain samples of a head-frame grid.
fn brain_samples(p: &Phantom, h: f64) -> Vec<Vector3<f64>> {
    let ext = (0.6 * p.biometry.ofd_mm / h).ceil() as i64;
    let mut out = Vec::new();
    for i in -ext..=ext {
        for j in -ext..=ext {
            for k in -ext..=ext {
                let q = Point3::new(
                    (i as f64 + 0.37) * h,
                    (j as f64 + 0.21) * h,
                    (k as f64 + 0.73) * h,
                );
                if p.fetal_tissue(&q).map(|t| t.label()) == Some(LABEL_BRAIN) {
                    out.push(q.coords);
                }
            }
        }
    }
    out
}

#[test]
fn the_head_origin_stays_the_brain_centre_of_mass() {
    for (ga, seed) in [(21.0, 1), (29.0, 2), (36.0, 3)] {
        let p = randomised(ga, seed);
        let s = brain_samples(&p, 1.5);
        let com = s.iter().sum::<Vector3<f64>>() / s.len() as f64;
        // The deformation moves the brain by second-order terms only.
        assert!(com.norm() < 1.0, "brain CoM {com} (GA {ga}, seed {seed})");
    }
}

#[test]
fn the_head_axes_still_hold_eyes_in_front_and_cerebellum_behind() {
    for seed in 0..12 {
        let p = randomised(20.0 + 1.5 * seed as f64, 100 + seed);
        let [l, r] = p.eye_centres();
        assert!(l.x < 0.0 && r.x > 0.0, "left eye on the left: {l} {r}");
        let mid = (l.coords + r.coords) / 2.0;
        let depression = (-mid.z).atan2(mid.y).to_degrees();
        assert!(mid.y > 0.0, "eyes anterior: {mid}");
        assert!(
            (5.0..=45.0).contains(&depression),
            "depression {depression}"
        );
        for e in [l, r] {
            // The deformation moves the globes by well under their radius.
            assert_eq!(p.fetal_tissue(&e).map(|t| t.label()), Some(LABEL_EYES));
        }
        let c = p.cerebellum_centre();
        assert!(c.y < 0.0 && c.z < 0.0, "cerebellum posterior-inferior: {c}");
    }
}

#[test]
fn anatomy_varies_far_beyond_the_typical_fetus() {
    let n = 40;
    let (mut depressions, mut body, mut faceless) = (Vec::new(), Vec::new(), 0);
    for seed in 0..n {
        let p = randomised(30.0, 500 + seed);
        let [l, r] = p.eye_centres();
        let mid = (l.coords + r.coords) / 2.0;
        depressions.push((-mid.z).atan2(mid.y).to_degrees());
        body.push(p.body_direction());
        // In front of the mouth (below the eyes, anterior): soft tissue with a face.
        let chin = Point3::from(mid + Vector3::new(0.0, 0.0, -3.5 * p.eye_radius_mm()));
        if p.fetal_tissue(&chin) != Some(Tissue::FetalSoft) {
            faceless += 1;
        }
    }
    let spread = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    };
    assert!(
        spread(&depressions) > 4.0,
        "eye depression sd {}",
        spread(&depressions)
    );
    // The body no longer keeps one direction in the head frame.
    let widest = body
        .iter()
        .flat_map(|a| body.iter().map(move |b| a.angle(b).to_degrees()))
        .fold(0.0, f64::max);
    assert!(widest > 70.0, "body directions within {widest}°");
    assert!(
        (4..=36).contains(&faceless),
        "{faceless} of {n} phantoms without a face"
    );
}

#[test]
fn a_typical_phantom_is_unchanged_by_the_new_option() {
    // Same seed, default options: every draw of the typical fetus is kept.
    let a = Phantom::sample(30.0, 7).expect("phantom");
    let b = Phantom::sample_with(30.0, 7, &PhantomOptions::default()).expect("phantom");
    assert_eq!(a.rest_pose(), b.rest_pose());
    let r = randomised(30.0, 7);
    assert_eq!(a.biometry.ga_weeks, r.biometry.ga_weeks);
}

fn with_anatomy(ga: f64, seed: u64, anatomy: AnatomyRange) -> Phantom {
    let options = PhantomOptions {
        anatomy,
        ..PhantomOptions::default()
    };
    Phantom::sample_with(ga, seed, &options).expect("valid phantom")
}

/// The neck ablation changes the neck alone: the same seed gives the same
/// head, and a body that stays within the typical fetus's forward flexion.
#[test]
fn the_rigid_neck_ablation_keeps_the_head_and_stiffens_only_the_neck() {
    let mut moved = 0;
    for seed in 0..16 {
        let ga = 22.0 + seed as f64;
        let free = with_anatomy(ga, 500 + seed, AnatomyRange::Randomised);
        let rigid = with_anatomy(ga, 500 + seed, AnatomyRange::RandomisedRigidNeck);
        assert_eq!(free.eye_centres(), rigid.eye_centres(), "seed {seed}");
        let brain = brain_samples(&free, 3.0);
        assert_eq!(
            brain,
            brain_samples(&rigid, 3.0),
            "seed {seed}: the brain moved"
        );
        // Typical flexion keeps the trunk below and behind or below the
        // head, never rotated or bent sideways: no lateral component.
        let d = rigid.body_direction();
        assert!(d.z < 0.0, "seed {seed}: body below the head, {d}");
        let typical = with_anatomy(ga, 500 + seed, AnatomyRange::Typical).body_direction();
        assert!(
            d.x.abs() <= typical.x.abs() + 0.15,
            "seed {seed}: rigid neck bent sideways: {d} (typical {typical})"
        );
        if (free.body_direction() - d).norm() > 0.2 {
            moved += 1;
        }
    }
    assert!(
        moved >= 8,
        "articulation moved the body in only {moved} of 16"
    );
}

/// Centre of the eye label near `centre` (head frame), sampled every `h` mm.
fn eye_centroid(p: &Phantom, centre: &Point3<f64>, h: f64) -> Point3<f64> {
    let reach = p.eye_radius_mm() + 4.0;
    let ext = (reach / h).ceil() as i64;
    let (mut sum, mut n) = (Vector3::zeros(), 0usize);
    for i in -ext..=ext {
        for j in -ext..=ext {
            for k in -ext..=ext {
                let q = centre + Vector3::new(i as f64, j as f64, k as f64) * h;
                if p.fetal_tissue(&q).map(|t| t.label()) == Some(LABEL_EYES) {
                    sum += q.coords;
                    n += 1;
                }
            }
        }
    }
    assert!(n > 0, "no eye voxels near {centre}");
    Point3::from(sum / n as f64)
}

#[test]
fn the_label_is_the_frame_the_annotation_rule_measures_on_the_rendered_head() {
    let mut moved = 0;
    for (ga, seed) in [(24.0, 7), (30.0, 11), (35.0, 19), (27.0, 23)] {
        let p = randomised(ga, seed);
        // Measured as an annotator would: centres of mass of the rendered labels.
        let brain = brain_samples(&p, 1.5);
        let com = Point3::from(brain.iter().sum::<Vector3<f64>>() / brain.len() as f64);
        let [l, r] = p.rendered_eye_centres();
        let (l, r) = (eye_centroid(&p, &l, 0.5), eye_centroid(&p, &r, 0.5));
        let measured = head_frame_from_landmarks(&com, &l, &r).expect("well posed");
        let label = p.annotation_offset().expect("annotates");
        let err = label.angle_to(&measured.rotation).to_degrees();
        assert!(
            err < 1.5,
            "label {err:.2}° from the measured frame (GA {ga}, seed {seed})"
        );
        // The construction frame is off by the eyes' depression away from 25°.
        let construction_err = measured.rotation.angle().to_degrees();
        if construction_err > 3.0 {
            moved += 1;
            assert!(
                err < construction_err / 2.0,
                "{err:.2}° vs {construction_err:.2}°"
            );
        }
    }
    assert!(
        moved >= 2,
        "only {moved} of 4 phantoms had eyes away from 25°"
    );
}

#[test]
fn typical_anatomy_is_labelled_at_its_construction_frame() {
    let p = Phantom::sample_with(30.0, 5, &PhantomOptions::default()).expect("valid phantom");
    assert_eq!(
        p.annotation_offset().expect("annotates"),
        Rotation3::identity()
    );
}
