//! The landmark baseline's eye stage against PyTorch: the golden file the
//! exporter wrote beside the shipped stage holds a real navigator, a crop
//! centre, the trainer's crop there and the float64 PyTorch softmax on it.
//! The Rust crop must be the trainer's crop and the Rust U-Net its softmax.

use std::path::PathBuf;

use e3pose_core::nalgebra::{Matrix4, Point3};
use e3pose_core::{Mask, Volume};
use e3pose_engine::eye_stage::{EyeSegmenter, EyeStageError, two_eye_components};
use e3pose_kernels::EyeStage;
use e3pose_lab::sensitivity::landmark::{landmark_pose, landmark_pose_on_grids};
use ndarray::{Array1, Array3, Array4};

fn stage_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default/eye-stage")
}

struct Golden {
    navigator: Array3<f32>,
    voxel_mm: f64,
    centre_index: Array1<f64>,
    crop: Array3<f32>,
    probs: Array4<f32>,
}

fn golden() -> Golden {
    let bytes = std::fs::read(stage_dir().join("golden.safetensors")).expect("golden file");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    let meta: serde_json::Value = serde_json::from_str(
        meta.metadata()
            .as_ref()
            .and_then(|m| m.get("golden"))
            .expect("golden metadata"),
    )
    .expect("json");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse");
    let f32s = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let t = st.tensor(name).expect(name);
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
        let v = t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        (t.shape().to_vec(), v)
    };
    let a3 = |(s, v): (Vec<usize>, Vec<f32>)| {
        Array3::from_shape_vec((s[0], s[1], s[2]), v).expect("3-d")
    };
    let c = st.tensor("centre_index").expect("centre");
    let centre: Vec<f64> = c
        .data()
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect();
    let (ps, pv) = f32s("probs");
    Golden {
        navigator: a3(f32s("navigator")),
        voxel_mm: meta["voxel_mm"].as_f64().expect("voxel_mm"),
        centre_index: Array1::from(centre),
        crop: a3(f32s("crop")),
        probs: Array4::from_shape_vec((ps[0], ps[1], ps[2], ps[3]), pv).expect("4-d"),
    }
}

fn max_abs_diff<'a>(
    a: impl IntoIterator<Item = &'a f32>,
    b: impl IntoIterator<Item = &'a f32>,
) -> f32 {
    a.into_iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The golden navigator in world terms: index i at i·voxel mm, axes along
/// the scanner's (the trainer works in index space, where this is exact).
fn navigator_volume(g: &Golden) -> Volume {
    let mut affine = Matrix4::identity();
    for a in 0..3 {
        affine[(a, a)] = g.voxel_mm;
    }
    Volume::new(g.navigator.clone(), affine).expect("volume")
}

#[test]
fn the_rust_crop_and_softmax_match_pytorch_on_the_golden_navigator() {
    let g = golden();
    let stage = EyeStage::load(stage_dir()).expect("stage loads");
    let mut seg = EyeSegmenter::new(&stage);
    let volume = navigator_volume(&g);
    let centre = Point3::new(
        g.centre_index[0] * g.voxel_mm,
        g.centre_index[1] * g.voxel_mm,
        g.centre_index[2] * g.voxel_mm,
    );
    let grid = seg.crop_grid(&volume, centre).expect("crop grid");
    let crop = EyeSegmenter::crop(&volume, &grid);
    assert_eq!(crop.data().dim(), g.crop.dim());
    let crop_err = max_abs_diff(crop.data(), &g.crop);
    assert!(
        crop_err <= 1e-5,
        "crop differs from the trainer's by {crop_err}"
    );

    let probs = seg.probabilities(&g.crop).expect("runs").to_owned();
    let err = max_abs_diff(&probs, &g.probs);
    assert!(err <= 1e-4, "softmax differs from PyTorch's by {err}");
    // the golden is not a trivial one: the eyes are there, and found
    let eyes = g.probs.index_axis(ndarray::Axis(0), 2);
    assert!(
        eyes.iter().any(|&p| p > 0.5),
        "the golden crop shows an eye"
    );

    // the whole stage on the navigator gives that mask, on that grid
    let out = seg.segment(&volume, centre).expect("segments");
    assert_eq!(out.grid.dims(), grid.dims());
    let threshold = stage.crop().eye_threshold as f32;
    let thresholded = Mask::new(eyes.mapv(|p| p > threshold));
    assert!(out.thresholded_voxels.abs_diff(thresholded.count()) <= 2);
    let want = two_eye_components(&thresholded);
    assert!(want.count() > 0 && want.count() <= thresholded.count());
    let differ = out
        .eyes
        .bits()
        .iter()
        .zip(want.bits())
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        differ <= 2,
        "{differ} eye voxels differ from PyTorch's mask"
    );
    assert!((out.peak_posterior - eyes.iter().copied().fold(0.0, f32::max)).abs() < 1e-3);
}

#[test]
fn the_eye_mask_keeps_two_eyes_and_drops_a_speck() {
    let mut bits = Array3::from_elem((20, 20, 20), false);
    for (idx, b) in bits.indexed_iter_mut() {
        let d = |c: [f64; 3]| {
            ((idx.0 as f64 - c[0]).powi(2)
                + (idx.1 as f64 - c[1]).powi(2)
                + (idx.2 as f64 - c[2]).powi(2))
            .sqrt()
        };
        // two eyes of ~33 voxels, a 1-voxel speck, and a smaller third blob
        *b = d([5.0, 5.0, 5.0]) <= 2.0
            || d([5.0, 14.0, 5.0]) <= 2.0
            || idx == (15, 15, 15)
            || d([15.0, 5.0, 15.0]) <= 1.0;
    }
    let mask = Mask::new(bits);
    let kept = two_eye_components(&mask);
    assert_eq!(
        kept.count(),
        2 * 33,
        "two eyes kept, speck and blob dropped"
    );
    assert!(kept.bits()[[5, 5, 5]] && kept.bits()[[5, 14, 5]] && !kept.bits()[[15, 15, 15]]);
    // one blob only: kept whole (the landmark method splits it)
    let one = Mask::new(Array3::from_shape_fn((8, 8, 8), |(i, j, k)| {
        i < 4 && j < 2 && k < 2
    }));
    assert_eq!(two_eye_components(&one).count(), 16);
    assert_eq!(
        two_eye_components(&Mask::new(Array3::from_elem((4, 4, 4), false))).count(),
        0
    );
}

#[test]
fn bad_crops_are_refused_not_run() {
    let stage = EyeStage::load(stage_dir()).expect("stage loads");
    let mut seg = EyeSegmenter::new(&stage);
    let g = stage.crop().grid;
    let e = seg
        .probabilities(&Array3::zeros((g[0], g[1], g[2] - 1)))
        .expect_err("wrong shape");
    assert!(matches!(e, EyeStageError::InputShape { .. }), "{e}");
    let mut nan = Array3::zeros((g[0], g[1], g[2]));
    nan[[1, 2, 3]] = f32::NAN;
    let e = seg.probabilities(&nan).expect_err("non-finite");
    assert!(matches!(e, EyeStageError::NonFiniteInput), "{e}");
}

#[test]
fn eyes_on_their_own_grid_give_the_frame_of_eyes_on_the_brain_grid() {
    // the same head drawn on a 4 mm grid (brain) and a 2 mm grid (eyes): the
    // two-grid landmark frame equals the one-grid frame up to voxelisation
    use e3pose_core::Grid;
    use e3pose_core::nalgebra::Matrix3;
    let draw = |spacing: f64| {
        let grid = Grid::centred(
            [64, 64, 64].map(|n| n * 4 / spacing as usize),
            &Matrix3::identity(),
            [spacing; 3],
            Point3::origin(),
        )
        .expect("grid");
        let d = grid.dims();
        let (mut brain, mut eyes) = (
            Array3::from_elem((d[0], d[1], d[2]), false),
            Array3::from_elem((d[0], d[1], d[2]), false),
        );
        for ((i, j, k), b) in brain.indexed_iter_mut() {
            let p = grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64));
            *b = (p.x / 30.0).powi(2) + (p.y / 40.0).powi(2) + (p.z / 32.0).powi(2) <= 1.0;
            let eye = |c: Point3<f64>| (p - c).norm() <= 7.0;
            eyes[[i, j, k]] =
                eye(Point3::new(-20.0, 45.0, -18.0)) || eye(Point3::new(20.0, 45.0, -18.0));
        }
        (grid, Mask::new(brain), Mask::new(eyes))
    };
    let (coarse, brain, eyes_coarse) = draw(4.0);
    let (fine, _, eyes_fine) = draw(2.0);
    let one = landmark_pose(&brain, &eyes_coarse, &coarse).expect("one grid");
    let two = landmark_pose_on_grids(&brain, &coarse, &eyes_fine, &fine).expect("two grids");
    let angle = e3pose_core::metrics::rotation_error(&one.pose.rotation, &two.pose.rotation);
    assert!(angle.to_degrees() < 1.0, "{}°", angle.to_degrees());
    assert!((one.left_eye - two.left_eye).norm() < 1.0);
    // an eye mask on the wrong grid is refused
    assert!(landmark_pose_on_grids(&brain, &coarse, &eyes_fine, &coarse).is_err());
}
