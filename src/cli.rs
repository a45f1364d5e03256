//! Command line: flags in a raw layer (clap, no system calls), then [`run`] builds the real
//! objects once, validated, and dispatches.
//!
//! `follower replay VIDEO [--config F] [--model M] [--telemetry out.jsonl] [--overlay out.y4m]
//! [--fps N]`. Without `--config`, `config/follower.toml` is looked for in the current folder
//! and in the folders above the executable (the repository root for `target/*/follower`);
//! without one, the built-in defaults apply, relative to the current folder.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};

use crate::config::Config;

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
    Replay(ReplayArgs),
    // -- `fly` (issue 4) goes here. --
    /// Fly: camera (or Y4M) in, velocity setpoints out to the autopilot over MAVLink.
    Fly(crate::fly::FlyArgs),
    /// Preflight: config, ONNX Runtime, model, camera, serial port, autopilot heartbeat,
    /// recorder space, clock; one PASS/FAIL/SKIP line each, exit 1 on any FAIL.
    Check(crate::check::CheckArgs),
}

#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// Y4M file (mono or 4:2:0), `-` for Y4M on stdin, or a folder of PNG/JPEG frames (with --fps).
    pub video: PathBuf,
    /// Config file (default: config/follower.toml of the repository).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// ONNX model, overriding `inference.model` (relative to the current folder).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Write per-frame telemetry (JSON lines) here.
    #[arg(long)]
    pub telemetry: Option<PathBuf>,
    /// Write an overlay video (Y4M) here.
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Frame rate of a folder of frames, frames per second.
    #[arg(long)]
    pub fps: Option<f64>,
    /// Never show a progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

/// `config/follower.toml` in the current folder or above the executable.
pub fn default_config_path() -> Option<PathBuf> {
    let rel = Path::new("config").join("follower.toml");
    let mut dirs: Vec<PathBuf> = std::env::current_dir().ok().into_iter().collect();
    if let Ok(exe) = std::env::current_exe() {
        dirs.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    dirs.into_iter().map(|d| d.join(&rel)).find(|p| p.is_file())
}

/// Loads `--config`, or the default file, or the built-in defaults.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<Config> {
    match path {
        Some(p) => Ok(Config::load(p)?),
        None => match default_config_path() {
            Some(p) => {
                tracing::info!(config = %p.display(), "using the repository's config");
                Ok(Config::load(&p)?)
            }
            None => {
                let cwd = std::env::current_dir().context("no current folder")?;
                tracing::info!("no config/follower.toml found; using the built-in defaults");
                Ok(Config::defaults(&cwd))
            }
        },
    }
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Replay(args) => crate::replay::run_cli(&args),
        Command::Fly(args) => crate::fly::run_cli(&args),
        Command::Check(args) => crate::check::run_cli(&args),
    }
}
