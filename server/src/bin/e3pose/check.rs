//! `e3pose check`: the pre-exam check, PASS or FAIL per item.

use std::path::PathBuf;
use std::process::ExitCode;

use e3pose_server::cli::{exit_code, init_logging};

use crate::server_args::{ServerArgs, env_token};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    server: ServerArgs,
    /// Navigator (NIfTI) for the warm-up estimate; the built-in example
    /// (docs/examples/navigator-ga30-6mm.nii.gz, a 30-week head) by default.
    #[arg(long)]
    navigator: Option<PathBuf>,
    /// Budget for the warm-up estimate, ms (default: workers.reply_budget_ms, or 1000 when that is 0).
    #[arg(long)]
    budget_ms: Option<u64>,
    /// Least free space on the recording file system, MiB.
    #[arg(long, default_value_t = e3pose_server::check::DEFAULT_MIN_FREE_MIB)]
    min_free_mib: u64,
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        init_logging("text", "error");
        let origin = match &self.server.config {
            Some(p) => p.display().to_string(),
            None => "built-in defaults (no --config)".into(),
        };
        let options = e3pose_server::check::CheckOptions {
            // `{e}`: the config errors name their cause themselves.
            config: self.server.config().map_err(|e| e.to_string()),
            config_origin: origin,
            backend: self.server.backend.request(),
            navigator: self.navigator,
            budget_ms: self.budget_ms,
            min_free_mib: self.min_free_mib,
            env_token: env_token()?,
        };
        let mut stdout = std::io::stdout();
        let passed = e3pose_server::check::run(&options, &mut stdout)?;
        Ok(exit_code(passed))
    }
}
