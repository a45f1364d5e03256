//! `follower fly [--config F] [--source S] [--pace P] [--link L] [--engage] [--model M]`: the
//! flight loop.
//!
//! One synchronous loop: a frame from the source (V4L2 camera, or Y4M from a file or stdin),
//! held until its time when the source is paced ([`Pace`]), the core's [`Pipeline::step`]
//! (unchanged from replay), the proposal to the link (which sends the frame's setpoint at
//! once, after the failsafe), and the step to the flight recorder.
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
use crate::link::{self, Link, LinkOptions, Proposal};
use crate::pipeline::Pipeline;
use crate::recorder::{FlightMeta, FramesKind, Recorder, RecorderStats};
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

/// `follower fly`.
pub fn run_cli(args: &FlyArgs) -> anyhow::Result<ExitCode> {
    // 1. Configuration, all of it, before anything opens.
    let (cfg, origin) = args.shared.resolve()?;
    crate::replay::log_origin(&origin);
    let config_path = match &origin {
        crate::config::ConfigOrigin::File(p) => Some(p.clone()),
        crate::config::ConfigOrigin::Defaults => None,
    };
    let root = cfg.base_dir.clone();
    crate::affinity::check_allowed(&cfg.inference.cpu_affinity).map_err(|e| anyhow::anyhow!("config: {e}"))?;
    let raw = cfg.raw.clone();
    let mut source = raw.source.validate()?;
    if let Some(s) = &args.source {
        source.spec = SourceSpec::parse(s).map_err(|e| anyhow::anyhow!("--source: {e}"))?;
    }
    let pace = match (args.pace, Pace::default_for(&source.spec)) {
        (Some(_), None) => bail!("--pace: a camera is live and cannot be paced; --pace is for a y4m: source"),
        (Some(p), Some(_)) => Some(p),
        (None, d) => d,
    };
    let mut link_params = raw.link.validate(&root)?;
    if let Some(l) = &args.link {
        if l.trim().is_empty() {
            bail!("--link: give a MAVLink address, e.g. serial:/dev/ttyACM0:921600");
        }
        link_params.address = l.trim().to_string();
    }
    let failsafe = raw.failsafe.validate()?;
    let mut recorder_params = raw.recorder.validate(&root)?;
    if let Some(d) = std::env::var_os("FOLLOWER_RECORDER_DIR").filter(|d| !d.is_empty()) {
        recorder_params.dir = PathBuf::from(d);
    }
    if failsafe.lost_leader_action == LostLeaderAction::Land && !args.engage {
        bail!(
            "config: failsafe.lost_leader_action = \"land\" changes the flight mode, which this binary \
             does only with --engage; pass --engage, or choose \"hover\" or \"stop_streaming\""
        );
    }

    // 2. Signals: the first SIGINT/SIGTERM sets a flag (the loop and the watchdog look at it);
    //    a second one, while the first is being handled, exits at once (code 1).
    let term = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, term.clone())
            .context("cannot install the signal handlers")?;
        signal_hook::flag::register(sig, term.clone()).context("cannot install the signal handlers")?;
    }

    // 3. The core.
    let mut pipeline = Pipeline::from_config(&cfg)?;
    let (iw, ih) = pipeline.input_size();
    let max_speed = cfg.control.max_speed_mps;

    // 4. The source.
    let source_name = match &source.spec {
        SourceSpec::V4l(p) => format!("v4l:{}", p.display()),
        SourceSpec::Y4mFile(p) => format!("y4m:{}", p.display()),
        SourceSpec::Y4mStdin => "y4m:-".to_string(),
    };
    let mut src = camera::open_source(&source.spec, &source.capture, Some(term.clone()))
        .map_err(|e| anyhow::anyhow!("cannot open the frame source {source_name}: {e}"))?;
    let fps = src.frame_rate_hz().filter(|f| f.is_finite() && *f > 0.0).unwrap_or(source.capture.fps as f64);
    let fs_settings = failsafe.settings(fps);
    tracing::info!(
        source = %src.describe(),
        pace = pace.map_or("live", Pace::name),
        model = %cfg.inference.model.display(),
        frame_timeout_s = fs_settings.frame_timeout_s,
        "flying"
    );
    let mut pacer = (pace == Some(Pace::Realtime)).then(Pacer::default);

    // 5. The link (before the recorder, so that a link that does not open leaves no empty
    //    flight folder behind; its first events wait for the recorder).
    let sink: Arc<std::sync::OnceLock<crate::recorder::EventRecorder>> = Arc::new(std::sync::OnceLock::new());
    let events: link::EventSink = {
        let sink = sink.clone();
        Arc::new(move |e: link::LinkEvent| {
            if let Some(r) = sink.get() {
                r.link_event(&e);
            }
        })
    };
    // Journaled when recorded (`link_inputs.jsonl`, `setpoints.jsonl`): held until the
    // recorder is there.
    let open = if recorder_params.enabled { Link::open_journaled } else { Link::open };
    let mut link = open(
        &link_params,
        LinkOptions { engage: args.engage, failsafe: fs_settings, max_speed_mps: max_speed },
        Some(events),
    )?;

    // 6. The recorder.
    let config_text = config_path.as_ref().and_then(|p| std::fs::read_to_string(p).ok());
    let meta = FlightMeta {
        source: source_name.clone(),
        link: link_params.address.clone(),
        config_file: config_path.as_ref().map(|p| p.display().to_string()),
        model: cfg.inference.model.display().to_string(),
        engage: args.engage,
        fps,
        follower_version: env!("CARGO_PKG_VERSION").to_string(),
    };
    let recorder = match Recorder::start(&recorder_params, &meta, config_text.as_deref()) {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!(dir = %recorder_params.dir.display(), error = %e, "flight recorder off: cannot create its folder");
            None
        }
    };
    let folder = recorder.as_ref().map(|r| r.folder().to_path_buf());
    let frames_kind = recorder.as_ref().map(Recorder::frames_kind);
    if let Some(r) = &recorder {
        let _ = sink.set(r.events());
        link.attach_journal(r.link_journal());
    } else {
        link.close_journal();
    }
    let recorder = Arc::new(Mutex::new(recorder));

    // 7. The watchdog for signals that arrive while the loop is blocked in a read. It also keeps
    //    systemd's watchdog fed while the loop is blocked in a read for longer than half of
    //    `WatchdogSec=` (a camera read may take up to `source.read_timeout_s`), but only while
    //    the loop's last turn is within what a healthy turn can take: the longest camera read,
    //    plus a margin; a Y4M read has no such bound (a paused simulator), so there only the
    //    turns themselves count.
    let finishing = Arc::new(AtomicBool::new(false));
    let pulse = Arc::new(LoopPulse::new());
    let turn_bound = match &source.spec {
        SourceSpec::V4l(_) => source.capture.read_timeout,
        _ => Duration::ZERO,
    } + Duration::from_millis(500);
    {
        let (term, finishing, recorder, stopper) = (term.clone(), finishing.clone(), recorder.clone(), link.stopper());
        let pulse = pulse.clone();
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
    }

    // 8. Ready (systemd: the unit leaves "activating"), then the loop.
    match crate::sdnotify::ready() {
        Ok(true) => {
            tracing::info!("sd_notify: READY=1");
            let _ = crate::sdnotify::status(&format!("flying: {source_name}, link {}", link_params.address));
        }
        Ok(false) => {}
        Err(e) => tracing::warn!(error = %e, "sd_notify: READY=1 failed"),
    }
    let mut sd_watchdog = crate::sdnotify::Watchdog::from_env();
    // The flight core's thread to its CPUs (`inference.cpu_affinity`, checked at start), now
    // that the link's, the recorder's and the watchdog's threads exist: a thread inherits the
    // mask of its creator, and those stay free to run anywhere.
    if !cfg.inference.cpu_affinity.is_empty() {
        crate::affinity::pin_current_thread(&cfg.inference.cpu_affinity).map_err(|e| anyhow::anyhow!("config: {e}"))?;
        tracing::info!(cpus = %crate::affinity::format_cpus(&cfg.inference.cpu_affinity), "pipeline thread pinned");
    }
    let mut s = FlySummary::default();
    // Stage timings, measured here around the core (which reads no clock): summary and events.
    let mut stage_clock = crate::timing::StageClock::default();
    let mut stage_stats = crate::timing::StageStats::default();
    let mut camera_lost = false;
    // With `link.attitude_derotation`, whether the last frame had a fresh ATTITUDE (logged on
    // every change).
    let derotate = link_params.attitude_derotation;
    let mut attitude_fresh: Option<bool> = None;
    let mut last_corrupt_log: Option<Instant> = None;
    let mut exit = ExitCode::SUCCESS;
    let record_event = |kind: &'static str, frame: Option<u64>, text: String| {
        if let Some(r) = crate::civil::lock(&recorder).as_ref() {
            r.event(kind, frame, text);
        }
    };
    loop {
        pulse.beat();
        sd_watchdog.tick();
        if term.load(Ordering::SeqCst) {
            s.ended_by = "signal".into();
            break;
        }
        match src.next_frame() {
            Ok(Some(frame)) => {
                if let Some(p) = pacer.as_mut() {
                    // Held until its time; a paced wait is a healthy loop (systemd's watchdog),
                    // and a signal cuts it short.
                    let due = p.due(frame.t_s(), Instant::now());
                    loop {
                        let left = due.saturating_duration_since(Instant::now());
                        if left.is_zero() || term.load(Ordering::SeqCst) {
                            break;
                        }
                        std::thread::sleep(left.min(Duration::from_millis(20)));
                        pulse.beat();
                        sd_watchdog.tick();
                    }
                }
                if camera_lost {
                    camera_lost = false;
                    tracing::info!("camera back");
                    link.status_text(MavSeverity::MAV_SEVERITY_INFO, "camera back");
                    record_event("camera", Some(frame.index()), "back".into());
                }
                let (fw, fh) = (frame.width(), frame.height());
                // De-rotation uses only a fresh ATTITUDE (`link.attitude_max_age_s`): an old one
                // would tilt the fix by an attitude the follower no longer has. Without one the
                // fix stays in the body frame for this frame.
                let attitude = if derotate { link.attitude().map(|a| [a.roll, a.pitch]) } else { None };
                if derotate && attitude_fresh != Some(attitude.is_some()) {
                    if attitude.is_some() {
                        tracing::info!(frame = frame.index(), "ATTITUDE fresh: de-rotating the camera measurement");
                        record_event("attitude", Some(frame.index()), "fresh: de-rotating".into());
                    } else {
                        tracing::warn!(
                            frame = frame.index(),
                            max_age_s = link_params.attitude_max_age_s,
                            "no fresh ATTITUDE: the camera measurement is not de-rotated"
                        );
                        record_event("attitude", Some(frame.index()), "stale or missing: not de-rotating".into());
                    }
                    attitude_fresh = Some(attitude.is_some());
                }
                pipeline.step_marked(frame.with_attitude(attitude), &mut stage_clock);
                stage_stats.add(&stage_clock.times());
                let rec = pipeline.record();
                link.propose(Proposal::from(rec));
                s.frames += 1;
                s.detections += rec.detected as u64;
                s.commands += rec.commanding() as u64;
                if let Some(r) = crate::civil::lock(&recorder).as_mut() {
                    match frames_kind {
                        Some(FramesKind::Camera) => r.step(frame.luma(), fw, fh, rec),
                        _ => r.step_model_input(pipeline.model_input(), iw, ih, rec),
                    };
                }
            }
            Ok(None) => {
                s.ended_by = if term.load(Ordering::SeqCst) { "signal".into() } else { "end of input".into() };
                break;
            }
            Err(e) if e.is_recoverable() => match e {
                SourceError::Disconnected(why) => {
                    if !camera_lost {
                        camera_lost = true;
                        s.camera_losses += 1;
                        link.frames_stalled();
                        tracing::error!("camera lost: {why}; zero velocity, reopening");
                        link.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "camera lost: zero velocity");
                        record_event("camera", None, format!("lost: {why}"));
                    }
                }
                other => {
                    s.dropped_frames += 1;
                    if last_corrupt_log.is_none_or(|t| t.elapsed() > Duration::from_secs(5)) {
                        tracing::warn!(dropped = s.dropped_frames, "frame dropped: {other}");
                        last_corrupt_log = Some(Instant::now());
                    }
                }
            },
            Err(e) => {
                link.frames_stalled();
                tracing::error!("the frame source failed: {e}");
                link.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "camera failed: zero velocity");
                record_event("camera", None, format!("failed: {e}"));
                s.ended_by = format!("source error: {e}");
                exit = ExitCode::FAILURE;
                break;
            }
        }
    }

    // 9. Zero, flush, summary.
    finishing.store(true, Ordering::SeqCst);
    if let Err(e) = crate::sdnotify::stopping() {
        tracing::warn!(error = %e, "sd_notify: STOPPING=1 failed");
    }
    link.shutdown();
    s.link = link.stats();
    s.stages = stage_stats.stats();
    let r = crate::civil::lock(&recorder).take();
    if let Some(r) = r {
        if stage_stats.steps() > 0 {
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
