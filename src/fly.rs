//! `follower fly [--config F] [--source S] [--pace P] [--link L] [--engage] [--model M]`: the
//! flight loop.
//!
//! One synchronous loop, the one `follower replay` runs too ([`crate::run`]): a frame from the
//! source (V4L2 camera, or Y4M from a file or stdin), held until its time when the source is
//! paced ([`Pace`]), the core's [`Pipeline::step`], the proposal to the link (which sends the
//! frame's setpoint at once, after the failsafe), and the step to the flight recorder. What is
//! the flight's own is its edges ([`FlyEdges`]: pacing, the link's ATTITUDE, the link and the
//! recorder, a lost camera, the signal); `run_cli` opens them in the order below.
//! Everything that must keep going when the loop is stuck in a read (HEARTBEAT, the >= 10 Hz
//! zero keepalive, zero within 2 frame periods of a stall) lives in the link's sender thread.
//!
//! Start-up order: config (all sections validated before anything opens), the core (model and
//! ONNX Runtime), the source (its frame rate sets the frame timeout), the link, the recorder.
//!
//! Pacing (`--pace`, Y4M only; a camera is live): `realtime`, the default for a file, plays
//! each frame at its own time (its timestamp from the first frame's, on a monotonic clock);
//! `lockstep` (alias `fast`), the default for stdin, takes each frame as soon as it is read,
//! so the writer sets the pace (the simulator writes frame k + 1 once it has frame k's
//! setpoint) and a file goes through as fast as the core runs. Before issue 14 every Y4M
//! source was `lockstep`: an 8 s clip went out as 244 setpoints in 0.22 s.
//!
//! Ending:
//! - end of the Y4M input, or SIGINT / SIGTERM: zero velocity (streamed for
//!   [`link::SHUTDOWN_ZERO_S`], the transport drained), recorder flushed, exit 0;
//! - a source that fails for good (truncated file, I/O error): the same, then exit 1;
//! - a signal while the loop is blocked in a read that the signal does not interrupt (stdin):
//!   a watchdog thread does the zero and the flush itself and exits 0.
//!
//! Attitude de-rotation (`link.attitude_derotation`): each frame goes to the core with the
//! follower's roll and pitch from the link's newest ATTITUDE if it is fresh
//! (`link.attitude_max_age_s`), and without one otherwise (logged, and a recorder event, on
//! every change); the recorder stores it with the frame, so a replay de-rotates the same way.
//!
//! systemd (`Type=notify`, `WatchdogSec=`; see `crate::sdnotify`, no-ops outside systemd):
//! `READY=1` once the model is loaded and the source, link and recorder are open; `WATCHDOG=1`
//! (rate-limited to half of `WatchdogSec=`) from the top of every turn of the frame loop, and
//! also from the signal-watchdog thread while the loop's last turn is recent enough for a
//! healthy loop (a camera read may block up to `source.read_timeout_s`), so a hung loop stops
//! the pings and gets restarted; `STOPPING=1` when shutting down.
//!
//! A lost camera (unplugged) is reported (log, STATUSTEXT, recorder event), zero goes out at
//! once, and the camera reopens with back-off while the link keeps streaming.

use crate::camera::{self, SourceSpec};
use crate::failsafe::LostLeaderAction;
use crate::frame::FrameRef;
use crate::link::{self, Link, LinkOptions, Proposal};
use crate::pipeline::Pipeline;
use crate::recorder::{FlightMeta, FramesKind, Recorder, RecorderStats};
use crate::run::Ended;
use crate::source::SourceError;
use anyhow::{bail, Context};
use mavlink::dialects::common::MavSeverity;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// `follower fly` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct FlyArgs {
    #[command(flatten)]
    pub shared: crate::config::SharedArgs,
    /// Frame source: `v4l:/dev/video0`, `y4m:PATH`, or `y4m:-` (Y4M on stdin). Overrides
    /// `source.uri` (default v4l:/dev/video0).
    #[arg(long)]
    pub source: Option<String>,
    /// How a Y4M source is paced: `realtime` plays each frame at its own time (the header's
    /// frame rate, or the recorder's `Xt` stamps) on a monotonic clock; `lockstep` (or `fast`)
    /// takes each frame as soon as it is read, so the writer of stdin sets the pace (the
    /// simulator) and a file plays as fast as the core runs. Default: realtime for `y4m:PATH`,
    /// lockstep for `y4m:-`. Not for a camera, which is live.
    #[arg(long, value_enum)]
    pub pace: Option<Pace>,
    /// MAVLink address: `serial:/dev/ttyACM0:921600`, `udpout:127.0.0.1:14540`,
    /// `udpin:0.0.0.0:14550`, `tcpout:HOST:PORT`. Overrides `link.address`.
    #[arg(long)]
    pub link: Option<String>,
    /// Request OFFBOARD (PX4) or GUIDED (ArduPilot Copter) once the autopilot is armed and the
    /// setpoint stream runs, until the mode is first confirmed; once the pilot leaves it, it is
    /// never requested again (commands resume only if the pilot selects it again). Without it
    /// the binary never changes the mode: the pilot does.
    #[arg(long)]
    pub engage: bool,
}

/// How a Y4M source is paced (`--pace`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Pace {
    /// Each frame at its own time: its timestamp from the first frame's, on a monotonic clock.
    Realtime,
    /// Each frame as soon as it is read: the writer (or the core's speed) sets the pace.
    #[value(alias = "fast")]
    Lockstep,
}

impl Pace {
    /// The default for a source: realtime for a Y4M file, lockstep for stdin (the simulator
    /// drives it frame by frame), `None` for a camera (live: never paced).
    pub fn default_for(spec: &SourceSpec) -> Option<Pace> {
        match spec {
            SourceSpec::Y4mFile(_) => Some(Pace::Realtime),
            SourceSpec::Y4mStdin => Some(Pace::Lockstep),
            SourceSpec::V4l(_) => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Pace::Realtime => "realtime",
            Pace::Lockstep => "lockstep",
        }
    }
}

/// A frame more than this late (the core or the disk was slow) restarts the realtime clock
/// from it, instead of the frames after it catching up as fast as they can be read.
pub const PACE_MAX_LAG: Duration = Duration::from_millis(250);
/// The longest a paced frame is held after it was read: a longer gap in the timestamps (a
/// recorded flight whose camera was away) is shortened to this, and the clock restarts from
/// that frame.
pub const PACE_MAX_GAP: Duration = Duration::from_secs(10);

/// `--pace realtime`: when each frame is due.
#[derive(Debug, Default)]
struct Pacer {
    /// A frame's timestamp (s) and when it went to the core: the clock's origin.
    anchor: Option<(f64, Instant)>,
}

impl Pacer {
    /// When the frame stamped `t_s` (s, non-decreasing) is due, read at `now`.
    fn due(&mut self, t_s: f64, now: Instant) -> Instant {
        let Some((t0, w0)) = self.anchor else {
            self.anchor = Some((t_s, now));
            return now;
        };
        let ahead = Duration::try_from_secs_f64((t_s - t0).max(0.0)).unwrap_or(Duration::MAX);
        let due = w0.checked_add(ahead).filter(|d| d.saturating_duration_since(now) <= PACE_MAX_GAP);
        match due {
            Some(d) if now.saturating_duration_since(d) <= PACE_MAX_LAG => d,
            // Too late, or too far ahead: this frame now (late) or after the longest gap.
            _ => {
                let d = if due.is_none() { now + PACE_MAX_GAP } else { now };
                self.anchor = Some((t_s, d));
                d
            }
        }
    }
}

/// When the frame loop last began a turn, for the systemd watchdog: pings sent from another
/// thread must stop when the loop stops turning, or a hung loop would never be restarted.
struct LoopPulse {
    base: Instant,
    /// Milliseconds since `base` of the last turn; `u64::MAX` before the first.
    last_ms: AtomicU64,
}

impl LoopPulse {
    fn new() -> LoopPulse {
        LoopPulse { base: Instant::now(), last_ms: AtomicU64::new(u64::MAX) }
    }
    /// The loop begins a turn.
    fn beat(&self) {
        self.last_ms.store(self.base.elapsed().as_millis() as u64, Ordering::SeqCst);
    }
    /// Whether the loop has turned within `bound`.
    fn alive_within(&self, bound: Duration) -> bool {
        let last = self.last_ms.load(Ordering::SeqCst);
        last != u64::MAX && (self.base.elapsed().as_millis() as u64).saturating_sub(last) <= bound.as_millis() as u64
    }
}

/// What a flight did, printed at the end.
#[derive(Debug, Clone, Default)]
pub struct FlySummary {
    /// Frames through the core.
    pub frames: u64,
    /// Frames with an accepted detection.
    pub detections: u64,
    /// Frames whose core command was non-zero.
    pub commands: u64,
    /// Frames dropped by the source (corrupt JPEG, ...).
    pub dropped_frames: u64,
    /// Times the camera was lost.
    pub camera_losses: u64,
    /// Why the loop ended.
    pub ended_by: String,
    /// Link counters.
    pub link: link::LinkStats,
    /// Recorder counters, if it ran.
    pub recorder: Option<RecorderStats>,
    /// The flight folder.
    pub folder: Option<PathBuf>,
    /// Median and p99 of each stage of the core, microseconds, in
    /// [`crate::pipeline::StageTimes::NAMES`] order (measured here, around the core).
    pub stages: [crate::timing::StageStat; 7],
}

impl std::fmt::Display for FlySummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let rate = if self.frames == 0 { 0.0 } else { 100.0 * self.detections as f64 / self.frames as f64 };
        writeln!(f, "ended by:         {}", self.ended_by)?;
        writeln!(
            f,
            "frames:           {} ({} dropped by the source, camera lost {} times)",
            self.frames, self.dropped_frames, self.camera_losses
        )?;
        writeln!(f, "detection rate:   {rate:.1} % ({} frames)", self.detections)?;
        writeln!(f, "core commands:    {} frames with a non-zero velocity", self.commands)?;
        write!(f, "{}", crate::timing::StageTable(&self.stages))?;
        let l = &self.link;
        writeln!(
            f,
            "setpoints sent:   {} ({} non-zero, {} keepalives); heartbeats {}; statustexts {} ({} dropped)",
            l.setpoints, l.setpoints_nonzero, l.keepalives, l.heartbeats_sent, l.statustexts, l.statustexts_dropped
        )?;
        let port =
            if l.port_losses > 0 { format!("; serial port lost {} times", l.port_losses) } else { String::new() };
        writeln!(
            f,
            "messages in:      {} ({} receive errors, {} send errors{port})",
            l.received, l.recv_errors, l.send_errors
        )?;
        match (&self.recorder, &self.folder) {
            (Some(r), Some(p)) => writeln!(
                f,
                "recorder:         {} ({} steps, {} dropped; {} events; {} bytes{})",
                p.display(),
                r.steps_written,
                r.steps_dropped_queue_full,
                r.events_written,
                r.bytes_written,
                r.stopped.as_ref().map(|s| format!("; stopped: {s}")).unwrap_or_default()
            ),
            _ => writeln!(f, "recorder:         off"),
        }
    }
}

/// The flight's edges of the one run loop ([`crate::run`]): the systemd pulse and the signal
/// at every turn, pacing, the link's fresh ATTITUDE, each step to the link and the recorder,
/// and a camera that is lost and comes back.
struct FlyEdges<'a> {
    link: &'a Link,
    recorder: &'a Mutex<Option<Recorder>>,
    frames_kind: Option<FramesKind>,
    /// The model input size (w, h), for the recorder's model-input frames.
    model_size: (usize, usize),
    pacer: Option<Pacer>,
    term: &'a AtomicBool,
    pulse: &'a LoopPulse,
    sd_watchdog: crate::sdnotify::Watchdog,
    /// `link.attitude_derotation`, `link.attitude_max_age_s`.
    derotate: bool,
    attitude_max_age_s: f64,
    /// Whether the last frame had a fresh ATTITUDE (logged on every change).
    attitude_fresh: Option<bool>,
    camera_lost: bool,
    camera_losses: u64,
    dropped_frames: u64,
    last_corrupt_log: Option<Instant>,
    /// Packed luma of a camera frame viewed in place (YUYV), for `recorder.frames = "camera"`;
    /// sized once, reused.
    camera_luma: Vec<u8>,
}

impl FlyEdges<'_> {
    fn record_event(&self, kind: &'static str, frame: Option<u64>, text: String) {
        if let Some(r) = crate::civil::lock(self.recorder).as_ref() {
            r.event(kind, frame, text);
        }
    }
}

impl crate::run::Edges for FlyEdges<'_> {
    fn turn(&mut self) -> bool {
        self.pulse.beat();
        self.sd_watchdog.tick();
        self.term.load(Ordering::SeqCst)
    }

    fn arrived(&mut self, frame: &FrameRef<'_>) {
        if self.camera_lost {
            self.camera_lost = false;
            tracing::info!("camera back");
            self.link.status_text(MavSeverity::MAV_SEVERITY_INFO, "camera back");
            self.record_event("camera", Some(frame.index()), "back".into());
        }
    }

    fn pace(&mut self, t_s: f64) {
        let Some(p) = self.pacer.as_mut() else { return };
        // Held until its time; a paced wait is a healthy loop (systemd's watchdog), and a signal
        // cuts it short.
        let due = p.due(t_s, Instant::now());
        loop {
            let left = due.saturating_duration_since(Instant::now());
            if left.is_zero() || self.term.load(Ordering::SeqCst) {
                break;
            }
            std::thread::sleep(left.min(Duration::from_millis(20)));
            self.pulse.beat();
            self.sd_watchdog.tick();
        }
    }

    fn attitude(&mut self, frame: &FrameRef<'_>) -> Option<[f64; 2]> {
        if !self.derotate {
            return None;
        }
        // De-rotation uses only a fresh ATTITUDE (`link.attitude_max_age_s`): an old one would
        // tilt the fix by an attitude the follower no longer has. Without one the fix stays in
        // the body frame for this frame.
        let attitude = self.link.attitude().map(|a| [a.roll, a.pitch]);
        if self.attitude_fresh != Some(attitude.is_some()) {
            if attitude.is_some() {
                tracing::info!(frame = frame.index(), "ATTITUDE fresh: de-rotating the camera measurement");
                self.record_event("attitude", Some(frame.index()), "fresh: de-rotating".into());
            } else {
                tracing::warn!(
                    frame = frame.index(),
                    max_age_s = self.attitude_max_age_s,
                    "no fresh ATTITUDE: the camera measurement is not de-rotated"
                );
                self.record_event("attitude", Some(frame.index()), "stale or missing: not de-rotating".into());
            }
            self.attitude_fresh = Some(attitude.is_some());
        }
        attitude
    }

    fn stepped(&mut self, pipeline: &Pipeline, frame: &FrameRef<'_>) -> anyhow::Result<()> {
        let rec = pipeline.record();
        self.link.propose(Proposal::from(rec));
        if let Some(r) = crate::civil::lock(self.recorder).as_mut() {
            let (iw, ih) = self.model_size;
            match self.frames_kind {
                Some(FramesKind::Camera) => {
                    r.step(frame.packed_into(&mut self.camera_luma), frame.width(), frame.height(), rec)
                }
                _ => r.step_model_input(pipeline.model_input(), iw, ih, rec),
            };
        }
        Ok(())
    }

    fn source_error(&mut self, e: SourceError, _frames: u64) -> Option<anyhow::Error> {
        match e {
            SourceError::Disconnected(why) => {
                if !self.camera_lost {
                    self.camera_lost = true;
                    self.camera_losses += 1;
                    self.link.frames_stalled();
                    tracing::error!("camera lost: {why}; zero velocity, reopening");
                    self.link.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "camera lost: zero velocity");
                    self.record_event("camera", None, format!("lost: {why}"));
                }
                None
            }
            other if other.is_recoverable() => {
                self.dropped_frames += 1;
                if self.last_corrupt_log.is_none_or(|t| t.elapsed() > Duration::from_secs(5)) {
                    tracing::warn!(dropped = self.dropped_frames, "frame dropped: {other}");
                    self.last_corrupt_log = Some(Instant::now());
                }
                None
            }
            fatal => {
                self.link.frames_stalled();
                tracing::error!("the frame source failed: {fatal}");
                self.link.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "camera failed: zero velocity");
                self.record_event("camera", None, format!("failed: {fatal}"));
                Some(anyhow::Error::new(fatal))
            }
        }
    }
}

/// Everything `follower fly` runs with, resolved and validated before anything opens.
struct FlyPlan {
    cfg: crate::config::Config,
    /// The config file, if any (copied into the flight folder).
    config_path: Option<PathBuf>,
    source: crate::camera::SourceParams,
    pace: Option<Pace>,
    link: link::LinkParams,
    failsafe: crate::failsafe::FailsafeParams,
    recorder: crate::recorder::RecorderParams,
}

impl FlyPlan {
    /// Step 1: the config, all of it, with the flags applied.
    fn resolve(args: &FlyArgs) -> anyhow::Result<FlyPlan> {
        let (cfg, origin) = args.shared.resolve()?;
        crate::replay::log_origin(&origin);
        let config_path = match &origin {
            crate::config::ConfigOrigin::File(p) => Some(p.clone()),
            crate::config::ConfigOrigin::Defaults => None,
        };
        crate::affinity::check_allowed(&cfg.inference.cpu_affinity).map_err(|e| anyhow::anyhow!("config: {e}"))?;
        let raw = &cfg.raw;
        let mut source = raw.source.validate()?;
        if let Some(s) = &args.source {
            source.spec = SourceSpec::parse(s).map_err(|e| anyhow::anyhow!("--source: {e}"))?;
        }
        let pace = match (args.pace, Pace::default_for(&source.spec)) {
            (Some(_), None) => bail!("--pace: a camera is live and cannot be paced; --pace is for a y4m: source"),
            (Some(p), Some(_)) => Some(p),
            (None, d) => d,
        };
        let mut link = raw.link.validate(&cfg.base_dir)?;
        if let Some(l) = &args.link {
            if l.trim().is_empty() {
                bail!("--link: give a MAVLink address, e.g. serial:/dev/ttyACM0:921600");
            }
            link.address = l.trim().to_string();
        }
        let failsafe = raw.failsafe.validate()?;
        let mut recorder = raw.recorder.validate(&cfg.base_dir)?;
        if let Some(d) = std::env::var_os("FOLLOWER_RECORDER_DIR").filter(|d| !d.is_empty()) {
            recorder.dir = PathBuf::from(d);
        }
        if failsafe.lost_leader_action == LostLeaderAction::Land && !args.engage {
            bail!(
                "config: failsafe.lost_leader_action = \"land\" changes the flight mode, which this binary \
                 does only with --engage; pass --engage, or choose \"hover\" or \"stop_streaming\""
            );
        }
        Ok(FlyPlan { cfg, config_path, source, pace, link, failsafe, recorder })
    }
}

/// Step 2, signals: the first SIGINT/SIGTERM sets the flag (the loop and the watchdog look at
/// it); a second one, while the first is being handled, exits at once (code 1).
fn install_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let term = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, term.clone())
            .context("cannot install the signal handlers")?;
        signal_hook::flag::register(sig, term.clone()).context("cannot install the signal handlers")?;
    }
    Ok(term)
}

/// Where the link's events go until the recorder is there (it starts after the link).
type EventSlot = Arc<std::sync::OnceLock<crate::recorder::EventRecorder>>;

/// Step 5, the link (before the recorder, so that a link that does not open leaves no empty
/// flight folder behind; its first events and its journal wait for the recorder).
fn open_link(plan: &FlyPlan, opts: LinkOptions) -> anyhow::Result<(Link, EventSlot)> {
    let slot: EventSlot = Arc::new(std::sync::OnceLock::new());
    let events: link::EventSink = {
        let slot = slot.clone();
        Arc::new(move |e: link::LinkEvent| {
            if let Some(r) = slot.get() {
                r.link_event(&e);
            }
        })
    };
    // Journaled when recorded (`link_inputs.jsonl`, `setpoints.jsonl`).
    let open = if plan.recorder.enabled { Link::open_journaled } else { Link::open };
    Ok((open(&plan.link, opts, Some(events))?, slot))
}

/// Step 6, the recorder: the flight folder, and the link's events and journal into it.
fn start_recorder(plan: &FlyPlan, meta: &FlightMeta, link: &Link, slot: &EventSlot) -> Option<Recorder> {
    let config_text = plan.config_path.as_ref().and_then(|p| std::fs::read_to_string(p).ok());
    let recorder = match Recorder::start(&plan.recorder, meta, config_text.as_deref()) {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!(dir = %plan.recorder.dir.display(), error = %e, "flight recorder off: cannot create its folder");
            None
        }
    };
    match &recorder {
        Some(r) => {
            let _ = slot.set(r.events());
            link.attach_journal(r.link_journal());
        }
        None => link.close_journal(),
    }
    recorder
}

/// Step 7, the watchdog for signals that arrive while the loop is blocked in a read. It also
/// keeps systemd's watchdog fed while the loop is blocked in a read for longer than half of
/// `WatchdogSec=` (a camera read may take up to `source.read_timeout_s`), but only while the
/// loop's last turn is within `turn_bound`, what a healthy turn can take.
fn spawn_signal_watchdog(
    term: Arc<AtomicBool>,
    finishing: Arc<AtomicBool>,
    recorder: Arc<Mutex<Option<Recorder>>>,
    stopper: link::LinkStopper,
    pulse: Arc<LoopPulse>,
    turn_bound: Duration,
) -> anyhow::Result<()> {
    let mut sd_watchdog = crate::sdnotify::Watchdog::from_env();
    std::thread::Builder::new()
        .name("signal-watchdog".into())
        .spawn(move || loop {
            std::thread::sleep(Duration::from_millis(20));
            if sd_watchdog.enabled() && pulse.alive_within(turn_bound) {
                sd_watchdog.tick();
            }
            if !term.load(Ordering::SeqCst) {
                continue;
            }
            // Give the loop a moment to notice; once it is finishing, let it finish.
            let t = Instant::now();
            while t.elapsed() < Duration::from_millis(300) && !finishing.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(5));
            }
            if finishing.load(Ordering::SeqCst) {
                return;
            }
            tracing::info!("signal while waiting for a frame: stopping from the watchdog");
            let _ = crate::sdnotify::stopping();
            stopper.stop(link::STOP_WAIT);
            let r = crate::civil::lock(&recorder).take();
            if let Some(r) = r {
                r.event("shutdown", None, "signal: zero velocity sent, recorder flushed");
                let _ = r.finish(Duration::from_secs(3));
            }
            let _ = std::io::stdout().flush();
            std::process::exit(0);
        })
        .context("cannot start the signal watchdog")?;
    Ok(())
}

/// Step 8, ready: systemd hears READY=1 (the unit leaves "activating"), and the flight core's
/// thread goes to its CPUs (`inference.cpu_affinity`), now that the link's, the recorder's and
/// the watchdog's threads exist: a thread inherits the mask of its creator, and those stay free
/// to run anywhere.
fn ready(plan: &FlyPlan) -> anyhow::Result<()> {
    match crate::sdnotify::ready() {
        Ok(true) => {
            tracing::info!("sd_notify: READY=1");
            let _ = crate::sdnotify::status(&format!("flying: {}, link {}", plan.source.spec, plan.link.address));
        }
        Ok(false) => {}
        Err(e) => tracing::warn!(error = %e, "sd_notify: READY=1 failed"),
    }
    let cpus = &plan.cfg.inference.cpu_affinity;
    if !cpus.is_empty() {
        crate::affinity::pin_current_thread(cpus).map_err(|e| anyhow::anyhow!("config: {e}"))?;
        tracing::info!(cpus = %crate::affinity::format_cpus(cpus), "pipeline thread pinned");
    }
    Ok(())
}

/// `follower fly`.
pub fn run_cli(args: &FlyArgs) -> anyhow::Result<ExitCode> {
    // 1-2. The config, all of it, before anything opens; then the signals.
    let plan = FlyPlan::resolve(args)?;
    let term = install_signals()?;

    // 3. The core.
    let mut pipeline = Pipeline::from_config(&plan.cfg)?;

    // 4. The source; its frame rate sets the frame timeout.
    let source_name = plan.source.spec.to_string();
    let mut src = camera::open_source(&plan.source.spec, &plan.source.capture, Some(term.clone()))
        .map_err(|e| anyhow::anyhow!("cannot open the frame source {source_name}: {e}"))?;
    let fps = src.frame_rate_hz().filter(|f| f.is_finite() && *f > 0.0).unwrap_or(plan.source.capture.fps as f64);
    let fs_settings = plan.failsafe.settings(fps);
    tracing::info!(
        source = %src.describe(),
        pace = plan.pace.map_or("live", Pace::name),
        model = %plan.cfg.inference.model.display(),
        frame_timeout_s = fs_settings.frame_timeout_s,
        "flying"
    );

    // 5-6. The link, then the recorder.
    let opts =
        LinkOptions { engage: args.engage, failsafe: fs_settings, max_speed_mps: plan.cfg.control.max_speed_mps };
    let (mut link, slot) = open_link(&plan, opts)?;
    let meta = FlightMeta {
        source: source_name,
        link: plan.link.address.clone(),
        config_file: plan.config_path.as_ref().map(|p| p.display().to_string()),
        model: plan.cfg.inference.model.display().to_string(),
        engage: args.engage,
        fps,
        follower_version: env!("CARGO_PKG_VERSION").to_string(),
    };
    let recorder = start_recorder(&plan, &meta, &link, &slot);
    let folder = recorder.as_ref().map(|r| r.folder().to_path_buf());
    let frames_kind = recorder.as_ref().map(Recorder::frames_kind);
    let recorder = Arc::new(Mutex::new(recorder));

    // 7. The signal watchdog. A Y4M read has no bound on its time (a paused simulator), so
    //    there only the loop's turns themselves feed systemd's watchdog.
    let finishing = Arc::new(AtomicBool::new(false));
    let pulse = Arc::new(LoopPulse::new());
    let turn_bound = match &plan.source.spec {
        SourceSpec::V4l(_) => plan.source.capture.read_timeout,
        _ => Duration::ZERO,
    } + Duration::from_millis(500);
    spawn_signal_watchdog(
        term.clone(),
        finishing.clone(),
        recorder.clone(),
        link.stopper(),
        pulse.clone(),
        turn_bound,
    )?;

    // 8. Ready, then the loop: the one `follower replay` runs too.
    ready(&plan)?;
    let mut edges = FlyEdges {
        link: &link,
        recorder: &recorder,
        frames_kind,
        model_size: pipeline.input_size(),
        pacer: (plan.pace == Some(Pace::Realtime)).then(Pacer::default),
        term: &term,
        pulse: &pulse,
        sd_watchdog: crate::sdnotify::Watchdog::from_env(),
        derotate: plan.link.attitude_derotation,
        attitude_max_age_s: plan.link.attitude_max_age_s,
        attitude_fresh: None,
        camera_lost: false,
        camera_losses: 0,
        dropped_frames: 0,
        last_corrupt_log: None,
        camera_luma: Vec::new(),
    };
    let out = crate::run::run(&mut pipeline, src.as_mut(), &mut edges);
    let r = &out.summary;
    let mut s = FlySummary {
        frames: r.frames,
        detections: r.detections,
        commands: r.commands,
        dropped_frames: edges.dropped_frames,
        camera_losses: edges.camera_losses,
        stages: r.stages,
        ..FlySummary::default()
    };
    let exit = if out.error.is_some() { ExitCode::FAILURE } else { ExitCode::SUCCESS };
    s.ended_by = match (&out.error, r.ended) {
        (Some(e), _) => format!("source error: {e}"),
        (None, Ended::Stopped) => "signal".into(),
        (None, _) if term.load(Ordering::SeqCst) => "signal".into(),
        (None, _) => "end of input".into(),
    };

    // 9. Zero, flush, summary.
    finishing.store(true, Ordering::SeqCst);
    if let Err(e) = crate::sdnotify::stopping() {
        tracing::warn!(error = %e, "sd_notify: STOPPING=1 failed");
    }
    link.shutdown();
    s.link = link.stats();
    let r = crate::civil::lock(&recorder).take();
    if let Some(r) = r {
        if s.frames > 0 {
            r.event("stage_times", None, format!("{:#}", crate::timing::StageTable(&s.stages)));
        }
        r.event("shutdown", None, format!("{}: zero velocity sent", s.ended_by));
        s.recorder = Some(r.finish(Duration::from_secs(5)));
        s.folder = folder;
    }
    let mut out = std::io::stdout().lock();
    let _ = write!(out, "{s}");
    let _ = out.flush();
    Ok(exit)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::failsafe::TrackInput;
    use crate::track::TrackState;
    use std::path::Path;

    #[test]
    fn the_shipped_config_has_the_live_sections_at_their_defaults() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let c = Config::load(&root.join("config/follower.toml")).unwrap();
        let d = crate::config::RawConfig::default();
        assert_eq!(format!("{:?}", c.raw.source), format!("{:?}", d.source));
        assert_eq!(format!("{:?}", c.raw.link), format!("{:?}", d.link));
        assert_eq!(format!("{:?}", c.raw.failsafe), format!("{:?}", d.failsafe));
        assert_eq!(format!("{:?}", c.raw.recorder), format!("{:?}", d.recorder));
        c.raw.source.validate().unwrap();
        c.raw.link.validate(root).unwrap();
        c.raw.failsafe.validate().unwrap();
        c.raw.recorder.validate(root).unwrap();
    }

    #[test]
    fn unknown_keys_in_the_live_sections_are_errors_naming_them() {
        for (section, key) in [("source", "device"), ("link", "baud"), ("failsafe", "timeout"), ("recorder", "path")] {
            let e = Config::from_toml_str(&format!("[{section}]\n{key} = 1\n"), Path::new("/r/config/f.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{section}.{key}: {e}");
        }
    }

    #[test]
    fn the_loop_pulse_is_alive_only_after_a_recent_turn() {
        let p = LoopPulse::new();
        assert!(!p.alive_within(Duration::from_secs(10)), "no turn yet");
        p.beat();
        assert!(p.alive_within(Duration::from_millis(200)));
        std::thread::sleep(Duration::from_millis(120));
        assert!(!p.alive_within(Duration::from_millis(50)), "a loop stuck longer than the bound is not alive");
        assert!(p.alive_within(Duration::from_millis(1000)));
        p.beat();
        assert!(p.alive_within(Duration::from_millis(50)));
    }

    #[test]
    fn pace_defaults_realtime_for_a_file_lockstep_for_stdin_none_for_a_camera() {
        assert_eq!(Pace::default_for(&SourceSpec::Y4mFile("a.y4m".into())), Some(Pace::Realtime));
        assert_eq!(Pace::default_for(&SourceSpec::Y4mStdin), Some(Pace::Lockstep));
        assert_eq!(Pace::default_for(&SourceSpec::V4l("/dev/video0".into())), None);
        use clap::ValueEnum;
        assert_eq!(Pace::from_str("fast", false), Ok(Pace::Lockstep));
        assert_eq!(Pace::from_str("lockstep", false), Ok(Pace::Lockstep));
        assert_eq!(Pace::from_str("realtime", false), Ok(Pace::Realtime));
    }

    #[test]
    fn the_pacer_holds_each_frame_until_its_time_from_the_first() {
        let w0 = Instant::now();
        let ms = |m: u64| Duration::from_millis(m);
        let mut p = Pacer::default();
        // (Stamps that are exact binary fractions, so that the arithmetic is exact.)
        // The first frame goes at once, whatever its stamp (a recording's Xt may start late).
        assert_eq!(p.due(8.0, w0), w0);
        // Each later frame is due its stamp's distance from the first, read early or on time.
        assert_eq!(p.due(8.0625, w0 + ms(1)), w0 + ms(62) + Duration::from_micros(500));
        assert_eq!(p.due(8.125, w0 + ms(125)), w0 + ms(125));
        // A little late: still on the original clock (no catch-up burst, no drift).
        assert_eq!(p.due(8.25, w0 + ms(400)), w0 + ms(250));
        // More than PACE_MAX_LAG late: now, and the clock restarts from this frame.
        let late = w0 + ms(500) + PACE_MAX_LAG + ms(1);
        assert_eq!(p.due(8.5, late), late);
        assert_eq!(p.due(8.625, late + ms(10)), late + ms(125));
        // A gap longer than PACE_MAX_GAP in the stamps is held PACE_MAX_GAP, then the clock
        // restarts there.
        let t = late + ms(125);
        assert_eq!(p.due(1000.0, t), t + PACE_MAX_GAP);
        assert_eq!(p.due(1000.5, t + PACE_MAX_GAP + ms(1)), t + PACE_MAX_GAP + ms(500));
        // A stamp that never ends (1e300 s ahead) does not overflow.
        assert_eq!(p.due(1e300, t), t + PACE_MAX_GAP);
    }

    #[test]
    fn track_states_map_to_the_failsafe_inputs() {
        for (t, i) in [
            (TrackState::Searching, TrackInput::Searching),
            (TrackState::Confirming, TrackInput::Searching),
            (TrackState::Tracking, TrackInput::Tracking),
            (TrackState::Coasting, TrackInput::Coasting),
            (TrackState::Lost, TrackInput::Lost),
        ] {
            assert_eq!(TrackInput::from(t), i);
        }
    }
}
