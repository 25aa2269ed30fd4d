//! What `serve` and `check` share: the configuration file and its overrides.

use std::path::PathBuf;

use e3pose_server::cli::BackendChoice;
use e3pose_server::config::Config;

#[derive(clap::Args, Debug)]
pub struct ServerArgs {
    /// TOML configuration (every key documented in deploy/e3pose.toml).
    #[arg(long, env = "E3POSE_CONFIG")]
    pub config: Option<PathBuf>,
    /// Model bundle directory (overrides model.dir).
    #[arg(long, env = "E3POSE_MODEL")]
    model: Option<PathBuf>,
    #[arg(long, env = "E3POSE_BACKEND", value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// gRPC listen address (overrides listen.grpc).
    #[arg(long, env = "E3POSE_GRPC_LISTEN")]
    grpc_listen: Option<std::net::SocketAddr>,
    /// HTTP listen address (overrides listen.http).
    #[arg(long, env = "E3POSE_HTTP_LISTEN")]
    http_listen: Option<std::net::SocketAddr>,
    /// Recording directory (overrides recording.dir).
    #[arg(long, env = "E3POSE_RECORD_DIR")]
    record_dir: Option<PathBuf>,
    /// Worker threads (overrides workers.threads).
    #[arg(long, env = "E3POSE_WORKERS")]
    workers: Option<usize>,
}

impl ServerArgs {
    /// The configuration file (or the defaults) with the flags applied, validated.
    pub fn config(&self) -> anyhow::Result<Config> {
        let mut cfg = match &self.config {
            Some(p) => Config::load(p)?,
            None => Config::default(),
        };
        if let Some(m) = &self.model {
            cfg.model.dir = m.clone();
        }
        if let Some(a) = self.grpc_listen {
            cfg.listen.grpc = a;
        }
        if let Some(a) = self.http_listen {
            cfg.listen.http = a;
        }
        if let Some(d) = &self.record_dir {
            cfg.recording.dir = d.clone();
        }
        if let Some(w) = self.workers {
            cfg.workers.threads = w;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The token from the environment, if set (not as a flag: flags show in `ps`).
pub fn env_token() -> anyhow::Result<Option<String>> {
    match std::env::var(e3pose_server::security::TOKEN_ENV) {
        Ok(t) => Ok(Some(t)),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => {
            anyhow::bail!("{} is not valid text", e3pose_server::security::TOKEN_ENV)
        }
    }
}
