//! Navigator geometry, affines, PSF integration, artifacts and determinism.

use e3pose_client_sim::artifacts::{ArtifactSpec, BiasField, SpinHistory};
use e3pose_client_sim::motion::rotation_deg;
use e3pose_client_sim::phantom::LABEL_BRAIN;
use e3pose_client_sim::{
    NavigatorSpec, Phantom, Psf, RenderOptions, acquire, acquire_navigator, render,
};
use e3pose_core::{Mask, Plane, Pose, nifti};
use nalgebra::{Point3, Vector3};

#[test]
fn default_navigator_geometry_is_exact() {
    let c = Point3::new(12.0, -30.0, 45.0);
    let spec = NavigatorSpec::new(c);
    assert_eq!(spec.dims(), [54, 54, 20]);
    let g = spec.grid().expect("grid");
    assert_eq!(g.spacing(), [6.0, 6.0, 6.0]);
    assert_eq!(g.extent(), [324.0, 324.0, 120.0]);
    // the centre lands on voxel (dims − 1)/2, a point 6 mm along +x one voxel further in i
    let v = g.world_to_voxel(c);
    assert!((v - Point3::new(26.5, 26.5, 9.5)).norm() < 1e-9);
    let v = g.world_to_voxel(c + Vector3::new(6.0, -12.0, 18.0));
    assert!((v - Point3::new(27.5, 24.5, 12.5)).norm() < 1e-9);
    // voxel (0,0,0) is the corner voxel centre
    let w = g.voxel_to_world(Point3::origin());
    assert!((w - (c - Vector3::new(159.0, 159.0, 57.0))).norm() < 1e-9);
}

#[test]
fn rotated_fov_has_the_right_direction_cosines() {
    let r = rotation_deg(Vector3::new(0.3, -1.0, 0.5), 37.0);
    let c = Point3::new(-5.0, 8.0, 2.0);
    let g = NavigatorSpec::new(c)
        .with_orientation(r)
        .with_voxel_mm(4.0)
        .grid()
        .expect("grid");
    assert!((g.direction() - r.matrix()).norm() < 1e-12);
    assert_eq!(g.dims(), [81, 81, 30]);
    // one voxel along j is 4 mm along the rotated second axis
    let a = g.voxel_to_world(Point3::new(3.0, 7.0, 2.0));
    let b = g.voxel_to_world(Point3::new(3.0, 8.0, 2.0));
    assert!(((b - a) - r.matrix().column(1) * 4.0).norm() < 1e-9);
    assert!((g.centre() - c).norm() < 1e-9);
    // invalid specs are refused
    assert!(NavigatorSpec::new(c).with_voxel_mm(0.0).grid().is_err());
    assert!(
        NavigatorSpec::new(c)
            .with_size_mm([f64::NAN, 1.0, 1.0])
            .grid()
            .is_err()
    );
}

#[test]
fn rendered_brain_sits_at_the_pose_and_survives_nifti() {
    let phantom = Phantom::sample(32.0, 7).expect("phantom");
    let pose = Pose::new(
        rotation_deg(Vector3::new(1.0, 1.0, 0.0), 70.0),
        phantom.rest_pose().translation,
    );
    let spec = NavigatorSpec::new(Point3::from(
        pose.translation + Vector3::new(7.0, -4.0, 3.0),
    ))
    .with_orientation(rotation_deg(Vector3::new(0.0, 0.2, 1.0), 15.0))
    .with_voxel_mm(4.0);
    let nav =
        acquire_navigator(&phantom, &pose, &spec, &ArtifactSpec::none(), 1).expect("navigator");
    let brain = Mask::from_labels(&nav.labels, LABEL_BRAIN);
    let com = brain
        .centre_of_mass_world(nav.volume.grid())
        .expect("brain in view");
    assert!(
        (com.coords - pose.translation).norm() < 1.5,
        "label CoM {com} vs pose {}",
        pose.translation
    );
    // LPS affine survives the RAS file boundary exactly (to f32 precision)
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("nav.nii.gz");
    nifti::write_volume(&path, &nav.volume).expect("write");
    let back = nifti::read_volume(&path).expect("read");
    assert!((back.affine() - nav.volume.affine()).norm() < 1e-3);
    assert_eq!(back.data(), nav.volume.data());
}

#[test]
fn box_psf_integrates_the_phantom() {
    // A 6 mm rendering equals the block average of a point-sampled 2 mm
    // rendering on the same sub-sample lattice (up to the per-voxel texture).
    let phantom = Phantom::sample(30.0, 12).expect("phantom");
    let pose = phantom.rest_pose();
    let c = Point3::from(pose.translation);
    let coarse = NavigatorSpec::new(c)
        .with_size_mm([72.0, 72.0, 48.0])
        .grid()
        .expect("grid");
    let fine = NavigatorSpec::new(c)
        .with_size_mm([72.0, 72.0, 48.0])
        .with_voxel_mm(2.0)
        .grid()
        .expect("grid");
    let full = render(
        &phantom,
        &pose,
        &coarse,
        &RenderOptions {
            adaptive: false,
            ..RenderOptions::uniform(Psf::Box { samples: 3 })
        },
        None,
    )
    .expect("render");
    let adaptive = render(
        &phantom,
        &pose,
        &coarse,
        &RenderOptions::uniform(Psf::Box { samples: 3 }),
        None,
    )
    .expect("render");
    let point = render(
        &phantom,
        &pose,
        &fine,
        &RenderOptions::uniform(Psf::Point),
        None,
    )
    .expect("render");
    let d = coarse.dims();
    let (mut diff_sum, mut n, mut adaptive_max) = (0.0f64, 0usize, 0.0f32);
    for i in 0..d[0] {
        for j in 0..d[1] {
            for k in 0..d[2] {
                let mut s = 0.0;
                for a in 0..3 {
                    for b in 0..3 {
                        for e in 0..3 {
                            s += point.volume.data()[[3 * i + a, 3 * j + b, 3 * k + e]] as f64;
                        }
                    }
                }
                let v = full.volume.data()[[i, j, k]] as f64;
                diff_sum += (v - s / 27.0).abs();
                n += 1;
                adaptive_max = adaptive_max
                    .max((adaptive.volume.data()[[i, j, k]] - full.volume.data()[[i, j, k]]).abs());
            }
        }
    }
    let mean_diff = diff_sum / n as f64;
    eprintln!(
        "box PSF vs 2 mm block average: mean abs diff {mean_diff:.4}; adaptive vs full max {adaptive_max:.4}"
    );
    assert!(
        mean_diff < 0.03,
        "box PSF vs block average: mean |Δ| {mean_diff}"
    );
    assert!(
        adaptive_max < 0.1,
        "adaptive vs full lattice: max |Δ| {adaptive_max}"
    );
    // and point sampling at 6 mm is further away from the block average than the PSF is
    let nearest = render(
        &phantom,
        &pose,
        &coarse,
        &RenderOptions::uniform(Psf::Point),
        None,
    )
    .expect("render");
    let mut nd = 0.0f64;
    for ((i, j, k), v) in nearest.volume.data().indexed_iter() {
        let mut s = 0.0;
        for a in 0..3 {
            for b in 0..3 {
                for e in 0..3 {
                    s += point.volume.data()[[3 * i + a, 3 * j + b, 3 * k + e]] as f64;
                }
            }
        }
        nd += (*v as f64 - s / 27.0).abs();
    }
    assert!(nd / n as f64 > 2.0 * mean_diff);
}

#[test]
fn spin_history_darkens_a_band_and_noise_is_reproducible() {
    let phantom = Phantom::sample(30.0, 3).expect("phantom");
    let pose = phantom.rest_pose();
    let spec = NavigatorSpec::new(Point3::from(pose.translation));
    let grid = spec.grid().expect("grid");
    let normal = pose.rotation * Vector3::z();
    let plane = Plane::new(Pose::new(pose.rotation, pose.translation));
    let sh = SpinHistory::new(plane, 3.0, 0.5, 4.0).expect("valid");
    let clean = acquire(
        &phantom,
        &pose,
        &grid,
        &ArtifactSpec::none(),
        &RenderOptions::default(),
        1,
    )
    .expect("acq");
    let banded = acquire(
        &phantom,
        &pose,
        &grid,
        &ArtifactSpec {
            spin_history: Some(sh),
            ..ArtifactSpec::none()
        },
        &RenderOptions::default(),
        1,
    )
    .expect("acq");
    let (mut near, mut far) = ((0.0, 0.0), (0.0, 0.0));
    for ((i, j, k), v) in clean.volume.data().indexed_iter() {
        let w = grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64));
        let dist = (w.coords - pose.translation).dot(&normal).abs();
        let b = banded.volume.data()[[i, j, k]] as f64;
        if dist < 1.0 {
            near.0 += b;
            near.1 += *v as f64;
        } else if dist > 12.0 {
            far.0 += b;
            far.1 += *v as f64;
        }
    }
    let (rn, rf) = (near.0 / near.1, far.0 / far.1);
    // a 3 mm band (α = e^{-1/8} ≈ 0.88) seen by 6 mm voxels: ~40 % darker on the plane
    assert!(rn < 0.8 && rn > 0.3, "on-plane ratio {rn}");
    assert!((rf - 1.0).abs() < 1e-6, "far ratio {rf}");

    let mut rng = e3pose_client_sim::rng::rng_from_seed(1);
    let artifacts = ArtifactSpec {
        snr: Some(12.0),
        bias: Some(BiasField::random_for_grid(&mut rng, &grid, 0.4).expect("bias")),
        spin_history: Some(sh),
        gain: 800.0,
    };
    let a = acquire_navigator(&phantom, &pose, &spec, &artifacts, 77).expect("acq");
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let b = one.install(|| acquire_navigator(&phantom, &pose, &spec, &artifacts, 77).expect("acq"));
    assert_eq!(a, b, "same seed, any thread count: same navigator");
    let c = acquire_navigator(&phantom, &pose, &spec, &artifacts, 78).expect("acq");
    assert_ne!(a.volume, c.volume);
    assert_eq!(a.labels, c.labels);
    assert!((a.noise_sigma - a.reference_signal / 12.0).abs() < 1e-9);
    assert!(a.volume.data().iter().all(|v| v.is_finite() && *v >= 0.0));
}

#[test]
fn phantoms_are_reproducible_from_the_seed() {
    let a = Phantom::sample(25.0, 42).expect("phantom");
    let b = Phantom::sample(25.0, 42).expect("phantom");
    let c = Phantom::sample(25.0, 43).expect("phantom");
    assert_eq!(a.rest_pose(), b.rest_pose());
    assert_eq!(a.eye_centres(), b.eye_centres());
    assert_ne!(a.rest_pose(), c.rest_pose());
    // bit-identical whatever the thread count (the CoM sum is ordered)
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let d = one.install(|| Phantom::sample(25.0, 42).expect("phantom"));
    assert_eq!(a.rest_pose(), d.rest_pose());
    assert_eq!(a.eye_centres(), d.eye_centres());
}

#[test]
fn gaussian_psf_and_invalid_psfs() {
    let phantom = Phantom::sample(27.0, 9).expect("phantom");
    let pose = phantom.rest_pose();
    let grid = NavigatorSpec::new(Point3::from(pose.translation))
        .with_size_mm([96.0, 96.0, 60.0])
        .grid()
        .expect("grid");
    let boxed = render(
        &phantom,
        &pose,
        &grid,
        &RenderOptions::uniform(Psf::Box { samples: 3 }),
        None,
    )
    .expect("render");
    let gauss = render(
        &phantom,
        &pose,
        &grid,
        &RenderOptions::uniform(Psf::Gaussian {
            fwhm_voxels: 1.0,
            samples: 4,
        }),
        None,
    )
    .expect("render");
    let mean = |v: &e3pose_core::Volume| {
        v.data().iter().map(|&x| x as f64).sum::<f64>() / v.data().len() as f64
    };
    // Both integrate the same object: equal means within a few percent, the Gaussian is smoother.
    assert!((mean(&boxed.volume) - mean(&gauss.volume)).abs() < 0.03 * mean(&boxed.volume));
    let tv = |v: &e3pose_core::Volume| {
        let d = v.data();
        let (nx, ny, nz) = d.dim();
        let mut s = 0.0f64;
        for i in 1..nx {
            for j in 0..ny {
                for k in 0..nz {
                    s += (d[[i, j, k]] - d[[i - 1, j, k]]).abs() as f64;
                }
            }
        }
        s
    };
    assert!(tv(&gauss.volume) < tv(&boxed.volume));
    for bad in [
        Psf::Box { samples: 0 },
        Psf::Box { samples: 9 },
        Psf::Gaussian {
            fwhm_voxels: f64::NAN,
            samples: 4,
        },
        Psf::Gaussian {
            fwhm_voxels: 1.0,
            samples: 1,
        },
    ] {
        assert!(
            render(&phantom, &pose, &grid, &RenderOptions::uniform(bad), None).is_err(),
            "{bad:?}"
        );
    }
}

#[test]
fn random_poses_cover_rotations_and_stay_in_the_uterus() {
    let phantom = Phantom::sample(33.0, 17).expect("phantom");
    let (axes, semi) = phantom.uterus_frame();
    let centre = phantom.uterus_centre();
    let mut rng = e3pose_client_sim::rng::rng_from_seed(8);
    let mut mean = nalgebra::Matrix3::zeros();
    let n = 400;
    for _ in 0..n {
        let p = phantom.random_pose(&mut rng);
        mean += p.rotation.matrix() / n as f64;
        let local = axes.transpose() * (p.translation - centre.coords);
        let u = Vector3::new(local.x / semi.x, local.y / semi.y, local.z / semi.z);
        assert!(u.norm() < 1.0, "head origin outside the cavity: {u}");
        let inv = p.inverse();
        assert_eq!(
            phantom
                .classify(&Point3::from(p.translation), &inv)
                .tissue
                .label(),
            LABEL_BRAIN
        );
    }
    // E[R] = 0 under the Haar measure
    assert!(mean.norm() < 0.3, "mean rotation {mean}");
}
