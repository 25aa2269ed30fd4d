//! Behaviour across the re-partition (issue 32): a session recorded by the
//! daemon as it was before the engine/lab split and the domain replies
//! (`fixtures/recording/`, see its README) replays in-process with today's
//! daemon to the same prescriptions and statuses.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn a_recording_made_before_the_re_partition_replays_to_the_same_prescriptions() {
    let out = tempfile::tempdir().expect("tmp");
    let json = out.path().join("replay.json");
    let run = Command::new(env!("CARGO_BIN_EXE_e3pose"))
        .current_dir(root())
        .args([
            "replay",
            "server/tests/fixtures/recording/pre-refactor-8-slices.mcap",
            "--backend",
            "cpu",
            // The safety rules it was recorded under.
            "--config",
            "server/tests/fixtures/recording/recorded-with.toml",
            // Across CPUs (AVX-512 or AVX2) sums run in another order; the
            // statuses must not change at all.
            "--max-rot-deg",
            "0.01",
            "--max-trans-mm",
            "0.01",
            "--json",
        ])
        .arg(&json)
        .output()
        .expect("e3pose replay runs");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("report")).expect("JSON");
    assert_eq!(report["navigators"], 8, "{stdout}");
    assert_eq!(report["compared"], 8, "{stdout}");
    assert_eq!(report["failed"], 0, "{stdout}");
}
