//! `follower check` (issue 6), run as the binary on a machine with no camera and no serial
//! port: one PASS/FAIL/SKIP line per check with the reason, what is missing said plainly, a
//! non-zero exit on any failure, a bounded run time, and a real HEARTBEAT exchange over UDP
//! with a peer in the test.

mod common;

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};
use mavlink::{MavConnection, MavHeader};

struct Setup {
    dir: tempfile::TempDir,
    config: PathBuf,
}

/// A config in `<tmp>/config/follower.toml` with a generated identity model, the recorder in
/// the temp folder, and the given source and link.
fn setup(source: &str, link: &str, extra: &str) -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let model = common::write(dir.path(), "identity.onnx", &common::onnx::elementwise("Identity", 96, 72));
    std::fs::create_dir_all(dir.path().join("config")).unwrap();
    let config = dir.path().join("config/follower.toml");
    let text = format!(
        "[inference]\nmodel = {model:?}\n\n[source]\nuri = {source:?}\n\n[link]\naddress = {link:?}\n\n[recorder]\ndir = \"flights\"\n{extra}",
        model = model.display().to_string()
    );
    std::fs::write(&config, text).unwrap();
    Setup { dir, config }
}

fn check(config: &Path, args: &[&str]) -> (Output, Duration) {
    let t = Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_follower"))
        .arg("check")
        .arg("--config")
        .arg(config)
        .args(args)
        .current_dir(common::repo_root())
        .env("RUST_LOG", "info")
        .env_remove("FOLLOWER_RECORDER_DIR")
        .env_remove("NO_COLOR")
        .output()
        .expect("the follower binary runs");
    (o, t.elapsed())
}

/// The report's line for `name`: (status, reason).
fn line(o: &Output, name: &str) -> (String, String) {
    let out = String::from_utf8_lossy(&o.stdout);
    for l in out.lines() {
        let mut parts = l.splitn(2, "  ");
        let status = parts.next().unwrap_or("").to_string();
        let rest = parts.next().unwrap_or("").trim_start();
        if let Some(reason) = rest.strip_prefix(name) {
            if reason.starts_with(' ') {
                return (status, reason.trim().to_string());
            }
        }
    }
    panic!("no `{name}` line in:\n{out}\nstderr:\n{}", String::from_utf8_lossy(&o.stderr));
}

fn assert_line(o: &Output, name: &str, status: &str, needles: &[&str]) {
    let (s, reason) = line(o, name);
    assert_eq!(s, status, "{name}: {reason}\n{}", common::text(o));
    for n in needles {
        assert!(reason.contains(n), "{name}: {reason:?} lacks {n:?}");
    }
}

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn without_hardware_it_says_what_is_missing_fails_and_does_not_hang() {
    let s = setup("v4l:/dev/nonexistent-video7", "serial:/dev/nonexistent-ttyACM7:921600", "");
    let (o, took) = check(&s.config, &["--timeout-s", "2"]);
    assert_eq!(o.status.code(), Some(1), "{}", common::text(&o));
    assert!(took < Duration::from_secs(10), "took {took:?}");
    assert_line(&o, "config", "PASS", &["valid", "v4l:/dev/nonexistent-video7"]);
    assert_line(&o, "onnxruntime", "PASS", &["version 1."]);
    assert_line(
        &o,
        "model",
        "PASS",
        &["identity.onnx", "(96x72)", "output finite", "blob area gain 1 (the model declares none)"],
    );
    assert_line(&o, "camera", "FAIL", &["missing", "/dev/nonexistent-video7 does not exist"]);
    assert_line(&o, "serial", "FAIL", &["missing", "/dev/nonexistent-ttyACM7 does not exist"]);
    assert_line(&o, "heartbeat", "SKIP", &["serial port"]);
    let flights = s.dir.path().join("flights");
    assert_line(&o, "recorder", "PASS", &[&flights.display().to_string(), "free"]);
    assert!(!flights.exists(), "the check must not create the recorder folder");
    assert_line(&o, "clock", "PASS", &["binary built"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("preflight: FAIL (2 failed: camera, serial;"), "{out}");
    // Every line is one of the three verdicts.
    for l in out.lines().filter(|l| !l.starts_with("preflight:")) {
        assert!(["PASS  ", "FAIL  ", "SKIP  "].iter().any(|p| l.starts_with(p)), "{l:?}");
    }
    // Not a terminal: the log lines carry no colour codes.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("loading ONNX Runtime"), "expected an info log line: {err}");
    assert!(!err.contains('\u{1b}'), "ANSI escape in the log: {err:?}");
}

#[test]
fn a_silent_udp_link_fails_at_the_deadline() {
    let port = free_udp_port();
    let s = setup("y4m:tests/fixtures/replay_clip.y4m", &format!("udpin:127.0.0.1:{port}"), "");
    let (o, took) = check(&s.config, &["--timeout-s", "1"]);
    assert_eq!(o.status.code(), Some(1), "{}", common::text(&o));
    assert_line(&o, "serial", "SKIP", &["not a serial port"]);
    assert_line(
        &o,
        "heartbeat",
        "FAIL",
        &["missing", "no HEARTBEAT", &format!("udpin:127.0.0.1:{port}"), "within 1.0 s", "nothing received"],
    );
    assert!(took >= Duration::from_secs(1) && took < Duration::from_secs(6), "took {took:?}");
}

#[test]
fn an_autopilot_heartbeat_over_udp_passes_with_its_type_and_mode() {
    // The peer listens (udpin) like PX4 SITL's offboard port; the check talks udpout to it and
    // must speak first: the peer answers only once it has heard the companion's HEARTBEAT.
    let port = free_udp_port();
    let peer = mavlink::connect::<MavMessage>(&format!("udpin:127.0.0.1:{port}")).unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        loop {
            let Ok((h, m)) = peer.recv() else { continue };
            if let MavMessage::HEARTBEAT(hb) = m {
                let _ = tx.send((h.component_id, hb.mavtype));
                break;
            }
        }
        let ap = MavHeader { system_id: 7, component_id: 1, sequence: 0 };
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 3 << 16, // PX4 POSCTL
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        });
        // A ground station's heartbeat first: it must not count.
        let gcs = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            ..match &hb {
                MavMessage::HEARTBEAT(d) => d.clone(),
                _ => unreachable!(),
            }
        });
        let _ = peer.send(&MavHeader { system_id: 255, component_id: 190, sequence: 0 }, &gcs);
        for _ in 0..20 {
            let _ = peer.send(&ap, &hb);
            std::thread::sleep(Duration::from_millis(100));
        }
    });
    let s = setup("y4m:tests/fixtures/replay_clip.y4m", &format!("udpout:127.0.0.1:{port}"), "");
    let (o, took) = check(&s.config, &["--timeout-s", "5"]);
    assert_line(&o, "camera", "PASS", &["recording, not a camera"]);
    assert_line(&o, "heartbeat", "PASS", &["system 7", "PX4", "MAV_TYPE_QUADROTOR", "mode POSCTL", "disarmed"]);
    let (comp, ty) = rx.recv_timeout(Duration::from_secs(1)).expect("the check sent its own HEARTBEAT");
    assert_eq!((comp, ty), (191, MavType::MAV_TYPE_ONBOARD_CONTROLLER));
    assert_eq!(o.status.code(), Some(0), "every check passes or is skipped:\n{}", common::text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("preflight: PASS"));
    assert!(took < Duration::from_secs(5), "took {took:?}");
}

#[test]
fn an_invalid_config_fails_naming_the_key_and_skips_what_needs_it() {
    let s = setup("v4l:/dev/video0", "serial:/dev/ttyACM0:921600", "\n[camera]\nhfov_deg = -3\n");
    let (o, took) = check(&s.config, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert_line(&o, "config", "FAIL", &["camera.hfov_deg"]);
    for name in ["onnxruntime", "model", "camera", "serial", "heartbeat", "recorder"] {
        assert_line(&o, name, "SKIP", &["needs a valid config"]);
    }
    assert_line(&o, "clock", "PASS", &[]);
    assert!(took < Duration::from_secs(5));
}

#[test]
fn a_missing_model_and_a_full_recorder_cap_fail() {
    let link = format!("udpin:127.0.0.1:{}", free_udp_port());
    let s = setup("y4m:tests/fixtures/replay_clip.y4m", &link, "max_total_mb = 1\n");
    let (o, _) = check(&s.config, &["--timeout-s", "0.5", "--model", "/nonexistent/model.onnx"]);
    assert_eq!(o.status.code(), Some(1));
    assert_line(&o, "model", "FAIL", &["missing", "/nonexistent/model.onnx"]);
    assert_line(&o, "recorder", "FAIL", &["max_total_mb"]);
}

#[test]
fn a_bad_timeout_is_refused() {
    let s = setup("v4l:/dev/video0", "serial:/dev/ttyACM0:921600", "");
    for t in ["0", "nan", "-1", "1000"] {
        let (o, _) = check(&s.config, &[&format!("--timeout-s={t}")]);
        assert_ne!(o.status.code(), Some(0), "--timeout-s {t}");
        assert!(o.stdout.is_empty());
        assert!(String::from_utf8_lossy(&o.stderr).contains("--timeout-s"), "{}", common::text(&o));
    }
}
