//! The files in deploy/ that are not Rust: the systemd unit passes
//! `systemd-analyze verify` (with the built binary in ExecStart, since the
//! verifier checks the command exists), and the install script is
//! shellcheck-clean. Both tools are Debian packages that .ci/run installs;
//! a missing tool fails the test rather than skipping it.

use std::path::{Path, PathBuf};
use std::process::Command;

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn tool(name: &str) -> Command {
    let found = Command::new("sh")
        .args(["-c", &format!("command -v {name}")])
        .output()
        .expect("sh");
    assert!(
        found.status.success(),
        "{name} is not installed (Debian package: {}); .ci/run installs it",
        if name == "systemd-analyze" {
            "systemd"
        } else {
            name
        }
    );
    Command::new(name)
}

#[test]
fn the_systemd_unit_verifies() {
    let unit = std::fs::read_to_string(deploy().join("e3pose.service")).expect("unit");
    const INSTALLED: &str = "ExecStart=/usr/local/bin/e3pose ";
    assert!(
        unit.contains(INSTALLED),
        "ExecStart names the installed binary"
    );
    for key in [
        "User=e3pose",
        "Restart=on-failure",
        "StartLimitBurst=",
        "MemoryMax=",
        "LimitNOFILE=",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "ProtectHome=yes",
        "PrivateTmp=yes",
        "ReadWritePaths=/var/lib/e3pose/recordings",
        "CapabilityBoundingSet=\n",
        "RestrictAddressFamilies=",
        "SystemCallFilter=@system-service",
        "DeviceAllow=char-drm rw",
        "DeviceAllow=/dev/nvidiactl rw",
    ] {
        assert!(unit.contains(key), "the unit lacks {key:?}");
    }
    let tmp = tempfile::tempdir().expect("tempdir");
    let path = tmp.path().join("e3pose.service");
    let exe = env!("CARGO_BIN_EXE_e3pose");
    std::fs::write(&path, unit.replace(INSTALLED, &format!("ExecStart={exe} "))).expect("write");
    let out = tool("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .expect("run systemd-analyze");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "systemd-analyze verify failed:\n{stderr}"
    );
    // Unknown keys and bad values are only warnings (exit 0): refuse them too.
    let about_ours: Vec<&str> = stderr.lines().filter(|l| l.contains("e3pose")).collect();
    assert!(
        about_ours.is_empty(),
        "systemd-analyze warned:\n{}",
        about_ours.join("\n")
    );
}

#[test]
fn the_install_script_is_shellcheck_clean() {
    let out = tool("shellcheck")
        .arg(deploy().join("install.sh"))
        .output()
        .expect("run shellcheck");
    assert!(
        out.status.success(),
        "shellcheck:\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

/// The installer turns the example configuration into the site one by
/// rewriting a few lines; each must still be there to rewrite.
#[test]
fn the_lines_the_installer_rewrites_exist() {
    let example = std::fs::read_to_string(deploy().join("e3pose.toml")).expect("example");
    let script = std::fs::read_to_string(deploy().join("install.sh")).expect("script");
    for line in [
        "dir = \"models/default\"",
        "dir = \"recordings\"",
        "# token_file = \"/etc/e3pose/token\"",
    ] {
        assert!(
            example.lines().any(|l| l == line),
            "e3pose.toml lacks {line:?}"
        );
    }
    assert!(script.contains("token_file = \"/etc/e3pose/token\""));
}

/// The installer's model step, run on its own against a scratch root (the
/// step's text with `/opt/e3pose` moved there and without the ownership
/// flags): what it installs must be a bundle the server loads whole, with its
/// calibration and the eye stage that calibration names. (It once copied the
/// networks only, and the installed server ran uncalibrated.)
#[test]
fn the_installed_model_is_the_whole_bundle() {
    let script = std::fs::read_to_string(deploy().join("install.sh")).expect("script");
    let start = script.find("step \"model bundle\"").expect("model step");
    let end = start
        + script[start..]
            .find("echo \"    current model")
            .expect("its end");
    let scratch = tempfile::tempdir().expect("tmp");
    let opt = scratch.path().join("opt");
    std::fs::create_dir_all(opt.join("models")).expect("mkdir");
    let step = script[start..end]
        .replace("/opt/e3pose", &opt.display().to_string())
        .replace("-o root -g root ", "");
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default");
    let run = |what: &str| {
        let out = Command::new("bash")
            .args(["-euo", "pipefail", "-c"])
            .arg(format!(
                "step() {{ :; }}\nmodel={}\n{step}",
                model.display()
            ))
            .output()
            .expect("bash");
        assert!(
            out.status.success(),
            "{what}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run("first install");
    run("the same bundle again");
    let current = opt.join("models/current");
    let installed = std::fs::canonicalize(&current).expect("current links to a version");
    let versions = std::fs::read_dir(opt.join("models"))
        .expect("models")
        .filter(|e| e.as_ref().is_ok_and(|e| e.path() != current))
        .count();
    assert_eq!(
        versions, 1,
        "a second run of the same bundle adds no version"
    );
    let loaded = e3pose_engine::model::Model::load(&current, e3pose_kernels::BackendKind::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", installed.display()));
    assert!(
        loaded.preprocess.calibration.is_some(),
        "the installed bundle lost its confidence calibration"
    );
    let shipped = e3pose_engine::model::Model::load(&model, e3pose_kernels::BackendKind::Cpu)
        .expect("shipped");
    assert_eq!(loaded.preprocess, shipped.preprocess);
    assert_eq!(
        loaded.eye_stage.as_ref().map(|s| s.model_id().to_owned()),
        shipped.eye_stage.as_ref().map(|s| s.model_id().to_owned())
    );
}
