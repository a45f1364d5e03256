//! End-to-end replay of the committed clip (tests/fixtures/replay_clip.y4m, rendered by the
//! Python side: the procedural quadcopter over clutter, with an absent stretch) with the
//! shipped model, against replay_clip_truth.jsonl: two runs byte-identical, one line
//! per frame, the speed limit, the detection rate, the localisation error
//! bounds, and zero commands once the absent leader is lost. Skips, saying so, until the clip
//! and the model exist. FOLLOWER_CLIP_LOOSE=1 scores a candidate model without the bounds.

mod common;

#[test]
fn replay_clip_against_truth() {
    let fx = common::repo_root().join("tests/fixtures");
    let (clip, truth) = (fx.join("replay_clip.y4m"), fx.join("replay_clip_truth.jsonl"));
    if !clip.is_file() || !truth.is_file() {
        return common::skip(
            "replay_clip",
            "tests/fixtures/replay_clip.y4m / replay_clip_truth.jsonl do not exist yet",
        );
    }
    // FOLLOWER_CLIP_MODEL scores another model on the same clip (a candidate before shipping).
    let model = std::env::var_os("FOLLOWER_CLIP_MODEL").map(std::path::PathBuf::from).or_else(common::shipped_model);
    let Some(model) = model else {
        return common::skip("replay_clip", "models/follower_siamese_96x72.onnx does not exist yet");
    };
    let d = tempfile::tempdir().unwrap();
    let (a, b) = (d.path().join("a.jsonl"), d.path().join("b.jsonl"));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    for t in [&a, &b] {
        let out = common::follower(&["replay", &s(&clip), "--model", &s(&model), "--telemetry", &s(t)]);
        assert!(out.status.success(), "{}", common::text(&out));
        if t == &a {
            println!("{}", String::from_utf8_lossy(&out.stdout));
        }
    }
    let ta = std::fs::read_to_string(&a).unwrap();
    assert_eq!(ta, std::fs::read_to_string(&b).unwrap());

    // score() itself asserts one telemetry line per frame, timestamps that follow the video,
    // and |cmd| <= 0.2 m/s on every frame.
    let telemetry = common::read_telemetry(&a);
    let cfg = common::config_with_model(&model);
    let sc = common::score(&telemetry, &common::read_truth(&truth), cfg.track.lost_after_s);
    println!("replay_clip with the shipped model: {sc:#?}");
    assert!(sc.long_absent > 0, "the clip has an absence longer than the lost time");
    if std::env::var_os("FOLLOWER_CLIP_LOOSE").is_none() {
        assert_clip_accuracy(&sc);
    }
}

/// The accuracy the product needs on this clip, and a regression gate: each error bound is
/// about 25 % above what the shipped model measures (or the first bound, where that is
/// tighter), so a model or chain change that makes the fixes worse fails the test command.
/// Measured on two machines alike (2026-12-17 and 2026-12-18). At this commit, with the model's blob area gain measured
/// on the procedural airframe and the range model that counts what the leader shows off the
/// axis (src/localise.rs), the shipped model gave: detection on 81 of 108 visible frames;
/// over every raw fix, range error median 13 % and p90 36 % (29 % over the fixes the filter
/// took), lateral error median 0.06 m and p90 0.18 m; and no command on the 12 frames after the
/// absent leader is lost. Since fixes whose range disagrees with the track update it by their
/// bearing (2026-12-18): 84 of 108, 13 % / 36 % (27 %), 0.06 / 0.18 m, no command; since groups
/// near the chosen blob join it (`measure.track_join_gap_px = 2`, 2026-12-21): 84 of 108,
/// 13 % / 33 % (27 %), 0.06 / 0.19 m, no command. (With the
/// model's fitted range model, `inference.range_model = "model"`, not the default: median 12 %
/// but p90 45 %, and a clutter blob during the absence ranged inside the acquisition limit
/// started a track: commands on 6 of the 12 frames.) Before those two changes: 75 of 108, 38 % / 47 %, 0.15 / 0.31 m, and
/// commands on 6 of the 12 frames. The same bounds hold for the core with exact segmentation:
/// tests/replay_synthetic.rs.
fn assert_clip_accuracy(sc: &common::Scores) {
    assert!(sc.detected_visible as f64 >= 0.7 * sc.visible as f64, "detections on visible frames: {sc:?}");
    assert!(sc.range_rel_median < 0.165 && sc.range_rel_p90 < 0.4, "range error {sc:?}");
    assert!(sc.lateral_median_m < 0.075 && sc.lateral_p90_m < 0.23, "lateral error {sc:?}");
    assert_eq!(sc.long_absent_commanding, 0, "commands while the leader is absent: {sc:?}");
}
