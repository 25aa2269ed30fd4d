//! `e3pose check` as an operator runs it: the built binary, the shipped
//! default model, real ports and a real recording directory.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

struct Outcome {
    ok: bool,
    stdout: String,
    stderr: String,
}

impl Outcome {
    /// The line for `item`, which must be there exactly once.
    fn line(&self, item: &str) -> &str {
        let found: Vec<&str> = self
            .stdout
            .lines()
            .filter(|l| l.get(6..).is_some_and(|rest| rest.starts_with(item)))
            .collect();
        assert_eq!(
            found.len(),
            1,
            "one {item:?} line expected in:\n{}",
            self.stdout
        );
        found[0]
    }

    fn verdict(&self, item: &str) -> &str {
        &self.line(item)[..4]
    }
}

/// Runs `e3pose check` on free loopback ports (port 0) and a fresh recording
/// directory, plus `args`.
fn check(tmp: &Path, args: &[&str], env: &[(&str, &str)]) -> Outcome {
    let record = tmp.join("recordings");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_e3pose"));
    cmd.current_dir(tmp).arg("check");
    for flag in ["--grpc-listen", "--http-listen"] {
        if !args.contains(&flag) {
            cmd.args([flag, "127.0.0.1:0"]);
        }
    }
    cmd.arg("--record-dir")
        .arg(&record)
        .args(args)
        .env_remove("E3POSE_TOKEN")
        .env_remove("E3POSE_CONFIG")
        .env_remove("E3POSE_BACKEND");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run e3pose check");
    Outcome {
        ok: out.status.success(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn default_model() -> String {
    repo().join("models/default").display().to_string()
}

const ITEMS: [&str; 9] = [
    "config",
    "bearer token",
    "tls",
    "model bundle",
    "backend",
    "warm-up",
    "port listen.grpc",
    "port listen.http",
    "recordings",
];

/// The shipped model on this machine's own backend choice passes every item.
/// The budget is the configuration's maximum: this test is about the
/// checks, not the speed of a debug build on a shared machine (the real
/// budget line is exercised below and timed by hand, see docs/deployment.md).
#[test]
fn passes_with_the_default_model() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let o = check(
        tmp.path(),
        &[
            "--model",
            &default_model(),
            "--budget-ms",
            "600000",
            "--min-free-mib",
            "1",
        ],
        &[],
    );
    assert!(o.ok, "check failed:\n{}\n{}", o.stdout, o.stderr);
    for item in ITEMS {
        assert_eq!(o.verdict(item), "PASS", "{}", o.stdout);
    }
    assert!(
        o.line("warm-up").contains("budget 600000 ms"),
        "{}",
        o.stdout
    );
    assert!(
        o.stdout.contains("check: all 9 items passed"),
        "{}",
        o.stdout
    );
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(tmp.path().join("recordings"))
            .expect("created")
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o700);
    }
}

#[test]
fn a_truncated_bundle_fails_clearly() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let bundle = tmp.path().join("broken-bundle");
    std::fs::create_dir(&bundle).expect("mkdir");
    let src = repo().join("models/default");
    std::fs::copy(src.join("manifest.json"), bundle.join("manifest.json")).expect("copy");
    let weights = std::fs::read(src.join("weights.safetensors")).expect("read weights");
    std::fs::write(
        bundle.join("weights.safetensors"),
        &weights[..weights.len() / 2],
    )
    .expect("write truncated");
    let o = check(
        tmp.path(),
        &["--model", &bundle.display().to_string(), "--backend", "cpu"],
        &[],
    );
    assert!(!o.ok, "a broken bundle passed:\n{}", o.stdout);
    assert_eq!(o.verdict("model bundle"), "FAIL");
    assert!(
        o.line("model bundle").contains("broken-bundle"),
        "{}",
        o.stdout
    );
    assert_eq!(o.verdict("backend"), "SKIP");
    assert_eq!(o.verdict("warm-up"), "SKIP");
    // The items that do not need the model are still checked.
    assert_eq!(o.verdict("port listen.http"), "PASS");
    assert!(o.stdout.contains("check: NOT READY"), "{}", o.stdout);
}

/// A port held by another program fails its item by name and address; a
/// budget no pipeline can keep (1 ms for two networks on a CPU) fails the warm-up.
#[test]
fn a_taken_port_and_an_overrun_budget_fail() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = taken.local_addr().expect("addr").to_string();
    let o = check(
        tmp.path(),
        &[
            "--model",
            &default_model(),
            "--backend",
            "cpu",
            "--http-listen",
            &addr,
            "--budget-ms",
            "1",
        ],
        &[],
    );
    assert!(!o.ok, "{}", o.stdout);
    assert_eq!(o.verdict("port listen.http"), "FAIL");
    assert!(o.line("port listen.http").contains(&addr), "{}", o.stdout);
    assert_eq!(o.verdict("port listen.grpc"), "PASS");
    assert_eq!(o.verdict("warm-up"), "FAIL");
    assert!(o.line("warm-up").contains("over budget"), "{}", o.stdout);
    drop(taken);
}

/// A listener on every interface still works, but the check says so: WARN
/// without a token (any host on the hospital network could read the
/// dashboard), PASS with one. Warnings do not fail the check; its last line
/// says there is something to read.
#[test]
fn a_wildcard_listener_without_a_token_is_a_warning() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let model = default_model();
    let args = [
        "--model",
        &model,
        "--backend",
        "cpu",
        "--budget-ms",
        "600000",
        "--min-free-mib",
        "1",
        "--http-listen",
        "0.0.0.0:0",
    ];
    let open = check(tmp.path(), &args, &[]);
    assert!(open.ok, "a warning failed the check:\n{}", open.stdout);
    assert_eq!(open.verdict("port listen.http"), "WARN", "{}", open.stdout);
    let line = open.line("port listen.http");
    assert!(
        line.contains("0.0.0.0:0")
            && line.contains("no bearer token")
            && line.contains("dashboard"),
        "{line}"
    );
    assert_eq!(open.verdict("port listen.grpc"), "PASS");
    assert!(
        open.stdout
            .contains("check: ready, with 1 warning(s) to read (8 passed)"),
        "{}",
        open.stdout
    );

    let guarded = check(
        tmp.path(),
        &args,
        &[("E3POSE_TOKEN", "wildcard-test-token-7d3e1f")],
    );
    assert!(guarded.ok, "{}", guarded.stdout);
    assert_eq!(
        guarded.verdict("port listen.http"),
        "PASS",
        "{}",
        guarded.stdout
    );
    assert!(
        guarded.stdout.contains("check: all 9 items passed"),
        "{}",
        guarded.stdout
    );
}

/// `--backend gpu` asks for a hardware GPU, with the same rule as `auto`:
/// a software rasteriser (lavapipe, present on CI) is not one. With every
/// Vulkan driver hidden from the loader there is certainly none.
#[test]
fn forced_gpu_without_a_hardware_adapter_fails() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let nowhere = tmp.path().join("no-such-icd.json");
    let nowhere = nowhere.display().to_string();
    let o = check(
        tmp.path(),
        &["--model", &default_model(), "--backend", "gpu"],
        &[
            ("VK_ICD_FILENAMES", &nowhere),
            ("VK_DRIVER_FILES", &nowhere),
        ],
    );
    assert!(!o.ok, "{}", o.stdout);
    assert_eq!(o.verdict("backend"), "FAIL");
    assert!(
        o.line("backend").contains("no hardware GPU adapter"),
        "{}",
        o.stdout
    );
    assert_eq!(o.verdict("warm-up"), "SKIP");
}

/// Without hiding anything, the verdict follows what this machine has.
#[test]
fn forced_gpu_follows_the_hardware_rule_on_this_machine() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let o = check(
        tmp.path(),
        &[
            "--model",
            &default_model(),
            "--backend",
            "gpu",
            "--budget-ms",
            "600000",
        ],
        &[],
    );
    let hardware = e3pose_kernels::gpu::hardware_adapter();
    let verdict = o.verdict("backend");
    match hardware {
        None => {
            assert_eq!(verdict, "FAIL", "{}", o.stdout);
            assert!(o.line("backend").contains("no hardware GPU adapter"));
        }
        Some(a) => {
            assert_eq!(verdict, "PASS", "{a}: {}", o.stdout);
            assert!(o.line("backend").contains(&a.name), "{}", o.stdout);
        }
    }
}

#[test]
fn a_bad_config_stops_the_check() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = tmp.path().join("e3pose.toml");
    std::fs::write(&cfg, "[workers]\nthread = 2\n").expect("write");
    let o = check(tmp.path(), &["--config", &cfg.display().to_string()], &[]);
    assert!(!o.ok);
    assert_eq!(o.verdict("config"), "FAIL");
    assert!(o.line("config").contains("thread"), "{}", o.stdout);
}

#[cfg(unix)]
#[test]
fn a_world_readable_token_file_fails() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().expect("tempdir");
    let token = tmp.path().join("token");
    std::fs::write(&token, "0123456789abcdef0123456789\n").expect("write");
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o644)).expect("chmod");
    let cfg = tmp.path().join("e3pose.toml");
    std::fs::write(
        &cfg,
        format!("[auth]\ntoken_file = {:?}\n", token.display().to_string()),
    )
    .expect("write");
    let o = check(
        tmp.path(),
        &[
            "--config",
            &cfg.display().to_string(),
            "--backend",
            "cpu",
            "--model",
            &default_model(),
        ],
        &[],
    );
    assert!(!o.ok);
    assert_eq!(o.verdict("bearer token"), "FAIL");
    assert!(o.line("bearer token").contains("chmod 600"), "{}", o.stdout);
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    let o = check(
        tmp.path(),
        &[
            "--config",
            &cfg.display().to_string(),
            "--backend",
            "cpu",
            "--model",
            &default_model(),
            "--budget-ms",
            "600000",
        ],
        &[],
    );
    assert_eq!(o.verdict("bearer token"), "PASS", "{}", o.stdout);
    assert!(
        !o.stdout.contains("0123456789abcdef"),
        "the token is never printed"
    );
}

/// The Foxglove live view has no authentication: `e3pose check` lists its
/// port only when it is on, passes it on loopback, warns about any other
/// address even with a token, and a non-loopback bind without
/// `allow_remote` stops the check at the config.
#[test]
fn a_live_view_beyond_loopback_is_a_warning_even_with_a_token() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let model = default_model();
    let cfg = tmp.path().join("e3pose.toml");
    let cfg_arg = cfg.display().to_string();
    let args = [
        "--config",
        &cfg_arg,
        "--model",
        &model,
        "--backend",
        "cpu",
        "--budget-ms",
        "600000",
        "--min-free-mib",
        "1",
    ];
    let token = [("E3POSE_TOKEN", "live-view-test-token-5b2c9a")];
    let write = |text: &str| std::fs::write(&cfg, text).expect("write config");

    write("[foxglove]\nlive = true\nlive_bind = \"127.0.0.1:0\"\n");
    let local = check(tmp.path(), &args, &token);
    assert!(local.ok, "{}", local.stdout);
    assert_eq!(
        local.verdict("port foxglove.live_bind"),
        "PASS",
        "{}",
        local.stdout
    );

    write("[foxglove]\nlive = true\nlive_bind = \"0.0.0.0:0\"\nallow_remote = true\n");
    let open = check(tmp.path(), &args, &token);
    assert!(open.ok, "a warning failed the check:\n{}", open.stdout);
    assert_eq!(
        open.verdict("port foxglove.live_bind"),
        "WARN",
        "{}",
        open.stdout
    );
    let line = open.line("port foxglove.live_bind");
    assert!(
        line.contains("no authentication") && line.contains("SSH tunnel"),
        "{line}"
    );

    write("[foxglove]\nlive = true\nlive_bind = \"0.0.0.0:0\"\n");
    let refused = check(tmp.path(), &args, &token);
    assert!(!refused.ok);
    assert_eq!(refused.verdict("config"), "FAIL", "{}", refused.stdout);
    assert!(
        refused.line("config").contains("allow_remote"),
        "{}",
        refused.stdout
    );

    write("[foxglove]\nlive = false\nlive_bind = \"0.0.0.0:0\"\n");
    let off = check(tmp.path(), &args, &token);
    assert!(off.ok, "{}", off.stdout);
    assert!(!off.stdout.contains("foxglove.live_bind"), "{}", off.stdout);
}
