//! `e3pose`: the fetal head pose feedback server and the daemon's own tools
//! (pre-exam check, pipeline bench, pose estimates of NIfTI files, in-process
//! replay). One module per subcommand; this file only dispatches.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bench;
mod check;
mod estimate;
mod replay;
mod serve;
mod server_args;

#[derive(Parser, Debug)]
#[command(
    name = "e3pose",
    version,
    about = "Real-time fetal head pose feedback for MRI (E(3)-Pose)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the feedback server (gRPC + HTTP). The bearer token may come
    /// from E3POSE_TOKEN instead of auth.token_file.
    Serve(serve::Args),
    /// Pre-exam check: configuration, security files, model bundle, backend,
    /// a timed warm-up estimate, ports, recording directory and disk space.
    /// Prints PASS or FAIL per item; exits non-zero on any FAIL.
    Check(check::Args),
    /// Time the whole pipeline per stage on one navigator (NIfTI).
    Bench(bench::Args),
    /// Re-run a recorded session (MCAP) in-process and compare every
    /// prescription with the recorded one; exits non-zero when one moved
    /// beyond the limits. (Against a live server: `e3pose-lab replay`.)
    Replay(replay::Args),
    /// Estimate head poses in NIfTI volumes (files or directories).
    Estimate(estimate::Args),
}

fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Serve(a) => a.run(),
        Command::Check(a) => a.run(),
        Command::Bench(a) => a.run(),
        Command::Replay(a) => a.run(),
        Command::Estimate(a) => a.run(),
    };
    result.unwrap_or_else(|e| {
        eprintln!("error: {e:#}");
        ExitCode::FAILURE
    })
}
