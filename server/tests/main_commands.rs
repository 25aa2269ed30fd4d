//! `e3pose bench`, run as a user runs it (the built binary, the shipped
//! model): what it prints. (The README's main command, the demo, is
//! `e3pose-lab`'s: lab/tests/demo.rs.)

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn bench_times_every_stage_with_and_without_the_confidence() {
    let run = Command::new(env!("CARGO_BIN_EXE_e3pose"))
        .current_dir(root())
        .args(["bench", "--backend", "cpu", "--warmup", "0", "--reps", "1"])
        .arg("server/tests/fixtures/heldout-6mm/images/sim000001.nii.gz")
        .output()
        .expect("e3pose bench runs");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains("1 reps (0 failed)"), "{stdout}");
    for stage in [
        "preprocess",
        "segment",
        "crop",
        "rotate",
        "confidence",
        "total",
    ] {
        assert!(
            stdout.lines().any(|l| l.starts_with(stage)),
            "no {stage} line: {stdout}"
        );
    }
    // The shipped bundle runs the eye stage, so the interleaved run without it is there.
    assert!(
        stdout.contains("without the eye stage e3pose-eyes-light-sim-preview-1 (interleaved)"),
        "{stdout}"
    );
    let json = stdout
        .lines()
        .find(|l| l.starts_with('{'))
        .expect("the JSON report line");
    let report: serde_json::Value = serde_json::from_str(json).expect("JSON");
    assert_eq!(report["reps"], 1);
    assert_eq!(report["failures"], 0);
    let ratio = report["confidence_cost_ratio"].as_f64().expect("ratio");
    assert!(ratio.is_finite() && ratio > 0.0, "{ratio}");
}
