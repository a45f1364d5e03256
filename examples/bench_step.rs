//! `cargo run --release --example bench_step -- --clip CLIP.y4m --model M.onnx [--threads N]
//! [--rounds R] [--cpu C] [--json OUT.json] [--size WxH] [--camera WxH | --no-camera]
//! [--jpeg-quality Q]`: the Rust half of `scripts/bench` (issues 7 and 15).
//!
//! On the same clip, interleaved batch by batch so that a busy machine slows all alike:
//! - (a) bare inference: `OrtSegmenter::segment` on the clip's model inputs (what ONNX Runtime
//!   alone costs, one call per frame);
//! - (b) the frame-to-MAVLink-bytes step of `follower fly`, the same code in the same order:
//!   the next frame from a Y4M source (over the clip held in memory: the frame has "arrived"),
//!   `Pipeline::step`, and `Link::propose`, which runs the failsafe, encodes
//!   SET_POSITION_TARGET_LOCAL_NED (MAVLink 2) and writes it to a UDP socket on loopback, where
//!   a small autopilot stand-in (PX4, armed, OFFBOARD, HEARTBEAT at 5 Hz) listens, so the
//!   failsafe follows and the command is the core's. The time is taken from before the frame
//!   is read to after the bytes are written: the latency frame arrival -> setpoint bytes;
//! - (b') the same without the link: `Pipeline::step` and the setpoint encoded into a reused
//!   buffer (no system call);
//! - (d) "camera_step" (issue 15), the whole per-frame path of `follower fly` on a V4L2 camera,
//!   once with YUYV and once with MJPEG buffers of `--camera` size (default 640x480): the clip's
//!   frames upscaled (nearest neighbour: the resize back to the model input then gives nearly
//!   the clip's own inputs, and detections, which a bilinear upscale blurs away; a check pass
//!   prints both counts), packed as YUYV with neutral chroma (128), or encoded ONCE, before any
//!   timing, as 3-component JPEGs (grey RGB: Y is the luma, Cb = Cr = 128) by the `image`
//!   crate's encoder at `--jpeg-quality` (default 80; about 36 KiB a frame at 640x480, in the
//!   range of a webcam's MJPEG). Each frame, from the filled
//!   buffer to the recorder: `LumaConverter::convert` as `V4lCamera::next_frame` calls it
//!   (YUYV with the driver's bytes per line, 2 x width), `FrameRef::new`, `Pipeline::step`
//!   (the AreaResizer to the model input is its first stage), `Link::propose` (failsafe,
//!   encode, UDP write to its own stand-in autopilot), and `Recorder::step_model_input` (the
//!   recorder as `follower fly` starts it from config/follower.toml's `[recorder]`, writing
//!   into a temporary folder; `frames = "model_input"` is the shipped setting), behind the
//!   mutex the fly loop takes. What the V4L2 ioctls (poll, DQBUF/QBUF) cost is not in it: no
//!   device here. The recorder's writer thread runs beside it: its CPU time (from
//!   /proc/self/task/TID/schedstat) is reported per frame apart, as it is off the flight
//!   thread.
//!
//! Prints medians and percentiles, and with `--json` writes them for scripts/bench.

use std::io::Write;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use follower::camera::convert::{LumaConverter, PixelFormat};
use follower::config::Config;
use follower::failsafe::FailsafeConfig;
use follower::frame::{AreaResizer, FrameRef};
use follower::link::{messages, EventSink, Link, LinkConfig, LinkEvent, LinkOptions, Proposal};
use follower::pipeline::Pipeline;
use follower::recorder::{EventRecorder, FlightMeta, FramesKind, Recorder, RecorderStats};
use follower::segment::{OrtSegmenter, Segmenter};
use follower::source::{FrameSource, Y4mSource};
use follower::timing::StageClock;
use mavlink::dialects::common::{MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};
use mavlink::{MavHeader, MavlinkVersion};

struct Args {
    clip: PathBuf,
    model: PathBuf,
    threads: usize,
    rounds: usize,
    cpu: Option<usize>,
    json: Option<PathBuf>,
    /// Model input size (w, h); None: the config's.
    size: Option<(usize, usize)>,
    /// Camera frame size for (d); None: (d) not run.
    camera: Option<(usize, usize)>,
    jpeg_quality: u8,
}

fn parse_size(t: &str, key: &str) -> Result<(usize, usize), String> {
    let (w, h) = t.split_once('x').ok_or_else(|| format!("{key} {t}: expected WxH"))?;
    Ok((w.parse().map_err(|e| format!("{key}: {e}"))?, h.parse().map_err(|e| format!("{key}: {e}"))?))
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        clip: PathBuf::from("tests/fixtures/replay_clip.y4m"),
        model: PathBuf::from("models/follower_siamese_96x72.onnx"),
        threads: 1,
        rounds: 40,
        cpu: None,
        json: None,
        size: None,
        camera: Some((640, 480)),
        jpeg_quality: 80,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().ok_or_else(|| format!("{k} needs a value"));
        match k.as_str() {
            "--clip" => a.clip = PathBuf::from(v()?),
            "--model" => a.model = PathBuf::from(v()?),
            "--threads" => a.threads = v()?.parse().map_err(|e| format!("--threads: {e}"))?,
            "--rounds" => a.rounds = v()?.parse().map_err(|e| format!("--rounds: {e}"))?,
            "--cpu" => a.cpu = Some(v()?.parse().map_err(|e| format!("--cpu: {e}"))?),
            "--json" => a.json = Some(PathBuf::from(v()?)),
            "--size" => a.size = Some(parse_size(&v()?, "--size")?),
            "--camera" => a.camera = Some(parse_size(&v()?, "--camera")?),
            "--no-camera" => a.camera = None,
            "--jpeg-quality" => {
                a.jpeg_quality = v()?.parse().map_err(|e| format!("--jpeg-quality: {e}"))?;
                if !(1..=100).contains(&a.jpeg_quality) {
                    return Err("--jpeg-quality: 1 to 100".into());
                }
            }
            "-h" | "--help" => {
                return Err("usage: bench_step [--clip Y4M] [--model ONNX] [--threads N] [--rounds R] [--cpu C] [--json OUT] [--size WxH] [--camera WxH | --no-camera] [--jpeg-quality Q]".into())
            }
            other => return Err(format!("unknown argument {other}")),
        }
    }
    if let Some((w, h)) = a.camera {
        if w < 2 || h < 2 || w % 2 != 0 || w > 4096 || h > 4096 {
            return Err(format!("--camera {w}x{h}: an even width, 2 to 4096 each"));
        }
    }
    Ok(a)
}

/// A PX4 stand-in on loopback: HEARTBEAT (armed, OFFBOARD) at 5 Hz to whoever sent last; counts
/// the datagrams it receives.
struct FakeAutopilot {
    port: u16,
    stop: Arc<AtomicBool>,
    received: Arc<AtomicU64>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl FakeAutopilot {
    fn start() -> FakeAutopilot {
        let sock = UdpSocket::bind("127.0.0.1:0").expect("bind loopback");
        sock.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        let port = sock.local_addr().unwrap().port();
        let stop = Arc::new(AtomicBool::new(false));
        let received = Arc::new(AtomicU64::new(0));
        let (st, rx) = (stop.clone(), received.clone());
        let handle = std::thread::spawn(move || {
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 6 << 16,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            let mut bytes = Vec::new();
            mavlink::write_versioned_msg(
                &mut bytes,
                MavlinkVersion::V2,
                MavHeader { system_id: 1, component_id: 1, sequence: 0 },
                &hb,
            )
            .unwrap();
            let mut peer = None;
            let mut last = Instant::now() - Duration::from_secs(1);
            let mut buf = [0u8; 1024];
            while !st.load(Ordering::Relaxed) {
                if let Ok((_, from)) = sock.recv_from(&mut buf) {
                    peer = Some(from);
                    rx.fetch_add(1, Ordering::Relaxed);
                }
                if let Some(p) = peer {
                    if last.elapsed() >= Duration::from_millis(200) {
                        let _ = sock.send_to(&bytes, p);
                        last = Instant::now();
                    }
                }
            }
        });
        FakeAutopilot { port, stop, received, handle: Some(handle) }
    }
}

impl Drop for FakeAutopilot {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// CPU time of the calling thread (s): what a frame cost on the core, without the time the
/// thread waited for it (a loaded or `nice`d machine preempts; wall time includes that).
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn pct(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    s[((s.len() - 1) as f64 * q).round() as usize]
}

/// The clip as Y4M frames read from memory, looped, with timestamps and indices running on.
struct Looped<'a> {
    clip: &'a [u8],
    src: Y4mSource<std::io::Cursor<&'a [u8]>>,
    t_offset: f64,
    i_offset: u64,
    period: f64,
    last_t: f64,
    last_i: u64,
}

impl<'a> Looped<'a> {
    fn new(clip: &'a [u8]) -> Looped<'a> {
        let src = Y4mSource::new(std::io::Cursor::new(clip), "clip".into()).expect("a readable Y4M clip");
        let period = 1.0 / src.frame_rate_hz().unwrap_or(24.0);
        Looped { clip, src, t_offset: 0.0, i_offset: 0, period, last_t: 0.0, last_i: 0 }
    }
    /// Runs `f` on the next frame (timing included: the frame is read inside).
    fn with_next<R>(&mut self, f: impl FnOnce(FrameRef<'_>) -> R) -> R {
        loop {
            match self.src.next_frame() {
                Ok(Some(fr)) => {
                    let t = fr.t_s() + self.t_offset;
                    let i = fr.index() + self.i_offset;
                    self.last_t = t;
                    self.last_i = i;
                    let fr =
                        FrameRef::new(fr.packed().expect("Y4M frames are packed luma"), fr.width(), fr.height(), t, i)
                            .unwrap();
                    return f(fr);
                }
                Ok(None) => {
                    self.src = Y4mSource::new(std::io::Cursor::new(self.clip), "clip".into()).unwrap();
                    self.t_offset = self.last_t + self.period;
                    self.i_offset = self.last_i + 1;
                }
                Err(e) => panic!("clip: {e}"),
            }
        }
    }
}

// -- (d) camera_step -------------------------------------------------------------------------

/// CPU time a thread of this process has run (ns), from `/proc/self/task/TID/schedstat` (its
/// first field), else `stat`'s utime + stime (clock ticks, coarse).
fn task_cpu_ns(tid: u32) -> Option<f64> {
    if let Ok(s) = std::fs::read_to_string(format!("/proc/self/task/{tid}/schedstat")) {
        if let Some(ns) = s.split_whitespace().next().and_then(|v| v.parse::<f64>().ok()) {
            return Some(ns);
        }
    }
    let s = std::fs::read_to_string(format!("/proc/self/task/{tid}/stat")).ok()?;
    // Fields after the parenthesised name: state is field 3, utime 14, stime 15.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Some(ticks / hz * 1e9)
}

/// The thread ids of this process now.
fn task_ids() -> Vec<u32> {
    std::fs::read_dir("/proc/self/task")
        .map(|d| d.filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok()).collect())
        .unwrap_or_default()
}

fn task_name(tid: u32) -> String {
    std::fs::read_to_string(format!("/proc/self/task/{tid}/comm")).map(|s| s.trim().to_string()).unwrap_or_default()
}

/// The clip's luma frames, upscaled (nearest neighbour) to the camera size.
fn camera_frames(clip: &[u8], w: usize, h: usize) -> Vec<Vec<u8>> {
    let mut src = Y4mSource::new(std::io::Cursor::new(clip), "clip".into()).unwrap();
    let mut out = Vec::new();
    while let Some(f) = src.next_frame().unwrap() {
        let img =
            image::GrayImage::from_raw(f.width() as u32, f.height() as u32, f.packed().expect("packed luma").to_vec())
                .expect("a luma frame");
        let big = image::imageops::resize(&img, w as u32, h as u32, image::imageops::FilterType::Nearest);
        out.push(big.into_raw());
    }
    out
}

/// YUYV (Y0 U Y1 V) with neutral chroma.
fn pack_yuyv(luma: &[u8]) -> Vec<u8> {
    luma.iter().flat_map(|&y| [y, 128]).collect()
}

/// A 3-component JPEG (the image crate's encoder, 4:2:2-style chroma subsampling) of a grey
/// frame: Y is the luma, Cb = Cr = 128.
fn encode_jpeg(luma: &[u8], w: usize, h: usize, quality: u8) -> Vec<u8> {
    let rgb: Vec<u8> = luma.iter().flat_map(|&y| [y, y, y]).collect();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode(&rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .expect("JPEG encodes");
    out
}

/// Per-frame samples of one camera case (s).
#[derive(Default)]
struct CameraSamples {
    wall: Vec<f64>,
    cpu: Vec<f64>,
    convert: Vec<f64>,
    step: Vec<f64>,
    resize: Vec<f64>,
    segment: Vec<f64>,
    /// Measure, and localise + track + control together, within the step (s).
    measure: Vec<f64>,
    localise_to_control: Vec<f64>,
    propose: Vec<f64>,
    record: Vec<f64>,
    /// Per round: this batch's CPU median over the round's inference batch's.
    paired_cpu_ratio: Vec<f64>,
    recorded: u64,
    record_refused: u64,
    detections: u64,
}

/// One camera case: buffers as the driver fills them, the converter, and its own core, link
/// (to its own stand-in autopilot) and recorder, as `follower fly` holds them.
struct CameraCase {
    name: &'static str,
    format: PixelFormat,
    buffers: Vec<Vec<u8>>,
    width: usize,
    height: usize,
    /// Bytes per line as the driver answers the format request (YUYV: 2 x width; MJPEG: 0).
    stride: usize,
    period: f64,
    converter: LumaConverter,
    luma: Vec<u8>,
    index: u64,
    pipe: Pipeline,
    derotate: bool,
    link: Link,
    recorder: Arc<Mutex<Option<Recorder>>>,
    frames_kind: Option<FramesKind>,
    writer_tids: Vec<u32>,
    samples: CameraSamples,
    // Last: dropped after the link.
    ap: FakeAutopilot,
}

impl CameraCase {
    #[allow(clippy::too_many_arguments)]
    fn new(
        name: &'static str,
        format: PixelFormat,
        buffers: Vec<Vec<u8>>,
        (width, height): (usize, usize),
        cfg: &Config,
        root: &Path,
        fps: f64,
        rec_dir: &Path,
        config_text: &str,
    ) -> CameraCase {
        let ap = FakeAutopilot::start();
        let link_cfg = LinkConfig { address: format!("udpout:127.0.0.1:{}", ap.port), ..Default::default() };
        let link_params = link_cfg.validate(root).unwrap();
        // The link's events go to the recorder once it exists, as in `follower fly`.
        let sink: Arc<OnceLock<EventRecorder>> = Arc::new(OnceLock::new());
        let events: EventSink = {
            let sink = sink.clone();
            Arc::new(move |e: LinkEvent| {
                if let Some(r) = sink.get() {
                    r.link_event(&e);
                }
            })
        };
        let fs = FailsafeConfig::default().validate().unwrap().settings(fps);
        let link = Link::open(
            &link_params,
            LinkOptions { engage: false, failsafe: fs, max_speed_mps: cfg.control.max_speed_mps },
            Some(events),
        )
        .expect("link");
        let mut params = cfg.raw.recorder.validate(root).expect("[recorder]");
        params.enabled = true;
        params.dir = rec_dir.join(name);
        let meta = FlightMeta {
            source: format!("bench_step:{name}"),
            link: link_params.address.clone(),
            config_file: Some("config/follower.toml".into()),
            model: cfg.inference.model.display().to_string(),
            engage: false,
            fps,
            follower_version: env!("CARGO_PKG_VERSION").to_string(),
        };
        let before = task_ids();
        let recorder = Recorder::start(&params, &meta, Some(config_text)).expect("the recorder starts");
        // The writer names itself once it runs: wait for it (a moment).
        let mut writer_tids: Vec<u32> = Vec::new();
        let t_name = Instant::now();
        while recorder.is_some() && writer_tids.is_empty() && t_name.elapsed() < Duration::from_secs(2) {
            writer_tids =
                task_ids().into_iter().filter(|t| !before.contains(t) && task_name(*t) == "flight-recorder").collect();
            if writer_tids.is_empty() {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        let frames_kind = recorder.as_ref().map(Recorder::frames_kind);
        if let Some(r) = &recorder {
            let _ = sink.set(r.events());
        }
        let stride = match format {
            PixelFormat::Yuyv => 2 * width,
            PixelFormat::Grey => width,
            PixelFormat::Mjpeg => 0,
        };
        CameraCase {
            name,
            format,
            buffers,
            width,
            height,
            stride,
            period: 1.0 / fps,
            converter: LumaConverter::new(),
            luma: Vec::new(),
            index: 0,
            pipe: Pipeline::from_config(cfg).expect("pipeline"),
            derotate: link_params.attitude_derotation,
            link,
            recorder: Arc::new(Mutex::new(recorder)),
            frames_kind,
            writer_tids,
            samples: CameraSamples::default(),
            ap,
        }
    }

    fn writer_cpu_ns(&self) -> f64 {
        self.writer_tids.iter().filter_map(|&t| task_cpu_ns(t)).sum()
    }

    /// One frame from its filled buffer to the recorder; with `keep`, its times are kept.
    fn frame(&mut self, keep: bool) {
        let (c0, t0) = (thread_cpu_s(), Instant::now());
        // `V4lCamera::next_frame`: the buffer's `bytesused` bytes as a frame (GREY and YUYV
        // viewed in place, MJPEG decoded).
        let buf = &self.buffers[self.index as usize % self.buffers.len()];
        let frame_no = self.index;
        self.index += 1;
        let frame = self
            .converter
            .frame(
                self.format,
                std::hint::black_box(buf),
                self.width,
                self.height,
                self.stride,
                frame_no as f64 * self.period,
                frame_no,
            )
            .expect("the buffer converts");
        let t1 = Instant::now();
        // The fly loop's turn.
        let attitude = if self.derotate { self.link.attitude().map(|a| [a.roll, a.pitch]) } else { None };
        let mut clock = StageClock::default();
        self.pipe.step_marked(frame.with_attitude(attitude), &mut clock);
        let t2 = Instant::now();
        let rec = self.pipe.record();
        self.link.propose(Proposal::from(rec));
        let t3 = Instant::now();
        let (iw, ih) = self.pipe.input_size();
        let (fw, fh) = (frame.width(), frame.height());
        let mut recorded = None;
        if let Ok(mut r) = self.recorder.lock() {
            if let Some(r) = r.as_mut() {
                recorded = Some(match self.frames_kind {
                    Some(FramesKind::Camera) => r.step(frame.packed_into(&mut self.luma), fw, fh, rec),
                    _ => r.step_model_input(self.pipe.model_input(), iw, ih, rec),
                });
            }
        }
        let t4 = Instant::now();
        let c1 = thread_cpu_s();
        if keep {
            let s = &mut self.samples;
            s.wall.push((t4 - t0).as_secs_f64());
            s.cpu.push(c1 - c0);
            s.convert.push((t1 - t0).as_secs_f64());
            s.step.push((t2 - t1).as_secs_f64());
            let t = clock.times();
            s.resize.push(t.resize * 1e-6);
            s.segment.push(t.segment * 1e-6);
            s.measure.push(t.measure * 1e-6);
            s.localise_to_control.push((t.localise + t.track + t.control) * 1e-6);
            s.propose.push((t3 - t2).as_secs_f64());
            s.record.push((t4 - t3).as_secs_f64());
            s.detections += rec.detected as u64;
            match recorded {
                Some(true) => s.recorded += 1,
                _ => s.record_refused += 1,
            }
        }
    }

    /// Stops the recorder (what it wrote is counted) and returns the case's figures.
    fn finish(self, a_cpu_med: f64, a_wall_med: f64, writer_cpu_ns: f64) -> serde_json::Value {
        let stats = self.link.stats();
        let rec_stats: RecorderStats = self
            .recorder
            .lock()
            .ok()
            .and_then(|mut r| r.take())
            .map(|r| r.finish(Duration::from_secs(10)))
            .unwrap_or_default();
        let s = &self.samples;
        let med = |v: &[f64]| pct(v, 0.5) * 1e6;
        let n = s.wall.len().max(1) as f64;
        let bytes: Vec<f64> = self.buffers.iter().map(|b| b.len() as f64).collect();
        let received = self.ap.received.load(Ordering::Relaxed);
        let writer_us = (!self.writer_tids.is_empty()).then_some(writer_cpu_ns / n / 1e3);
        let out = serde_json::json!({
            "format": self.name,
            "width": self.width,
            "height": self.height,
            "buffer_bytes_mean": bytes.iter().sum::<f64>() / bytes.len() as f64,
            "buffer_bytes_min": pct(&bytes, 0.0),
            "buffer_bytes_max": pct(&bytes, 1.0),
            "samples": s.wall.len(),
            "median_us": med(&s.wall),
            "p99_us": pct(&s.wall, 0.99) * 1e6,
            "max_us": pct(&s.wall, 1.0) * 1e6,
            "cpu_median_us": med(&s.cpu),
            "cpu_p99_us": pct(&s.cpu, 0.99) * 1e6,
            "ratio_over_inference_cpu": pct(&s.cpu, 0.5) * 1e6 / a_cpu_med,
            "ratio_over_inference": pct(&s.wall, 0.5) * 1e6 / a_wall_med,
            "ratio_over_inference_cpu_paired_median": pct(&s.paired_cpu_ratio, 0.5),
            "convert_median_us": med(&s.convert),
            "step_median_us": med(&s.step),
            "resize_within_step_median_us": med(&s.resize),
            "segment_within_step_median_us": med(&s.segment),
            "measure_within_step_median_us": med(&s.measure),
            "localise_to_control_within_step_median_us": med(&s.localise_to_control),
            "propose_median_us": med(&s.propose),
            "record_median_us": med(&s.record),
            "record_p99_us": pct(&s.record, 0.99) * 1e6,
            "recorder_writer_cpu_per_frame_us": writer_us,
            "detections": s.detections,
            "recorder_steps_accepted": s.recorded,
            "recorder_steps_refused": s.record_refused,
            "recorder": rec_stats,
            "setpoints_sent": stats.setpoints,
            "setpoints_nonzero": stats.setpoints_nonzero,
            "datagrams_at_autopilot": received,
        });
        drop(self.link);
        drop(self.ap);
        out
    }
}

fn main() -> std::process::ExitCode {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            return std::process::ExitCode::from(2);
        }
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let config_path = root.join("config/follower.toml");
    let config_text = std::fs::read_to_string(&config_path).expect("config/follower.toml");
    let mut cfg = Config::load(&config_path).expect("config/follower.toml");
    cfg.inference.model = args.model.clone();
    cfg.inference.intra_threads = args.threads;
    if let Some((w, h)) = args.size {
        // A finer model: the clip's frames are resized to its input like any camera's.
        cfg.inference.input_width = w;
        cfg.inference.input_height = h;
    }
    if let Some(c) = args.cpu {
        follower::affinity::pin_current_thread(&[c]).expect("--cpu");
    }
    let clip = std::fs::read(&args.clip).unwrap_or_else(|e| panic!("{}: {e}", args.clip.display()));

    // The model inputs of the clip's frames, for (a).
    let (w, h) = (cfg.inference.input_width, cfg.inference.input_height);
    let mut resizer = AreaResizer::new(w, h);
    let mut inputs: Vec<Vec<f32>> = Vec::new();
    {
        let mut src = Y4mSource::new(std::io::Cursor::new(&clip[..]), "clip".into()).unwrap();
        while let Some(f) = src.next_frame().unwrap() {
            let mut v = vec![0.0f32; w * h];
            resizer.resize(&f, &mut v);
            inputs.push(v);
        }
    }
    let n_frames = inputs.len();
    let mut seg = OrtSegmenter::new(&cfg.inference, &cfg.base_dir).expect("the model loads");
    let mut heat = vec![0.0f32; w * h];

    // (b): the pipeline and a real link to the stand-in autopilot.
    let ap = FakeAutopilot::start();
    let fps = 1.0 / Looped::new(&clip).period;
    let link_cfg = LinkConfig { address: format!("udpout:127.0.0.1:{}", ap.port), ..Default::default() };
    let link_params = link_cfg.validate(&root).unwrap();
    let fs = FailsafeConfig::default().validate().unwrap().settings(fps);
    let link = Link::open(
        &link_params,
        LinkOptions { engage: false, failsafe: fs, max_speed_mps: cfg.control.max_speed_mps },
        None,
    )
    .expect("link");
    let mut pipe_b = Pipeline::from_config(&cfg).expect("pipeline");
    let mut frames_b = Looped::new(&clip);
    // (b'): a second pipeline, the setpoint encoded into a buffer.
    let mut pipe_c = Pipeline::from_config(&cfg).expect("pipeline");
    let mut frames_c = Looped::new(&clip);
    let mut wire: Vec<u8> = Vec::with_capacity(512);

    // (d): the camera buffers, made once before any timing, and a core, link and recorder each.
    let rec_dir = tempfile::Builder::new().prefix("bench_step-flights-").tempdir().expect("a temporary folder");
    let mut cases: Vec<CameraCase> = Vec::new();
    let mut clip_pass_detections = None;
    if let Some((cw, ch)) = args.camera {
        let big = camera_frames(&clip, cw, ch);
        let yuyv: Vec<Vec<u8>> = big.iter().map(|l| pack_yuyv(l)).collect();
        let jpegs: Vec<Vec<u8>> = big.iter().map(|l| encode_jpeg(l, cw, ch, args.jpeg_quality)).collect();
        // Both decode to (about) the upscaled luma through the converter the camera uses.
        let mut conv = LumaConverter::new();
        let mut out = Vec::new();
        conv.convert(PixelFormat::Yuyv, &yuyv[0], cw, ch, 2 * cw, &mut out).unwrap();
        assert_eq!(out, big[0], "YUYV round trip");
        conv.convert(PixelFormat::Mjpeg, &jpegs[0], cw, ch, 0, &mut out).expect("the JPEG decodes");
        let mad = out.iter().zip(&big[0]).map(|(&a, &b)| (a as f64 - b as f64).abs()).sum::<f64>() / out.len() as f64;
        assert!(mad < 4.0, "JPEG round trip: mean absolute difference {mad:.2}");
        // One pass over the clip through fresh cores, as the clip and as the camera frames: the
        // upscale and the resize back should leave the detections about as they are.
        let mut sanity = (0u64, 0u64);
        {
            let mut p1 = Pipeline::from_config(&cfg).expect("pipeline");
            let mut src = Y4mSource::new(std::io::Cursor::new(&clip[..]), "clip".into()).unwrap();
            while let Some(f) = src.next_frame().unwrap() {
                sanity.0 += p1.step(f).detected as u64;
            }
            let mut p2 = Pipeline::from_config(&cfg).expect("pipeline");
            for (i, l) in big.iter().enumerate() {
                let f = FrameRef::new(l, cw, ch, i as f64 / fps, i as u64).unwrap();
                sanity.1 += p2.step(f).detected as u64;
            }
        }
        clip_pass_detections = Some(sanity);
        let at = |name, format, buffers| {
            CameraCase::new(name, format, buffers, (cw, ch), &cfg, &root, fps, rec_dir.path(), &config_text)
        };
        cases.push(at("yuyv", PixelFormat::Yuyv, yuyv));
        cases.push(at("mjpeg", PixelFormat::Mjpeg, jpegs));
    }

    // Warm up: the links find their autopilots (HEARTBEAT) and everything has run once.
    let t_warm = Instant::now();
    while link.autopilot().heartbeats == 0 && t_warm.elapsed() < Duration::from_secs(5) {
        frames_b.with_next(|f| {
            let rec = pipe_b.step(f);
            link.propose(Proposal::from(rec));
        });
        std::thread::sleep(Duration::from_millis(5));
    }
    for case in cases.iter_mut() {
        let t_warm = Instant::now();
        let mut k = 0;
        while (case.link.autopilot().heartbeats == 0 && t_warm.elapsed() < Duration::from_secs(5)) || k < 20 {
            case.frame(false);
            k += 1;
            if case.link.autopilot().heartbeats == 0 {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
    for k in 0..20 {
        seg.segment(&inputs[k % n_frames], &mut heat).unwrap();
    }

    let batch = 50;
    let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
    let (mut a_cpu, mut b_cpu) = (Vec::new(), Vec::new());
    let mut seg_in_b = Vec::new();
    let mut detections_b = 0u64;
    let mut k = 0usize;
    let sent_before = link.stats();
    let writer_before: Vec<f64> = cases.iter().map(CameraCase::writer_cpu_ns).collect();
    for _ in 0..args.rounds {
        let a_round = a_cpu.len();
        for i in 0..batch {
            let x = &inputs[(k + i) % n_frames];
            let (c0, t0) = (thread_cpu_s(), Instant::now());
            seg.segment(std::hint::black_box(x), &mut heat).unwrap();
            a.push(t0.elapsed().as_secs_f64());
            a_cpu.push(thread_cpu_s() - c0);
        }
        let a_round_med = pct(&a_cpu[a_round..], 0.5);
        for _ in 0..batch {
            let (c0, t0) = (thread_cpu_s(), Instant::now());
            let mut clock = StageClock::default();
            frames_b.with_next(|f| {
                let rec = pipe_b.step_marked(f, &mut clock);
                link.propose(Proposal::from(rec));
            });
            b.push(t0.elapsed().as_secs_f64());
            b_cpu.push(thread_cpu_s() - c0);
            seg_in_b.push(clock.times().segment * 1e-6);
            detections_b += pipe_b.record().detected as u64;
        }
        for _ in 0..batch {
            let t0 = Instant::now();
            frames_c.with_next(|f| {
                let rec = pipe_c.step(f);
                let v = rec.cmd_body_mps;
                let msg = messages::velocity_setpoint(
                    (rec.t_s * 1000.0).round() as u32,
                    1,
                    1,
                    [v.x as f32, v.y as f32, v.z as f32],
                    None,
                );
                wire.clear();
                mavlink::write_versioned_msg(
                    &mut wire,
                    MavlinkVersion::V2,
                    MavHeader { system_id: 1, component_id: messages::COMPONENT_ID, sequence: 0 },
                    &msg,
                )
                .unwrap();
                std::hint::black_box(&wire);
            });
            c.push(t0.elapsed().as_secs_f64());
        }
        for case in cases.iter_mut() {
            let start = case.samples.cpu.len();
            for _ in 0..batch {
                case.frame(true);
            }
            let r = pct(&case.samples.cpu[start..], 0.5) / a_round_med;
            case.samples.paired_cpu_ratio.push(r);
        }
        k += batch;
    }
    let writer_cpu: Vec<f64> = cases.iter().zip(&writer_before).map(|(c, &b0)| c.writer_cpu_ns() - b0).collect();
    let stats = link.stats();
    let sent = stats.setpoints - sent_before.setpoints;
    let nonzero = stats.setpoints_nonzero - sent_before.setpoints_nonzero;
    drop(link);
    let received = ap.received.load(Ordering::Relaxed);
    drop(ap);

    let med = |v: &[f64]| pct(v, 0.5);
    let (a_med_us, a_cpu_med_us) = (med(&a) * 1e6, med(&a_cpu) * 1e6);
    let camera: Vec<serde_json::Value> =
        cases.into_iter().zip(writer_cpu).map(|(case, wc)| case.finish(a_cpu_med_us, a_med_us, wc)).collect();
    let mut out = serde_json::json!({
        "model": args.model.display().to_string(),
        "clip": args.clip.display().to_string(),
        "clip_frames": n_frames,
        "intra_threads": args.threads,
        "cpu": args.cpu,
        "samples": a.len(),
        "inference_median_us": a_med_us,
        "inference_p99_us": pct(&a, 0.99) * 1e6,
        "step_median_us": med(&b) * 1e6,
        "step_p50_us": med(&b) * 1e6,
        "step_p99_us": pct(&b, 0.99) * 1e6,
        "step_max_us": pct(&b, 1.0) * 1e6,
        "inference_cpu_median_us": a_cpu_med_us,
        "inference_cpu_p99_us": pct(&a_cpu, 0.99) * 1e6,
        "step_cpu_median_us": med(&b_cpu) * 1e6,
        "step_cpu_p99_us": pct(&b_cpu, 0.99) * 1e6,
        "ratio_step_over_inference_cpu": med(&b_cpu) / med(&a_cpu),
        "segment_within_step_median_us": med(&seg_in_b) * 1e6,
        "step_encode_only_median_us": med(&c) * 1e6,
        "step_encode_only_p99_us": pct(&c, 0.99) * 1e6,
        "ratio_step_over_inference": med(&b) / med(&a),
        "ratio_step_encode_only_over_inference": med(&c) / med(&a),
        "step_detections": detections_b,
        "setpoints_sent": sent,
        "setpoints_nonzero": nonzero,
        "datagrams_at_autopilot": received,
    });
    println!(
        "bench_step ({} thread{}): inference median {:.1} us | frame->setpoint bytes (Y4M + step + propose over UDP) median {:.1} us, p99 {:.1} us (CPU time: median {:.1} us, p99 {:.1} us) | step + encode only {:.1} us | b/a {:.3} | {} setpoints, {} non-zero",
        args.threads,
        if args.threads == 1 { "" } else { "s" },
        med(&a) * 1e6,
        med(&b) * 1e6,
        pct(&b, 0.99) * 1e6,
        med(&b_cpu) * 1e6,
        pct(&b_cpu, 0.99) * 1e6,
        med(&c) * 1e6,
        med(&b) / med(&a),
        sent,
        nonzero
    );
    if let Some((cw, ch)) = args.camera {
        for d in &camera {
            println!(
                "camera_step {} {cw}x{ch}: median {:.1} us, p99 {:.1} us (CPU time: median {:.1} us = {:.3}x inference) | convert {:.1}, step {:.1} (resize {:.1}), propose {:.1}, record {:.1} us | writer thread {:.1} us CPU/frame | {} detections, {} setpoints, {} non-zero | {} recorded",
                d["format"].as_str().unwrap_or("?"),
                d["median_us"].as_f64().unwrap_or(f64::NAN),
                d["p99_us"].as_f64().unwrap_or(f64::NAN),
                d["cpu_median_us"].as_f64().unwrap_or(f64::NAN),
                d["ratio_over_inference_cpu"].as_f64().unwrap_or(f64::NAN),
                d["convert_median_us"].as_f64().unwrap_or(f64::NAN),
                d["step_median_us"].as_f64().unwrap_or(f64::NAN),
                d["resize_within_step_median_us"].as_f64().unwrap_or(f64::NAN),
                d["propose_median_us"].as_f64().unwrap_or(f64::NAN),
                d["record_median_us"].as_f64().unwrap_or(f64::NAN),
                d["recorder_writer_cpu_per_frame_us"].as_f64().unwrap_or(f64::NAN),
                d["detections"],
                d["setpoints_sent"],
                d["setpoints_nonzero"],
                d["recorder"]["steps_written"],
            );
        }
        let (d_clip, d_cam) = clip_pass_detections.unwrap_or_default();
        println!("camera_step check, one pass over the clip ({n_frames} frames) through a fresh core: {d_clip} detections as the clip, {d_cam} as {cw}x{ch} camera frames");
        out["camera"] = serde_json::json!({
            "width": cw,
            "height": ch,
            "jpeg_quality": args.jpeg_quality,
            "clip_pass_detections": {"clip": d_clip, "camera_frames": d_cam},
            "cases": camera,
        });
    }
    drop(rec_dir);
    if let Some(p) = &args.json {
        let mut f = std::fs::File::create(p).expect("--json file");
        writeln!(f, "{}", serde_json::to_string_pretty(&out).unwrap()).unwrap();
    }
    std::process::ExitCode::SUCCESS
}
