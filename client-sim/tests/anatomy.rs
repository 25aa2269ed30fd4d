//! The anatomy is where the head pose says it is.

use e3pose_client_sim::phantom::{EYE_DEPRESSION_DEG, LABEL_BRAIN, LABEL_EYES, Side};
use e3pose_client_sim::rng::{rng_from_seed, uniform, uniform_rotation};
use e3pose_client_sim::{LesionKind, LesionSpec, Phantom, PhantomOptions, Tissue};
use e3pose_core::Pose;
use nalgebra::{Point3, Vector3};

fn phantoms() -> Vec<Phantom> {
    [(19.0, 3), (26.0, 11), (31.5, 5), (37.5, 8)]
        .iter()
        .map(|&(ga, seed)| Phantom::sample(ga, seed).expect("valid phantom"))
        .collect()
}

#[test]
fn eyes_are_anterior_inferior_symmetric_and_follow_the_25_degree_rule() {
    for p in phantoms() {
        let [l, r] = p.eye_centres();
        assert!(l.x < 0.0 && r.x > 0.0, "left eye on the left (−x): {l} {r}");
        assert!((l.x + r.x).abs() < 1e-9 && (l.y - r.y).abs() < 1e-9 && (l.z - r.z).abs() < 1e-9);
        let mid = (l.coords + r.coords) / 2.0;
        assert!(mid.y > 0.0 && mid.z < 0.0, "eyes anterior-inferior: {mid}");
        let depression = (-mid.z).atan2(mid.y).to_degrees();
        assert!(
            (depression - EYE_DEPRESSION_DEG).abs() < 1e-9,
            "{depression}"
        );
        for e in [l, r] {
            assert_eq!(p.fetal_tissue(&e).map(|t| t.label()), Some(LABEL_EYES));
        }
        // The eye separation and size follow the biometry.
        assert!((r.x - l.x - p.biometry.eye_separation_mm).abs() < 1e-9);
        assert!((2.0 * p.eye_radius_mm() - p.biometry.ocular_diameter_mm).abs() < 1e-9);
    }
}

#[test]
fn cerebellum_is_posterior_inferior_and_brain_surrounds_the_origin() {
    for p in phantoms() {
        assert_eq!(
            p.fetal_tissue(&Point3::origin()).map(|t| t.label()),
            Some(LABEL_BRAIN)
        );
        let c = p.cerebellum_centre();
        assert!(
            c.y < -0.25 * p.biometry.ofd_mm / 2.0 && c.z < 0.0,
            "cerebellum at {c}"
        );
        // Every cerebellum sample of a coarse scan lies posterior of the origin,
        // and their mean is posterior-inferior.
        let (mut sum, mut n) = (Vector3::zeros(), 0);
        let h = 2.0;
        let ext = (p.biometry.ofd_mm / 2.0 / h).ceil() as i64;
        for i in -ext..=ext {
            for j in -ext..=ext {
                for k in -ext..=ext {
                    let q = Point3::new(i as f64 * h, j as f64 * h, k as f64 * h);
                    if p.fetal_tissue(&q) == Some(Tissue::Cerebellum) {
                        assert!(q.y < 0.0, "cerebellum voxel anterior: {q}");
                        sum += q.coords;
                        n += 1;
                    }
                }
            }
        }
        assert!(n > 50, "cerebellum found ({n} samples)");
        let mean = sum / n as f64;
        assert!(mean.y < 0.0 && mean.z < 0.0, "cerebellum mean {mean}");
    }
}

/// Brain samples of a head-frame grid: their centre of mass is the origin.
#[test]
fn head_origin_is_the_brain_centre_of_mass() {
    for p in phantoms().into_iter().take(2) {
        let h = 1.0;
        let ext = (0.5 * p.biometry.ofd_mm / h).ceil() as i64;
        let (mut sum, mut n) = (Vector3::zeros(), 0usize);
        for i in -ext..=ext {
            for j in -ext..=ext {
                for k in -ext..=ext {
                    let q = Point3::new(
                        (i as f64 + 0.37) * h,
                        (j as f64 + 0.21) * h,
                        (k as f64 + 0.73) * h,
                    );
                    if p.fetal_tissue(&q).map(|t| t.label()) == Some(LABEL_BRAIN) {
                        sum += q.coords;
                        n += 1;
                    }
                }
            }
        }
        let com = sum / n as f64;
        assert!(
            com.norm() < 0.3,
            "brain CoM {com} (GA {})",
            p.biometry.ga_weeks
        );
    }
}

fn mirror_mismatches(p: &Phantom, n: usize) -> Vec<Point3<f64>> {
    let mut rng = rng_from_seed(99);
    let r = 0.55 * p.biometry.ofd_mm;
    let mut bad = Vec::new();
    for _ in 0..n {
        let q = Point3::new(
            uniform(&mut rng, 0.0, r),
            uniform(&mut rng, -r, r),
            uniform(&mut rng, -r, r),
        );
        let m = Point3::new(-q.x, q.y, q.z);
        if p.fetal_tissue(&q) != p.fetal_tissue(&m) {
            bad.push(q);
        }
    }
    bad
}

#[test]
fn hemispheres_are_mirror_symmetric_up_to_the_lesion() {
    let ga = 30.0;
    let clean = Phantom::sample(ga, 4).expect("phantom");
    // The fetus is symmetric about the mid-sagittal plane except the heart,
    // liver and stomach in the body, and the limbs' random poses: test the head.
    let head = |p: &Phantom, q: &Point3<f64>| {
        q.coords.norm() < 0.9 * p.head_radius_mm() && q.z > -0.35 * p.biometry.ofd_mm
    };
    let bad: Vec<_> = mirror_mismatches(&clean, 40_000)
        .into_iter()
        .filter(|q| head(&clean, q))
        .collect();
    assert!(
        bad.is_empty(),
        "{} asymmetric head points, e.g. {:?}",
        bad.len(),
        bad.first()
    );

    let opts = PhantomOptions {
        lesion: Some(LesionSpec {
            diameter_mm: 12.0,
            kind: LesionKind::Cyst,
            side: Some(Side::Right),
            beyond_hemisphere: false,
        }),
        ..PhantomOptions::default()
    };
    let lesioned = Phantom::sample_with(ga, 4, &opts).expect("phantom");
    let (c, radius) = lesioned.lesion().expect("has a lesion");
    assert!(c.x > 0.0, "right hemisphere is +x");
    assert_eq!(lesioned.fetal_tissue(&c), Some(Tissue::Lesion));
    let bad: Vec<_> = mirror_mismatches(&lesioned, 40_000)
        .into_iter()
        .filter(|q| head(&lesioned, q))
        .collect();
    assert!(!bad.is_empty(), "the lesion breaks the symmetry");
    for q in &bad {
        // within the lesion, allowing for the domain warp
        assert!(
            (q - c).norm() < 1.3 * radius + 1.0,
            "asymmetry at {q}, lesion at {c} r {radius}"
        );
    }
    // The lesion is labelled brain: same labels, same pose.
    assert_eq!(lesioned.eye_centres(), clean.eye_centres());
}

#[test]
fn world_evaluation_follows_the_pose() {
    let p = Phantom::sample(28.0, 21).expect("phantom");
    let mut rng = rng_from_seed(5);
    for _ in 0..5 {
        let pose = Pose::new(
            uniform_rotation(&mut rng),
            p.uterus_centre().coords + Vector3::new(10.0, -5.0, 3.0),
        );
        let inv = pose.inverse();
        let [l, r] = p.eye_centres();
        for (q, expect) in [
            (Point3::origin(), LABEL_BRAIN),
            (l, LABEL_EYES),
            (r, LABEL_EYES),
            (p.cerebellum_centre(), LABEL_BRAIN),
        ] {
            let w = pose.apply_point(&q);
            assert_eq!(
                p.classify(&w, &inv).tissue.label(),
                expect,
                "at head point {q}"
            );
        }
        // Far from the head: maternal tissue, air or amniotic fluid, never fetal brain.
        let far = pose.apply_point(&Point3::new(0.0, 0.0, 400.0));
        assert_eq!(p.classify(&far, &inv).tissue.label(), 0);
    }
}

#[test]
fn biometry_scales_the_head_with_age() {
    let young = Phantom::sample(19.0, 1).expect("phantom");
    let old = Phantom::sample(37.0, 1).expect("phantom");
    assert!(old.biometry.bpd_mm > 1.6 * young.biometry.bpd_mm);
    assert!(old.head_radius_mm() > 1.5 * young.head_radius_mm());
    assert!(Phantom::sample(40.0, 1).is_err());
    let bad = PhantomOptions {
        lesion: Some(LesionSpec {
            diameter_mm: -3.0,
            kind: LesionKind::Cyst,
            side: None,
            beyond_hemisphere: false,
        }),
        ..PhantomOptions::default()
    };
    assert!(Phantom::sample_with(30.0, 1, &bad).is_err());
}
