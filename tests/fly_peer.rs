//! `follower fly` against an independent peer: pymavlink scripts in tests/peer/ play the
//! autopilot (over UDP or TCP on loopback, and over a socat pseudo-terminal pair for the serial
//! path),
//! run the real binary with Y4M frames on its stdin, and assert from the autopilot's side.
//! See each script's docstring for its phases. The model is an identity network
//! (heatmap = luma / 255) so a bright disc in the frames is the leader, exactly.
//!
//! The scripts run with the project's venv (`$FOLLOWER_VENV`, else `<repo>/.venv`); without
//! it (or without pymavlink / socat) a test prints why and skips. Every run is bounded by a
//! timeout.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn venv_python() -> Result<PathBuf, String> {
    let venv =
        std::env::var_os("FOLLOWER_VENV").map(PathBuf::from).unwrap_or_else(|| common::repo_root().join(".venv"));
    let py = venv.join("bin").join("python");
    if !py.is_file() {
        return Err(format!("no Python venv at {} (run scripts/setup.sh)", venv.display()));
    }
    let ok = Command::new(&py)
        .args(["-c", "import pymavlink, serial"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        return Err(format!("{} lacks pymavlink or pyserial", py.display()));
    }
    Ok(py)
}

struct Run {
    dir: tempfile::TempDir,
    config: PathBuf,
}

/// A folder with an identity model and a config that records into it.
fn setup(extra_config: &str) -> Run {
    setup_with(extra_config, |dir| common::write(dir, "identity.onnx", &common::onnx::elementwise("Identity", 96, 72)))
}

/// The same with the model `model(dir)` returns.
fn setup_with(extra_config: &str, model: impl FnOnce(&Path) -> PathBuf) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let model = model(dir.path());
    let config = dir.path().join("follower.toml");
    let text = format!(
        "[inference]\nmodel = {model:?}\n\n[recorder]\ndir = {rec:?}\n\n{extra_config}\n",
        model = model.display().to_string(),
        rec = dir.path().join("flights").display().to_string(),
    );
    std::fs::write(&config, text).unwrap();
    Run { dir, config }
}

/// Runs `tests/peer/<script>` with the binary and the config; returns its output, or panics
/// with it if the script fails or times out.
fn peer(test: &str, script: &str, run: &Run, extra: &[&str], timeout: Duration) -> Option<String> {
    let py = match venv_python() {
        Ok(p) => p,
        Err(why) => {
            common::skip(test, &why);
            return None;
        }
    };
    let script_path = common::repo_root().join("tests").join("peer").join(script);
    let mut child = Command::new(py)
        .arg(&script_path)
        .args(["--bin", env!("CARGO_BIN_EXE_follower")])
        .arg("--config")
        .arg(&run.config)
        .arg("--out")
        .arg(run.dir.path())
        .args(extra)
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python runs");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut out = String::new();
    child.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    let text = format!("{out}{err}");
    println!("{text}");
    match status {
        Some(s) if s.success() => Some(text),
        Some(s) => panic!("{script} failed ({s}):\n{text}"),
        None => panic!("{script} timed out after {} s:\n{text}", timeout.as_secs()),
    }
}

/// `follower replay` of a recorded flight's frames with its config gives the flight's
/// telemetry again, byte for byte (the core reads no clock); and `follower replay FLIGHT_DIR
/// --setpoints FILE`, which re-runs the link's supervisor and failsafe on the recorded autopilot
/// messages, turns and times, writes every message the flight sent, byte for byte.
fn assert_replay_matches(run: &Run, folder: &Path, what: &str) {
    let replayed = run.dir.path().join("replay.jsonl");
    let o = common::follower(&[
        "replay",
        folder.join("frames.y4m").to_str().unwrap(),
        "--config",
        folder.join("config.toml").to_str().unwrap(),
        "--telemetry",
        replayed.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", common::text(&o));
    let a = std::fs::read_to_string(folder.join("telemetry.jsonl")).unwrap();
    let b = std::fs::read_to_string(&replayed).unwrap();
    assert_eq!(a, b, "the replay of {what} differs from the flight");

    let setpoints = run.dir.path().join("setpoints_replayed.jsonl");
    let telemetry = run.dir.path().join("replay_of_folder.jsonl");
    let o = common::follower(&[
        "replay",
        folder.to_str().unwrap(),
        "--setpoints",
        setpoints.to_str().unwrap(),
        "--telemetry",
        telemetry.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", common::text(&o));
    assert_eq!(a, std::fs::read_to_string(&telemetry).unwrap(), "the folder's replay of {what} differs");
    let flown = std::fs::read_to_string(folder.join("setpoints.jsonl")).unwrap();
    let again = std::fs::read_to_string(&setpoints).unwrap();
    let velocity = flown.lines().filter(|l| l.contains("SET_POSITION_TARGET_LOCAL_NED")).count();
    assert!(velocity > 20, "{what}: {velocity} setpoints in the flight's setpoints.jsonl");
    for (k, (x, y)) in flown.lines().zip(again.lines()).enumerate() {
        assert_eq!(x, y, "{what}: message {k} the link re-run would send differs from the one it sent");
    }
    assert_eq!(flown.lines().count(), again.lines().count(), "{what}: messages sent vs re-run");
    assert_eq!(flown, again, "{what}: the re-run link's messages are the flight's, byte for byte");
}

/// The one flight folder under `run`'s recorder dir.
fn flight_folder(run: &Run) -> PathBuf {
    let dirs: Vec<PathBuf> =
        std::fs::read_dir(run.dir.path().join("flights")).unwrap().flatten().map(|e| e.path()).collect();
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    dirs[0].clone()
}

/// Frames in a mono Y4M file (header + "FRAME ...\n" + w*h bytes each), and their `Xt` stamps.
fn y4m_frames(p: &Path) -> (usize, usize, Vec<f64>) {
    let b = std::fs::read(p).unwrap();
    let nl = b.iter().position(|&c| c == b'\n').unwrap();
    let header = std::str::from_utf8(&b[..nl]).unwrap();
    let dim = |k: char| header.split(' ').find_map(|t| t.strip_prefix(k)).unwrap().parse::<usize>().unwrap();
    let (w, h) = (dim('W'), dim('H'));
    assert!(header.ends_with("Cmono"), "{header}");
    let mut i = nl + 1;
    let mut stamps = Vec::new();
    while i < b.len() {
        let e = i + b[i..].iter().position(|&c| c == b'\n').unwrap();
        let fh = std::str::from_utf8(&b[i..e]).unwrap();
        assert!(fh.starts_with("FRAME"), "{fh}");
        let t = fh.split(' ').find_map(|t| t.strip_prefix("Xt=")).unwrap().parse::<f64>().unwrap();
        stamps.push(t);
        i = e + 1 + w * h;
        assert!(i <= b.len(), "a whole number of frames");
    }
    (w, h, stamps)
}

/// The frame headers (`FRAME ...`) of a mono Y4M file.
fn y4m_frame_headers(p: &Path) -> Vec<String> {
    let b = std::fs::read(p).unwrap();
    let nl = b.iter().position(|&c| c == b'\n').unwrap();
    let header = std::str::from_utf8(&b[..nl]).unwrap();
    let dim = |k: char| header.split(' ').find_map(|t| t.strip_prefix(k)).unwrap().parse::<usize>().unwrap();
    let (w, h) = (dim('W'), dim('H'));
    let (mut i, mut out) = (nl + 1, Vec::new());
    while i < b.len() {
        let e = i + b[i..].iter().position(|&c| c == b'\n').unwrap();
        out.push(String::from_utf8(b[i..e].to_vec()).unwrap());
        i = e + 1 + w * h;
    }
    out
}

#[test]
fn udp_flight_heartbeat_setpoints_engagement_leader_loss_stall_and_sigint() {
    let run = setup("");
    let Some(_) = peer("udp_flight", "flight.py", &run, &[], Duration::from_secs(90)) else { return };

    // The flight recorder: frames and telemetry aligned, readable, events written.
    let folder = flight_folder(&run);
    let (w, h, stamps) = y4m_frames(&folder.join("frames.y4m"));
    assert_eq!((w, h), (96, 72));
    let tel = common::read_telemetry(&folder.join("telemetry.jsonl"));
    assert_eq!(tel.len(), stamps.len(), "one telemetry line per recorded frame");
    for (line, t) in tel.iter().zip(&stamps) {
        assert!((line["t"].as_f64().unwrap() - t).abs() < 1e-9);
    }
    let written: usize =
        std::fs::read_to_string(run.dir.path().join("frames_written")).unwrap().trim().parse().unwrap();
    assert!(tel.len() + 2 >= written && tel.len() <= written, "recorded {} of {written} frames", tel.len());
    let events = std::fs::read_to_string(folder.join("events.jsonl")).unwrap();
    let kinds: Vec<String> = events
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["event"].as_str().unwrap().to_string())
        .collect();
    for k in ["autopilot_found", "mode", "reason", "leader", "statustext", "shutdown"] {
        assert!(kinds.iter().any(|x| x == k), "event {k} in {kinds:?}");
    }
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(folder.join("flight.json")).unwrap()).unwrap();
    assert_eq!(meta["recorder"]["steps_dropped_queue_full"], 0);
    assert!(folder.join("config.toml").is_file());

    // `follower replay` re-runs the flight exactly: byte-identical telemetry.
    assert_replay_matches(&run, &folder, "the recorded flight");
}

#[test]
fn engage_requests_offboard_once_on_px4_and_never_takes_control_back() {
    let run = setup("");
    peer("engage_px4", "engage.py", &run, &["--autopilot", "px4"], Duration::from_secs(60));
}

#[test]
fn engage_requests_guided_once_on_ardupilot_copter() {
    let run = setup("");
    peer("engage_ardupilot", "engage.py", &run, &["--autopilot", "ardupilot"], Duration::from_secs(60));
}

#[test]
fn engage_gives_up_after_the_configured_attempts() {
    let run = setup("[link]\nengage_max_attempts = 3\nengage_retry_s = 0.5\n");
    peer(
        "engage_refused",
        "engage.py",
        &run,
        &["--refuse", "--attempts", "3", "--retry", "0.5"],
        Duration::from_secs(60),
    );
}

fn signed_setup() -> (Run, PathBuf) {
    let key: Vec<u8> = (0..32u8).map(|i| i.wrapping_mul(73).wrapping_add(11)).collect();
    let dir_key = tempfile::tempdir().unwrap().keep();
    let key_path = dir_key.join("signing.key");
    std::fs::write(&key_path, &key).unwrap();
    let run = setup(&format!("[link]\nsigning_key_file = {:?}\n", key_path.display().to_string()));
    (run, key_path)
}

#[test]
fn signing_accepts_the_right_key() {
    let (run, key) = signed_setup();
    peer(
        "signing_right",
        "signing.py",
        &run,
        &["--peer-key", "right", "--key", key.to_str().unwrap()],
        Duration::from_secs(60),
    );
}

#[test]
fn signing_refuses_a_wrong_key_and_unsigned_input() {
    let (run, key) = signed_setup();
    peer(
        "signing_wrong",
        "signing.py",
        &run,
        &["--peer-key", "wrong", "--key", key.to_str().unwrap()],
        Duration::from_secs(60),
    );
    let (run, key) = signed_setup();
    peer(
        "signing_none",
        "signing.py",
        &run,
        &["--peer-key", "none", "--key", key.to_str().unwrap()],
        Duration::from_secs(60),
    );
}

/// Issue 14.8.2 (and 14.8.3 over TCP): at the end of the input, or on SIGTERM, zero velocity
/// streams for at least 250 ms before the link closes, nothing non-zero after the first zero;
/// TCP read timeouts are not counted as receive errors.
#[test]
fn at_the_end_zero_streams_for_300_ms_before_the_link_closes_over_udp_and_tcp() {
    for (transport, end) in [("udp", "eof"), ("tcp", "eof"), ("tcp", "sigterm")] {
        let run = setup("");
        let name = format!("shutdown_{transport}_{end}");
        if peer(&name, "shutdown.py", &run, &["--transport", transport, "--end", end], Duration::from_secs(60))
            .is_none()
        {
            return;
        }
    }
}

#[test]
fn udp_link_survives_random_bytes_and_recovers_after_heartbeats_stop() {
    let run = setup("");
    peer("robust_udp", "robustness.py", &run, &["--transport", "udp"], Duration::from_secs(90));
}

#[test]
fn serial_link_over_a_socat_pty_pair() {
    if Command::new("socat").arg("-V").stdout(Stdio::null()).stderr(Stdio::null()).status().is_err() {
        common::skip("serial_link", "socat is not installed (apt install socat)");
        return;
    }
    let run = setup("");
    peer("robust_serial", "robustness.py", &run, &["--transport", "serial"], Duration::from_secs(90));
}

#[test]
fn serial_port_unplugged_and_replugged_on_the_same_path_resumes_heartbeat_and_setpoints() {
    if Command::new("socat").arg("-V").stdout(Stdio::null()).stderr(Stdio::null()).status().is_err() {
        common::skip("serial_unplug", "socat is not installed (apt install socat)");
        return;
    }
    let run = setup("");
    let Some(_) = peer("serial_unplug", "serial_unplug.py", &run, &[], Duration::from_secs(90)) else { return };
    // The flight recorder has both events, in order.
    let events = std::fs::read_to_string(flight_folder(&run).join("events.jsonl")).unwrap();
    let kinds: Vec<String> = events
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["event"].as_str().unwrap().to_string())
        .collect();
    let lost = kinds.iter().position(|k| k == "port_lost").unwrap_or_else(|| panic!("no port_lost event in {kinds:?}"));
    let back = kinds.iter().position(|k| k == "port_back").unwrap_or_else(|| panic!("no port_back event in {kinds:?}"));
    assert!(lost < back, "{kinds:?}");
}

#[test]
fn attitude_derotation_uses_only_fresh_attitude_and_the_flight_replays_exactly() {
    let run = setup("[link]\nattitude_derotation = true\n");
    let Some(_) = peer("attitude", "attitude.py", &run, &[], Duration::from_secs(90)) else { return };

    // The recorder stored the attitude with the frames that were de-rotated, and only those.
    let folder = flight_folder(&run);
    let headers = y4m_frame_headers(&folder.join("frames.y4m"));
    let tilted = headers.iter().filter(|h| h.contains(" Xr=0 Xp=0.15")).count();
    let level = headers.iter().filter(|h| !h.contains(" Xr=")).count();
    assert!(tilted >= 20 && level >= 20, "{tilted} frames with the attitude, {level} without, of {}", headers.len());
    let first_tilted = headers.iter().position(|h| h.contains(" Xr=")).unwrap();
    let last_tilted = headers.iter().rposition(|h| h.contains(" Xr=")).unwrap();
    assert!(
        headers[last_tilted + 1..].iter().all(|h| !h.contains(" Xr=")),
        "the attitude came back after it went stale"
    );
    assert!(headers[first_tilted..=last_tilted].iter().all(|h| h.contains(" Xr=")), "gaps while ATTITUDE streamed");

    // `follower replay` of the recorded frames de-rotates the same frames the same way.
    assert_replay_matches(&run, &folder, "the de-rotated flight");
}

/// Prints the binary's log (and keeps its folder) if the test fails after the peer passed.
struct KeepOnPanic(PathBuf, String);
impl Drop for KeepOnPanic {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let copy = std::env::temp_dir().join(format!("fly-failed-{}", std::process::id()));
            let _ = std::fs::create_dir_all(&copy);
            for e in std::fs::read_dir(&self.0).into_iter().flatten().flatten() {
                let _ = std::fs::copy(e.path(), copy.join(e.file_name()));
            }
            eprintln!("---- follower fly log ----\n{}\n(files copied to {})", self.1, copy.display());
        }
    }
}

/// The shipped model if there is one, else the identity network (on the replay clip it
/// detects the bright leader and some clutter: plenty of non-zero commands to compare).
fn clip_model(dir: &Path) -> PathBuf {
    common::shipped_model()
        .unwrap_or_else(|| common::write(dir, "identity.onnx", &common::onnx::elementwise("Identity", 96, 72)))
}

#[test]
fn fly_sends_exactly_what_the_core_computes_on_the_replay_clip_and_records_it_for_replay() {
    let clip = common::repo_root().join("tests/fixtures/replay_clip.y4m");
    if !clip.is_file() {
        common::skip("fly_replay_clip", "tests/fixtures/replay_clip.y4m is missing (made by the Python side)");
        return;
    }
    let run = setup_with("", clip_model);
    let Some(_) =
        peer("fly_replay_clip", "clip.py", &run, &["--clip", clip.to_str().unwrap()], Duration::from_secs(60))
    else {
        return;
    };
    let log = std::fs::read_to_string(run.dir.path().join("fly.stderr")).unwrap_or_default();
    let _keep = KeepOnPanic(run.dir.path().to_path_buf(), log);

    // The flight's telemetry is the replay's, frame for frame.
    let folder = flight_folder(&run);
    let flown = std::fs::read_to_string(folder.join("telemetry.jsonl")).unwrap();
    let replayed = run.dir.path().join("replay.jsonl");
    let o = common::follower(&[
        "replay",
        clip.to_str().unwrap(),
        "--config",
        run.config.to_str().unwrap(),
        "--telemetry",
        replayed.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", common::text(&o));
    assert_eq!(flown, std::fs::read_to_string(&replayed).unwrap());

    // Every frame got one setpoint stamped with its time, carrying the core's command (in
    // OFFBOARD with the leader tracked) or zero (otherwise): the failsafe only ever zeroes.
    let tel = common::read_telemetry(&folder.join("telemetry.jsonl"));
    let sps = common::read_telemetry(&run.dir.path().join("setpoints.jsonl"));
    let mut nonzero = 0;
    for line in &tel {
        let stamp = (line["t"].as_f64().unwrap() * 1000.0).round() as u64;
        // The last one with the frame's stamp: keepalives before the first frame are stamped
        // with the link's uptime and may share a later frame's stamp, but arrive before it.
        let Some(sp) = sps.iter().rev().find(|s| s["time_boot_ms"].as_u64() == Some(stamp)) else {
            panic!("frame {} (t {stamp} ms) got no setpoint", line["frame"]);
        };
        let sent = [sp["vx"].as_f64().unwrap(), sp["vy"].as_f64().unwrap(), sp["vz"].as_f64().unwrap()];
        let cmd = common::vec3(&line["cmd_body_mps"]).unwrap();
        let track = line["track"].as_str().unwrap();
        if matches!(track, "tracking" | "coasting") {
            // f32 on the wire (and at the 0.2 m/s limit, the link scales back an f32 rounding
            // that would exceed it by an ulp).
            for (s, c) in sent.iter().zip(cmd) {
                assert!((s - c).abs() <= 1e-6, "frame {}: sent {sent:?}, core {cmd:?}", line["frame"]);
            }
        } else {
            assert_eq!(sent, [0.0; 3], "frame {} ({track}): sent {sent:?}", line["frame"]);
        }
        nonzero += (sent != [0.0; 3]) as usize;
    }
    assert!(nonzero > 10, "only {nonzero} non-zero setpoints");
    println!("{} frames, {nonzero} non-zero setpoints, all equal to the core's commands", tel.len());
}
