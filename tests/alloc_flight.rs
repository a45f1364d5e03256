//! The whole flight loop allocates nothing in steady state, on any thread (issue 15.2).
//!
//! `tests/alloc.rs` watches `Pipeline::step` on its own thread. This test runs the fly loop's
//! per-frame path as `follower fly` runs it, with the real parts and their threads:
//! - the Y4M file source (`Y4mSource` over a `BufReader<File>`);
//! - the core, `Pipeline::step_marked`, timed by the `StageClock` into `StageStats`;
//! - the link over UDP to an in-process autopilot (HEARTBEAT in GUIDED, ATTITUDE at 50 Hz):
//!   `Link::attitude` for the de-rotation, `Link::propose` (the failsafe, the supervisor and the
//!   MAVLink encode on this thread), the sender thread's keepalive and HEARTBEAT, the reader
//!   thread's decode;
//! - the flight recorder, `Recorder::step_model_input`, and its writer thread (frames, telemetry,
//!   the link's journal of inputs and sent messages, its periodic flush and sync).
//!
//! A counting global allocator counts every allocation of every thread of the process while the
//! window is open, except the autopilot's (the peer, not the follower). The window opens after
//! a warm-up in which the leader is acquired and every buffer has found its size, and it covers
//! several HEARTBEAT periods and recorder flushes. Events (leader lost or acquired, a mode change)
//! carry a text and may allocate; the clip keeps the leader in view so that the window is steady
//! state. The test also checks the window was not idle: non-zero setpoints reached the autopilot,
//! frames were de-rotated, and the recorder wrote every step.
//!
//! One test, no libtest harness (`harness = false`), so that no other test and no harness thread
//! allocates inside the window.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::BufReader;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use follower::link::{Link, LinkConfig, LinkOptions, Proposal};
use follower::recorder::{FlightMeta, Recorder, RecorderConfig};
use follower::source::{FrameSource, Y4mSource};
use mavlink::dialects::common::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA,
};
use mavlink::MavHeader;

struct Counting;

/// Counting is on (the window is open).
static ARMED: AtomicBool = AtomicBool::new(false);
/// Allocations (and reallocations) counted.
static COUNT: AtomicU64 = AtomicU64::new(0);
/// The sizes of the first counted allocations, for the failure message.
static SIZES: [AtomicUsize; 16] = [const { AtomicUsize::new(0) }; 16];

thread_local! {
    /// This thread is the test's autopilot: not counted.
    static EXEMPT: Cell<bool> = const { Cell::new(false) };
    /// Inside the allocation tracer (`ALLOC_TRACE=1`): do not trace the tracer.
    static TRACING: Cell<bool> = const { Cell::new(false) };
}

static TRACE: AtomicBool = AtomicBool::new(false);

fn counted(size: usize) {
    if !ARMED.load(Ordering::Relaxed) || EXEMPT.try_with(|e| e.get()).unwrap_or(false) {
        return;
    }
    let n = COUNT.fetch_add(1, Ordering::Relaxed) as usize;
    if n < SIZES.len() {
        SIZES[n].store(size, Ordering::Relaxed);
    }
    // With ALLOC_TRACE=1, where each allocation comes from (a debugging aid: the backtrace
    // allocates, so the tracer's own allocations are not traced).
    if TRACE.load(Ordering::Relaxed) && TRACING.try_with(|t| !t.replace(true)).unwrap_or(false) {
        let name = std::thread::current().name().map(str::to_owned);
        eprintln!("allocation of {size} bytes on {name:?}:\n{}", std::backtrace::Backtrace::force_capture());
        TRACING.with(|t| t.set(false));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        counted(l.size());
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        counted(l.size());
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        counted(n);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

const W: usize = 96;
const H: usize = 72;
const FPS: f64 = 24.0;
/// Frames before the window opens (2 s of clip).
const WARM_UP: usize = 48;
/// Frames in the window (8 s of clip).
const COUNTED: usize = 192;
/// The loop runs at twice the clip's rate: the window is about 4 s of wall time, four
/// HEARTBEAT periods and four recorder flushes.
const FRAME_PERIOD: Duration = Duration::from_millis(21);

/// A Y4M clip (mono, 96x72, 24 fps) in which the leader stays in view: a disc of the area the
/// configured leader shows (the core's forward model), moving smoothly between 1.6 m and 3.0 m,
/// over a moving textured background. With an identity model the threshold picks the disc.
fn steady_clip(cfg: &follower::config::Config, frames: usize) -> Vec<u8> {
    let fx = (W as f64 / 2.0) / (cfg.camera.hfov_rad / 2.0).tan();
    let fy = (H as f64 / 2.0) / (cfg.camera.vfov_rad / 2.0).tan();
    let cam = follower::localise::CameraModel::new(W, H, &cfg.camera, &cfg.leader);
    let mut out = format!("YUV4MPEG2 W{W} H{H} F24:1 Ip A1:1 Cmono\n").into_bytes();
    for k in 0..frames {
        let t = k as f64 / FPS;
        let (x, y, z) = (0.3 * (t * 0.5).sin(), -0.1 + 0.08 * (t * 0.4).cos(), 2.3 - 0.7 * (t * 0.35).cos());
        let (u, v) = (W as f64 / 2.0 + fx * x / z, H as f64 / 2.0 + fy * y / z);
        let r2 = cam.leader_pixels(&nalgebra::Vector3::new(x, y, z), None) / std::f64::consts::PI;
        out.extend_from_slice(b"FRAME\n");
        for j in 0..H {
            for i in 0..W {
                let (cx, cy) = (i as f64 + 0.5, j as f64 + 0.5);
                let lit = (cx - u).powi(2) + (cy - v).powi(2) <= r2;
                let bg = 80.0 + 40.0 * ((cx * 0.31 + t * 2.0).sin() * (cy * 0.23 - t).cos());
                out.push(if lit { 240 } else { bg as u8 });
            }
        }
    }
    out
}

/// What the test's autopilot saw.
#[derive(Default)]
struct Seen {
    setpoints: AtomicU64,
    nonzero: AtomicU64,
    heartbeats: AtomicU64,
}

/// An ArduCopter in GUIDED on a UDP socket: HEARTBEAT at 5 Hz, ATTITUDE at 50 Hz (a small roll
/// and pitch), to whoever sent it the last datagram; counts what arrives. Runs until `stop`.
fn autopilot(sock: UdpSocket, seen: Arc<Seen>, stop: Arc<AtomicBool>) {
    EXEMPT.with(|e| e.set(true));
    sock.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
    let (mut peer, mut seq, t0) = (None, 0u8, Instant::now());
    let (mut last_hb, mut last_att) = (t0 - Duration::from_secs(1), t0);
    let mut buf = [0u8; 2048];
    while !stop.load(Ordering::SeqCst) {
        if let Ok((n, from)) = sock.recv_from(&mut buf) {
            peer = Some(from);
            let mut r = mavlink::MavlinkReader::new(&buf[..n]);
            while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                match m {
                    MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) => {
                        seen.setpoints.fetch_add(1, Ordering::Relaxed);
                        if [s.vx, s.vy, s.vz] != [0.0; 3] {
                            seen.nonzero.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    MavMessage::HEARTBEAT(_) => {
                        seen.heartbeats.fetch_add(1, Ordering::Relaxed);
                    }
                    _ => {}
                }
            }
        }
        let Some(peer) = peer else { continue };
        let mut send = |m: MavMessage| {
            let mut b = Vec::new();
            let h = MavHeader { system_id: 7, component_id: 1, sequence: seq };
            seq = seq.wrapping_add(1);
            mavlink::write_versioned_msg(&mut b, mavlink::MavlinkVersion::V2, h, &m).unwrap();
            let _ = sock.send_to(&b, peer);
        };
        if last_hb.elapsed() >= Duration::from_millis(200) {
            last_hb = Instant::now();
            send(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 4, // ArduCopter GUIDED
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
        }
        if last_att.elapsed() >= Duration::from_millis(20) {
            last_att = Instant::now();
            let ms = t0.elapsed().as_millis() as u32;
            send(MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                roll: 0.04 * (ms as f32 * 0.001).sin(),
                pitch: -0.06,
                yaw: 0.3,
                ..Default::default()
            }));
        }
    }
}

/// The counter counts another thread's allocations, and not the exempt thread's: otherwise a
/// window of 0 would prove nothing.
fn the_counter_sees_every_thread_but_the_exempt_one() {
    ARMED.store(true, Ordering::SeqCst);
    let seen = std::thread::spawn(|| {
        let before = COUNT.load(Ordering::SeqCst);
        std::hint::black_box(vec![1u8; 1000]);
        let counted = COUNT.load(Ordering::SeqCst) - before;
        EXEMPT.with(|e| e.set(true));
        let before = COUNT.load(Ordering::SeqCst);
        std::hint::black_box(vec![1u8; 1000]);
        (counted, COUNT.load(Ordering::SeqCst) - before)
    })
    .join()
    .unwrap();
    ARMED.store(false, Ordering::SeqCst);
    assert!(seen.0 >= 1, "a spawned thread's allocation was not counted");
    assert_eq!(seen.1, 0, "the exempt thread's allocation was counted");
}

fn main() {
    TRACE.store(std::env::var("ALLOC_TRACE").as_deref() == Ok("1"), Ordering::Relaxed);
    the_counter_sees_every_thread_but_the_exempt_one();
    let d = tempfile::tempdir().unwrap();
    let model = common::write(d.path(), "id.onnx", &common::onnx::elementwise("Identity", W as i64, H as i64));
    let cfg = common::config_with_model(&model);
    let clip = common::write(d.path(), "clip.y4m", &steady_clip(&cfg, WARM_UP + COUNTED));

    // The autopilot.
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let address = format!("udpout:{}", sock.local_addr().unwrap());
    let (seen, stop) = (Arc::new(Seen::default()), Arc::new(AtomicBool::new(false)));
    let ap = {
        let (seen, stop) = (seen.clone(), stop.clone());
        std::thread::spawn(move || autopilot(sock, seen, stop))
    };

    // The recorder and the link, as `follower fly` opens them (the link's events go to the
    // recorder).
    let recorder_cfg = RecorderConfig { dir: d.path().join("flights").display().to_string(), ..Default::default() };
    let recorder_params = recorder_cfg.validate(d.path()).unwrap();
    let meta = FlightMeta {
        source: format!("y4m:{}", clip.display()),
        link: address.clone(),
        config_file: None,
        model: model.display().to_string(),
        engage: false,
        fps: FPS,
        follower_version: env!("CARGO_PKG_VERSION").into(),
    };
    let mut recorder = Recorder::start(&recorder_params, &meta, None).unwrap().expect("recording is on");
    let events = recorder.events();
    let sink: follower::link::EventSink = Arc::new(move |e| events.link_event(&e));
    let link_params =
        LinkConfig { address, attitude_derotation: true, ..LinkConfig::default() }.validate(d.path()).unwrap();
    let failsafe = cfg.raw.failsafe.validate().unwrap().settings(FPS);
    let mut link = Link::open_journaled(
        &link_params,
        LinkOptions { engage: false, failsafe, max_speed_mps: cfg.control.max_speed_mps },
        Some(sink),
    )
    .unwrap();
    link.attach_journal(recorder.link_journal());

    let mut pipeline = follower::pipeline::Pipeline::from_config(&cfg).unwrap();
    let (iw, ih) = pipeline.input_size();
    let mut src =
        Y4mSource::new(BufReader::with_capacity(1 << 16, std::fs::File::open(&clip).unwrap()), "clip".into()).unwrap();
    let mut stage_clock = follower::timing::StageClock::default();
    let mut stage_stats = follower::timing::StageStats::default();

    // Wait for the autopilot's HEARTBEAT and a fresh ATTITUDE, so the warm-up follows.
    let t0 = Instant::now();
    while link.attitude().is_none() || link.autopilot().heartbeat_age_s.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(5), "the test's autopilot was not found");
        std::thread::sleep(Duration::from_millis(10));
    }

    let (mut frames, mut derotated, mut detected) = (0usize, 0usize, 0usize);
    let (mut nonzero_before, mut heartbeats_before) = (0, 0);
    let mut recorded = 0usize;
    while let Some(frame) = src.next_frame().unwrap() {
        if frames == WARM_UP {
            nonzero_before = seen.nonzero.load(Ordering::SeqCst);
            heartbeats_before = seen.heartbeats.load(Ordering::SeqCst);
            COUNT.store(0, Ordering::SeqCst);
            ARMED.store(true, Ordering::SeqCst);
        }
        let next = Instant::now() + FRAME_PERIOD;
        let attitude = link.attitude().map(|a| [a.roll, a.pitch]);
        pipeline.step_marked(frame.with_attitude(attitude), &mut stage_clock);
        stage_stats.add(&stage_clock.times());
        let rec = pipeline.record();
        link.propose(Proposal::from(rec));
        recorded += recorder.step_model_input(pipeline.model_input(), iw, ih, rec) as usize;
        if frames >= WARM_UP {
            derotated += attitude.is_some() as usize;
            detected += rec.detected as usize;
        }
        frames += 1;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    // Closed with the last frame: frames that stop are an event (zero, "camera frames stalled").
    ARMED.store(false, Ordering::SeqCst);
    let allocations = COUNT.load(Ordering::SeqCst);
    let sizes: Vec<usize> =
        SIZES.iter().take(allocations.min(16) as usize).map(|s| s.load(Ordering::Relaxed)).collect();

    let nonzero = seen.nonzero.load(Ordering::SeqCst) - nonzero_before;
    let heartbeats = seen.heartbeats.load(Ordering::SeqCst) - heartbeats_before;
    // What the writer had flushed to the file by the time the window closed.
    let flushed = std::fs::read(recorder.folder().join("telemetry.jsonl")).unwrap().split(|&b| b == b'\n').count() - 1;
    let stats = link.stats();
    link.shutdown();
    let folder = recorder.folder().to_path_buf();
    let written = recorder.finish(Duration::from_secs(5));
    let journal = std::fs::read_to_string(folder.join("link_inputs.jsonl")).unwrap().lines().count();
    let sent = std::fs::read_to_string(folder.join("setpoints.jsonl")).unwrap().lines().count();
    stop.store(true, Ordering::SeqCst);
    ap.join().unwrap();

    // The window was the flight, not an idle loop.
    assert_eq!(frames, WARM_UP + COUNTED, "the clip was read to its end");
    assert!(detected >= COUNTED * 9 / 10, "the leader was detected in {detected} of {COUNTED} counted frames");
    assert!(derotated >= COUNTED * 9 / 10, "{derotated} of {COUNTED} counted frames were de-rotated");
    assert!(
        nonzero as usize >= COUNTED * 9 / 10,
        "{nonzero} non-zero setpoints reached the autopilot in the window ({COUNTED} frames; link {stats:?})"
    );
    assert!(heartbeats >= 3, "{heartbeats} HEARTBEATs from the follower in the window");
    assert!(
        flushed >= WARM_UP + COUNTED / 3,
        "the recorder flushed in the window: {flushed} telemetry lines on disk when it closed"
    );
    assert_eq!(recorded, frames, "every step was handed to the recorder");
    assert_eq!(written.steps_written, frames as u64, "the recorder wrote every step: {written:?}");
    assert!(journal > 2 * frames && sent > frames, "the link's journal: {journal} inputs, {sent} messages sent");
    assert_eq!(written.link_lines_dropped_queue_full, 0, "{written:?}");

    assert_eq!(
        allocations,
        0,
        "the flight loop allocated {allocations} times over {COUNTED} frames (sizes of the first: {sizes:?}); \
         rerun with ALLOC_TRACE=1 for where; the flight's events:\n{}",
        std::fs::read_to_string(folder.join("events.jsonl")).unwrap_or_default()
    );
    println!(
        "alloc_flight: 0 allocations over {COUNTED} frames on every thread; {nonzero} non-zero setpoints, \
         {heartbeats} HEARTBEATs, {flushed} telemetry lines flushed in the window"
    );
}
