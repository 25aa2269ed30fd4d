//! The README's main command, `e3pose-lab demo`, run as a user runs it (the
//! built binary, the shipped model): what it prints and what it leaves behind.

use std::path::PathBuf;
use std::process::Command;

use e3pose_proto::convert::status_name;
use e3pose_proto::v1;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn demo_runs_a_short_stack_and_keeps_its_summary_recording_and_scan_json() {
    let out = tempfile::tempdir().expect("tmp");
    let run = Command::new(env!("CARGO_BIN_EXE_e3pose-lab"))
        .current_dir(root())
        .args(["demo", "--backend", "cpu", "--slices", "3", "--out"])
        .arg(out.path())
        .output()
        .expect("e3pose-lab demo runs");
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
        // The shipped model finds a pose on every demo navigator; the one
        // ERROR a working server may send here is a navigator shed
        // unestimated under load (this test can share two cores with the
        // rest of the suite) before the session had a pose to fall back on.
        let reason = s["reason"].as_str().expect("reason");
        assert!(
            status != "ERROR"
                || reason.starts_with("deadline")
                || reason.starts_with("server overloaded"),
            "slice {k}: ERROR that was not shed: {reason}"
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
    // Read through: one /navigator and one /prescription per slice, in index
    // order, and the prescriptions are what scan.json says the client got.
    let session = stack["session_id"].as_str().expect("session_id");
    let (mut navigators, mut prescriptions) = (Vec::new(), Vec::new());
    let (mut started, mut ended) = (Vec::new(), Vec::new());
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        match m.channel.topic.as_str() {
            "/navigator" => navigators.push(decode::<v1::Navigator>(&m.data)),
            "/prescription" => prescriptions.push(decode::<v1::Prescription>(&m.data)),
            "/session" => started.push(decode::<v1::SessionStarted>(&m.data)),
            "/session_end" => ended.push(decode::<v1::SessionEnded>(&m.data)),
            _ => {}
        }
    }
    assert_eq!(started.len(), 1);
    assert_eq!(started[0].session_id, session);
    assert_eq!(
        started[0].model_id,
        stack["model_id"].as_str().expect("model")
    );
    assert_eq!(ended.len(), 1);
    assert_eq!((ended[0].navigators, ended[0].prescriptions), (3, 3));
    assert_eq!(navigators.len(), slices.len(), "one /navigator per slice");
    assert_eq!(
        prescriptions.len(),
        slices.len(),
        "one /prescription per slice"
    );
    for (k, n) in navigators.iter().enumerate() {
        assert_eq!((n.session_id.as_str(), n.index), (session, k as u32));
    }
    for ((k, p), s) in prescriptions.iter().enumerate().zip(slices) {
        assert_eq!((p.session_id.as_str(), p.index), (session, k as u32));
        assert_eq!(
            status_name(p.status),
            s["status"].as_str().expect("status"),
            "slice {k}: {}",
            p.reason
        );
        assert_eq!(p.reason, s["reason"].as_str().expect("reason"), "slice {k}");
        // a recorded plane exactly when scan.json has a prescription, and
        // the same plane (centre and normal)
        assert_eq!(
            p.next_plane.is_some(),
            !s["prescription"].is_null(),
            "slice {k}"
        );
        if let Some(plane) = &p.next_plane {
            let xyz = |v: &Option<v1::Vec3>| {
                let v = v.as_ref().expect("vector");
                [v.x, v.y, v.z]
            };
            for (key, recorded) in [
                ("origin", xyz(&plane.origin)),
                ("normal", xyz(&plane.normal)),
            ] {
                let reported: Vec<f64> = s["prescription"][key]
                    .as_array()
                    .expect(key)
                    .iter()
                    .map(|c| c.as_f64().expect("coordinate"))
                    .collect();
                assert_eq!(reported.len(), 3, "slice {k} {key}");
                for (a, b) in recorded.iter().zip(&reported) {
                    assert!(
                        (a - b).abs() < 1e-9,
                        "slice {k} {key}: {recorded:?} vs {reported:?}"
                    );
                }
            }
        }
    }
    let png = std::fs::read(out.path().join("trajectory.png")).expect("trajectory.png");
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
    // four panels of plotters charts, not blank
    let mut reader = png::Decoder::new(std::io::Cursor::new(png))
        .read_info()
        .expect("png header");
    let mut pixels = vec![0; reader.output_buffer_size().expect("size")];
    let info = reader.next_frame(&mut pixels).expect("png frame");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    assert!(info.width >= 1000 && info.height >= 4 * 250, "{info:?}");
    pixels.truncate(info.buffer_size());
    let inked = pixels
        .chunks_exact(3)
        .filter(|p| *p != [255, 255, 255])
        .count();
    assert!(inked > pixels.len() / 3 / 100, "trajectory.png is blank");
}

fn decode<M: prost::Message + Default>(data: &[u8]) -> M {
    M::decode(data).expect("a recorded message decodes")
}
