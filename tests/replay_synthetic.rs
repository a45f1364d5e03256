//! End to end through the `follower` binary on a clip rendered by the test itself (no file
//! from the Python side): real ONNX Runtime with an identity model, the Y4M reader (file and
//! stdin), telemetry, overlay, summary. Asserts localisation error bounds against the known
//! positions, zero commands once the absent leader is declared lost, and two runs giving
//! byte-identical telemetry.

mod common;

use std::io::Write;
use std::process::{Command, Stdio};

#[test]
fn synthetic_clip_end_to_end() {
    let d = tempfile::tempdir().unwrap();
    let cfg = common::config_with_model(std::path::Path::new("unused"));
    let (clip, truth) = common::synthetic_clip(&cfg);
    let clip_path = common::write(d.path(), "clip.y4m", &clip);
    let model = common::write(d.path(), "id.onnx", &common::onnx::elementwise("Identity", 96, 72));
    let (tel_a, tel_b, overlay) = (d.path().join("a.jsonl"), d.path().join("b.jsonl"), d.path().join("o.y4m"));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();

    let out = common::follower(&[
        "replay",
        &s(&clip_path),
        "--model",
        &s(&model),
        "--telemetry",
        &s(&tel_a),
        "--overlay",
        &s(&overlay),
    ]);
    let txt = common::text(&out);
    assert!(out.status.success(), "{txt}");
    assert!(
        txt.contains("frames:           144") && txt.contains("detection rate:") && txt.contains("commands issued:"),
        "{txt}"
    );
    assert!(txt.contains("segment") && txt.contains("median / p99"), "{txt}");

    let tel = common::read_telemetry(&tel_a);
    let sc = common::score(&tel, &truth, cfg.track.lost_after_s);
    println!("{sc:#?}");
    assert_eq!(sc.detected_visible, sc.visible, "every visible frame detected by the identity model");
    // Bounds: pixel quantisation of a disc of about 30 to 350 pixels (the clip is fixed and the
    // model exact, so they are tight: a half-pixel centroid offset fails them).
    assert!(sc.range_rel_median < 0.02 && sc.range_rel_p90 < 0.05, "range error {sc:?}");
    assert!(sc.lateral_median_m < 0.005 && sc.lateral_p90_m < 0.015, "lateral error {sc:?}");
    assert!(sc.long_absent >= 10, "the clip has a long absence");
    assert_eq!(sc.long_absent_commanding, 0, "commands while the leader is gone: {sc:?}");
    assert_eq!(sc.long_absent_no_track, sc.long_absent);
    // The stray specks never make a detection.
    for v in &tel[60..96] {
        assert_eq!(v["detected"], false, "{v}");
    }
    // The filtered position follows the truth in the body frame (x = Z, y = X, z = Y).
    let mut worst: f64 = 0.0;
    for (v, tr) in tel.iter().zip(&truth).skip(12).take(40) {
        let (Some(b), Some(p)) = (common::vec3(&v["leader_body_m"]), tr.cam) else { panic!("tracking") };
        worst = worst.max(((b[0] - p[2]).powi(2) + (b[1] - p[0]).powi(2) + (b[2] - p[1]).powi(2)).sqrt());
    }
    assert!(worst < 0.25, "filtered position error {worst} m");
    // Setpoint and command follow the control law.
    for v in &tel {
        if let (Some(b), Some(s)) = (common::vec3(&v["leader_body_m"]), common::vec3(&v["setpoint_body_m"])) {
            assert!((s[0] - (b[0] - 2.0)).abs() < 1e-9 && (s[1] - b[1]).abs() < 1e-9 && (s[2] - b[2]).abs() < 1e-9);
        }
    }

    // Overlay: a readable Y4M, one frame per input frame, at twice the size.
    let mut dec = y4m::decode(std::fs::File::open(&overlay).unwrap()).unwrap();
    assert_eq!((dec.get_width(), dec.get_height()), (192, 144));
    let mut n = 0;
    while dec.read_frame().is_ok() {
        n += 1;
    }
    assert_eq!(n, 144);

    // Second run, from stdin: byte-identical telemetry.
    let mut child = Command::new(env!("CARGO_BIN_EXE_follower"))
        .args(["replay", "-", "--model", &s(&model), "--telemetry", &s(&tel_b)])
        .current_dir(common::repo_root())
        .env("RUST_LOG", "warn")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(&clip).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", common::text(&out));
    let a = std::fs::read_to_string(&tel_a).unwrap();
    let b = std::fs::read_to_string(&tel_b).unwrap();
    assert_ne!(a, "", "telemetry written");
    assert_eq!(a, b, "replays must be deterministic");
}
