//! Bad input through the `follower` binary: clear message, non-zero exit (1, never a panic's
//! 101), and for a truncated video a complete telemetry file for the frames that were read.

mod common;

use std::path::Path;

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn assert_clean_failure(out: &std::process::Output, must_contain: &[&str]) {
    let txt = common::text(out);
    assert_eq!(out.status.code(), Some(1), "exit code 1 expected:\n{txt}");
    assert!(!txt.contains("panicked"), "{txt}");
    for m in must_contain {
        assert!(txt.contains(m), "expected `{m}` in:\n{txt}");
    }
}

struct Fixture {
    dir: tempfile::TempDir,
    clip: Vec<u8>,
    model: std::path::PathBuf,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::config_with_model(Path::new("unused"));
    let (clip, _) = common::synthetic_clip(&cfg);
    let model = common::write(dir.path(), "id.onnx", &common::onnx::elementwise("Identity", 96, 72));
    Fixture { dir, clip, model }
}

#[test]
fn truncated_y4m_keeps_the_telemetry_of_every_frame_read() {
    let f = fixture();
    let frame = 6 + 96 * 72;
    let header = f.clip.iter().position(|&b| b == b'\n').unwrap() + 1;
    // 40 whole frames and half of the 41st.
    let cut = common::write(f.dir.path(), "cut.y4m", &f.clip[..header + 40 * frame + frame / 2]);
    let tel = f.dir.path().join("t.jsonl");
    let out = common::follower(&["replay", &s(&cut), "--model", &s(&f.model), "--telemetry", &s(&tel)]);
    assert_clean_failure(&out, &["truncated", "frame 40 is incomplete", "40 complete frames"]);
    let lines = common::read_telemetry(&tel);
    assert_eq!(lines.len(), 40, "every frame read is in the telemetry");
    assert_eq!(lines[39]["frame"], 39);
    // The summary still prints.
    assert!(common::text(&out).contains("frames:           40"));
}

#[test]
fn corrupt_frame_marker_is_reported() {
    let f = fixture();
    let frame = 6 + 96 * 72;
    let header = f.clip.iter().position(|&b| b == b'\n').unwrap() + 1;
    let mut bad = f.clip[..header + 3 * frame].to_vec();
    bad[header + 2 * frame..header + 2 * frame + 5].copy_from_slice(b"JUNK!");
    let p = common::write(f.dir.path(), "bad.y4m", &bad);
    let tel = f.dir.path().join("t.jsonl");
    let out = common::follower(&["replay", &s(&p), "--model", &s(&f.model), "--telemetry", &s(&tel)]);
    assert_clean_failure(&out, &["frame 2 is corrupt"]);
    assert_eq!(common::read_telemetry(&tel).len(), 2);
}

#[test]
fn not_a_video_is_refused() {
    let f = fixture();
    let p = common::write(f.dir.path(), "clip.y4m", b"not a y4m file\n");
    assert_clean_failure(
        &common::follower(&["replay", &s(&p), "--model", &s(&f.model)]),
        &["not a readable Y4M stream"],
    );
    let p = common::write(f.dir.path(), "clip.avi", b"RIFF");
    assert_clean_failure(
        &common::follower(&["replay", &s(&p), "--model", &s(&f.model)]),
        &["not a Y4M file", "ffmpeg"],
    );
    let p = f.dir.path().join("absent.y4m");
    assert_clean_failure(&common::follower(&["replay", &s(&p), "--model", &s(&f.model)]), &["absent.y4m"]);
    assert_clean_failure(&common::follower(&["replay", &s(f.dir.path()), "--model", &s(&f.model)]), &["--fps"]);
}

#[test]
fn missing_non_onnx_and_wrong_shape_models_are_refused() {
    let f = fixture();
    let clip = common::write(f.dir.path(), "clip.y4m", &f.clip);
    let missing = f.dir.path().join("missing.onnx");
    assert_clean_failure(
        &common::follower(&["replay", &s(&clip), "--model", &s(&missing)]),
        &["missing.onnx", "not found"],
    );
    let junk = common::write(f.dir.path(), "junk.onnx", b"\x00\x01 definitely not protobuf \xff\xfe");
    assert_clean_failure(
        &common::follower(&["replay", &s(&clip), "--model", &s(&junk)]),
        &["could not be loaded as an ONNX model"],
    );
    let wrong = common::write(f.dir.path(), "wrong.onnx", &common::onnx::elementwise("Identity", 64, 48));
    assert_clean_failure(
        &common::follower(&["replay", &s(&clip), "--model", &s(&wrong)]),
        &["[1, 1, 48, 64]", "[1, 1, 72, 96]"],
    );
}

#[test]
fn malformed_configs_are_refused_naming_the_key() {
    let f = fixture();
    let clip = common::write(f.dir.path(), "clip.y4m", &f.clip);
    std::fs::create_dir_all(f.dir.path().join("config")).unwrap();
    for (text, key) in [
        ("[camera]\nhfov = 40\n", "hfov"),
        ("[control]\nmax_speed_mps = nan\n", "control.max_speed_mps"),
        ("[leader]\nheight_m = -0.15\n", "leader.height_m"),
        ("[track]\nmin_range_m = 9.0\nmax_range_m = 3.0\n", "track.min_range_m"),
        ("[measure\nthreshold = 0.8\n", "not valid"),
    ] {
        let cfg = common::write(&f.dir.path().join("config"), "bad.toml", text.as_bytes());
        let out = common::follower(&["replay", &s(&clip), "--config", &s(&cfg), "--model", &s(&f.model)]);
        assert_clean_failure(&out, &[key]);
    }
    let out = common::follower(&["replay", &s(&clip), "--config", &s(&f.dir.path().join("nope.toml"))]);
    assert_clean_failure(&out, &["nope.toml"]);
}

#[test]
fn a_configured_library_that_does_not_exist_is_an_error_that_says_how_to_install() {
    let f = fixture();
    let clip = common::write(f.dir.path(), "clip.y4m", &f.clip);
    std::fs::create_dir_all(f.dir.path().join("config")).unwrap();
    let cfg = common::write(
        &f.dir.path().join("config"),
        "lib.toml",
        b"[inference]\nonnxruntime_library = \"lib/nowhere.so\"\n",
    );
    let out = common::follower(&["replay", &s(&clip), "--config", &s(&cfg), "--model", &s(&f.model)]);
    assert_clean_failure(
        &out,
        &["inference.onnxruntime_library", "nowhere.so", "pip install onnxruntime", "apt install libonnxruntime1.21"],
    );
}

#[test]
fn bad_flags_exit_2() {
    let out = common::follower(&["replay"]);
    assert_eq!(out.status.code(), Some(2));
    let out = common::follower(&["replay", "x.y4m", "--fps", "fast"]);
    assert_eq!(out.status.code(), Some(2));
}
