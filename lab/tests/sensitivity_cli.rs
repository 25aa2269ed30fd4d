//! `e3pose-lab sensitivity` end to end on a handful of navigators with the
//! shipped model: the JSON has every point, method and navigator, failures
//! add up, and the figures are PNGs. Bad parameters fail with a message.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// One successful small run on the shipped model: `extra` flags (another
/// model, an eye stage), then `--per-point`, `--voxel-mm`, one orientation
/// bin and `--lesion-mm`. Returns the output folder, stdout and the JSON.
fn small_run(
    extra: &[&std::ffi::OsStr],
    per_point: &str,
    voxel_mm: &str,
    lesion_mm: &str,
) -> (tempfile::TempDir, String, serde_json::Value) {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_e3pose-lab"))
        .args(["sensitivity", "--backend", "cpu", "--model"])
        .arg(root().join("models/default"))
        .args(extra)
        .arg("--out")
        .arg(dir.path())
        .args(["--per-point", per_point, "--voxel-mm", voxel_mm])
        .args(["--orientation-bins", "1", "--lesion-mm", lesion_mm])
        .output()
        .expect("run e3pose-lab");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sensitivity failed: {stderr}");
    let text = std::fs::read_to_string(dir.path().join("sensitivity.json")).expect("json");
    let report = serde_json::from_str(&text).expect("valid JSON");
    (
        dir,
        String::from_utf8_lossy(&out.stdout).into_owned(),
        report,
    )
}

fn manifest_of(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).expect("manifest"))
        .expect("manifest JSON")
}

#[test]
fn a_small_run_writes_the_report_with_the_expected_structure() {
    let (dir, stdout, r) = small_run(&[], "2", "6", "0,30");
    assert!(stdout.contains("### Voxel size"), "{stdout}");
    assert_eq!(r["per_point"], 2);
    assert_eq!(r["landmark_model_id"], r["model_id"]);
    let methods: Vec<&str> = r["methods"]
        .as_array()
        .expect("methods")
        .iter()
        .map(|m| m.as_str().expect("name"))
        .collect();
    assert_eq!(
        methods,
        ["e3pose", "motion_blind", "landmark_unet", "landmark_oracle"]
    );
    // 6 mm with and without the band, one orientation bin, lesions 0 and 30 mm
    let points = r["points"].as_array().expect("points");
    let studies: Vec<&str> = points
        .iter()
        .map(|p| p["study"].as_str().expect("study"))
        .collect();
    assert_eq!(
        studies,
        [
            "voxel_size",
            "voxel_size",
            "orientation",
            "lesion",
            "lesion"
        ]
    );
    assert_eq!(
        points[2]["orientation_bin"],
        serde_json::json!([0.0, 180.0])
    );
    let navs = r["navigators"].as_array().expect("navigators");
    for (i, p) in points.iter().enumerate() {
        assert_eq!(p["index"], i as u64);
        let ms = p["methods"].as_array().expect("methods");
        assert_eq!(ms.len(), 4);
        let here: Vec<&serde_json::Value> =
            navs.iter().filter(|n| n["point"] == i as u64).collect();
        assert_eq!(here.len(), 2, "point {i}: two navigators");
        for (m, name) in ms.iter().zip(&methods) {
            assert_eq!(m["method"], *name, "{m}");
            assert_eq!(m["n"], 2, "{m}");
            // The summary recomputed from this point's navigators: the
            // failures counted, the statistics over the others.
            let errors: Vec<Option<f64>> = here
                .iter()
                .map(|n| {
                    let o = n["outcomes"]
                        .as_array()
                        .expect("outcomes")
                        .iter()
                        .find(|o| o["method"] == *name)
                        .expect("method present");
                    o["error_deg"].as_f64()
                })
                .collect();
            let mut ok: Vec<f64> = errors.iter().flatten().copied().collect();
            ok.sort_by(f64::total_cmp);
            assert_eq!(m["failures"], (errors.len() - ok.len()) as u64, "{m}");
            // statistics exactly when something succeeded
            assert_eq!(m["mean_deg"].is_null(), ok.is_empty(), "{m}");
            assert_eq!(m["sd_deg"].is_null(), ok.is_empty(), "{m}");
            assert_eq!(m["median_deg"].is_null(), ok.is_empty(), "{m}");
            if ok.is_empty() {
                continue;
            }
            let k = ok.len() as f64;
            let mean = ok.iter().sum::<f64>() / k;
            // sample sd (n - 1), 0 for a single value; median of 1 or 2 values
            let sd = if ok.len() == 1 {
                0.0
            } else {
                (ok.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (k - 1.0)).sqrt()
            };
            let median = if ok.len() % 2 == 1 {
                ok[ok.len() / 2]
            } else {
                (ok[ok.len() / 2 - 1] + ok[ok.len() / 2]) / 2.0
            };
            for (key, want) in [("mean_deg", mean), ("sd_deg", sd), ("median_deg", median)] {
                let got = m[key].as_f64().expect(key);
                assert!(
                    (got - want).abs() <= 1e-9 * want.abs().max(1.0),
                    "point {i} {name} {key}: {got} vs {want} from {ok:?}"
                );
            }
        }
        // motion-blind never fails: it does not look at the image
        assert_eq!(ms[1]["failures"], 0);
    }
    // The lesion points' mean drawn diameter is their navigators' mean: 0 mm
    // exactly where no lesion was asked for; the other studies have none.
    for (i, p) in points.iter().enumerate() {
        let drawn: Vec<f64> = navs
            .iter()
            .filter(|n| n["point"] == i as u64)
            .map(|n| n["effective_lesion_mm"].as_f64().expect("drawn lesion"))
            .collect();
        match p["study"].as_str() {
            Some("lesion") => {
                let got = p["effective_lesion_mm_mean"].as_f64().expect("lesion");
                let want = drawn.iter().sum::<f64>() / drawn.len() as f64;
                assert!((got - want).abs() <= 1e-9 * want.max(1.0), "{p}: {drawn:?}");
            }
            _ => assert!(p["effective_lesion_mm_mean"].is_null(), "{p}"),
        }
    }
    assert_eq!(points[3]["effective_lesion_mm_mean"], 0.0);
    assert!(
        points[4]["effective_lesion_mm_mean"]
            .as_f64()
            .expect("lesion")
            > 0.0
    );
    assert_eq!(navs.len(), 5 * 2);
    for n in navs {
        let outcomes = n["outcomes"].as_array().expect("outcomes");
        assert_eq!(outcomes.len(), 4);
        for o in outcomes {
            // an error or a reason, never both, never neither
            assert_ne!(o["error_deg"].is_null(), o["failure"].is_null(), "{o}");
        }
        let seed = n["phantom_seed"].as_u64().expect("seed");
        assert!((800_000..800_002).contains(&seed));
    }
    let figures = [
        "error_vs_voxel_size.png",
        "error_vs_orientation.png",
        "error_vs_lesion_size.png",
    ];
    for png in figures {
        let bytes = std::fs::read(dir.path().join(png)).expect("figure");
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
        let (w, h, pixels) = decode_rgb(&dir.path().join(png));
        assert!(w >= 1000 && h >= 700, "{png}: {w}x{h}");
        let inked = pixels
            .chunks_exact(3)
            .filter(|p| *p != [255, 255, 255])
            .count();
        assert!(inked > pixels.len() / 3 / 100, "{png} is blank");
    }
    assert!(dir.path().join("sensitivity.md").exists());
    // --replot draws the same figures from the JSON alone, and nothing else
    let again = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_e3pose-lab"))
        .args(["sensitivity", "--replot"])
        .arg(dir.path().join("sensitivity.json"))
        .arg("--out")
        .arg(again.path())
        .output()
        .expect("run e3pose-lab");
    assert!(
        out.status.success(),
        "replot failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for png in figures {
        assert_eq!(
            decode_rgb(&again.path().join(png)),
            decode_rgb(&dir.path().join(png)),
            "{png} replotted"
        );
    }
    assert!(!again.path().join("sensitivity.json").exists());
    assert!(!again.path().join("sensitivity.md").exists());
}

/// An 8-bit RGB PNG's width, height and pixels.
fn decode_rgb(path: &std::path::Path) -> (u32, u32, Vec<u8>) {
    let file = std::fs::File::open(path).expect("open png");
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .expect("png header");
    let mut buf = vec![0; reader.output_buffer_size().expect("size")];
    let info = reader.next_frame(&mut buf).expect("png frame");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// With `--landmark-model` the baseline's masks come from the second bundle
/// (here the untrained golden fixture, whose U-Net finds no brain), while
/// E(3)-Pose still runs on `--model`.
#[test]
fn a_landmark_model_supplies_the_baseline_masks_only() {
    let tiny = root().join("train/fixtures/golden/tiny");
    let (dir, _, r) = small_run(
        &["--landmark-model".as_ref(), tiny.as_os_str()],
        "1",
        "6",
        "0",
    );
    let manifest = manifest_of(&tiny);
    assert_eq!(r["landmark_model_id"], manifest["model_id"]);
    assert_ne!(r["landmark_model_id"], r["model_id"]);
    let markdown = std::fs::read_to_string(dir.path().join("sensitivity.md")).expect("md");
    assert!(
        markdown.contains("uses the brain and eye masks of"),
        "{markdown}"
    );
    let navigators = r["navigators"].as_array().expect("navigators");
    assert_eq!(navigators.len(), 4);
    for n in navigators {
        let outcome = |m: &str| {
            n["outcomes"]
                .as_array()
                .expect("outcomes")
                .iter()
                .find(|o| o["method"] == m)
                .cloned()
                .expect("method present")
        };
        assert!(outcome("e3pose")["error_deg"].is_number(), "{n}");
        // the shipped model's own masks would fail on the eyes instead
        let failure = outcome("landmark_unet")["failure"]
            .as_str()
            .map(str::to_owned);
        assert!(
            failure
                .as_deref()
                .is_some_and(|f| f.contains("no brain found")),
            "{n}"
        );
    }
}

#[test]
fn a_missing_landmark_model_is_named_in_the_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_e3pose-lab"))
        .args([
            "sensitivity",
            "--backend",
            "cpu",
            "--per-point",
            "1",
            "--model",
        ])
        .arg(root().join("models/default"))
        .args(["--landmark-model", "/nonexistent/bundle"])
        .args(["--out", "/nonexistent/never-written"])
        .output()
        .expect("run e3pose-lab");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("--landmark-model"), "{stderr}");
}

#[test]
fn malformed_parameters_fail_with_a_message_not_a_panic() {
    for args in [
        &["--per-point", "0"][..],
        &["--voxel-mm", "6,nan"],
        &["--voxel-mm", "40"],
        &["--orientation-bins", "0"],
        &["--lesion-mm=-5"],
        &["--per-point", "many"],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_e3pose-lab"))
            .args([
                "sensitivity",
                "--backend",
                "cpu",
                "--out",
                "/nonexistent/never-written",
            ])
            .args(args)
            .output()
            .expect("run e3pose-lab");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(
            stderr.contains("error"),
            "{args:?} gave no error message: {stderr}"
        );
    }
}

/// With `--eye-stage` the landmark baseline's eyes come from the shipped
/// second-stage U-Net on its 3 mm crop; the shipped pose U-Net alone finds
/// no eyes, so every landmark (U-Net) success here is the stage's.
#[test]
fn an_eye_stage_supplies_the_landmark_eyes() {
    let stage = root().join("models/default/eye-stage");
    let (dir, _, r) = small_run(&["--eye-stage".as_ref(), stage.as_os_str()], "3", "3", "0");
    let manifest = manifest_of(&stage);
    assert_eq!(r["eye_stage_id"], manifest["model_id"]);
    assert_eq!(r["landmark_model_id"], r["model_id"]);
    let markdown = std::fs::read_to_string(dir.path().join("sensitivity.md")).expect("md");
    assert!(
        markdown.contains("takes its eye mask from the eye stage"),
        "{markdown}"
    );
    let navigators = r["navigators"].as_array().expect("navigators");
    let mut found = 0;
    for n in navigators {
        let landmark = n["outcomes"]
            .as_array()
            .expect("outcomes")
            .iter()
            .find(|o| o["method"] == "landmark_unet")
            .cloned()
            .expect("landmark_unet");
        if let Some(peak) = n["eye_stage_peak_posterior"].as_f64() {
            assert!((0.0..=1.0).contains(&peak), "{n}");
        } else {
            // no peak: the first stage gave no brain to centre the crop on
            assert!(
                landmark["failure"]
                    .as_str()
                    .is_some_and(|f| f.contains("no masks")),
                "{n}"
            );
        }
        found += usize::from(landmark["error_deg"].is_number());
    }
    assert!(
        found > 0,
        "the eye stage found two eyes on none of the 3 mm navigators: {navigators:?}"
    );
}

#[test]
fn a_pose_bundle_given_as_the_eye_stage_is_refused_by_name() {
    let out = Command::new(env!("CARGO_BIN_EXE_e3pose-lab"))
        .args([
            "sensitivity",
            "--backend",
            "cpu",
            "--per-point",
            "1",
            "--model",
        ])
        .arg(root().join("models/default"))
        .arg("--eye-stage")
        .arg(root().join("models/default"))
        .args(["--out", "/nonexistent/never-written"])
        .output()
        .expect("run e3pose-lab");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("--eye-stage"), "{stderr}");
    assert!(stderr.contains("e3pose-eye-stage"), "{stderr}");
}
