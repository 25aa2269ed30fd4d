//! Server configuration: a TOML file, overridden by flags and environment.
//! Every key, with its default, is in `deploy/e3pose.toml`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use e3pose_engine::safety::SafetyLimits;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("config {path} is invalid: {source}")]
    Parse {
        path: String,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("config: {0}")]
    Invalid(String),
}

#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub listen: ListenConfig,
    pub model: ModelConfig,
    pub workers: WorkersConfig,
    pub limits: LimitsConfig,
    pub recording: RecordingConfig,
    pub safety: SafetyLimits,
    pub tracking: e3pose_engine::tracking::TrackingConfig,
    pub coverage: e3pose_engine::coverage::CoverageConfig,
    pub logging: LoggingConfig,
    pub erti: ErtiConfig,
    pub mrd: MrdConfig,
    pub auth: AuthConfig,
    pub tls: TlsConfig,
    pub foxglove: FoxgloveConfig,
}

/// The optional live Foxglove view: a Foxglove WebSocket server streaming
/// each exchange's views (the navigator grid, planes, head frame, mask) and
/// prescriptions. It has no bearer token and no TLS, and what it streams
/// holds patient images: loopback only unless `allow_remote` says otherwise.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FoxgloveConfig {
    /// Serve the live view (off by default).
    pub live: bool,
    /// Where the WebSocket server listens (loopback by default).
    pub live_bind: SocketAddr,
    /// Accept a `live_bind` that is not a loopback address (`e3pose check`
    /// still warns about it; see deploy/RUNBOOK.md).
    pub allow_remote: bool,
}

impl Default for FoxgloveConfig {
    fn default() -> Self {
        Self {
            live: false,
            live_bind: SocketAddr::from(([127, 0, 0, 1], 8765)),
            allow_remote: false,
        }
    }
}

/// The optional bearer token that every gRPC call and every HTTP route but
/// `/healthz` must present (`E3POSE_TOKEN` is the other way to give it).
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    /// A file holding the token (one line); refused when other users may read it.
    pub token_file: Option<PathBuf>,
}

/// Optional TLS on the gRPC and HTTP listeners (both or neither). With it on,
/// plaintext connections are refused. The scanner bridges stay plaintext.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsConfig {
    /// PEM certificate chain, the server's certificate first.
    pub cert_file: Option<PathBuf>,
    /// PEM private key (PKCS#8, PKCS#1 or SEC1); refused when other users may read it.
    pub key_file: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ListenConfig {
    /// gRPC (the scanner bridge). Loopback unless the bridge runs on another host.
    pub grpc: SocketAddr,
    /// HTTP health, readiness and metrics. Loopback by default.
    pub http: SocketAddr,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Model bundle directory.
    pub dir: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorkersConfig {
    /// Worker threads, each with its own backend instance.
    pub threads: usize,
    /// Navigators that may wait for a worker (at most one per session).
    pub queue_capacity: usize,
    /// The scanner's reply budget, ms. A navigator whose queue wait plus the
    /// recent compute time would overrun it is answered at once without being
    /// estimated ("deadline"): its reply would come too late to be used, and
    /// working on it would delay the fresh ones. 0 never sheds.
    pub reply_budget_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// Largest gRPC message accepted, MiB.
    pub max_message_mib: usize,
    /// Largest navigator accepted, voxels.
    pub max_voxels: u64,
    /// Most sessions open at once; StartSession beyond it is refused with
    /// RESOURCE_EXHAUSTED (each open session holds a recording file).
    pub max_sessions: usize,
    /// Seconds a client may take to send an HTTP request's headers; a slower
    /// one is disconnected.
    pub http_header_timeout_s: f64,
    /// HTTP connections open at once (dashboard streams included); more are
    /// closed on arrival and counted.
    pub http_max_connections: usize,
    /// Seconds a gRPC client may take, once connected, to send its first
    /// bytes (the HTTP/2 preface or a TLS ClientHello); a silent one is
    /// disconnected.
    pub grpc_first_byte_timeout_s: f64,
    /// gRPC connections open at once; more are closed on arrival and counted.
    pub grpc_max_connections: usize,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordingConfig {
    pub enabled: bool,
    pub dir: PathBuf,
    /// "exchange" (default): every exchange reaches the disk before the next
    /// is written; "never": the operating system decides.
    pub fsync: crate::recorder::Fsync,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoggingConfig {
    /// "text" or "json".
    pub format: String,
    /// tracing filter, e.g. "info" or "e3pose_server=debug".
    pub filter: String,
}

/// Where a bridge session's stack plan comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlanSource {
    /// The `stack` table of the bridge's section.
    Config,
    /// The newest gRPC session (StartSession) that no bridge has attached to yet.
    Session,
}

/// A parallel stack plan in the head frame (as the gRPC `ParallelStack`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StackConfig {
    /// "sagittal", "coronal" or "axial" (of the fetal head).
    pub orientation: String,
    pub slices: u32,
    pub thickness_mm: f64,
    pub spacing_mm: f64,
}

/// Timeouts and connection limits shared by the bridge listeners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BridgeTimeouts {
    /// Once a message's first byte has arrived, the whole message must arrive
    /// within this (slow senders are cut off).
    pub message_timeout_s: f64,
    /// Longest wait for the next message on an open connection.
    pub idle_timeout_s: f64,
}

/// The MURFI/"ERTI" external-image listener and its "ping" transform listener.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ErtiConfig {
    pub enabled: bool,
    /// Images from the scanner (ICE "vsend").
    pub images: SocketAddr,
    /// "ping" requests from the pulse sequence.
    pub transforms: SocketAddr,
    /// Largest pixel block accepted, MiB.
    pub max_pixel_mib: usize,
    pub message_timeout_s: f64,
    pub idle_timeout_s: f64,
    /// Open connections per listener; more are refused.
    pub max_connections: usize,
    pub plan: PlanSource,
    pub stack: StackConfig,
}

/// The MRD (ISMRMRD) streaming listener, as FIRE and Gadgetron clients speak it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MrdConfig {
    pub enabled: bool,
    pub listen: SocketAddr,
    /// Largest IMAGE message accepted (header, attributes and pixels), MiB.
    pub max_message_mib: usize,
    /// Largest text body accepted (CONFIG_TEXT, HEADER XML, TEXT, image attributes), KiB.
    pub max_text_kib: usize,
    pub message_timeout_s: f64,
    pub idle_timeout_s: f64,
    pub max_connections: usize,
    pub plan: PlanSource,
    pub stack: StackConfig,
}

impl Default for StackConfig {
    fn default() -> Self {
        Self {
            orientation: "axial".into(),
            slices: 20,
            thickness_mm: 3.0,
            spacing_mm: 3.5,
        }
    }
}

impl Default for BridgeTimeouts {
    fn default() -> Self {
        Self {
            message_timeout_s: 10.0,
            idle_timeout_s: 600.0,
        }
    }
}

impl Default for ErtiConfig {
    fn default() -> Self {
        let t = BridgeTimeouts::default();
        Self {
            enabled: false,
            images: SocketAddr::from(([127, 0, 0, 1], 15000)),
            transforms: SocketAddr::from(([127, 0, 0, 1], 15001)),
            max_pixel_mib: 64,
            message_timeout_s: t.message_timeout_s,
            idle_timeout_s: t.idle_timeout_s,
            max_connections: 16,
            plan: PlanSource::Config,
            stack: StackConfig::default(),
        }
    }
}

impl Default for MrdConfig {
    fn default() -> Self {
        let t = BridgeTimeouts::default();
        Self {
            enabled: false,
            listen: SocketAddr::from(([127, 0, 0, 1], 9002)),
            max_message_mib: 64,
            max_text_kib: 1024,
            message_timeout_s: t.message_timeout_s,
            idle_timeout_s: t.idle_timeout_s,
            max_connections: 16,
            plan: PlanSource::Config,
            stack: StackConfig::default(),
        }
    }
}

impl ErtiConfig {
    pub fn timeouts(&self) -> BridgeTimeouts {
        BridgeTimeouts {
            message_timeout_s: self.message_timeout_s,
            idle_timeout_s: self.idle_timeout_s,
        }
    }
}

impl MrdConfig {
    pub fn timeouts(&self) -> BridgeTimeouts {
        BridgeTimeouts {
            message_timeout_s: self.message_timeout_s,
            idle_timeout_s: self.idle_timeout_s,
        }
    }
}

impl StackConfig {
    /// The plan as the gRPC API spells it (so a bridge session records the
    /// same StartSessionRequest a gRPC client would have sent).
    pub fn to_wire(&self) -> Result<e3pose_proto::v1::StackPlan, ConfigError> {
        use e3pose_proto::v1;
        let orientation = match self.orientation.to_ascii_lowercase().as_str() {
            "sagittal" => v1::SliceOrientation::Sagittal,
            "coronal" => v1::SliceOrientation::Coronal,
            "axial" => v1::SliceOrientation::Axial,
            other => {
                return Err(ConfigError::Invalid(format!(
                    "stack.orientation must be sagittal, coronal or axial, got {other:?}"
                )));
            }
        };
        Ok(v1::StackPlan {
            kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
                orientation: orientation as i32,
                slices: self.slices,
            })),
            thickness_mm: self.thickness_mm,
            spacing_mm: self.spacing_mm,
        })
    }
}

fn check_bridge(
    section: &str,
    timeouts: BridgeTimeouts,
    max_connections: usize,
    stack: &StackConfig,
) -> Result<(), ConfigError> {
    let ok = |t: f64| t.is_finite() && t > 0.0 && t <= 86_400.0;
    if !ok(timeouts.message_timeout_s) || !ok(timeouts.idle_timeout_s) {
        return Err(ConfigError::Invalid(format!(
            "{section}.message_timeout_s and idle_timeout_s must be in (0, 86400] s"
        )));
    }
    if max_connections == 0 || max_connections > 1024 {
        return Err(ConfigError::Invalid(format!(
            "{section}.max_connections must be 1..=1024"
        )));
    }
    let wire = stack
        .to_wire()
        .map_err(|e| ConfigError::Invalid(format!("{section}.{e}")))?;
    e3pose_proto::convert::stack_plan_from_wire(&wire)
        .map_err(|e| ConfigError::Invalid(format!("{section}.stack: {e}")))?;
    Ok(())
}

impl Default for ListenConfig {
    fn default() -> Self {
        Self {
            grpc: SocketAddr::from(([127, 0, 0, 1], 50051)),
            http: SocketAddr::from(([127, 0, 0, 1], 9090)),
        }
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("models/default"),
        }
    }
}

impl Default for WorkersConfig {
    fn default() -> Self {
        Self {
            threads: 1,
            queue_capacity: 32,
            reply_budget_ms: 1000,
        }
    }
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            max_message_mib: 64,
            max_voxels: e3pose_proto::convert::DEFAULT_MAX_VOXELS,
            max_sessions: crate::session::MAX_SESSIONS,
            http_header_timeout_s: 10.0,
            http_max_connections: 128,
            grpc_first_byte_timeout_s: 10.0,
            grpc_max_connections: 64,
        }
    }
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            dir: PathBuf::from("recordings"),
            fsync: crate::recorder::Fsync::default(),
        }
    }
}

impl Default for LoggingConfig {
    fn default() -> Self {
        Self {
            format: "text".into(),
            filter: "info".into(),
        }
    }
}

impl Config {
    pub fn from_toml(text: &str, path: &str) -> Result<Config, ConfigError> {
        let c: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_string(),
            source: Box::new(e),
        })?;
        c.validate()?;
        Ok(c)
    }

    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.workers.threads == 0 || self.workers.threads > 64 {
            return Err(ConfigError::Invalid(
                "workers.threads must be 1..=64".into(),
            ));
        }
        if self.workers.reply_budget_ms > 600_000 {
            return Err(ConfigError::Invalid(
                "workers.reply_budget_ms must be at most 600000 (10 min; 0 turns shedding off)"
                    .into(),
            ));
        }
        if self.workers.queue_capacity == 0 {
            return Err(ConfigError::Invalid(
                "workers.queue_capacity must be at least 1".into(),
            ));
        }
        if !(1..=crate::session::MAX_SESSIONS).contains(&self.limits.max_sessions) {
            return Err(ConfigError::Invalid(format!(
                "limits.max_sessions must be 1..={}",
                crate::session::MAX_SESSIONS
            )));
        }
        let l = &self.limits;
        for (timeout_key, timeout_s, max_key, max) in [
            (
                "http_header_timeout_s",
                l.http_header_timeout_s,
                "http_max_connections",
                l.http_max_connections,
            ),
            (
                "grpc_first_byte_timeout_s",
                l.grpc_first_byte_timeout_s,
                "grpc_max_connections",
                l.grpc_max_connections,
            ),
        ] {
            if !(timeout_s.is_finite() && (0.1..=600.0).contains(&timeout_s)) {
                return Err(ConfigError::Invalid(format!(
                    "limits.{timeout_key} must be 0.1..=600 seconds, got {timeout_s}"
                )));
            }
            if !(1..=4096).contains(&max) {
                return Err(ConfigError::Invalid(format!(
                    "limits.{max_key} must be 1..=4096, got {max}"
                )));
            }
        }
        if self.limits.max_message_mib == 0 || self.limits.max_message_mib > 1024 {
            return Err(ConfigError::Invalid(
                "limits.max_message_mib must be 1..=1024".into(),
            ));
        }
        if !matches!(self.logging.format.as_str(), "text" | "json") {
            return Err(ConfigError::Invalid(format!(
                "logging.format must be \"text\" or \"json\", got {:?}",
                self.logging.format
            )));
        }
        check_bridge(
            "erti",
            self.erti.timeouts(),
            self.erti.max_connections,
            &self.erti.stack,
        )?;
        check_bridge(
            "mrd",
            self.mrd.timeouts(),
            self.mrd.max_connections,
            &self.mrd.stack,
        )?;
        if self.erti.max_pixel_mib == 0 || self.erti.max_pixel_mib > 1024 {
            return Err(ConfigError::Invalid(
                "erti.max_pixel_mib must be 1..=1024".into(),
            ));
        }
        if self.mrd.max_message_mib == 0 || self.mrd.max_message_mib > 1024 {
            return Err(ConfigError::Invalid(
                "mrd.max_message_mib must be 1..=1024".into(),
            ));
        }
        if self.mrd.max_text_kib == 0 || self.mrd.max_text_kib > 65_536 {
            return Err(ConfigError::Invalid(
                "mrd.max_text_kib must be 1..=65536".into(),
            ));
        }
        if self.tls.cert_file.is_some() != self.tls.key_file.is_some() {
            return Err(ConfigError::Invalid(
                "tls.cert_file and tls.key_file go together: set both, or neither for plaintext"
                    .into(),
            ));
        }
        let empty = |p: &Option<PathBuf>| p.as_ref().is_some_and(|p| p.as_os_str().is_empty());
        if empty(&self.auth.token_file) || empty(&self.tls.cert_file) || empty(&self.tls.key_file) {
            return Err(ConfigError::Invalid(
                "auth.token_file, tls.cert_file and tls.key_file must not be empty paths (leave the key out instead)".into(),
            ));
        }
        let f = &self.foxglove;
        if f.live && !f.live_bind.ip().is_loopback() && !f.allow_remote {
            return Err(ConfigError::Invalid(format!(
                "foxglove.live_bind {} is not a loopback address: the live view has no \
                 authentication or TLS and streams navigator images; keep it on 127.0.0.1 \
                 (reach it through an SSH tunnel), or set foxglove.allow_remote = true \
                 (deploy/RUNBOOK.md)",
                f.live_bind
            )));
        }
        let s = &self.safety;
        if s.min_brain_ml.partial_cmp(&s.max_brain_ml) != Some(std::cmp::Ordering::Less) {
            return Err(ConfigError::Invalid(
                "safety.min_brain_ml must be below max_brain_ml".into(),
            ));
        }
        if let Some(why) = self.tracking.problems().into_iter().next() {
            return Err(ConfigError::Invalid(why));
        }
        if let Some(why) = self.coverage.problems().into_iter().next() {
            return Err(ConfigError::Invalid(format!("coverage.{why}")));
        }
        if let Some(p) = s.max_miss_probability
            && !(0.0..=1.0).contains(&p)
        {
            return Err(ConfigError::Invalid(format!(
                "safety.max_miss_probability {p} must lie in 0..1"
            )));
        }
        if !(0.0..=180.0).contains(&s.large_turn_deg) {
            return Err(ConfigError::Invalid(format!(
                "safety.large_turn_deg {} must lie in 0..180",
                s.large_turn_deg
            )));
        }
        if !(1..=16).contains(&s.large_turn_confirmations) {
            return Err(ConfigError::Invalid(format!(
                "safety.large_turn_confirmations {} must lie in 1..=16",
                s.large_turn_confirmations
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_safe_and_valid() {
        let c = Config::default();
        c.validate().expect("defaults valid");
        assert!(c.listen.http.ip().is_loopback());
        assert!(c.listen.grpc.ip().is_loopback());
        assert!(c.erti.images.ip().is_loopback());
        assert!(c.erti.transforms.ip().is_loopback());
        assert!(c.mrd.listen.ip().is_loopback());
        assert_eq!(c.auth, AuthConfig::default());
        assert_eq!(c.tls, TlsConfig::default());
        assert_eq!(
            [
                c.erti.images.port(),
                c.erti.transforms.port(),
                c.mrd.listen.port()
            ],
            [15000, 15001, 9002]
        );
    }

    #[test]
    fn coverage_keys_are_checked_by_name() {
        let c = Config::from_toml("[coverage]\ngrid_mm = 0.5\nmask_navigators = 2\n", "t")
            .expect("valid");
        assert_eq!((c.coverage.grid_mm, c.coverage.mask_navigators), (0.5, 2));
        for (toml, name) in [
            ("[coverage]\ngrid_mm = 0\n", "coverage.grid_mm"),
            // A grid so fine it could not be allocated.
            ("[coverage]\ngrid_mm = 0.01\n", "coverage.grid_mm"),
            (
                "[coverage]\nmask_navigators = 0\n",
                "coverage.mask_navigators",
            ),
            (
                "[coverage]\ndefault_count = 100\n",
                "coverage.default_count",
            ),
            ("[coverage]\nmotion_deg = -1\n", "coverage.motion_deg"),
        ] {
            let e = Config::from_toml(toml, "t").expect_err(toml);
            assert!(e.to_string().contains(name), "{toml}: {e}");
        }
        // The slice delay is [tracking]'s, not a coverage key.
        let e = Config::from_toml("[coverage]\nslice_delay_s = 1.0\n", "t").expect_err("unknown");
        assert!(e.to_string().contains("slice_delay_s"), "{e}");
    }

    #[test]
    fn bridge_sections_are_checked() {
        let c = Config::from_toml(
            "[erti]\nenabled = true\nplan = \"session\"\n[mrd.stack]\norientation = \"sagittal\"\nslices = 5\n",
            "t",
        )
        .expect("valid");
        assert!(c.erti.enabled);
        assert_eq!(c.erti.plan, PlanSource::Session);
        assert_eq!(c.mrd.stack.slices, 5);
        for bad in [
            "[erti.stack]\norientation = \"oblique\"\n",
            "[mrd.stack]\nslices = 0\n",
            "[mrd]\nmessage_timeout_s = 0.0\n",
            "[erti]\nmax_connections = 0\n",
            "[erti]\nmax_pixel_mib = 0\n",
            "[tls]\ncert_file = \"/etc/e3pose/cert.pem\"\n",
            "[tls]\nkey_file = \"/etc/e3pose/key.pem\"\n",
            "[auth]\ntoken_file = \"\"\n",
        ] {
            assert!(
                matches!(Config::from_toml(bad, "t"), Err(ConfigError::Invalid(_))),
                "{bad}"
            );
        }
        assert!(matches!(
            Config::from_toml("[erti]\nplan = \"grpc\"\n", "t"),
            Err(ConfigError::Parse { .. })
        ));
    }

    #[test]
    fn parses_partial_files_and_rejects_unknown_keys() {
        let c = Config::from_toml(
            "[workers]\nthreads = 2\n[safety]\nmax_rotation_jump_deg = 45.0\n",
            "t",
        )
        .expect("valid");
        assert_eq!(c.workers.threads, 2);
        assert_eq!(c.safety.max_rotation_jump_deg, 45.0);
        assert_eq!(c.workers.queue_capacity, 32);
        assert!(matches!(
            Config::from_toml("[workers]\nthread = 2\n", "t"),
            Err(ConfigError::Parse { .. })
        ));
        assert!(matches!(
            Config::from_toml("[workers]\nthreads = 0\n", "t"),
            Err(ConfigError::Invalid(_))
        ));
    }
}

#[cfg(test)]
mod foxglove_live {
    use super::*;

    #[test]
    fn the_live_view_is_off_and_on_loopback_by_default() {
        let c = Config::default();
        assert!(!c.foxglove.live && !c.foxglove.allow_remote);
        assert!(c.foxglove.live_bind.ip().is_loopback());
        assert_eq!(c.foxglove.live_bind.port(), 8765);
    }

    #[test]
    fn a_live_view_beyond_loopback_is_refused_unless_allowed() {
        let on = |bind: &str, extra: &str| {
            Config::from_toml(
                &format!("[foxglove]\nlive = true\nlive_bind = \"{bind}\"\n{extra}"),
                "t",
            )
        };
        on("127.0.0.1:8765", "").expect("loopback is fine");
        on("[::1]:8765", "").expect("IPv6 loopback is fine");
        for bind in ["0.0.0.0:8765", "10.1.2.3:8765", "[::]:8765"] {
            let e = on(bind, "").expect_err("non-loopback refused").to_string();
            assert!(
                e.contains("foxglove.live_bind") && e.contains("allow_remote"),
                "{e}"
            );
            on(bind, "allow_remote = true").expect("allowed explicitly");
        }
        // Off, the address is not looked at.
        Config::from_toml("[foxglove]\nlive_bind = \"0.0.0.0:8765\"\n", "t")
            .expect("unused bind is fine");
        assert!(Config::from_toml("[foxglove]\nlive_port = 1\n", "t").is_err());
    }
}

#[cfg(test)]
mod example_file {
    use super::*;

    /// deploy/e3pose.toml documents every key with its default; keep them in step.
    #[test]
    fn the_shipped_example_is_the_defaults() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/e3pose.toml");
        let c = Config::load(Path::new(path)).expect("example parses");
        assert_eq!(c, Config::default());
    }
}
