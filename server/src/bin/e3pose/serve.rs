//! `e3pose serve`: the daemon, until SIGTERM or Ctrl-C.

use std::process::ExitCode;

use anyhow::Context;
use e3pose_engine::model::Model;
use e3pose_server::cli::{init_logging, load_model};
use e3pose_server::config::Config;

use crate::server_args::{ServerArgs, env_token};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    server: ServerArgs,
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        let cfg = self.server.config()?;
        init_logging(&cfg.logging.format, &cfg.logging.filter);
        // Secrets are checked before the model loads: a bad token file fails fast.
        let security = e3pose_server::security::Security::load(&cfg, env_token()?)?;
        let model = load_model(&cfg.model.dir, self.server.backend)?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .context("starting the async runtime")?;
        rt.block_on(serve(cfg, model, security))?;
        Ok(ExitCode::SUCCESS)
    }
}

async fn serve(
    cfg: Config,
    model: Model,
    security: e3pose_server::security::Security,
) -> anyhow::Result<()> {
    survive_the_file_size_limit();
    let running = e3pose_server::serve::start_secured(&cfg, model, security).await?;
    tracing::info!(grpc = %running.grpc_addr, http = %running.http_addr, "e3pose serving");
    let stop = running.stopper();
    tokio::spawn(async move {
        shutdown_signal().await;
        tracing::info!("shutdown requested; finishing in-flight work");
        let _ = stop.send(true);
    });
    running.wait().await
}

/// A file-size limit (`ulimit -f`, systemd `LimitFSIZE`) would kill the
/// daemon mid-exam with SIGXFSZ once a recording reached it. With the signal
/// caught, the write fails instead (EFBIG), and the recorder stops that
/// recording and says so, as it does for a full disk; every session goes on.
fn survive_the_file_size_limit() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::from_raw(libc::SIGXFSZ)) {
            Ok(mut limit) => {
                tokio::spawn(async move {
                    while limit.recv().await.is_some() {
                        tracing::warn!(
                            "a write reached the file-size limit (SIGXFSZ); that recording stops"
                        );
                    }
                });
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot catch SIGXFSZ: a file-size limit would stop the server")
            }
        }
    }
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                    return;
                }
            };
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
