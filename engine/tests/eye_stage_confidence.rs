//! The confidence's eye signal on the shipped bundle: its calibration names
//! the eye stage in `models/default/eye-stage`, the model loads it (or is
//! refused by name), and the stage sees the eyes where the pose U-Net, at
//! 6 mm, does not.

use std::path::{Path, PathBuf};

use e3pose_core::nifti;
use e3pose_engine::confidence::{Calibration, EYE_STAGE_DIR};
use e3pose_engine::model::{Model, ModelError};
use e3pose_engine::pipeline::{PipelineError, StageTimings, estimate_pose_with_eyes};
use e3pose_kernels::BackendKind;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn navigators() -> Vec<PathBuf> {
    let dir = root().join("server/tests/fixtures/heldout-6mm/images");
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .expect("fixture images")
        .map(|e| e.expect("entry").path())
        .collect();
    files.sort();
    files
}

fn copy(from: &Path, to: &Path, names: &[&str]) {
    std::fs::create_dir_all(to).expect("mkdir");
    for n in names {
        std::fs::copy(from.join(n), to.join(n)).expect("copy");
    }
}

const BUNDLE_FILES: [&str; 3] = ["manifest.json", "weights.safetensors", "confidence.json"];
const STAGE_FILES: [&str; 2] = ["manifest.json", "weights.safetensors"];

#[test]
fn the_shipped_bundle_runs_its_eye_stage_and_the_stage_sees_the_eyes() {
    let dir = root().join("models/default");
    let model = Model::load(&dir, BackendKind::Cpu).expect("the default model loads");
    let named = Calibration::load_from_bundle(&dir)
        .expect("calibration reads")
        .expect("the default model is calibrated")
        .eye_stage
        .expect("its calibration names an eye stage");
    let stage = model.eye_stage.as_ref().expect("the model loaded it");
    assert_eq!(stage.model_id(), named);

    let mut backend = (model.factory)().expect("backend");
    let mut eyes = model.eye_segmenter().expect("one eye network per worker");
    let files = navigators();
    assert!(files.len() >= 24, "{} fixture navigators", files.len());
    let (mut found, mut unet_found, mut no_brain, mut errors) = (0, 0, 0, Vec::new());
    for f in &files {
        let volume = nifti::read_volume(f).expect("reads");
        let mut t = StageTimings::default();
        let with = match estimate_pose_with_eyes(
            backend.as_mut(),
            Some(&mut eyes),
            &model.preprocess,
            &volume,
            &mut t,
        ) {
            Ok(e) => e,
            // The held-out set's one navigator without a brain found.
            Err(PipelineError::NoBrain(_)) => {
                no_brain += 1;
                continue;
            }
            Err(e) => panic!("{}: {e}", f.display()),
        };
        let without =
            estimate_pose_with_eyes(backend.as_mut(), None, &model.preprocess, &volume, &mut t)
                .expect("estimates");
        // The eye stage changes only the eye signals, never the pose.
        assert_eq!(with.pose, without.pose, "{}", f.display());
        let s = with.confidence.signals;
        if s.eyes_found {
            found += 1;
            errors.push(s.eye_direction_error_deg);
        }
        unet_found += usize::from(without.confidence.signals.eyes_found);
    }
    errors.sort_by(f64::total_cmp);
    let median = errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN);
    eprintln!(
        "eye stage found eyes on {found} of {}, pose U-Net on {unet_found}; median angle between the eyes and where the pose puts them {median:.1}°",
        files.len()
    );
    // The pose U-Net never reaches the eye posterior at 6 mm (why the
    // stage exists); the stage finds them on most navigators, and where it
    // does they lie where the (mostly right) pose puts them.
    assert!(no_brain <= 1, "{no_brain} navigators without a brain");
    assert_eq!(unet_found, 0);
    assert!(2 * found >= files.len(), "found on {found}");
    assert!(median < 30.0, "median eye direction error {median:.1}°");
}

#[test]
fn a_calibration_whose_eye_stage_is_missing_or_another_refuses_the_bundle() {
    let shipped = root().join("models/default");
    let tmp = tempfile::tempdir().expect("tmp");
    let bundle = tmp.path().join("bundle");
    copy(&shipped, &bundle, &BUNDLE_FILES);

    let err = Model::load(&bundle, BackendKind::Cpu).expect_err("no eye stage in the bundle");
    assert!(matches!(err, ModelError::EyeStage { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains(EYE_STAGE_DIR), "{msg}");

    let stage = bundle.join(EYE_STAGE_DIR);
    copy(&shipped.join(EYE_STAGE_DIR), &stage, &STAGE_FILES);
    let manifest = stage.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest).expect("manifest")).expect("json");
    m["model_id"] = "some-other-eye-stage".into();
    std::fs::write(&manifest, m.to_string()).expect("write");
    let err = Model::load(&bundle, BackendKind::Cpu).expect_err("another eye stage");
    let msg = err.to_string();
    assert!(
        matches!(err, ModelError::EyeStageMismatch { .. }) && msg.contains("some-other-eye-stage"),
        "{msg}"
    );

    // The same files with the shipped stage load.
    copy(&shipped.join(EYE_STAGE_DIR), &stage, &STAGE_FILES);
    let model = Model::load(&bundle, BackendKind::Cpu).expect("loads");
    assert!(model.eye_stage.is_some());
}
