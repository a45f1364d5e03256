//! Command line: flags in a raw layer (clap, no system calls), then [`run`] builds the real
//! objects once, validated, and dispatches.
//!
//! `follower replay VIDEO [--config F] [--model M] [--telemetry out.jsonl] [--overlay out.y4m]
//! [--fps N]`. Without `--config`, `config/follower.toml` is looked for in the current folder
//! and in the folders above the executable (the repository root for `target/*/follower`);
//! without one, the built-in defaults apply, relative to the current folder
//! ([`crate::config::SharedArgs`], flattened into every subcommand's arguments). Each subcommand's arguments live with the subcommand
//! (`replay::ReplayArgs`, `fly::FlyArgs`, `check::CheckArgs`); nothing imports this module but
//! `main`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "follower",
    version,
    about = "Follow a leader quadcopter with a webcam: segmentation CNN, Kalman filter, velocity setpoints"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run a recorded video through the flight core: telemetry, overlay, summary.
    Replay(crate::replay::ReplayArgs),
    // -- `fly` (issue 4) goes here. --
    /// Fly: camera (or Y4M) in, velocity setpoints out to the autopilot over MAVLink.
    Fly(crate::fly::FlyArgs),
    /// Preflight: config, ONNX Runtime, model, camera, serial port, autopilot heartbeat,
    /// recorder space, clock; one PASS/FAIL/SKIP line each, exit 1 on any FAIL.
    Check(crate::check::CheckArgs),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Replay(args) => crate::replay::run_cli(&args),
        Command::Fly(args) => crate::fly::run_cli(&args),
        Command::Check(args) => crate::check::run_cli(&args),
    }
}
