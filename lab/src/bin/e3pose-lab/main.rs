//! `e3pose-lab`: the tools that need both the engine and the simulator.
//! One module per subcommand; this file only dispatches.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod demo;
mod replay;
mod sensitivity;

#[derive(Parser, Debug)]
#[command(
    name = "e3pose-lab",
    version,
    about = "e3pose tools on the simulator: loopback demo, sensitivity study, live replay"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Start the server on loopback, run a short simulated closed-loop scan
    /// against it over gRPC, and print and keep what happened.
    Demo(demo::Args),
    /// Rotation-error sensitivity study: navigator voxel size (with and
    /// without the spin-history band), initial head orientation and lesion
    /// size; E(3)-Pose in-process against motion-blind and an eyes-and-brain
    /// landmark baseline (on the U-Net's masks and on the true labels), all
    /// on the same simulated navigators. Writes sensitivity.json,
    /// sensitivity.md and three PNG figures to --out.
    Sensitivity(sensitivity::Args),
    /// Send a recorded session (MCAP) to a live server and compare every
    /// prescription with the recorded one; exits non-zero when one moved
    /// beyond the limits. (In-process: `e3pose replay`.)
    Replay(replay::Args),
}

fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Demo(a) => a.run(),
        Command::Sensitivity(a) => a.run(),
        Command::Replay(a) => a.run(),
    };
    result.unwrap_or_else(|e| {
        eprintln!("error: {e:#}");
        ExitCode::FAILURE
    })
}
