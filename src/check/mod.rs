//! `follower check [--config F] [--timeout-s N]`: the preflight a pilot runs before takeoff
//! (and that the systemd unit runs before every start, into the journal).
//!
//! One line per check on stdout, `PASS`, `FAIL` or `SKIP`, the check's name and the reason:
//!
//! | check         | passes when                                                              |
//! | ------------- | ------------------------------------------------------------------------ |
//! | `config`      | the file parses and every section validates, as `follower fly` does it   |
//! | `onnxruntime` | the library is found and loads; its version (`OrtGetApiBase()->GetVersionString()`) |
//! | `model`       | the model loads, matches the config, and one inference gives finite output |
//! | `camera`      | the V4L2 device opens (format, size, rate as negotiated) and gives a frame |
//! | `serial`      | the serial port of a `serial:` link opens (SKIP for UDP/TCP links)       |
//! | `heartbeat`   | an autopilot HEARTBEAT arrives within `--timeout-s` (its type and mode)  |
//! | `recorder`    | its folder is writable, has room for 10 minutes, and is under its cap    |
//! | `clock`       | the system time is after this binary's build date                       |
//!
//! The exit code is 1 when any check fails, else 0. A check that cannot run because an
//! earlier one failed (no config, no serial port) is SKIP with the reason. Every check that
//! touches hardware runs in a thread of its own with a deadline, so a wedged driver or a silent
//! link costs at most that deadline: the whole run is bounded by about `--timeout-s` + 10 s.
//!
//! While waiting for the autopilot, the check sends this binary's own HEARTBEAT (onboard
//! controller, component 191) at 1 Hz, as `follower fly` does: a `udpout:` peer such as PX4
//! SITL only answers once it has heard from us. It sends nothing else.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::MavMessage;

use crate::camera::{CaptureRequest, SourceSpec, V4lCamera};
use crate::config::Config;
use crate::link::transport::Transport;
use crate::link::{autopilot, messages, LinkParams};
use crate::recorder::{FramesKind, RecorderParams};
use crate::segment::{self, GainSource, Segmenter};
use crate::source::FrameSource;

mod devices;
mod heartbeat;
mod runtime;
mod system;

use devices::*;
use heartbeat::*;
use runtime::*;
use system::*;

/// The build time of this binary (Unix seconds), from build.rs (`SOURCE_DATE_EPOCH` when set).
pub const BUILD_EPOCH_S: &str = env!("FOLLOWER_BUILD_EPOCH");

/// The oldest ONNX Runtime this binary accepts (`ort`'s `api-21`).
pub const MIN_ORT_MINOR: u32 = 21;

/// Default wait for the autopilot's HEARTBEAT (about 5 missed at 1 Hz), seconds.
pub const DEFAULT_HEARTBEAT_TIMEOUT_S: f64 = 5.0;

/// Deadline for opening the serial port.
const SERIAL_DEADLINE: Duration = Duration::from_secs(3);
/// Extra time over the source's read timeout for opening the camera and getting a frame.
const CAMERA_EXTRA: Duration = Duration::from_secs(3);
/// Recording the check wants room for, seconds of flight.
const RECORDER_MIN_S: f64 = 600.0;
/// Rough telemetry and event bytes per recorded step (JSON line).
const RECORDER_STEP_OVERHEAD_B: f64 = 700.0;

/// `follower check` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct CheckArgs {
    #[command(flatten)]
    pub shared: crate::config::SharedArgs,
    /// Wait this long for the autopilot's HEARTBEAT, seconds.
    #[arg(long, default_value_t = DEFAULT_HEARTBEAT_TIMEOUT_S)]
    pub timeout_s: f64,
    /// Frame source to check instead of `source.uri` (as `follower fly --source`).
    #[arg(long)]
    pub source: Option<String>,
    /// MAVLink address to check instead of `link.address` (as `follower fly --link`).
    #[arg(long)]
    pub link: Option<String>,
}

/// The outcome of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Pass,
    Fail,
    Skip,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Pass => "PASS",
            Status::Fail => "FAIL",
            Status::Skip => "SKIP",
        }
    }
}

/// One line of the report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Line {
    pub name: &'static str,
    pub status: Status,
    pub detail: String,
}

impl Line {
    fn new(name: &'static str, status: Status, detail: impl Into<String>) -> Line {
        Line { name, status, detail: detail.into() }
    }
}

impl std::fmt::Display for Line {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}  {:<11}  {}", self.status.as_str(), self.name, self.detail)
    }
}

/// What the config check hands to the others.
struct Checked {
    cfg: Config,
    source: crate::camera::SourceParams,
    link: LinkParams,
    recorder: RecorderParams,
}

/// `follower check`: prints the lines as they complete, then a summary; exit 1 on any FAIL.
pub fn run_cli(args: &CheckArgs) -> anyhow::Result<ExitCode> {
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0 && args.timeout_s <= 600.0) {
        anyhow::bail!("--timeout-s must be a number of seconds in (0, 600], got {}", args.timeout_s);
    }
    let mut out = std::io::stdout().lock();
    let lines = run(args, &mut |l| {
        let _ = writeln!(out, "{l}");
        let _ = out.flush();
    });
    let failed: Vec<&str> = lines.iter().filter(|l| l.status == Status::Fail).map(|l| l.name).collect();
    let count = |s| lines.iter().filter(|l| l.status == s).count();
    let (pass, skip) = (count(Status::Pass), count(Status::Skip));
    let mut out = std::io::stdout().lock();
    if failed.is_empty() {
        let _ = writeln!(out, "preflight: PASS ({pass} passed, {skip} skipped)");
    } else {
        let _ = writeln!(
            out,
            "preflight: FAIL ({} failed: {}; {pass} passed, {skip} skipped)",
            failed.len(),
            failed.join(", ")
        );
    }
    let _ = out.flush();
    Ok(if failed.is_empty() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// Runs every check in order, handing each line to `emit` as soon as it is known.
pub fn run(args: &CheckArgs, emit: &mut dyn FnMut(&Line)) -> Vec<Line> {
    let mut lines = Vec::new();
    let mut push = |l: Line, lines: &mut Vec<Line>| {
        emit(&l);
        lines.push(l);
    };

    let checked = match check_config(args) {
        Ok((c, detail)) => {
            push(Line::new("config", Status::Pass, detail), &mut lines);
            Some(c)
        }
        Err(e) => {
            push(Line::new("config", Status::Fail, e), &mut lines);
            None
        }
    };
    let Some(c) = checked else {
        for name in ["onnxruntime", "model", "camera", "serial", "heartbeat", "recorder"] {
            push(Line::new(name, Status::Skip, "needs a valid config (see the config line)"), &mut lines);
        }
        push(check_clock(), &mut lines);
        return lines;
    };

    let ort_ok = {
        let l = check_onnxruntime(&c.cfg);
        let ok = l.status == Status::Pass;
        push(l, &mut lines);
        ok
    };
    if ort_ok {
        push(check_model(&c.cfg), &mut lines);
    } else {
        push(Line::new("model", Status::Skip, "needs ONNX Runtime (see the onnxruntime line)"), &mut lines);
    }
    push(check_camera(&c.source.spec, &c.source.capture), &mut lines);
    let serial = check_serial(&c.link.address);
    let serial_failed = serial.status == Status::Fail;
    push(serial, &mut lines);
    if serial_failed {
        push(Line::new("heartbeat", Status::Skip, "needs the serial port (see the serial line)"), &mut lines);
    } else {
        push(check_heartbeat(&c.link, Duration::from_secs_f64(args.timeout_s)), &mut lines);
    }
    push(check_recorder(&c.recorder, &c.cfg, &c.source.capture), &mut lines);
    push(check_clock(), &mut lines);
    lines
}

/// Runs `f` on a thread of its own and waits at most `limit` for it. A thread that overruns
/// is left behind (blocked in a driver or a socket); the process ends soon after anyway.
fn within<T: Send + 'static>(limit: Duration, name: &str, f: impl FnOnce() -> T + Send + 'static) -> Result<T, String> {
    let (tx, rx) = mpsc::channel();
    std::thread::Builder::new()
        .name(format!("check-{name}"))
        .spawn(move || {
            let _ = tx.send(f());
        })
        .map_err(|e| format!("cannot start a thread: {e}"))?;
    rx.recv_timeout(limit).map_err(|e| match e {
        mpsc::RecvTimeoutError::Timeout => {
            format!("no answer within {:.1} s (a hung driver or device?)", limit.as_secs_f64())
        }
        mpsc::RecvTimeoutError::Disconnected => "the check panicked".to_string(),
    })
}

// ---------------------------------------------------------------------------------------------
// config
// ---------------------------------------------------------------------------------------------

fn check_config(args: &CheckArgs) -> Result<(Checked, String), String> {
    let (cfg, origin) = args.shared.resolve().map_err(|e| e.to_string())?;
    let origin = match origin {
        crate::config::ConfigOrigin::File(p) => p.display().to_string(),
        crate::config::ConfigOrigin::Defaults => {
            "no config file found (looked for config/follower.toml): the built-in defaults".to_string()
        }
    };
    let root = cfg.base_dir.clone();
    let mut source = cfg.raw.source.validate()?;
    if let Some(s) = &args.source {
        source.spec = SourceSpec::parse(s.trim()).map_err(|e| format!("--source: {e}"))?;
    }
    let mut link = cfg.raw.link.validate(&root)?;
    if let Some(l) = &args.link {
        if l.trim().is_empty() {
            return Err("--link: give a MAVLink address, e.g. serial:/dev/ttyACM0:921600".into());
        }
        link.address = l.trim().to_string();
    }
    cfg.raw.failsafe.validate()?;
    let mut recorder = cfg.raw.recorder.validate(&root)?;
    if let Some(d) = std::env::var_os("FOLLOWER_RECORDER_DIR").filter(|d| !d.is_empty()) {
        recorder.dir = PathBuf::from(d);
    }
    let detail = format!(
        "{origin}: valid (source {}, link {}, model {})",
        source.spec,
        link.address,
        cfg.inference.model.display()
    );
    Ok((Checked { cfg, source, link, recorder }, detail))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_read_status_name_reason() {
        let l = Line::new("camera", Status::Fail, "missing: /dev/video0");
        assert_eq!(l.to_string(), "FAIL  camera       missing: /dev/video0");
    }

    #[test]
    fn serial_addresses() {
        assert_eq!(parse_serial("serial:/dev/ttyACM0:921600"), Some(Ok(("/dev/ttyACM0".into(), 921_600))));
        assert!(parse_serial("udpout:127.0.0.1:14540").is_none());
        assert!(matches!(parse_serial("serial:/dev/ttyACM0"), Some(Err(_))));
        assert!(matches!(parse_serial("serial:/dev/ttyACM0:fast"), Some(Err(_))));
    }

    #[test]
    fn clock_before_the_build_fails() {
        let build = 1_797_000_000;
        assert_eq!(clock_verdict(build + 60, build).0, Status::Pass);
        let (s, d) = clock_verdict(86_400, build);
        assert_eq!(s, Status::Fail);
        assert!(d.contains("behind the build date") && d.contains("1970-01-02"), "{d}");
        assert_eq!(clock_verdict(build + 30 * 365 * 86_400, build).0, Status::Fail);
    }

    #[test]
    fn the_build_epoch_is_a_number() {
        let b: i64 = BUILD_EPOCH_S.parse().expect("FOLLOWER_BUILD_EPOCH is Unix seconds");
        assert!(b > 1_700_000_000, "{b}");
    }

    #[test]
    fn recorder_space_rules() {
        let d = Path::new("/var/lib/follower/flights");
        let mb = 1024 * 1024;
        let rate = 200_000.0; // ~ 11 MiB/min
        assert_eq!(space_verdict(d, 10_000 * mb, 0, 2048 * mb, rate).0, Status::Pass);
        let (s, t) = space_verdict(d, 50 * mb, 0, 2048 * mb, rate);
        assert_eq!(s, Status::Fail);
        assert!(t.contains("of disk left"), "{t}");
        let (s, t) = space_verdict(d, 10_000 * mb, 2040 * mb, 2048 * mb, rate);
        assert_eq!(s, Status::Fail);
        assert!(t.contains("max_total_mb"), "{t}");
    }

    #[test]
    fn free_space_of_a_real_folder() {
        let f = free_bytes(Path::new("/")).unwrap();
        assert!(f > 0);
        assert!(free_bytes(Path::new("/nonexistent/folder/x")).is_err());
    }

    #[test]
    fn non_finite_model_output_fails() {
        let m = Path::new("m.onnx");
        assert_eq!(finite_verdict(m, 2, 1, &[0.0, 1.0], 1.0, 1.0).status, Status::Pass);
        let l = finite_verdict(m, 2, 1, &[0.0, f32::NAN], 1.0, 1.0);
        assert_eq!(l.status, Status::Fail);
        assert!(l.detail.contains("1 of 2"), "{}", l.detail);
    }

    #[test]
    fn a_slow_check_is_cut_at_its_deadline() {
        let t = Instant::now();
        let r = within(Duration::from_millis(100), "sleepy", || std::thread::sleep(Duration::from_secs(5)));
        assert!(r.unwrap_err().contains("no answer within 0.1 s"));
        assert!(t.elapsed() < Duration::from_secs(2));
    }
}
