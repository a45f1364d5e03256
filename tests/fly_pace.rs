//! `follower fly --pace` (issue 14.8.1): a Y4M file plays at its own frame rate by default,
//! `--pace fast` (= `lockstep`) reads it as fast as the core runs, and a camera cannot be
//! paced. The link goes to a UDP socket here that only listens: the binary streams a (zero)
//! setpoint per frame even without an autopilot, stamped with the frame's time, which says
//! when each frame went through.

mod common;

use std::net::UdpSocket;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;

const FRAMES: u64 = 20;
const FPS: u64 = 20;
/// The clip's first `Xt` stamp (s): far above the link's uptime, so the keepalives before the
/// first frame (stamped with the uptime) cannot be taken for a frame's setpoint.
const T0_S: u64 = 100;

fn setup(d: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let model = common::write(d, "identity.onnx", &common::onnx::elementwise("Identity", 96, 72));
    let config = common::write(
        d,
        "follower.toml",
        format!(
            "[inference]\nmodel = {:?}\n\n[recorder]\ndir = {:?}\n",
            model.display().to_string(),
            d.join("flights").display().to_string()
        )
        .as_bytes(),
    );
    let mut clip = format!("YUV4MPEG2 W96 H72 F{FPS}:1 Ip A1:1 Cmono\n").into_bytes();
    for k in 0..FRAMES {
        clip.extend_from_slice(format!("FRAME Xt={} Xi={k}\n", T0_S as f64 + k as f64 / FPS as f64).as_bytes());
        clip.extend(std::iter::repeat_n(60u8, 96 * 72));
    }
    let clip_path = common::write(d, "clip.y4m", &clip);
    (config, clip_path)
}

/// Runs `follower fly` on the clip with `extra` flags; returns when the setpoints stamped with
/// the first and the last frame's time arrived, and the exit status.
fn fly(extra: &[&str]) -> (Duration, bool, String) {
    let d = tempfile::tempdir().unwrap();
    let (config, clip) = setup(d.path());
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_follower"))
        .args(["fly", "--config", config.to_str().unwrap(), "--source"])
        .arg(format!("y4m:{}", clip.display()))
        .arg("--link")
        .arg(format!("udpout:{}", sock.local_addr().unwrap()))
        .args(extra)
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let first_ms = (T0_S * 1000) as u32;
    let last_ms = first_ms + ((FRAMES - 1) * 1000 / FPS) as u32;
    let (mut first, mut last) = (None, None);
    let t0 = Instant::now();
    let mut buf = [0u8; 2048];
    let status = loop {
        if let Ok((n, _)) = sock.recv_from(&mut buf) {
            let mut r = mavlink::MavlinkReader::new(&buf[..n]);
            while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) = m {
                    if s.time_boot_ms == first_ms && first.is_none() {
                        first = Some(Instant::now());
                    }
                    if s.time_boot_ms == last_ms && last.is_none() {
                        last = Some(Instant::now());
                    }
                }
            }
        }
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "fly did not end");
    };
    let mut log = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut log).unwrap();
    let (Some(a), Some(b)) = (first, last) else { panic!("no setpoint for the first or the last frame:\n{log}") };
    (b - a, status.success(), log)
}

#[test]
fn a_y4m_file_plays_at_its_frame_rate_by_default_and_as_fast_as_it_can_with_pace_fast() {
    let clip_s = Duration::from_millis((FRAMES - 1) * 1000 / FPS);
    let (span, ok, log) = fly(&[]);
    assert!(ok, "{log}");
    assert!(log.contains("pace=\"realtime\"") || log.contains("pace=realtime"), "the log names the pace:\n{log}");
    assert!(span >= clip_s - Duration::from_millis(20), "realtime: the clip's {clip_s:?} went through in {span:?}");
    assert!(span < clip_s + Duration::from_secs(2), "realtime: {span:?} for a {clip_s:?} clip");
    println!("realtime: first to last frame's setpoint {span:?} (clip {clip_s:?})");

    let (span, ok, log) = fly(&["--pace", "fast"]);
    assert!(ok, "{log}");
    assert!(span < clip_s / 2, "fast: {span:?} for a {clip_s:?} clip");
    println!("fast: first to last frame's setpoint {span:?}");
}

#[test]
fn a_camera_cannot_be_paced() {
    let d = tempfile::tempdir().unwrap();
    let (config, _) = setup(d.path());
    let o = common::follower(&[
        "fly",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "v4l:/dev/nonexistent-video",
        "--pace",
        "realtime",
        "--link",
        "udpout:127.0.0.1:9",
    ]);
    assert!(!o.status.success());
    let text = common::text(&o);
    assert!(text.contains("--pace") && text.contains("camera"), "{text}");
}

#[test]
fn fly_help_documents_pace() {
    let o = common::follower(&["fly", "--help"]);
    assert!(o.status.success());
    let text = common::text(&o);
    for w in ["--pace", "realtime", "lockstep", "fast"] {
        assert!(text.contains(w), "{w} missing from `follower fly --help`:\n{text}");
    }
}
