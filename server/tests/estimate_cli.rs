//! `e3pose estimate` end to end: a committed NIfTI in, a pose out, through the
//! real binary; corrupt inputs and bundles give clear errors and a failing exit.
//!
//! The model is the tiny random-weight golden bundle. Its U-Net is untrained,
//! so its manifest's brain threshold is lowered to 0 in a copy: every voxel
//! then counts as brain and the plumbing (segment → crop → E3CNN → pose) runs.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn navigator() -> PathBuf {
    root().join("server/tests/fixtures/navigator_small.nii.gz")
}

/// The golden tiny bundle, copied with `edit` applied to its manifest.
fn bundle(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let src = root().join("train/fixtures/golden/tiny");
    let dst = dir.join("bundle");
    std::fs::create_dir_all(&dst).expect("mkdir");
    for f in ["manifest.json", "weights.safetensors"] {
        std::fs::copy(src.join(f), dst.join(f)).expect("copy bundle");
    }
    let text = std::fs::read_to_string(dst.join("manifest.json")).expect("manifest");
    let mut m: serde_json::Value = serde_json::from_str(&text).expect("json");
    edit(&mut m);
    std::fs::write(dst.join("manifest.json"), m.to_string()).expect("write manifest");
    dst
}

fn permissive(m: &mut serde_json::Value) {
    m["preprocessing"]["brain_threshold"] = serde_json::json!(0.0);
}

fn e3pose(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_e3pose"))
        .args(args)
        .output()
        .expect("run e3pose")
}

#[test]
fn estimate_gives_a_finite_orthonormal_pose() {
    let dir = tempfile::tempdir().expect("tempdir");
    let b = bundle(dir.path(), permissive);
    let out = e3pose(&[
        "estimate",
        "--model",
        b.to_str().expect("utf8"),
        navigator().to_str().expect("utf8"),
    ]);
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let rec = &json[0];
    assert_ne!(rec["status"], "ERROR", "{rec}");
    let m: Vec<Vec<f64>> = serde_json::from_value(rec["pose_world"].clone()).expect("4x4");
    let r = e3pose_core::nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    assert!(m.iter().flatten().all(|v| v.is_finite()));
    assert!((r.transpose() * r - e3pose_core::nalgebra::Matrix3::identity()).norm() < 1e-6);
    assert!((r.determinant() - 1.0).abs() < 1e-6);
    assert_eq!(m[3], vec![0.0, 0.0, 0.0, 1.0]);
    let v: Vec<Vec<f64>> = serde_json::from_value(rec["pose_voxel"].clone()).expect("4x4");
    assert!(v.iter().flatten().all(|x| x.is_finite()));
    assert!(rec["timings_ms"]["total"].as_f64().expect("timing") > 0.0);

    let csv = e3pose(&[
        "estimate",
        "--format",
        "csv",
        "--model",
        b.to_str().expect("utf8"),
        navigator().to_str().expect("utf8"),
    ]);
    assert!(csv.status.success());
    let text = String::from_utf8(csv.stdout).expect("utf8");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(lines[0].split(',').count(), lines[1].split(',').count());
}

#[test]
fn corrupt_and_absurd_inputs_fail_clearly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let b = bundle(dir.path(), permissive);
    let truncated = dir.path().join("truncated.nii.gz");
    let bytes = std::fs::read(navigator()).expect("fixture");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    let garbage = dir.path().join("garbage.nii");
    std::fs::write(&garbage, vec![7u8; 500]).expect("write");
    let missing = dir.path().join("missing.nii");
    for (file, needle) in [
        (&truncated, "gzip"),
        (&garbage, "sizeof_hdr"),
        (&missing, "missing.nii"),
    ] {
        let out = e3pose(&[
            "estimate",
            "--model",
            b.to_str().expect("utf8"),
            file.to_str().expect("utf8"),
        ]);
        assert!(!out.status.success(), "{} must fail", file.display());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{}: {err}", file.display());
    }
    // A bundle whose weights are cut short is refused before anything runs.
    let broken = bundle(dir.path(), |_| {});
    let w = std::fs::read(broken.join("weights.safetensors")).expect("weights");
    std::fs::write(broken.join("weights.safetensors"), &w[..w.len() - 100]).expect("truncate");
    let out = e3pose(&[
        "estimate",
        "--model",
        broken.to_str().expect("utf8"),
        navigator().to_str().expect("utf8"),
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("model bundle"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
