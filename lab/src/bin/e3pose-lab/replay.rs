//! `e3pose-lab replay`: a recorded session sent to a live server, compared
//! prescription by prescription.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use e3pose_client_sim::cli_security::ClientSecurityArgs;
use e3pose_server::cli::{ReplayArgs, finish_replay, init_logging, progress_bar};
use e3pose_server::replay::{Outcome, Recording, ReplayReport};

#[derive(clap::Args, Debug)]
pub struct Args {
    recording: PathBuf,
    /// The live server (host:port).
    #[arg(long)]
    against: String,
    #[command(flatten)]
    replay: ReplayArgs,
    /// Token and TLS for a secured server.
    #[command(flatten)]
    security: ClientSecurityArgs,
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        init_logging("text", "warn");
        let recording = Recording::read(&self.recording)?;
        let bar = progress_bar(
            recording.exchanges.len() as u64,
            "replaying {bar:30} {pos}/{len} navigators",
        );
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .context("starting the async runtime")?;
        let target = self.security.target(&self.against)?;
        let outcomes = rt.block_on(e3pose_lab::replay_live::replay_live(
            &recording,
            target,
            self.replay.pace.into(),
            |done: usize, _| bar.set_position(done as u64),
        ))?;
        bar.finish_and_clear();
        let model_id = outcomes
            .iter()
            .flatten()
            .find_map(|x| match x {
                Outcome::Prescription(p) => Some(p.model_id.clone()),
                _ => None,
            })
            .unwrap_or_else(|| format!("server at {}", self.against));
        let report = ReplayReport::from_outcomes(
            &self.recording.display().to_string(),
            &recording,
            &model_id,
            self.replay.thresholds.into(),
            &outcomes,
        );
        finish_replay(&report, self.replay.json.as_deref())
    }
}
