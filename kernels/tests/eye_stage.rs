//! The second-stage eye model loader: the shipped stage loads and runs, and
//! bad stages are refused whole with an error naming the problem.

use std::path::{Path, PathBuf};

use e3pose_kernels::{BundleError, EyeStage, UNet};
use serde_json::{Value, json};

fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default/eye-stage")
}

/// A private copy of the shipped stage (manifest + weights).
fn copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    for f in ["manifest.json", "weights.safetensors"] {
        std::fs::copy(shipped().join(f), dir.path().join(f)).expect("copy");
    }
    dir
}

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut Value)) {
    let p = dir.join("manifest.json");
    let mut v: Value = serde_json::from_slice(&std::fs::read(&p).expect("read")).expect("json");
    f(&mut v);
    std::fs::write(&p, serde_json::to_vec(&v).expect("ser")).expect("write");
}

fn refused(f: impl FnOnce(&mut Value)) -> BundleError {
    let d = copy();
    edit_manifest(d.path(), f);
    EyeStage::load(d.path()).expect_err("a bad stage is refused")
}

#[test]
fn the_shipped_stage_loads_and_its_unet_gives_a_softmax_on_its_grid() {
    let stage = EyeStage::load(shipped()).expect("shipped eye stage loads");
    let crop = stage.crop();
    assert_eq!(crop.grid, stage.manifest().unet.input_grid);
    assert_eq!(crop.eye_class, 2);
    assert!(crop.eye_threshold > 0.0 && crop.eye_threshold < 1.0);
    let mut net = UNet::for_eye_stage(&stage);
    assert_eq!(net.input_dims(), crop.grid);
    let n: usize = crop.grid.iter().product();
    let input: Vec<f32> = (0..n).map(|i| ((i * 7) % 13) as f32 / 12.0).collect();
    let probs = net.forward(&input, None).to_vec();
    assert_eq!(probs.len(), 3 * n);
    let worst = (0..n)
        .map(|v| (probs[v] + probs[n + v] + probs[2 * n + v] - 1.0).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "softmax sums off by {worst}");
}

#[test]
fn a_pose_bundle_is_not_an_eye_stage_and_each_crop_rule_is_checked() {
    let e = refused(|v| v["format"] = json!("e3pose-bundle"));
    assert!(
        matches!(&e, BundleError::Format { found, expected } if found == "e3pose-bundle" && *expected == "e3pose-eye-stage"),
        "{e}"
    );
    let e = refused(|v| v["version"] = json!(2));
    assert!(matches!(e, BundleError::Version { found: 2 }), "{e}");
    for (key, value, says) in [
        ("centre", json!("fov_centre"), "centre \"fov_centre\""),
        (
            "grid",
            json!([32, 32, 32]),
            "differs from the U-Net's input grid",
        ),
        ("spacing_mm", json!(0.0), "spacing 0 mm"),
        ("spacing_mm", json!(-3.0), "spacing -3 mm"),
        ("eye_threshold", json!(1.0), "eye threshold 1"),
        ("eye_class", json!(0), "eye class 0"),
        ("eye_class", json!(3), "eye class 3"),
        ("rescale_after_resample", json!(false), "only min-max"),
    ] {
        let e = refused(|v| v["crop"][key] = value.clone());
        assert!(e.to_string().contains(says), "{key}: {e}");
    }
    let e = refused(|v| v["dtype"] = json!("f16"));
    assert!(matches!(e, BundleError::Dtype { .. }), "{e}");
    let e = refused(|v| v["weights"] = json!("../weights.safetensors"));
    assert!(matches!(e, BundleError::WeightsPath { .. }), "{e}");
    let e = refused(|v| {
        v["unet"]["ops"][0]["weight"] = json!("unet.nowhere.weight");
    });
    assert!(
        matches!(&e, BundleError::MissingTensor { name } if name == "unet.nowhere.weight"),
        "{e}"
    );
    let e = refused(|v| {
        v.as_object_mut().expect("object").remove("crop");
    });
    assert!(matches!(e, BundleError::Json { .. }), "{e}");
}

#[test]
fn a_missing_or_garbled_stage_names_its_file() {
    let d = tempfile::tempdir().expect("tempdir");
    let e = EyeStage::load(d.path()).expect_err("no manifest");
    assert!(e.to_string().contains("manifest.json"), "{e}");
    let d = copy();
    std::fs::write(d.path().join("weights.safetensors"), b"not safetensors").expect("write");
    let e = EyeStage::load(d.path()).expect_err("garbled weights");
    assert!(matches!(e, BundleError::Safetensors { .. }), "{e}");
}
