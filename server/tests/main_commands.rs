//! The README's main command, `e3pose demo`, and `e3pose bench`, run as a
//! user runs them (the built binary, the shipped model): what they print and
//! what they leave behind.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn demo_runs_a_short_stack_and_keeps_its_summary_recording_and_scan_json() {
    let out = tempfile::tempdir().expect("tmp");
    let run = Command::new(env!("CARGO_BIN_EXE_e3pose"))
        .current_dir(root())
        .args(["demo", "--backend", "cpu", "--slices", "3", "--out"])
        .arg(out.path())
        .output()
        .expect("e3pose demo runs");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // The printed table: one row per slice, then the summary against motion-blind.
    assert!(
        stdout.contains("slices 3 (0 without a prescription)"),
        "{stdout}"
    );
    assert!(
        stdout.contains("closed loop") && stdout.contains("motion-blind"),
        "{stdout}"
    );

    let scan: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.path().join("scan.json")).expect("scan.json"),
    )
    .expect("scan.json is JSON");
    assert_eq!(scan["summary"]["slices"], 3);
    let stack = &scan["stacks"][0];
    assert_eq!(stack["model_id"], "e3pose-light-sim-preview-4");
    let slices = stack["slices"].as_array().expect("slices");
    assert_eq!(slices.len(), 3);
    for (k, s) in slices.iter().enumerate() {
        assert_eq!(s["index"], k as u64);
        let status = s["status"].as_str().expect("status");
        assert!(
            ["OK", "LOW_CONFIDENCE", "FALLBACK", "ERROR"].contains(&status),
            "{status}"
        );
        assert!(s["latency_ms"].as_f64().expect("latency") > 0.0);
        // A slice with a prescription is scored against the true head.
        assert_eq!(s["prescription"].is_null(), s["obliqueness_deg"].is_null());
    }
    // The recording it names is a complete MCAP file: magic at both ends.
    let recording = PathBuf::from(stack["recording"].as_str().expect("recording"));
    assert!(recording.starts_with(out.path()), "{}", recording.display());
    let bytes = std::fs::read(&recording).expect("recording");
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    assert!(
        bytes.starts_with(MAGIC) && bytes.ends_with(MAGIC),
        "not a finished MCAP file"
    );
    let png = std::fs::read(out.path().join("trajectory.png")).expect("trajectory.png");
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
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
