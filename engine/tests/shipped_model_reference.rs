//! The Rust pipeline on the shipped model (`models/default`) against the
//! Python evaluation, navigator by navigator.
//!
//! `tests/fixtures/heldout-6mm/` holds 26 navigators of the held-out set
//! (`e3pose-sim dataset --seed 424242`, 6 mm; see its README): the first 24,
//! a failure (sim000044) and the one where no brain is found (sim000094).
//! `reference.json` there is what `python -m e3pose_train.reference_outputs`
//! found on them with this bundle (the command is in train/README.md; re-run
//! it when the shipped model changes). For every navigator the Rust pipeline
//! must reproduce it:
//!
//! - the rotation within 0.5° of Python's;
//! - the E3CNN's raw outputs (e_x, e_y, e_z before orthonormalisation)
//!   within 1e-4 relative, per vector: `‖a − b‖ / ‖b‖`;
//! - the brain mask (U-Net grid, largest component) within 2 voxels;
//! - the brain centre within 0.05 voxel;
//! - the rotation error against the truth in `poses.csv` (computed here
//!   from the Euler angles, not read from the JSON) within 0.5° of the one
//!   Python found;
//! - "no brain" where Python found none.
//!
//! On the golden navigator (`models/default/golden.safetensors`), the inputs
//! the pipeline hands the two networks must also be the evaluation's (the
//! networks themselves are held to the golden in kernels/tests/golden.rs).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use e3pose_core::nalgebra::{Matrix3, Rotation3, Vector3};
use e3pose_core::nifti;
use e3pose_engine::model::Model;
use e3pose_engine::pipeline::{PipelineError, estimate_pose, pose_in_voxels};
use e3pose_kernels::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use ndarray::Array3;

const MAX_ROTATION_DIFF_DEG: f64 = 0.5;
const MAX_RAW_REL: f64 = 1e-4;
const MAX_MASK_VOXELS: usize = 2;
const MAX_CENTRE_DIFF_VOX: f64 = 0.05;
const MAX_TRUTH_ERROR_DIFF_DEG: f64 = 0.5;
/// The pipeline's network inputs against the golden's (values in [0, 1]).
const MAX_INPUT_DIFF: f32 = 1e-5;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../server/tests/fixtures/heldout-6mm")
}

/// The real backend, keeping what the pipeline hands it and gets back.
struct Recording {
    inner: Box<dyn Backend>,
    unet_input: Option<Array3<f32>>,
    crop: Option<Array3<f32>>,
    raw: Option<RawAxes>,
}

impl Recording {
    fn new(inner: Box<dyn Backend>) -> Self {
        Self {
            inner,
            unet_input: None,
            crop: None,
            raw: None,
        }
    }

    fn clear(&mut self) {
        self.unet_input = None;
        self.crop = None;
        self.raw = None;
    }
}

impl Backend for Recording {
    fn kind(&self) -> BackendKind {
        self.inner.kind()
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
    fn unet_input_dims(&self) -> [usize; 3] {
        self.inner.unet_input_dims()
    }
    fn e3cnn_input_size(&self) -> usize {
        self.inner.e3cnn_input_size()
    }
    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        self.clear();
        self.unet_input = Some(input.clone());
        self.inner.segment(input)
    }
    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        let raw = self.inner.rotation_axes(input)?;
        // The first E3CNN pass after a segmentation is the pose's crop; the
        // bundle's confidence views follow it on rotated crops.
        if self.crop.is_none() {
            self.crop = Some(input.clone());
            self.raw = Some(raw);
        }
        Ok(raw)
    }
}

/// `M = Rz(c)·Ry(b)·Rx(a)` from `poses.csv`: the true head axes (columns)
/// in the stored array's index axes (the dataset's `rotation` convention).
fn truth_from_csv(path: &Path) -> HashMap<String, Matrix3<f64>> {
    let text = std::fs::read_to_string(path).expect("poses.csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (id, rx, ry, rz) = (col("frame_id"), col("rot_x"), col("rot_y"), col("rot_z"));
    lines
        .map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            let deg = |i: usize| f[i].parse::<f64>().expect("angle").to_radians();
            let m = Rotation3::from_axis_angle(&Vector3::z_axis(), deg(rz))
                * Rotation3::from_axis_angle(&Vector3::y_axis(), deg(ry))
                * Rotation3::from_axis_angle(&Vector3::x_axis(), deg(rx));
            (f[id].to_string(), *m.matrix())
        })
        .collect()
}

fn matrix(v: &serde_json::Value) -> Matrix3<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).expect("3x3 rows");
    Matrix3::from_fn(|i, j| rows[i][j])
}

fn vector(v: &serde_json::Value) -> Vector3<f64> {
    let c: Vec<f64> = serde_json::from_value(v.clone()).expect("3-vector");
    Vector3::new(c[0], c[1], c[2])
}

fn geodesic_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let c = (((a.transpose() * b).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

fn load_reference() -> serde_json::Value {
    let text = std::fs::read_to_string(fixture().join("reference.json")).expect("reference.json");
    let doc: serde_json::Value = serde_json::from_str(&text).expect("reference JSON");
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("models/default/manifest.json")).expect("manifest"),
    )
    .expect("manifest JSON");
    assert_eq!(
        doc["model_id"], manifest["model_id"],
        "reference.json was written for another model: regenerate it (train/README.md, \
         `python -m e3pose_train.reference_outputs`)"
    );
    doc
}

fn backend() -> (Model, Recording) {
    let model = Model::load(&root().join("models/default"), BackendKind::Cpu).expect("model loads");
    let inner = (model.factory)().expect("backend");
    (model, Recording::new(inner))
}

#[derive(Default)]
struct Worst {
    rotation: f64,
    raw: f64,
    mask: usize,
    centre: f64,
    truth: f64,
    /// Not held to a bound: the raw outputs against the float64 network's.
    raw_f64: f64,
}

#[test]
fn the_rust_pipeline_reproduces_the_python_evaluation_on_every_committed_navigator() {
    let doc = load_reference();
    let frames = doc["frames"].as_array().expect("frames");
    assert!(frames.len() >= 24, "only {} navigators", frames.len());
    let truth = truth_from_csv(&fixture().join("poses.csv"));
    assert_eq!(truth.len(), frames.len(), "poses.csv and reference.json");
    let (model, mut backend) = backend();

    let mut worst = Worst::default();
    let mut failures = Vec::new();
    let mut no_brain = 0;
    for f in frames {
        let id = f["frame_id"].as_str().expect("frame_id");
        let volume = nifti::read_volume(fixture().join(format!("images/{id}.nii.gz")))
            .unwrap_or_else(|e| panic!("{id}: {e}"));
        backend.clear();
        let result = estimate_pose(&mut backend, &model.preprocess, &volume);
        if f["status"] == "no_brain" {
            match result {
                Err(PipelineError::NoBrain(_)) => no_brain += 1,
                other => failures.push(format!(
                    "{id}: Python found no brain, Rust gave {:?}",
                    other.map(|e| e.brain_voxels)
                )),
            }
            continue;
        }
        assert_eq!(f["status"], "ok", "{id}: status {}", f["status"]);
        let est = match result {
            Ok(est) => est,
            Err(e) => {
                failures.push(format!("{id}: Python found a pose, Rust failed: {e}"));
                continue;
            }
        };
        let mut fail = |what: String| failures.push(format!("{id}: {what}"));

        // Pose, in voxel-index terms as the evaluation states it.
        let pv = pose_in_voxels(&volume, &est.pose);
        let mut r = pv.fixed_view::<3, 3>(0, 0).into_owned();
        for mut c in r.column_iter_mut() {
            c /= c.norm();
        }
        let d_rot = geodesic_deg(&r, &matrix(&f["rotation_index"]));
        worst.rotation = worst.rotation.max(d_rot);
        if d_rot.is_nan() || d_rot > MAX_ROTATION_DIFF_DEG {
            fail(format!("rotation {d_rot:.3}° from Python's"));
        }
        let centre = Vector3::new(pv[(0, 3)], pv[(1, 3)], pv[(2, 3)]);
        let d_centre = (centre - vector(&f["com_index"])).norm();
        worst.centre = worst.centre.max(d_centre);
        if d_centre.is_nan() || d_centre > MAX_CENTRE_DIFF_VOX {
            fail(format!("brain centre {d_centre:.4} voxels from Python's"));
        }

        // The networks' raw outputs, in the crop's (= the file's) index axes.
        let raw = backend.raw.expect("the E3CNN ran");
        for (name, got) in [("e_x", raw.e_x), ("e_y", raw.e_y), ("e_z", raw.e_z)] {
            let got = Vector3::new(got[0] as f64, got[1] as f64, got[2] as f64);
            let want = vector(&f["raw_axes"][name]);
            let rel = (got - want).norm() / want.norm();
            worst.raw = worst.raw.max(rel);
            let want64 = vector(&f["raw_axes_f64"][name]);
            worst.raw_f64 = worst.raw_f64.max((got - want64).norm() / want64.norm());
            if rel.is_nan() || rel > MAX_RAW_REL {
                fail(format!(
                    "raw {name} {got:?} vs Python's {want:?}: relative {rel:.2e}"
                ));
            }
        }

        // The brain mask.
        let want_voxels = f["brain_voxels"].as_u64().expect("brain_voxels") as usize;
        let d_mask = est.brain_voxels.abs_diff(want_voxels);
        worst.mask = worst.mask.max(d_mask);
        if d_mask > MAX_MASK_VOXELS {
            fail(format!(
                "brain mask {} voxels, Python's {want_voxels}",
                est.brain_voxels
            ));
        }

        // The error against the truth is the one Python reported.
        let err = geodesic_deg(&r, &truth[id]);
        let want_err = f["rotation_error_deg"]
            .as_f64()
            .expect("rotation_error_deg");
        let d_truth = (err - want_err).abs();
        worst.truth = worst.truth.max(d_truth);
        if d_truth.is_nan() || d_truth > MAX_TRUTH_ERROR_DIFF_DEG {
            fail(format!(
                "rotation error {err:.2}° against the truth, Python's {want_err:.2}°"
            ));
        }
        eprintln!(
            "{id}: Δrot {d_rot:.4}°, raw rel ≤ {:.1e}, mask {} (Δ{d_mask}), Δcentre {d_centre:.1e} vox, \
             error vs truth {err:.2}° (Python {want_err:.2}°)",
            worst_raw(&raw, f),
            est.brain_voxels
        );
    }
    eprintln!(
        "over {} navigators: max rotation difference {:.4}°, max raw relative {:.2e}, \
         max mask difference {} voxels, max centre difference {:.2e} voxels, \
         max difference of the error vs truth {:.4}° (raw against the float64 network: {:.2e})",
        frames.len(),
        worst.rotation,
        worst.raw,
        worst.mask,
        worst.centre,
        worst.truth,
        worst.raw_f64
    );
    assert!(
        failures.is_empty(),
        "{} disagreements with the Python evaluation:\n{}",
        failures.len(),
        failures.join("\n")
    );
    assert!(
        no_brain >= 1,
        "the fixture must hold a navigator with no brain found"
    );
}

fn worst_raw(raw: &RawAxes, f: &serde_json::Value) -> f64 {
    [("e_x", raw.e_x), ("e_y", raw.e_y), ("e_z", raw.e_z)]
        .into_iter()
        .map(|(name, v)| {
            let got = Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64);
            let want = vector(&f["raw_axes"][name]);
            (got - want).norm() / want.norm()
        })
        .fold(0.0, f64::max)
}

/// The golden file's tensor `name` (f32) and its shape.
fn golden_tensor(bytes: &[u8], name: &str) -> (Vec<usize>, Vec<f32>) {
    let st = safetensors::SafeTensors::deserialize(bytes).expect("golden parses");
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
    let v = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    (t.shape().to_vec(), v)
}

#[test]
fn the_pipeline_hands_the_networks_the_evaluations_inputs_on_the_golden_navigator() {
    let doc = load_reference();
    let id = doc["golden"]["frame_id"].as_str().expect("golden frame");
    let bytes = std::fs::read(root().join("models/default/golden.safetensors")).expect("golden");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    let meta: serde_json::Value = serde_json::from_str(
        meta.metadata()
            .as_ref()
            .and_then(|m| m.get("golden"))
            .expect("golden metadata"),
    )
    .expect("metadata JSON");
    assert_eq!(
        meta["frame_id"], id,
        "golden and reference.json name other navigators"
    );

    let (model, mut backend) = backend();
    let volume = nifti::read_volume(fixture().join(format!("images/{id}.nii.gz"))).expect("reads");
    let est = estimate_pose(&mut backend, &model.preprocess, &volume).expect("estimates");
    // The shipped bundle is calibrated, and runs the views it asks for.
    assert!(
        est.confidence.is_calibrated(),
        "models/default has confidence.json"
    );
    assert_eq!(est.confidence.signals.views, model.preprocess.views);
    for (name, got) in [
        (
            "unet.input",
            backend.unet_input.as_ref().expect("U-Net ran"),
        ),
        ("e3cnn.input", backend.crop.as_ref().expect("E3CNN ran")),
    ] {
        let (shape, want) = golden_tensor(&bytes, name);
        assert_eq!(got.shape(), shape.as_slice(), "{name}");
        let got = got.as_standard_layout();
        let d = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        eprintln!("{name}: max |Rust − Python| {d:.2e}");
        assert!(
            d <= MAX_INPUT_DIFF,
            "{name} differs from the evaluation's by {d:.2e}"
        );
    }
}
