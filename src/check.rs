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
use mavlink::MavConnection;

use crate::camera::{CaptureRequest, SourceSpec, V4lCamera};
use crate::config::Config;
use crate::link::{autopilot, messages, LinkParams};
use crate::recorder::{FramesKind, RecorderParams};
use crate::segment::{self, GainSource, Segmenter};
use crate::source::FrameSource;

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
        source_name(&source.spec),
        link.address,
        cfg.inference.model.display()
    );
    Ok((Checked { cfg, source, link, recorder }, detail))
}

fn source_name(s: &SourceSpec) -> String {
    match s {
        SourceSpec::V4l(p) => format!("v4l:{}", p.display()),
        SourceSpec::Y4mFile(p) => format!("y4m:{}", p.display()),
        SourceSpec::Y4mStdin => "y4m:-".into(),
    }
}

// ---------------------------------------------------------------------------------------------
// onnxruntime, model
// ---------------------------------------------------------------------------------------------

fn check_onnxruntime(cfg: &Config) -> Line {
    let found = segment::find_onnxruntime(cfg.inference.onnxruntime_library.as_deref(), &cfg.base_dir);
    let (path, source) = match found {
        Ok(x) => x,
        Err(e) => return Line::new("onnxruntime", Status::Fail, format!("missing: {e}")),
    };
    if let Err(e) = segment::runtime(cfg.inference.onnxruntime_library.as_deref(), &cfg.base_dir) {
        return Line::new("onnxruntime", Status::Fail, e.to_string());
    }
    let loaded = segment::loaded_library().map(Path::to_path_buf).unwrap_or(path);
    let from = format!("{} ({})", loaded.display(), format!("{source:?}").to_lowercase());
    match ort_version(&loaded) {
        Ok(v) => {
            let minor = v.split('.').nth(1).and_then(|m| m.parse::<u32>().ok()).unwrap_or(0);
            if minor >= MIN_ORT_MINOR {
                Line::new(
                    "onnxruntime",
                    Status::Pass,
                    format!("version {v} from {from}; 1.{MIN_ORT_MINOR} or newer needed"),
                )
            } else {
                Line::new(
                    "onnxruntime",
                    Status::Fail,
                    format!("version {v} from {from} is too old: 1.{MIN_ORT_MINOR} or newer needed"),
                )
            }
        }
        Err(e) => {
            Line::new("onnxruntime", Status::Fail, format!("loaded from {from}, but its version is unknown: {e}"))
        }
    }
}

/// The version string of the ONNX Runtime library at `lib`, from its `OrtGetApiBase()`. The
/// library is already loaded by `ort`, so `dlopen` returns the same handle (reference counted).
pub fn ort_version(lib: &Path) -> Result<String, String> {
    use std::ffi::{CStr, CString};
    use std::os::unix::ffi::OsStrExt;
    let c = CString::new(lib.as_os_str().as_bytes()).map_err(|_| "the path has a NUL byte".to_string())?;
    // SAFETY: dlopen/dlsym/dlclose with valid C strings; the symbol, when present, is
    // `const OrtApiBase* OrtGetApiBase(void)`, and `GetVersionString` returns a static,
    // NUL-terminated string that must not be freed.
    unsafe {
        let h = libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL);
        if h.is_null() {
            let e = libc::dlerror();
            return Err(if e.is_null() {
                "dlopen failed".into()
            } else {
                CStr::from_ptr(e).to_string_lossy().into_owned()
            });
        }
        let sym = libc::dlsym(h, c"OrtGetApiBase".as_ptr());
        let result = if sym.is_null() {
            Err("it does not export OrtGetApiBase".to_string())
        } else {
            let get: unsafe extern "C" fn() -> *const ort::sys::OrtApiBase = std::mem::transmute(sym);
            let base = get();
            if base.is_null() {
                Err("OrtGetApiBase returned NULL".to_string())
            } else {
                let s = ((*base).GetVersionString)();
                if s.is_null() {
                    Err("GetVersionString returned NULL".to_string())
                } else {
                    Ok(CStr::from_ptr(s).to_string_lossy().into_owned())
                }
            }
        };
        libc::dlclose(h);
        result
    }
}

fn check_model(cfg: &Config) -> Line {
    let t0 = Instant::now();
    let mut seg = match segment::OrtSegmenter::new(&cfg.inference, &cfg.base_dir) {
        Ok(s) => s,
        Err(e @ segment::SegmentError::ModelMissing { .. }) => {
            return Line::new("model", Status::Fail, format!("missing: {e}"))
        }
        Err(e) => return Line::new("model", Status::Fail, e.to_string()),
    };
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let (w, h) = seg.input_size();
    // A mid-grey frame with a brighter square: any real model gives finite output on it.
    let mut input = vec![0.5f32; w * h];
    for y in h / 3..2 * h / 3 {
        for x in w / 3..2 * w / 3 {
            input[y * w + x] = 0.9;
        }
    }
    let mut heat = vec![0f32; w * h];
    let t1 = Instant::now();
    if let Err(e) = seg.segment(&input, &mut heat) {
        return Line::new(
            "model",
            Status::Fail,
            format!("{} loaded, but inference failed: {e}", cfg.inference.model.display()),
        );
    }
    let run_ms = t1.elapsed().as_secs_f64() * 1e3;
    let mut line = finite_verdict(&cfg.inference.model, w, h, &heat, load_ms, run_ms);
    if line.status == Status::Pass {
        // The gain changes every range: the pilot should see which one flies.
        let gain = match segment::blob_area_gain(cfg.inference.blob_area_gain, &seg) {
            (g, GainSource::Config) => format!("blob area gain {g} (config)"),
            (g, GainSource::Model) => format!("blob area gain {g} (model metadata)"),
            (_, GainSource::Default) => "blob area gain 1 (the model declares none)".to_string(),
        };
        let range = match segment::range_model(cfg.inference.range_model, &seg).1 {
            segment::RangeModelSource::Model => "range from the model's fitted range model",
            segment::RangeModelSource::ConfigArea => "range from area (config inference.range_model = \"area\")",
            segment::RangeModelSource::ModelHasNone => "range from area (the model declares no fitted range model)",
        };
        line.detail = format!("{}; {gain}; {range}", line.detail);
    }
    line
}

fn finite_verdict(model: &Path, w: usize, h: usize, heat: &[f32], load_ms: f64, run_ms: f64) -> Line {
    let bad = heat.iter().filter(|v| !v.is_finite()).count();
    if bad > 0 {
        return Line::new(
            "model",
            Status::Fail,
            format!("{}: {bad} of {} output values are not finite (NaN or infinite)", model.display(), heat.len()),
        );
    }
    let (lo, hi) = heat.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    Line::new(
        "model",
        Status::Pass,
        format!("{} ({w}x{h}): loaded in {load_ms:.0} ms, one inference in {run_ms:.1} ms, output finite in [{lo:.3}, {hi:.3}]", model.display()),
    )
}

// ---------------------------------------------------------------------------------------------
// camera
// ---------------------------------------------------------------------------------------------

/// `/dev/video*` present now, for the reason of a missing camera.
fn video_devices() -> String {
    let mut v: Vec<String> = std::fs::read_dir("/dev")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("video"))
                .map(|n| format!("/dev/{n}"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

fn check_camera(spec: &SourceSpec, req: &CaptureRequest) -> Line {
    match spec {
        SourceSpec::Y4mStdin => {
            Line::new("camera", Status::Skip, "source is Y4M on stdin (y4m:-, the simulator): no camera to open")
        }
        SourceSpec::Y4mFile(p) => match crate::source::open_recording(p, None) {
            Ok(src) => {
                Line::new("camera", Status::Pass, format!("source is a recording, not a camera: {}", src.describe()))
            }
            Err(e) => Line::new("camera", Status::Fail, format!("source y4m:{}: {e}", p.display())),
        },
        SourceSpec::V4l(dev) => {
            if !dev.exists() {
                return Line::new(
                    "camera",
                    Status::Fail,
                    format!(
                        "missing: {} does not exist: no camera connected? (video devices present: {})",
                        dev.display(),
                        video_devices()
                    ),
                );
            }
            let (dev, req) = (dev.clone(), *req);
            let limit = req.read_timeout + CAMERA_EXTRA;
            let r = within(limit, "camera", move || -> Result<String, String> {
                let t0 = Instant::now();
                let mut cam = V4lCamera::open(&dev, req).map_err(|e| e.to_string())?;
                let neg = cam.negotiated().ok_or("the driver reported no format")?;
                let fps = neg.fps.map_or("rate not reported".to_string(), |f| format!("{f:.1} fps"));
                let opened = format!(
                    "{}: {:?} {}x{} at {fps} (asked for {}x{} at {} fps)",
                    dev.display(),
                    neg.format,
                    neg.width,
                    neg.height,
                    req.width,
                    req.height,
                    req.fps
                );
                match cam.next_frame() {
                    Ok(Some(f)) => Ok(format!(
                        "{opened}; first frame {}x{} after {:.2} s",
                        f.width(),
                        f.height(),
                        t0.elapsed().as_secs_f64()
                    )),
                    Ok(None) => Err(format!("{opened}; but the stream ended before a frame")),
                    Err(e) => Err(format!("{opened}; but no frame: {e}")),
                }
            });
            match r {
                Ok(Ok(d)) => Line::new("camera", Status::Pass, d),
                Ok(Err(e)) => Line::new("camera", Status::Fail, e),
                Err(e) => Line::new("camera", Status::Fail, format!("{}: {e}", source_name(spec))),
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// serial
// ---------------------------------------------------------------------------------------------

/// `serial:PORT:BAUD` -> (PORT, BAUD); `None` for another kind of address.
pub fn parse_serial(address: &str) -> Option<Result<(String, u32), String>> {
    let rest = address.strip_prefix("serial:")?;
    Some(match rest.rsplit_once(':') {
        Some((port, baud)) if !port.is_empty() => baud
            .parse::<u32>()
            .map(|b| (port.to_string(), b))
            .map_err(|_| format!("bad baud rate {baud:?} in {address}")),
        _ => Err(format!("{address} is not serial:PORT:BAUD")),
    })
}

fn serial_ports() -> String {
    // USB CDC (Pixhawk), USB-serial adapters, and the SoC UARTs (Exynos ttySAC, PL011 ttyAMA);
    // not the legacy PC ports ttyS*, which exist on every x86 machine.
    let mut v: Vec<String> = std::fs::read_dir("/dev")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| ["ttyACM", "ttyUSB", "ttyAMA", "ttySAC"].iter().any(|p| n.starts_with(p)))
                .map(|n| format!("/dev/{n}"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

fn check_serial(address: &str) -> Line {
    let (port, baud) = match parse_serial(address) {
        None => return Line::new("serial", Status::Skip, format!("the link is {address}, not a serial port")),
        Some(Err(e)) => return Line::new("serial", Status::Fail, e),
        Some(Ok(x)) => x,
    };
    if !Path::new(&port).exists() {
        return Line::new(
            "serial",
            Status::Fail,
            format!(
                "missing: {port} does not exist: autopilot not connected or not powered? (serial ports present: {})",
                serial_ports()
            ),
        );
    }
    let p = port.clone();
    let r = within(SERIAL_DEADLINE, "serial", move || {
        serialport::new(&p, baud).timeout(Duration::from_millis(100)).open().map(|_| ()).map_err(|e| e.to_string())
    });
    match r {
        Ok(Ok(())) => Line::new("serial", Status::Pass, format!("{port} opens at {baud} baud")),
        Ok(Err(e)) => Line::new(
            "serial",
            Status::Fail,
            format!("{port} exists but does not open: {e} (permission: is the user in group dialout?)"),
        ),
        Err(e) => Line::new("serial", Status::Fail, format!("{port}: {e}")),
    }
}

// ---------------------------------------------------------------------------------------------
// heartbeat
// ---------------------------------------------------------------------------------------------

/// What the heartbeat wait saw.
#[derive(Debug, Clone, Default)]
struct Heard {
    messages: u64,
    other_heartbeats: u64,
}

fn connect(params: &LinkParams) -> std::io::Result<mavlink::Connection<MavMessage>> {
    let mut conn = match parse_serial(&params.address) {
        Some(Ok((port, baud))) => {
            use mavlink::Connectable;
            // 100 ms read timeout: the crate's 1 ms default makes a reader spin.
            mavlink::SerialConfig::new(port, baud).timeout(Duration::from_millis(100)).connect::<MavMessage>()?
        }
        Some(Err(e)) => return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, e)),
        None => mavlink::connect::<MavMessage>(&params.address)?,
    };
    conn.set_protocol_version(mavlink::MavlinkVersion::V2);
    match &params.signing {
        Some(k) => conn.setup_signing(Some(mavlink::SigningConfig::new(k.key, params.signing_link_id, true, false))),
        None => conn.set_allow_recv_any_version(true),
    }
    Ok(conn)
}

fn check_heartbeat(params: &LinkParams, timeout: Duration) -> Line {
    let address = params.address.clone();
    let (tx, rx) = mpsc::channel::<Result<String, String>>();
    let stop = Arc::new(AtomicBool::new(false));
    let heard = Arc::new(std::sync::Mutex::new(Heard::default()));
    let t0 = Instant::now();
    {
        let (params, stop, heard) = (params.clone(), stop.clone(), heard.clone());
        let spawned = std::thread::Builder::new().name("check-heartbeat".into()).spawn(move || {
            let conn = match connect(&params) {
                Ok(c) => Arc::new(c),
                Err(e) => {
                    let _ = tx.send(Err(format!("cannot open {}: {e}", params.address)));
                    return;
                }
            };
            // Our own HEARTBEAT at 1 Hz while waiting.
            {
                let (conn, stop, sysid) = (conn.clone(), stop.clone(), params.system_id);
                let _ = std::thread::Builder::new().name("check-heartbeat-tx".into()).spawn(move || {
                    let mut seq = 0u8;
                    while !stop.load(Ordering::SeqCst) {
                        let h = mavlink::MavHeader {
                            system_id: u32::from(sysid),
                            component_id: messages::COMPONENT_ID,
                            sequence: seq,
                        };
                        seq = seq.wrapping_add(1);
                        let _ = conn.send(&h, &messages::heartbeat());
                        for _ in 0..10 {
                            if stop.load(Ordering::SeqCst) {
                                return;
                            }
                            std::thread::sleep(Duration::from_millis(100));
                        }
                    }
                });
            }
            while !stop.load(Ordering::SeqCst) {
                match conn.recv() {
                    Ok((header, MavMessage::HEARTBEAT(hb))) => {
                        let mut h = crate::civil::lock(&heard);
                        h.messages += 1;
                        let sysid = header.system_id;
                        let wanted = params.autopilot_system_id.is_none_or(|w| u32::from(w) == sysid);
                        if !autopilot::is_autopilot_heartbeat(header.component_id, &hb) || !wanted {
                            h.other_heartbeats += 1;
                            continue;
                        }
                        let kind = autopilot::kind_of(&hb);
                        let detail = format!(
                            "system {sysid}: {} {:?}, mode {}, {}, status {:?}",
                            kind.name(),
                            hb.mavtype,
                            autopilot::mode_name(kind, hb.custom_mode),
                            if autopilot::is_armed(&hb) { "ARMED" } else { "disarmed" },
                            hb.system_status
                        );
                        let _ = tx.send(Ok(detail));
                        return;
                    }
                    Ok(_) => crate::civil::lock(&heard).messages += 1,
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        });
        if let Err(e) = spawned {
            return Line::new("heartbeat", Status::Fail, format!("cannot start a thread: {e}"));
        }
    }
    let r = rx.recv_timeout(timeout);
    stop.store(true, Ordering::SeqCst);
    let heard = crate::civil::lock(&heard).clone();
    match r {
        Ok(Ok(d)) => Line::new(
            "heartbeat",
            Status::Pass,
            format!("{d} (after {:.1} s on {address})", t0.elapsed().as_secs_f64()),
        ),
        Ok(Err(e)) => Line::new("heartbeat", Status::Fail, e),
        Err(_) => {
            let seen = if heard.messages == 0 {
                "nothing received".to_string()
            } else {
                format!(
                    "{} messages received, {} heartbeats from others (ground station, companion, or another system id)",
                    heard.messages, heard.other_heartbeats
                )
            };
            let who =
                params.autopilot_system_id.map_or("an autopilot".to_string(), |s| format!("autopilot system {s}"));
            Line::new(
                "heartbeat",
                Status::Fail,
                format!("missing: no HEARTBEAT from {who} on {address} within {:.1} s ({seen})", timeout.as_secs_f64()),
            )
        }
    }
}

// ---------------------------------------------------------------------------------------------
// recorder
// ---------------------------------------------------------------------------------------------

/// Free bytes for an unprivileged user on the file system holding `path` (`statvfs`).
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(|_| std::io::Error::other("NUL in path"))?;
    // SAFETY: a valid C string and a zeroed statvfs out-parameter.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

fn writable(path: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(c) = std::ffi::CString::new(path.as_os_str().as_bytes()) else { return false };
    // SAFETY: a valid C string.
    unsafe { libc::access(c.as_ptr(), libc::W_OK | libc::X_OK) == 0 }
}

fn mib(b: f64) -> String {
    if b >= 10.0 * 1024.0 * 1024.0 * 1024.0 {
        format!("{:.1} GiB", b / (1024.0 * 1024.0 * 1024.0))
    } else {
        format!("{:.0} MiB", b / (1024.0 * 1024.0))
    }
}

/// The verdict on the recorder's space: `free` bytes on its file system, `used` by earlier
/// flights under a cap of `cap` bytes, recording about `rate` bytes a second.
pub fn space_verdict(dir: &Path, free: u64, used: u64, cap: u64, rate: f64) -> (Status, String) {
    let need = (rate * RECORDER_MIN_S) as u64;
    let headroom = cap.saturating_sub(used);
    let minutes = |b: u64| b as f64 / rate.max(1.0) / 60.0;
    let summary = format!(
        "{}: {} free, earlier flights use {} of the {} cap; about {}/min",
        dir.display(),
        mib(free as f64),
        mib(used as f64),
        mib(cap as f64),
        mib(rate * 60.0)
    );
    if headroom < need {
        return (
            Status::Fail,
            format!(
                "{summary}: only {:.1} min left under recorder.max_total_mb; delete old flights or raise the cap",
                minutes(headroom)
            ),
        );
    }
    if free < need {
        return (Status::Fail, format!("{summary}: only {:.1} min of disk left; free some space", minutes(free)));
    }
    (Status::Pass, format!("{summary}: {:.0} min of recording", minutes(free.min(headroom))))
}

fn check_recorder(p: &RecorderParams, cfg: &Config, req: &CaptureRequest) -> Line {
    if !p.enabled {
        return Line::new("recorder", Status::Skip, "recorder.enabled = false: flights are not recorded");
    }
    // The folder, or the nearest existing folder above it (the recorder creates the rest).
    let probe = p.dir.ancestors().find(|a| a.is_dir()).map(Path::to_path_buf);
    let Some(probe) = probe else {
        return Line::new("recorder", Status::Fail, format!("{}: no existing folder above it", p.dir.display()));
    };
    if !writable(&probe) {
        let what = if probe == p.dir {
            "is not writable".to_string()
        } else {
            format!("does not exist and {} is not writable", probe.display())
        };
        return Line::new(
            "recorder",
            Status::Fail,
            format!("{} {what} by this user: flights would not be recorded", p.dir.display()),
        );
    }
    let free = match free_bytes(&probe) {
        Ok(f) => f,
        Err(e) => {
            return Line::new("recorder", Status::Fail, format!("{}: cannot read the free space: {e}", probe.display()))
        }
    };
    let used = crate::recorder::dir_size(&p.dir);
    let frame_bytes = match p.frames {
        FramesKind::ModelInput => (cfg.inference.input_width * cfg.inference.input_height) as f64,
        FramesKind::Camera => (req.width as f64) * (req.height as f64),
    };
    let rate = req.fps as f64 * (frame_bytes + RECORDER_STEP_OVERHEAD_B);
    let (s, d) = space_verdict(&p.dir, free, used, p.max_total_bytes, rate);
    Line::new("recorder", s, d)
}

// ---------------------------------------------------------------------------------------------
// clock
// ---------------------------------------------------------------------------------------------

/// UTC date and time, `YYYY-MM-DD HH:MM:SS UTC`.
pub fn utc_string(unix_s: i64) -> String {
    crate::civil::Utc::from_unix(unix_s).to_string()
}

/// The verdict on the clock: `now` and the build time, Unix seconds.
pub fn clock_verdict(now: i64, build: i64) -> (Status, String) {
    const YEARS_20: i64 = 20 * 365 * 86_400;
    let when = format!("system time {}, binary built {}", utc_string(now), utc_string(build));
    if now < build {
        (Status::Fail, format!("{when}: the clock is behind the build date (no RTC battery and no time sync?); flight folders and logs would carry wrong times"))
    } else if now > build + YEARS_20 {
        (Status::Fail, format!("{when}: the clock is implausibly far ahead"))
    } else {
        (Status::Pass, when)
    }
}

/// Whether the kernel considers the clock synchronised (`adjtimex`, read only); `None` when
/// it cannot tell (a seccomp filter such as the unit's `ProtectClock=` refuses the call).
fn clock_synchronised() -> Option<bool> {
    // SAFETY: adjtimex with modes = 0 only reads; the struct is a zeroed out-parameter.
    let mut t: libc::timex = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::adjtimex(&mut t) };
    match r {
        -1 => None,
        libc::TIME_ERROR => Some(false),
        _ => Some(true),
    }
}

fn check_clock() -> Line {
    let now = match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_secs() as i64,
        Err(_) => return Line::new("clock", Status::Fail, "the system time is before 1970"),
    };
    let build: i64 = BUILD_EPOCH_S.parse().unwrap_or(0);
    let (s, mut d) = clock_verdict(now, build);
    d.push_str(match clock_synchronised() {
        Some(true) => " (kernel: synchronised)",
        Some(false) => " (kernel: not synchronised)",
        None => "",
    });
    Line::new("clock", s, d)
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
