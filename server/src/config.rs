//! Server configuration: a TOML file, overridden by flags and environment.
//! Every key, with its default, is in `deploy/e3pose.toml`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use crate::safety::SafetyLimits;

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
    pub logging: LoggingConfig,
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
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// Largest gRPC message accepted, MiB.
    pub max_message_mib: usize,
    /// Largest navigator accepted, voxels.
    pub max_voxels: u64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordingConfig {
    pub enabled: bool,
    pub dir: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoggingConfig {
    /// "text" or "json".
    pub format: String,
    /// tracing filter, e.g. "info" or "e3pose_server=debug".
    pub filter: String,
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
        }
    }
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            max_message_mib: 64,
            max_voxels: crate::convert::DEFAULT_MAX_VOXELS,
        }
    }
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            dir: PathBuf::from("recordings"),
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
        if self.workers.queue_capacity == 0 {
            return Err(ConfigError::Invalid(
                "workers.queue_capacity must be at least 1".into(),
            ));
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
        let s = &self.safety;
        if s.min_brain_ml.partial_cmp(&s.max_brain_ml) != Some(std::cmp::Ordering::Less) {
            return Err(ConfigError::Invalid(
                "safety.min_brain_ml must be below max_brain_ml".into(),
            ));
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
