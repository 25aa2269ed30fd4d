//! `e3pose check`: the pre-exam preflight. Each item prints one line,
//! `PASS`, `WARN` (ready, but open wider than the runbook allows), `FAIL` or
//! `SKIP` (could not run because an earlier item failed), as soon as it is
//! known; any FAIL or SKIP makes the command exit non-zero.

use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::config::Config;
use crate::security::{Security, TokenOrigin, live_view_exposure, wildcard_exposure};
use e3pose_engine::model::{BackendRequest, Model, load_model};
use e3pose_engine::pipeline::{StageTimings, estimate_pose_with_eyes};
use e3pose_engine::safety::implausibilities;

/// Least free space on the recording file system by default, MiB. An hour
/// of navigators every 3 s records well under 1 GiB; this leaves margin.
pub const DEFAULT_MIN_FREE_MIB: u64 = 2048;
/// Timed estimates after the warm-up one; the slowest is held to the budget.
const TIMED_RUNS: usize = 3;
/// The warm-up navigator built in: a 30-week head at 6 mm (docs/examples).
const EXAMPLE_NAVIGATOR: &[u8] = include_bytes!("../../docs/examples/navigator-ga30-6mm.nii.gz");

#[derive(Debug)]
pub struct CheckOptions {
    /// The configuration with the command's overrides, or why it is unusable.
    pub config: Result<Config, String>,
    /// Where it came from, for the report.
    pub config_origin: String,
    pub backend: BackendRequest,
    pub navigator: Option<PathBuf>,
    pub budget_ms: Option<u64>,
    pub min_free_mib: u64,
    /// The value of `E3POSE_TOKEN`, if set.
    pub env_token: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Pass,
    /// Usable, but a person should look: it does not fail the check.
    Warn,
    Fail,
    Skip,
}

struct Report<'a> {
    out: &'a mut dyn Write,
    failed: usize,
    skipped: usize,
    passed: usize,
    warned: usize,
}

impl Report<'_> {
    fn item(
        &mut self,
        verdict: Verdict,
        name: &str,
        detail: impl AsRef<str>,
    ) -> std::io::Result<()> {
        let word = match verdict {
            Verdict::Pass => {
                self.passed += 1;
                "PASS"
            }
            Verdict::Warn => {
                self.warned += 1;
                "WARN"
            }
            Verdict::Fail => {
                self.failed += 1;
                "FAIL"
            }
            Verdict::Skip => {
                self.skipped += 1;
                "SKIP"
            }
        };
        // One line per item, so the report can be read (and grepped) by line.
        let detail: Vec<&str> = detail
            .as_ref()
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && l.chars().any(|c| c.is_alphanumeric()))
            .collect();
        writeln!(self.out, "{word}  {name:<16} {}", detail.join(" "))?;
        self.out.flush()
    }

    fn result<T, E: std::fmt::Display>(
        &mut self,
        name: &str,
        r: Result<T, E>,
        ok: impl FnOnce(&T) -> String,
    ) -> std::io::Result<Option<T>> {
        match r {
            Ok(v) => {
                self.item(Verdict::Pass, name, ok(&v))?;
                Ok(Some(v))
            }
            Err(e) => {
                self.item(Verdict::Fail, name, e.to_string())?;
                Ok(None)
            }
        }
    }
}

/// Runs every check, writing one line each; returns whether all passed.
pub fn run(options: &CheckOptions, out: &mut dyn Write) -> std::io::Result<bool> {
    let mut r = Report {
        out,
        failed: 0,
        skipped: 0,
        passed: 0,
        warned: 0,
    };
    let config = match &options.config {
        Ok(c) => {
            r.item(
                Verdict::Pass,
                "config",
                format!("{} parses and validates", options.config_origin),
            )?;
            c
        }
        Err(e) => {
            r.item(Verdict::Fail, "config", e)?;
            r.item(
                Verdict::Skip,
                "(the rest)",
                "nothing else is checked without a valid configuration",
            )?;
            return finish(r);
        }
    };

    let token_required = security(&mut r, config, options.env_token.clone())?;

    let bundle = r.result(
        "model bundle",
        Model::load(&config.model.dir, e3pose_kernels::BackendKind::Cpu),
        |m| {
            let confidence = match (&m.preprocess.calibration, &m.eye_stage) {
                (None, _) => "uncalibrated: replies carry no miss probability".to_string(),
                (Some(c), None) => format!(
                    "confidence calibrated, threshold {:.3}",
                    c.max_miss_probability
                ),
                (Some(c), Some(s)) => format!(
                    "confidence calibrated, threshold {:.3}, eye stage {}",
                    c.max_miss_probability,
                    s.model_id()
                ),
            };
            format!(
                "{} loads and validates (model {}; {confidence})",
                config.model.dir.display(),
                m.id
            )
        },
    )?;
    let model = match bundle {
        Some(cpu_model) => backend(&mut r, config, options.backend, cpu_model)?,
        None => {
            r.item(Verdict::Skip, "backend", "no usable model bundle")?;
            None
        }
    };
    match model {
        Some(m) => warm_up(&mut r, config, options, &m)?,
        None => r.item(Verdict::Skip, "warm-up", "no backend to run it on")?,
    }

    ports(&mut r, config, token_required)?;
    recordings(&mut r, config, options.min_free_mib)?;
    finish(r)
}

fn finish(r: Report<'_>) -> std::io::Result<bool> {
    let ok = r.failed == 0 && r.skipped == 0;
    if ok && r.warned == 0 {
        writeln!(r.out, "check: all {} items passed", r.passed)?;
    } else if ok {
        writeln!(
            r.out,
            "check: ready, with {} warning(s) to read ({} passed)",
            r.warned, r.passed
        )?;
    } else {
        writeln!(
            r.out,
            "check: NOT READY ({} failed, {} skipped, {} warned, {} passed)",
            r.failed, r.skipped, r.warned, r.passed
        )?;
    }
    Ok(ok)
}

/// The token and TLS lines; returns whether a token will be required.
fn security(
    r: &mut Report<'_>,
    config: &Config,
    env_token: Option<String>,
) -> std::io::Result<bool> {
    // The token and TLS are loaded apart, so each gets its own line.
    let mut token_only = config.clone();
    token_only.tls = Default::default();
    let mut tls_only = config.clone();
    tls_only.auth = Default::default();
    let token = Security::load(&token_only, env_token).map(|s| {
        let line = match &s.token_origin {
            Some(o) => {
                let mode = match o {
                    TokenOrigin::File(p) => file_mode(p)
                        .map(|m| format!(", file mode {m:04o}"))
                        .unwrap_or_default(),
                    TokenOrigin::Env => String::new(),
                };
                let n = s.token.as_ref().map_or(0, |t| t.len());
                format!("required on gRPC and HTTP (from {o}, {n} characters{mode})")
            }
            None => {
                "none configured: any client that reaches the gRPC or HTTP port is served".into()
            }
        };
        (line, s.token.is_some())
    });
    let token_required = r
        .result("bearer token", token, |(line, _)| line.clone())?
        .is_some_and(|(_, required)| required);
    let tls = Security::load(&tls_only, None).map(|s| match &s.tls {
        Some(t) => format!(
            "on: {} ({} certificate(s)) and its key read, parse and match; plaintext is refused",
            t.cert_file.display(),
            t.chain_len
        ),
        None => "off: gRPC and HTTP are plaintext (keep them on loopback or a trusted link)".into(),
    });
    r.result("tls", tls, |t| t.clone())?;
    Ok(token_required)
}

fn file_mode(p: &Path) -> Option<u32> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::metadata(p)
            .ok()
            .map(|m| m.permissions().mode() & 0o7777)
    }
    #[cfg(not(unix))]
    {
        let _ = p;
        None
    }
}

/// Loads the model on the backend the exam will use. Forcing the GPU asks
/// for hardware: like `auto`, the check never counts a software rasteriser
/// (lavapipe) as a GPU, since it cannot keep the reply budget.
fn backend(
    r: &mut Report<'_>,
    config: &Config,
    request: BackendRequest,
    cpu_model: Model,
) -> std::io::Result<Option<Model>> {
    let dir = &config.model.dir;
    match request {
        BackendRequest::Cpu => {
            r.item(Verdict::Pass, "backend", "cpu (forced with --backend cpu)")?;
            Ok(Some(cpu_model))
        }
        BackendRequest::Auto => {
            let adapter = e3pose_kernels::gpu::hardware_adapter();
            match load_model(dir, BackendRequest::Auto) {
                Ok(m) => {
                    let on = probe_description(&m);
                    let why = match &adapter {
                        None => "auto: no hardware GPU adapter".to_string(),
                        Some(a) => format!("auto: hardware adapter {a}"),
                    };
                    r.item(Verdict::Pass, "backend", format!("{on} ({why})"))?;
                    Ok(Some(m))
                }
                Err(e) => {
                    r.item(Verdict::Fail, "backend", e.to_string())?;
                    Ok(None)
                }
            }
        }
        BackendRequest::Gpu => {
            let Some(adapter) = e3pose_kernels::gpu::hardware_adapter() else {
                let seen: Vec<String> = e3pose_kernels::gpu::list_adapters()
                    .iter()
                    .map(|a| a.to_string())
                    .collect();
                let seen = if seen.is_empty() {
                    "none at all".to_string()
                } else {
                    format!("only software ones: {}", seen.join("; "))
                };
                r.item(
                    Verdict::Fail,
                    "backend",
                    format!(
                        "--backend gpu but no hardware GPU adapter (Vulkan adapters seen: {seen}); check the driver, /dev/dri and /dev/nvidia* access, or use --backend auto/cpu"
                    ),
                )?;
                return Ok(None);
            };
            match load_model(dir, BackendRequest::Gpu) {
                Ok(m) => {
                    r.item(
                        Verdict::Pass,
                        "backend",
                        format!(
                            "{} (forced with --backend gpu; hardware adapter {adapter})",
                            probe_description(&m)
                        ),
                    )?;
                    Ok(Some(m))
                }
                Err(e) => {
                    r.item(
                        Verdict::Fail,
                        "backend",
                        format!("--backend gpu on {adapter}: {e}"),
                    )?;
                    Ok(None)
                }
            }
        }
    }
}

fn probe_description(m: &Model) -> String {
    match (m.factory)() {
        Ok(b) => b.describe(),
        Err(e) => format!("(backend description unavailable: {e})"),
    }
}

/// One warm-up estimate, then a few timed ones; each must complete, and the
/// slowest must fit the budget.
fn warm_up(
    r: &mut Report<'_>,
    config: &Config,
    options: &CheckOptions,
    model: &Model,
) -> std::io::Result<()> {
    let budget_ms = options
        .budget_ms
        .unwrap_or(match config.workers.reply_budget_ms {
            0 => 1000,
            b => b,
        });
    let (volume, which) = match &options.navigator {
        Some(p) => match e3pose_core::nifti::read_volume(p) {
            Ok(v) => (v, p.display().to_string()),
            Err(e) => return r.item(Verdict::Fail, "warm-up", format!("navigator: {e}")),
        },
        None => match e3pose_core::nifti::decode(EXAMPLE_NAVIGATOR) {
            Ok((v, _)) => (v, "the built-in 30-week example navigator".to_string()),
            Err(e) => return r.item(Verdict::Fail, "warm-up", format!("built-in navigator: {e}")),
        },
    };
    let mut engine = match (model.factory)() {
        Ok(e) => e,
        Err(e) => {
            return r.item(
                Verdict::Fail,
                "warm-up",
                format!("building the backend: {e}"),
            );
        }
    };
    // The whole of what a worker runs, the eye stage included.
    let mut eyes = model.eye_segmenter();
    let mut times = Vec::with_capacity(TIMED_RUNS);
    let mut last = None;
    for run in 0..=TIMED_RUNS {
        let t0 = Instant::now();
        let mut stages = StageTimings::default();
        match estimate_pose_with_eyes(
            engine.as_mut(),
            eyes.as_mut(),
            &model.preprocess,
            &volume,
            &mut stages,
        ) {
            Ok(est) => {
                if run > 0 {
                    times.push(t0.elapsed());
                }
                last = Some(est);
            }
            Err(e) => {
                return r.item(
                    Verdict::Fail,
                    "warm-up",
                    format!("estimate on {which} failed: {e}"),
                );
            }
        }
    }
    let Some(est) = last else {
        return r.item(Verdict::Fail, "warm-up", "no estimate ran");
    };
    let slowest = times.iter().max().copied().unwrap_or(Duration::ZERO);
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let mut sorted = times.clone();
    sorted.sort();
    let median = sorted
        .get(sorted.len() / 2)
        .copied()
        .unwrap_or(Duration::ZERO);
    let doubts = implausibilities(&config.safety, &est);
    let timing = format!(
        "on {which}: median {:.0} ms, slowest {:.0} ms of {TIMED_RUNS} after one warm-up; budget {budget_ms} ms; {} (brain {:.0} ml)",
        ms(median),
        ms(slowest),
        engine.describe(),
        est.brain_volume_ml
    );
    // The safety rules' verdict is reported, not judged: it measures the
    // model on one head (the preview model's axes on this example are not
    // all consistent), while this item is about the machine keeping the budget.
    let pose = if doubts.is_empty() {
        "pose passes the safety rules".to_string()
    } else {
        format!("pose flagged: {}", doubts.join("; "))
    };
    if ms(slowest) > budget_ms as f64 {
        r.item(
            Verdict::Fail,
            "warm-up",
            format!("over budget: {timing}; {pose}"),
        )
    } else {
        r.item(Verdict::Pass, "warm-up", format!("{timing}; {pose}"))
    }
}

/// Every listener the configuration enables, by name.
pub fn listeners(config: &Config) -> Vec<(&'static str, SocketAddr)> {
    let mut v = vec![
        ("listen.grpc", config.listen.grpc),
        ("listen.http", config.listen.http),
    ];
    if config.erti.enabled {
        v.push(("erti.images", config.erti.images));
        v.push(("erti.transforms", config.erti.transforms));
    }
    if config.mrd.enabled {
        v.push(("mrd.listen", config.mrd.listen));
    }
    if config.foxglove.live {
        v.push(("foxglove.live_bind", config.foxglove.live_bind));
    }
    v
}

/// Why listener `name` at `addr` is open wider than the runbook allows.
fn exposure(name: &str, addr: SocketAddr, token_required: bool) -> Option<String> {
    if name == "foxglove.live_bind" {
        live_view_exposure(addr)
    } else {
        wildcard_exposure(name, addr, token_required)
    }
}

fn ports(r: &mut Report<'_>, config: &Config, token_required: bool) -> std::io::Result<()> {
    for (name, addr) in listeners(config) {
        match std::net::TcpListener::bind(addr) {
            Ok(_) => match exposure(name, addr, token_required) {
                Some(why) => r.item(
                    Verdict::Warn,
                    &format!("port {name}"),
                    format!("{addr} can be bound, but it {why} (deploy/RUNBOOK.md, network layout)"),
                )?,
                None => r.item(Verdict::Pass, &format!("port {name}"), format!("{addr} can be bound"))?,
            },
            Err(e) => r.item(
                Verdict::Fail,
                &format!("port {name}"),
                format!(
                    "{addr} cannot be bound: {e} (is e3pose or another program already on it? stop it, or change {name}; an address must belong to this machine)"
                ),
            )?,
        }
    }
    Ok(())
}

fn recordings(r: &mut Report<'_>, config: &Config, min_free_mib: u64) -> std::io::Result<()> {
    if !config.recording.enabled {
        return r.item(
            Verdict::Pass,
            "recordings",
            "recording.enabled = false: nothing is recorded",
        );
    }
    let dir = &config.recording.dir;
    match recording_dir(dir, min_free_mib) {
        Ok(detail) => r.item(Verdict::Pass, "recordings", detail),
        Err(why) => r.item(
            Verdict::Fail,
            "recordings",
            format!("{}: {why}", dir.display()),
        ),
    }
}

/// The recording directory exists (created owner-only, as the server would),
/// is private, takes a file, and has room.
fn recording_dir(dir: &Path, min_free_mib: u64) -> Result<String, String> {
    let mut created = "";
    if !dir.exists() {
        let mut b = std::fs::DirBuilder::new();
        b.recursive(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::DirBuilderExt;
            b.mode(0o700);
        }
        b.create(dir)
            .map_err(|e| format!("cannot create it: {e}"))?;
        created = "created, ";
    }
    if !dir.is_dir() {
        return Err("is not a directory".into());
    }
    let mode = file_mode(dir).unwrap_or(0);
    if mode & 0o077 != 0 {
        return Err(format!(
            "other users may enter it (mode {mode:04o}); recordings hold patient images: chmod 700 it"
        ));
    }
    let probe = dir.join(format!(".e3pose-check-{}", std::process::id()));
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600);
    }
    let written = o
        .open(&probe)
        .and_then(|mut f| f.write_all(b"e3pose check\n").and_then(|_| f.sync_all()));
    let _ = std::fs::remove_file(&probe);
    written.map_err(|e| format!("not writable: {e}"))?;
    let free_mib = free_mib(dir).map_err(|e| format!("cannot read the free space: {e}"))?;
    if free_mib < min_free_mib {
        return Err(format!(
            "only {free_mib} MiB free, below {min_free_mib} MiB: move or delete old recordings (see the runbook's retention rules)"
        ));
    }
    Ok(format!(
        "{}: {created}mode {mode:04o}, writable, {:.1} GiB free (at least {min_free_mib} MiB wanted)",
        dir.display(),
        free_mib as f64 / 1024.0
    ))
}

fn free_mib(dir: &Path) -> std::io::Result<u64> {
    let s = rustix::fs::statvfs(dir)?;
    Ok(s.f_bavail.saturating_mul(s.f_frsize) >> 20)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listeners_follow_the_enabled_bridges() {
        let mut c = Config::default();
        assert_eq!(listeners(&c).len(), 2);
        c.erti.enabled = true;
        c.mrd.enabled = true;
        let names: Vec<_> = listeners(&c).into_iter().map(|(n, _)| n).collect();
        assert_eq!(
            names,
            [
                "listen.grpc",
                "listen.http",
                "erti.images",
                "erti.transforms",
                "mrd.listen"
            ]
        );
        c.foxglove.live = true;
        let last = listeners(&c).last().copied();
        assert_eq!(last, Some(("foxglove.live_bind", c.foxglove.live_bind)));
    }

    #[test]
    fn a_live_view_beyond_loopback_is_flagged_even_with_a_token() {
        let at = |s: &str| s.parse::<SocketAddr>().expect("address");
        assert_eq!(
            exposure("foxglove.live_bind", at("127.0.0.1:8765"), false),
            None
        );
        assert_eq!(exposure("foxglove.live_bind", at("[::1]:8765"), true), None);
        for a in ["10.0.0.5:8765", "0.0.0.0:8765", "[::]:8765"] {
            let why = exposure("foxglove.live_bind", at(a), true).expect("flagged");
            assert!(why.contains("no authentication"), "{why}");
        }
        // The other listeners keep their own rule (a wildcard with a token is fine).
        assert_eq!(exposure("listen.grpc", at("0.0.0.0:50051"), true), None);
    }

    #[test]
    fn check_warns_about_a_remote_live_view_and_passes_a_loopback_one() {
        let mut c = Config::default();
        c.listen.grpc = "127.0.0.1:0".parse().expect("addr");
        c.listen.http = "127.0.0.1:0".parse().expect("addr");
        c.foxglove.live = true;
        c.foxglove.allow_remote = true;
        let mut run = |bind: &str| {
            c.foxglove.live_bind = bind.parse().expect("addr");
            let mut out = Vec::new();
            let mut r = Report {
                out: &mut out,
                failed: 0,
                skipped: 0,
                passed: 0,
                warned: 0,
            };
            ports(&mut r, &c, false).expect("report");
            let warned = r.warned;
            (warned, String::from_utf8(out).expect("utf-8"))
        };
        let (warned, text) = run("0.0.0.0:0");
        assert_eq!(warned, 1, "{text}");
        assert!(
            text.lines()
                .any(|l| l.starts_with("WARN  port foxglove.live_bind") && l.contains("SSH tunnel")),
            "{text}"
        );
        let (warned, text) = run("127.0.0.1:0");
        assert_eq!(warned, 0, "{text}");
        assert!(text.contains("PASS  port foxglove.live_bind"), "{text}");
    }

    #[cfg(unix)]
    #[test]
    fn a_shared_recording_directory_fails_and_a_new_one_is_private() {
        use std::os::unix::fs::PermissionsExt;
        let tmp = tempfile::tempdir().expect("tempdir");
        let fresh = tmp.path().join("new").join("recordings");
        let ok = recording_dir(&fresh, 0).expect("fresh directory passes");
        assert!(ok.contains("created"), "{ok}");
        assert_eq!(file_mode(&fresh), Some(0o700));
        assert_eq!(
            std::fs::read_dir(&fresh).expect("list").count(),
            0,
            "probe removed"
        );
        std::fs::set_permissions(&fresh, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        let e = recording_dir(&fresh, 0).expect_err("0755 is refused");
        assert!(e.contains("chmod 700"), "{e}");
        std::fs::set_permissions(&fresh, std::fs::Permissions::from_mode(0o700)).expect("chmod");
        let e = recording_dir(&fresh, u64::MAX).expect_err("no disk is that large");
        assert!(e.contains("MiB free"), "{e}");
    }
}
