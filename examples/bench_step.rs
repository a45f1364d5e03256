//! `cargo run --release --example bench_step -- --clip CLIP.y4m --model M.onnx [--threads N]
//! [--rounds R] [--cpu C] [--json OUT.json]`: the Rust half of `scripts/bench` (issue 7).
//!
//! On the same clip, interleaved batch by batch so that a busy machine slows both alike:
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
//!   buffer (no system call).
//!
//! Prints medians and percentiles, and with `--json` writes them for scripts/bench.

use std::io::Write;
use std::net::UdpSocket;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use follower::config::Config;
use follower::failsafe::FailsafeConfig;
use follower::frame::{AreaResizer, FrameRef};
use follower::link::{messages, Link, LinkConfig, LinkOptions, Proposal};
use follower::pipeline::Pipeline;
use follower::segment::{OrtSegmenter, Segmenter};
use follower::source::{FrameSource, Y4mSource};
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
            "--size" => {
                let t = v()?;
                let (w, h) = t.split_once('x').ok_or_else(|| format!("--size {t}: expected WxH"))?;
                a.size = Some((w.parse().map_err(|e| format!("--size: {e}"))?, h.parse().map_err(|e| format!("--size: {e}"))?));
            }
            "-h" | "--help" => {
                return Err("usage: bench_step [--clip Y4M] [--model ONNX] [--threads N] [--rounds R] [--cpu C] [--json OUT] [--size WxH]".into())
            }
            other => return Err(format!("unknown argument {other}")),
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
            mavlink::write_versioned_msg(&mut bytes, MavlinkVersion::V2, MavHeader { system_id: 1, component_id: 1, sequence: 0 }, &hb)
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
                    let fr = FrameRef::new(fr.luma(), fr.width(), fr.height(), t, i).unwrap();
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

fn main() -> std::process::ExitCode {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            return std::process::ExitCode::from(2);
        }
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut cfg = Config::load(&root.join("config/follower.toml")).expect("config/follower.toml");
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
    let link = Link::open(&link_params, LinkOptions { engage: false, failsafe: fs, max_speed_mps: cfg.control.max_speed_mps }, None)
        .expect("link");
    let mut pipe_b = Pipeline::from_config(&cfg).expect("pipeline");
    let mut frames_b = Looped::new(&clip);
    // (b'): a second pipeline, the setpoint encoded into a buffer.
    let mut pipe_c = Pipeline::from_config(&cfg).expect("pipeline");
    let mut frames_c = Looped::new(&clip);
    let mut wire: Vec<u8> = Vec::with_capacity(512);

    // Warm up: the link finds the autopilot (HEARTBEAT) and everything has run once.
    let t_warm = Instant::now();
    while link.autopilot().heartbeats == 0 && t_warm.elapsed() < Duration::from_secs(5) {
        frames_b.with_next(|f| {
            let rec = pipe_b.step(f);
            link.propose(Proposal::from(rec));
        });
        std::thread::sleep(Duration::from_millis(5));
    }
    for k in 0..20 {
        seg.segment(&inputs[k % n_frames], &mut heat).unwrap();
    }

    let batch = 50;
    let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
    let (mut a_cpu, mut b_cpu) = (Vec::new(), Vec::new());
    let mut seg_in_b = Vec::new();
    let mut k = 0usize;
    let sent_before = link.stats();
    for _ in 0..args.rounds {
        for i in 0..batch {
            let x = &inputs[(k + i) % n_frames];
            let (c0, t0) = (thread_cpu_s(), Instant::now());
            seg.segment(std::hint::black_box(x), &mut heat).unwrap();
            a.push(t0.elapsed().as_secs_f64());
            a_cpu.push(thread_cpu_s() - c0);
        }
        for _ in 0..batch {
            let (c0, t0) = (thread_cpu_s(), Instant::now());
            frames_b.with_next(|f| {
                let rec = pipe_b.step(f);
                link.propose(Proposal::from(rec));
            });
            b.push(t0.elapsed().as_secs_f64());
            b_cpu.push(thread_cpu_s() - c0);
            seg_in_b.push(pipe_b.record().stage_us.segment * 1e-6);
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
        k += batch;
    }
    let stats = link.stats();
    let sent = stats.setpoints - sent_before.setpoints;
    let nonzero = stats.setpoints_nonzero - sent_before.setpoints_nonzero;
    drop(link);
    let received = ap.received.load(Ordering::Relaxed);
    drop(ap);

    let med = |v: &[f64]| pct(v, 0.5);
    let out = serde_json::json!({
        "model": args.model.display().to_string(),
        "clip": args.clip.display().to_string(),
        "clip_frames": n_frames,
        "intra_threads": args.threads,
        "cpu": args.cpu,
        "samples": a.len(),
        "inference_median_us": med(&a) * 1e6,
        "inference_p99_us": pct(&a, 0.99) * 1e6,
        "step_median_us": med(&b) * 1e6,
        "step_p50_us": med(&b) * 1e6,
        "step_p99_us": pct(&b, 0.99) * 1e6,
        "step_max_us": pct(&b, 1.0) * 1e6,
        "inference_cpu_median_us": med(&a_cpu) * 1e6,
        "inference_cpu_p99_us": pct(&a_cpu, 0.99) * 1e6,
        "step_cpu_median_us": med(&b_cpu) * 1e6,
        "step_cpu_p99_us": pct(&b_cpu, 0.99) * 1e6,
        "ratio_step_over_inference_cpu": med(&b_cpu) / med(&a_cpu),
        "segment_within_step_median_us": med(&seg_in_b) * 1e6,
        "step_encode_only_median_us": med(&c) * 1e6,
        "step_encode_only_p99_us": pct(&c, 0.99) * 1e6,
        "ratio_step_over_inference": med(&b) / med(&a),
        "ratio_step_encode_only_over_inference": med(&c) / med(&a),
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
    if let Some(p) = &args.json {
        let mut f = std::fs::File::create(p).expect("--json file");
        writeln!(f, "{}", serde_json::to_string_pretty(&out).unwrap()).unwrap();
    }
    std::process::ExitCode::SUCCESS
}
