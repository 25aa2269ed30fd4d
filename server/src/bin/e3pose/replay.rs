//! `e3pose replay`: a recorded session re-run in-process with a model and a
//! configuration's safety limits, compared prescription by prescription.

use std::path::PathBuf;
use std::process::ExitCode;

use e3pose_server::cli::{ModelArgs, ReplayArgs, finish_replay, init_logging, progress_bar};
use e3pose_server::config::Config;
use e3pose_server::replay::{Recording, ReplayReport, replay_offline};

#[derive(clap::Args, Debug)]
pub struct Args {
    recording: PathBuf,
    /// The model to replay with.
    #[command(flatten)]
    model: ModelArgs,
    /// Server configuration whose safety limits the replay applies.
    #[arg(long)]
    config: Option<PathBuf>,
    #[command(flatten)]
    replay: ReplayArgs,
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        init_logging("text", "warn");
        let recording = Recording::read(&self.recording)?;
        let cfg = match &self.config {
            Some(p) => Config::load(p)?,
            None => Config::default(),
        };
        let model = self.model.load()?;
        let bar = progress_bar(
            recording.exchanges.len() as u64,
            "replaying {bar:30} {pos}/{len} navigators",
        );
        let outcomes = replay_offline(
            &recording,
            &model,
            &cfg.safety,
            cfg.limits.max_voxels,
            self.replay.pace.into(),
            |done: usize, _| bar.set_position(done as u64),
        )?;
        bar.finish_and_clear();
        let report = ReplayReport::from_outcomes(
            &self.recording.display().to_string(),
            &recording,
            &model.id,
            self.replay.thresholds.into(),
            &outcomes,
        );
        finish_replay(&report, self.replay.json.as_deref())
    }
}
