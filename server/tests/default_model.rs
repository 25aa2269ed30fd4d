//! The shipped default model (`models/default`) through `e3pose estimate`.
//!
//! On the example navigator in `docs/examples`, written by
//! `e3pose-sim navigator --ga 30 --seed 7 --voxel 6 --image docs/examples/navigator-ga30-6mm.nii.gz`,
//! the brain centre must be within 6 mm of the true head origin (which that
//! command printed; its rotation was not recorded) and the rotation must be
//! proper. The rotation itself is checked on the committed held-out
//! navigators (`tests/fixtures/heldout-6mm`), against the Python
//! evaluation's `reference.json` and the truth in `poses.csv`: here on
//! three of them through the CLI's JSON, and on all of them, with the raw
//! network outputs and the brain masks, in `shipped_model_reference.rs`.

use std::path::PathBuf;
use std::process::Command;

use e3pose_core::nalgebra::{Matrix3, Rotation3, Vector3};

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

/// `e3pose estimate` on three committed held-out navigators: a good one
/// (the golden's), a 169° failure (sim000015: the network's answer, wrong as
/// it is, is still Python's) and the one without a brain found (sim000094).
/// Each `pose_voxel` rotation must be within 0.5° of the Python evaluation's,
/// and its error against the truth within 0.5° of Python's; the navigator
/// without a brain must be an ERROR that says so (and fail the command).
#[test]
fn default_model_gives_the_python_rotation_on_committed_navigators() {
    let fixture = root().join("server/tests/fixtures/heldout-6mm");
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture.join("reference.json")).expect("reference.json"),
    )
    .expect("reference JSON");
    let golden = reference["golden"]["frame_id"]
        .as_str()
        .expect("golden frame");
    let ids = [golden, "sim000015", "sim000094"];
    let out = Command::new(env!("CARGO_BIN_EXE_e3pose"))
        .args([
            "estimate",
            "--backend",
            "cpu",
            "--format",
            "json",
            "--model",
        ])
        .arg(root().join("models/default"))
        .args(ids.map(|id| fixture.join(format!("images/{id}.nii.gz"))))
        .output()
        .expect("run e3pose");
    // One file fails (no brain): the exit status says so, the records are all there.
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "sim000094 must fail: {stderr}");
    assert!(
        stderr.contains("sim000094.nii.gz: no brain found"),
        "{stderr}"
    );
    let records: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON records");
    let records = records.as_array().expect("records");
    assert_eq!(records.len(), ids.len(), "one record per file");
    let csv = std::fs::read_to_string(fixture.join("poses.csv")).expect("poses.csv");
    let m3 = |v: &serde_json::Value| {
        let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).expect("matrix rows");
        Matrix3::from_fn(|i, j| rows[i][j])
    };
    let angle = |a: &Matrix3<f64>, b: &Matrix3<f64>| {
        (((a.transpose() * b).trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    };
    for (rec, id) in records.iter().zip(ids) {
        assert!(
            rec["file"]
                .as_str()
                .expect("file")
                .ends_with(&format!("{id}.nii.gz")),
            "{rec}"
        );
        let py = reference["frames"]
            .as_array()
            .expect("frames")
            .iter()
            .find(|f| f["frame_id"] == id)
            .expect("frame in reference.json");
        if py["status"] == "no_brain" {
            assert_eq!(rec["status"], "ERROR", "{id}: {rec}");
            assert!(
                rec["reason"].as_str().expect("reason").contains("no brain"),
                "{id}: {rec}"
            );
            continue;
        }
        assert_ne!(rec["status"], "ERROR", "{id}: {rec}");
        // pose_voxel: head frame (mm) -> voxel indices; its columns, made
        // unit, are the head axes in index space
        let pv: Vec<Vec<f64>> = serde_json::from_value(rec["pose_voxel"].clone()).expect("4x4");
        let mut r = Matrix3::from_fn(|i, j| pv[i][j]);
        for mut c in r.column_iter_mut() {
            c /= c.norm();
        }
        let d = angle(&r, &m3(&py["rotation_index"]));
        assert!(d <= 0.5, "{id}: rotation {d:.3}° from Python's");
        // the truth: M = Rz·Ry·Rx of the row's Euler angles (index axes)
        let row: Vec<f64> = csv
            .lines()
            .find(|l| l.starts_with(&format!("{id},")))
            .expect("poses.csv row")
            .split(',')
            .skip(1)
            .take(3)
            .map(|v| v.parse::<f64>().expect("angle").to_radians())
            .collect();
        let truth = Rotation3::from_axis_angle(&Vector3::z_axis(), row[2])
            * Rotation3::from_axis_angle(&Vector3::y_axis(), row[1])
            * Rotation3::from_axis_angle(&Vector3::x_axis(), row[0]);
        let err = angle(&r, truth.matrix());
        let want = py["rotation_error_deg"].as_f64().expect("error");
        assert!(
            (err - want).abs() <= 0.5,
            "{id}: {err:.2}° from the truth, Python {want:.2}°"
        );
    }
}

/// `e3cnn.output_convention.rotation` picks the rule that turns the three
/// axes into a rotation; a name the server does not know refuses the bundle.
#[test]
fn the_rotation_rule_comes_from_the_manifest() {
    use e3pose_core::RotationRule;
    use e3pose_engine::model::{Model, ModelError};
    use e3pose_kernels::BackendKind;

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
    // The manifest reader refuses both, naming what was wrong, before any
    // weights are touched.
    let refused = |loaded: Result<Model, ModelError>| match loaded {
        Err(ModelError::Bundle { source, .. }) => source.to_string(),
        other => panic!("the bundle must be refused, got {other:?}"),
    };
    let why = refused(with_rule(Some("svd")).1);
    assert!(
        why.contains("rotation rule \"svd\" is not known")
            && why.contains("svd_pseudovector_sign, svd_cross_vectors"),
        "{why}"
    );
    // A convention that is not an object cannot name a rule: refused, not defaulted.
    let why =
        refused(with_manifest(&|m| m["e3cnn"]["output_convention"] = "svd_cross_vectors".into()).1);
    assert!(why.contains("is not an object"), "{why}");
}
