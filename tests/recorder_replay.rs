//! Exact replay of a recorded camera flight: a camera's frames are not evenly spaced, the
//! recorder may drop steps, and with `link.attitude_derotation` each frame carries the
//! follower's attitude. The flight recorder writes all of it into the frame headers
//! (`FRAME Xt=<s> Xi=<index> [Xr=<rad> Xp=<rad>]`), and `follower replay` of `frames.y4m` must
//! give the flight's telemetry back line for line (byte for byte), its `t` values the
//! camera's own stamps.

mod common;

use follower::frame::FrameRef;
use follower::pipeline::Pipeline;
use follower::recorder::{FlightMeta, Recorder, RecorderConfig};

#[test]
fn a_recorded_flight_with_irregular_timestamps_gaps_and_attitude_replays_exactly() {
    let d = tempfile::tempdir().unwrap();
    let model = common::write(d.path(), "identity.onnx", &common::onnx::elementwise("Identity", 96, 72));
    let cfg = common::config_with_model(&model);
    let config = common::write(
        d.path(),
        "follower.toml",
        format!("[inference]\nmodel = {:?}\n", model.display().to_string()).as_bytes(),
    );
    let (clip, _) = common::synthetic_clip(&cfg);
    let header = clip.iter().position(|&b| b == b'\n').unwrap() + 1;
    let frames: Vec<&[u8]> = clip[header..].chunks(6 + 96 * 72).map(|c| &c[6..]).collect();

    // The "flight": the core on each frame, stamped like a camera that jitters around 24 fps
    // (stamps far from index / rate, and not representable in few digits), indices with gaps
    // (frames the camera dropped), and an attitude on a stretch of frames.
    let params =
        RecorderConfig { dir: d.path().join("flights").display().to_string(), queue_steps: 1000, ..Default::default() }
            .validate(d.path())
            .unwrap();
    let meta = FlightMeta { fps: 24.0, ..Default::default() };
    let mut rec = Recorder::start(&params, &meta, None).unwrap().unwrap();
    let folder = rec.folder().to_path_buf();
    let mut pipe = Pipeline::from_config(&cfg).unwrap();
    let (mut t, mut stamps, mut tilted) = (1234.5678, Vec::new(), 0);
    for (k, f) in frames.iter().enumerate() {
        t += (0.6 + 0.8 * ((k as f64 * 1.7).sin() * 0.5 + 0.5)) / 24.0;
        let index = (k + k / 10) as u64;
        let attitude =
            (20..100).contains(&k).then(|| [0.08 * (k as f64 * 0.2).sin(), 0.15 + 0.05 * (k as f64 * 0.3).cos()]);
        let r = pipe.step(FrameRef::new(f, 96, 72, t, index).unwrap().with_attitude(attitude));
        tilted += (r.attitude_rad.is_some() && r.leader_meas_body_m.is_some()) as usize;
        assert!(rec.step_model_input(pipe.model_input(), 96, 72, pipe.record()), "step {k} dropped");
        stamps.push(t);
    }
    let stats = rec.finish(std::time::Duration::from_secs(5));
    assert_eq!(stats.steps_written, frames.len() as u64);
    assert!(tilted > 20, "the attitude must reach fixes ({tilted})");
    let flown = std::fs::read_to_string(folder.join("telemetry.jsonl")).unwrap();

    let replayed = d.path().join("replay.jsonl");
    let o = common::follower(&[
        "replay",
        folder.join("frames.y4m").to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--telemetry",
        replayed.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", common::text(&o));

    let text = std::fs::read_to_string(&replayed).unwrap();
    assert_eq!(text.lines().count(), stamps.len());
    for (k, (line, t)) in text.lines().zip(&stamps).enumerate() {
        // Read `t` with Rust's parser (serde_json's may be off by an ulp): it must be the stamp,
        // exactly.
        let replay_t: f64 = line["{\"t\":".len()..line.find(',').unwrap()].parse().unwrap();
        assert_eq!(replay_t, *t, "frame {k}: the replay's t is not the camera's stamp");
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["frame"].as_u64(), Some((k + k / 10) as u64), "frame {k}: the recorded index");
    }
    for (k, (x, y)) in flown.lines().zip(text.lines()).enumerate() {
        assert_eq!(x, y, "line {k} of the replay differs from the flight");
    }
    assert_eq!(flown, text, "the replay's telemetry is the flight's, byte for byte");
}
