//! The shipped default model (`models/default`) loads in the engine and finds
//! the brain of a committed simulated navigator.
//!
//! The navigator was written by
//! `e3pose-sim navigator --ga 30 --seed 7 --voxel 6 --image docs/examples/navigator-ga30-6mm.nii.gz`,
//! which printed the true head origin (brain centre of mass) below. The
//! default model is a preview whose rotation is untrained (see its model
//! card), so only the translation is held to a tolerance here; the rotation
//! must at least be a proper rotation.

use std::path::PathBuf;
use std::process::Command;

const TRUE_CENTRE_LPS_MM: [f64; 3] = [-2.742, -17.097, -1.284];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn default_model_estimates_the_example_navigator() {
    let out = Command::new(env!("CARGO_BIN_EXE_e3pose"))
        .args(["estimate", "--backend", "cpu", "--model"])
        .arg(root().join("models/default"))
        .arg(root().join("docs/examples/navigator-ga30-6mm.nii.gz"))
        .output()
        .expect("run e3pose");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "estimate failed: {stderr}");
    let records: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON records");
    let rec = &records[0];
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("models/default/manifest.json")).expect("manifest"),
    )
    .expect("manifest JSON");
    assert_eq!(rec["model_id"], manifest["model_id"]);
    assert_ne!(rec["status"], "ERROR", "{rec}");
    let centre: Vec<f64> = rec["brain_centre_lps_mm"]
        .as_array()
        .expect("centre")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    let err = centre
        .iter()
        .zip(TRUE_CENTRE_LPS_MM)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        err < 6.0,
        "brain centre {centre:?} is {err:.1} mm from the truth"
    );
    let pose = rec["pose_world"].as_array().expect("pose");
    let r: Vec<Vec<f64>> = pose[..3]
        .iter()
        .map(|row| {
            row.as_array().expect("row")[..3]
                .iter()
                .map(|v| v.as_f64().expect("f64"))
                .collect()
        })
        .collect();
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((dot - want).abs() < 1e-6, "rotation not orthonormal: {r:?}");
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    assert!((det - 1.0).abs() < 1e-6, "det {det}");
}

/// `e3cnn.output_convention.rotation` picks the rule that turns the three
/// axes into a rotation; a name the server does not know refuses the bundle.
#[test]
fn the_rotation_rule_comes_from_the_manifest() {
    use e3pose_core::RotationRule;
    use e3pose_kernels::BackendKind;
    use e3pose_server::model::{Model, ModelError};

    let src = root().join("models/default");
    let with_manifest = |edit: &dyn Fn(&mut serde_json::Value)| {
        let dir = tempfile::tempdir().expect("temp dir");
        std::fs::copy(
            src.join("weights.safetensors"),
            dir.path().join("weights.safetensors"),
        )
        .expect("copy weights");
        let text = std::fs::read_to_string(src.join("manifest.json")).expect("manifest");
        let mut m: serde_json::Value = serde_json::from_str(&text).expect("manifest JSON");
        edit(&mut m);
        std::fs::write(dir.path().join("manifest.json"), m.to_string()).expect("write manifest");
        let loaded = Model::load(dir.path(), BackendKind::Cpu);
        (dir, loaded)
    };
    let with_rule = |rule: Option<&str>| {
        with_manifest(&|m| {
            let conv = m["e3cnn"]["output_convention"]
                .as_object_mut()
                .expect("output_convention object");
            match rule {
                Some(r) => conv.insert("rotation".into(), r.into()),
                None => conv.remove("rotation"),
            };
        })
    };
    let rule = |r: Option<&str>| {
        with_rule(r)
            .1
            .expect("bundle loads")
            .preprocess
            .rotation_rule
    };
    assert_eq!(rule(None), RotationRule::SvdPseudovectorSign);
    assert_eq!(
        rule(Some("svd_pseudovector_sign")),
        RotationRule::SvdPseudovectorSign
    );
    assert_eq!(
        rule(Some("svd_cross_vectors")),
        RotationRule::SvdCrossVectors
    );
    match with_rule(Some("svd")).1 {
        Err(ModelError::Unsupported { what, .. }) => {
            assert!(what.contains("rotation rule \"svd\""), "{what}")
        }
        other => panic!("an unknown rule must refuse the bundle, got {other:?}"),
    }
    // A convention that is not an object cannot name a rule: refused, not defaulted.
    match with_manifest(&|m| m["e3cnn"]["output_convention"] = "svd_cross_vectors".into()).1 {
        Err(ModelError::Unsupported { what, .. }) => {
            assert!(what.contains("not an object"), "{what}")
        }
        other => panic!("a non-object convention must refuse the bundle, got {other:?}"),
    }
}
