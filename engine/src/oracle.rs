//! For other crates' tests (feature `test-support`): a stand-in backend
//! whose "networks" read the answer off a synthetic head (a brain ellipsoid
//! with an anterior marker along +e_y and a superior one along +e_z), that
//! head rendered on any navigator grid, and the two as a [`Model`]. The
//! daemon's tests and the lab's scanner-bridge tests share it.

use std::sync::Arc;

use e3pose_core::nalgebra::{Point3, Vector3};
use e3pose_core::{Grid, Pose, Volume};
use e3pose_kernels::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use ndarray::{Array3, Array4};

use crate::model::Model;
use crate::pipeline::PreprocessConfig;

/// The stand-in backend (see the module).
#[derive(Debug)]
pub struct Oracle {
    pub unet: [usize; 3],
    pub crop: usize,
}

impl Oracle {
    pub fn new() -> Self {
        let c = config();
        Self {
            unet: c.unet_dims,
            crop: c.e3cnn_size,
        }
    }
}

impl Default for Oracle {
    fn default() -> Self {
        Self::new()
    }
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
pub fn navigator(grid: &Grid, head: &Pose) -> Volume {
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

pub fn config() -> PreprocessConfig {
    PreprocessConfig {
        unet_dims: [48, 48, 32],
        unet_spacing_mm: 6.0,
        brain_threshold: 0.9,
        eye_threshold: 0.8,
        connectivity: e3pose_core::Connectivity::Six,
        crop_fraction: 0.6,
        e3cnn_size: 32,
        rotation_rule: e3pose_core::RotationRule::SvdPseudovectorSign,
        views: 0,
        calibration: None,
    }
}

/// The oracle backend as a model ("oracle-test", [`config`]'s preprocessing).
pub fn oracle_model() -> Model {
    Model {
        id: "oracle-test".into(),
        preprocess: config(),
        eye_stage: None,
        factory: Arc::new(|| Ok(Box::new(Oracle::new()) as Box<dyn Backend>)),
    }
}
