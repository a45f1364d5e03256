//! `follower replay`: a recorded video through the same [`Pipeline::step`] the flight loop
//! calls, with telemetry (JSON lines), an overlay video and a summary.
//!
//! Given a flight folder (the flight recorder's), it replays its `frames.y4m` with its
//! `config.toml` (unless `--config` names another), and with `--setpoints FILE` it re-runs the
//! link too: the flight's supervisor and failsafe, fed the recorded autopilot messages, turns
//! and times of `link_inputs.jsonl` and this replay's proposals, write every message the link
//! would have sent, in the format of the flight's own `setpoints.jsonl` (`crate::link::journal`),
//! so the two files can be compared.
//!
//! A truncated or corrupt video ends the replay with a clear message and a non-zero exit; the
//! telemetry and overlay files hold every frame read before it, flushed. Deterministic: frame
//! timestamps come from the video and the core reads no clock, so two replays (and a replay of
//! a recorded flight) write the same telemetry, byte for byte. Stage timings are measured here,
//! around the core, and go to the summary only.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use crate::overlay::OverlayWriter;
use crate::pipeline::{Pipeline, StepRecord};
use crate::source::{self, FrameSource};
use crate::telemetry::TelemetryWriter;
pub use crate::timing::StageStat;

/// What a replay did, and how it ended: the one run loop's summary and outcome.
pub use crate::run::{RunOutcome as ReplayOutcome, RunSummary as ReplaySummary};

/// Where the per-frame results go.
pub trait ReplaySink {
    fn frame(&mut self, pipeline: &Pipeline, rec: &StepRecord) -> anyhow::Result<()>;
    fn finish(&mut self) -> anyhow::Result<()>;
}

/// Telemetry file and overlay video, either optional.
pub struct FileSinks<W: Write> {
    pub telemetry: Option<TelemetryWriter<W>>,
    pub overlay: Option<OverlayWriter<std::io::BufWriter<std::fs::File>>>,
}

impl<W: Write> ReplaySink for FileSinks<W> {
    fn frame(&mut self, p: &Pipeline, rec: &StepRecord) -> anyhow::Result<()> {
        if let Some(t) = &mut self.telemetry {
            t.write(rec).context("cannot write telemetry")?;
        }
        if let Some(o) = &mut self.overlay {
            let cam = p.camera();
            o.write(p.model_input(), p.heatmap(), p.threshold(), rec, |b| cam.project_body(b))
                .map_err(|e| anyhow::anyhow!("cannot write the overlay: {e}"))?;
        }
        Ok(())
    }
    fn finish(&mut self) -> anyhow::Result<()> {
        if let Some(t) = &mut self.telemetry {
            t.flush().context("cannot write telemetry")?;
        }
        Ok(())
    }
}

/// The replay's edges of the one run loop ([`crate::run`]): the recorded attitude (the
/// default), every record to the sink, a progress bar, and the first source error ends it.
struct ReplayEdges<'a> {
    sink: &'a mut dyn ReplaySink,
    progress: Option<&'a indicatif::ProgressBar>,
}

impl crate::run::Edges for ReplayEdges<'_> {
    fn stepped(&mut self, pipeline: &Pipeline, _frame: &crate::frame::FrameRef<'_>) -> anyhow::Result<()> {
        self.sink.frame(pipeline, pipeline.record())?;
        if let Some(p) = self.progress {
            p.inc(1);
        }
        Ok(())
    }
    fn finish(&mut self) -> anyhow::Result<()> {
        self.sink.finish()
    }
}

/// Runs every frame of `src` through `pipeline`, in the loop `follower fly` runs
/// ([`crate::run::run`]). Stops at the end of the source or at the first source error
/// (reported in the outcome); the sink is finished (flushed) either way.
pub fn run(
    pipeline: &mut Pipeline,
    src: &mut dyn FrameSource,
    sink: &mut dyn ReplaySink,
    progress: Option<&indicatif::ProgressBar>,
) -> ReplayOutcome {
    crate::run::run(pipeline, src, &mut ReplayEdges { sink, progress })
}

#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// Y4M file (mono or 4:2:0), `-` for Y4M on stdin, a folder of PNG/JPEG frames (with
    /// --fps), or a flight folder of the flight recorder.
    pub video: PathBuf,
    /// With a flight folder: re-run the link as well, and write every message it would have sent
    /// here (JSON lines, as the flight's setpoints.jsonl).
    #[arg(long)]
    pub setpoints: Option<PathBuf>,
    #[command(flatten)]
    pub shared: crate::config::SharedArgs,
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

/// `follower replay`.
/// Says in the log which config a subcommand runs with.
pub fn log_origin(origin: &crate::config::ConfigOrigin) {
    match origin {
        crate::config::ConfigOrigin::File(p) => tracing::info!(config = %p.display(), "using this config"),
        crate::config::ConfigOrigin::Defaults => {
            tracing::info!("no config/follower.toml found; using the built-in defaults")
        }
    }
}

/// A flight folder of the flight recorder: `frames.y4m` and `flight.json` in it.
fn flight_folder(p: &Path) -> Option<&Path> {
    (p.is_dir() && p.join("frames.y4m").is_file() && p.join("flight.json").is_file()).then_some(p)
}

/// The link of a recorded flight, re-run from its journal, as a sink of the replay's records.
struct LinkSink<'a> {
    link: crate::link::journal::LinkReplay<std::io::BufWriter<std::fs::File>>,
    inner: &'a mut dyn ReplaySink,
}

impl ReplaySink for LinkSink<'_> {
    fn frame(&mut self, pipeline: &Pipeline, rec: &StepRecord) -> anyhow::Result<()> {
        self.link.propose(crate::link::Proposal::from(rec))?;
        self.inner.frame(pipeline, rec)
    }
    fn finish(&mut self) -> anyhow::Result<()> {
        let r = self.inner.finish();
        self.link.finish()?;
        r
    }
}

/// The link as the flight in `folder` opened it (its config, engage flag and frame rate), re-run
/// from its `link_inputs.jsonl`, writing to `out`.
fn link_replay(
    cfg: &crate::config::Config,
    folder: &Path,
    out: &Path,
) -> anyhow::Result<crate::link::journal::LinkReplay<std::io::BufWriter<std::fs::File>>> {
    let journal_path = folder.join("link_inputs.jsonl");
    let journal = std::fs::read_to_string(&journal_path).with_context(|| {
        format!("--setpoints: cannot read {} (a flight recorded before the link's journal?)", journal_path.display())
    })?;
    let flight: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(folder.join("flight.json"))?)
        .with_context(|| format!("{} is not JSON", folder.join("flight.json").display()))?;
    let engage = flight["flight"]["engage"].as_bool().context("flight.json has no flight.engage")?;
    let fps = flight["flight"]["fps"].as_f64().context("flight.json has no flight.fps")?;
    // The signing key signs bytes, and decides nothing: the replay does not need the file.
    let mut link_cfg = cfg.raw.link.clone();
    link_cfg.signing_key_file.clear();
    let params = link_cfg.validate(&cfg.base_dir)?;
    let failsafe = cfg.raw.failsafe.validate()?;
    let opts =
        crate::link::LinkOptions { engage, failsafe: failsafe.settings(fps), max_speed_mps: cfg.control.max_speed_mps };
    let w = std::io::BufWriter::new(create(out)?);
    Ok(crate::link::journal::LinkReplay::new(&params, opts, &journal, w)?)
}

pub fn run_cli(args: &ReplayArgs) -> anyhow::Result<ExitCode> {
    let flight = flight_folder(&args.video);
    let mut shared = args.shared.clone();
    if let Some(f) = flight {
        if shared.config.is_none() && f.join("config.toml").is_file() {
            shared.config = Some(f.join("config.toml"));
        }
    }
    let (cfg, origin) = shared.resolve()?;
    log_origin(&origin);
    let video = flight.map_or_else(|| args.video.clone(), |f| f.join("frames.y4m"));
    let link = match (&args.setpoints, flight) {
        (None, _) => None,
        (Some(out), Some(f)) => Some(link_replay(&cfg, f, out)?),
        (Some(_), None) => anyhow::bail!(
            "--setpoints re-runs the link of a recorded flight: give a flight folder (with frames.y4m, \
             flight.json and link_inputs.jsonl), not {}",
            args.video.display()
        ),
    };
    let mut src =
        source::open_recording(&video, args.fps).with_context(|| format!("cannot read {}", video.display()))?;
    let mut pipeline = Pipeline::from_config(&cfg)?;
    tracing::info!(source = %src.describe(), model = %cfg.inference.model.display(), "replaying");

    let telemetry = match &args.telemetry {
        Some(p) => Some(TelemetryWriter::new(create(p)?)),
        None => None,
    };
    let overlay = match &args.overlay {
        Some(p) => {
            let (w, h) = pipeline.input_size();
            let fps = src.frame_rate_hz().unwrap_or(24.0);
            Some(
                OverlayWriter::new(std::io::BufWriter::new(create(p)?), w, h, fps)
                    .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display()))?,
            )
        }
        None => None,
    };
    let mut sinks = FileSinks { telemetry, overlay };

    let bar = (!args.no_progress && std::io::stderr().is_terminal()).then(|| {
        let b = match src.len_hint() {
            Some(n) => indicatif::ProgressBar::new(n),
            None => indicatif::ProgressBar::new_spinner(),
        };
        b.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {pos}/{len} frames {per_sec} {wide_bar}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });
    let (out, sent) = match link {
        Some(link) => {
            let mut sink = LinkSink { link, inner: &mut sinks };
            let out = run(&mut pipeline, src.as_mut(), &mut sink, bar.as_ref());
            (out, Some(sink.link.sent))
        }
        None => (run(&mut pipeline, src.as_mut(), &mut sinks, bar.as_ref()), None),
    };
    drop(sinks); // flushes the overlay
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let mut stdout = std::io::stdout().lock();
    let _ = write!(stdout, "{}", out.summary);
    if let (Some(n), Some(p)) = (sent, &args.setpoints) {
        let _ = writeln!(stdout, "link re-run:      {n} messages sent, in {}", p.display());
    }
    let _ = stdout.flush();
    match out.error {
        None => Ok(ExitCode::SUCCESS),
        Some(e) => {
            if let Some(p) = &args.telemetry {
                eprintln!("telemetry for the {} frames read is complete in {}", out.summary.frames, p.display());
            }
            Err(e)
        }
    }
}

fn create(p: &Path) -> anyhow::Result<std::fs::File> {
    std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))
}
