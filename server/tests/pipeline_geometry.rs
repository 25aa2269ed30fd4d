//! The pipeline's geometry, checked with a stand-in backend whose "networks"
//! read the answer off a synthetic head: a bright brain ellipsoid carrying an
//! anterior marker (+e_y) and a superior marker (+e_z). Whatever the
//! navigator's affine (oblique, left-handed voxel axes), the recovered pose
//! must be the construction's, which pins the tensor-axis → world mapping.

use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose, Volume};
use e3pose_kernels::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use e3pose_server::pipeline::{PipelineError, PreprocessConfig, estimate_pose};
use ndarray::{Array3, Array4};

struct Oracle {
    unet: [usize; 3],
    crop: usize,
}

fn centroid(data: &Array3<f32>, keep: impl Fn(Vector3<f64>, f32) -> bool) -> Vector3<f64> {
    let (mut s, mut n) = (Vector3::zeros(), 0.0);
    for ((i, j, k), &v) in data.indexed_iter() {
        let p = Vector3::new(i as f64, j as f64, k as f64);
        if keep(p, v) {
            s += p;
            n += 1.0;
        }
    }
    s / n
}

impl Backend for Oracle {
    fn kind(&self) -> BackendKind {
        BackendKind::Cpu
    }
    fn describe(&self) -> String {
        "oracle".into()
    }
    fn unet_input_dims(&self) -> [usize; 3] {
        self.unet
    }
    fn e3cnn_input_size(&self) -> usize {
        self.crop
    }
    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        let (x, y, z) = input.dim();
        let mut p = Array4::zeros((3, x, y, z));
        for ((i, j, k), &v) in input.indexed_iter() {
            let brain = if v > 0.2 { 1.0 } else { 0.0 };
            p[[0, i, j, k]] = 1.0 - brain;
            p[[1, i, j, k]] = brain;
        }
        Ok(Segmentation { probabilities: p })
    }
    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        let c = (self.crop as f64 - 1.0) / 2.0;
        let centre = Vector3::new(c, c, c);
        let ey_marker = centroid(input, |_, v| v > 0.9);
        // Interpolation leaves a shell of in-between values round the bright
        // marker; keep the dimmer marker's window clear of it.
        let mut reach: f64 = 0.0;
        for ((i, j, k), &v) in input.indexed_iter() {
            if v > 0.9 {
                reach = reach.max((Vector3::new(i as f64, j as f64, k as f64) - ey_marker).norm());
            }
        }
        let ez = centroid(input, |p, v| {
            (0.5..0.7).contains(&v) && (p - ey_marker).norm() > reach + 2.0
        }) - centre;
        let ey = ey_marker - centre;
        let ex = ey.cross(&ez);
        let f = |v: Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
        Ok(RawAxes {
            e_x: f(ex),
            e_y: f(ey),
            e_z: f(ez),
        })
    }
}

/// Renders the synthetic head on an arbitrary navigator grid.
fn navigator(grid: &Grid, head: &Pose) -> Volume {
    let d = grid.dims();
    let inv = head.inverse();
    let data = Array3::from_shape_fn((d[0], d[1], d[2]), |(i, j, k)| {
        let w = grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64));
        let h = inv.apply_point(&w);
        let inside = |c: Vector3<f64>, r: f64| (h.coords - c).norm() < r;
        let brain = (h.x / 34.0).powi(2) + (h.y / 40.0).powi(2) + (h.z / 30.0).powi(2) < 1.0;
        if inside(Vector3::new(0.0, 28.0, 0.0), 9.0) {
            1.0
        } else if inside(Vector3::new(0.0, 0.0, 20.0), 8.0) {
            0.6
        } else if brain {
            0.3
        } else {
            0.0
        }
    });
    Volume::new(data, *grid.affine()).expect("finite navigator")
}

fn config() -> PreprocessConfig {
    PreprocessConfig {
        unet_dims: [48, 48, 32],
        unet_spacing_mm: 6.0,
        brain_threshold: 0.9,
        eye_threshold: 0.8,
        connectivity: e3pose_core::Connectivity::Six,
        crop_fraction: 0.6,
        e3cnn_size: 32,
    }
}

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
