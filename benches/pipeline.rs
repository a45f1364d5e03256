//! Criterion benches of the flight core: each stage, bare inference, and the whole
//! frame-to-command step; then the ratio whole step / bare inference (goal <= 1.2).
//!
//! The model is `FOLLOWER_BENCH_MODEL` if set, else the shipped
//! models/follower_siamese_96x72.onnx, else a Table I network with fixed pseudo-random weights
//! (the same layers and cost). Run: `cargo bench --bench pipeline` (add `-- --quick` for a
//! short run).

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, Criterion};
use follower::config::Config;
use follower::control::Controller;
use follower::frame::{AreaResizer, FrameRef};
use follower::localise::CameraModel;
use follower::measure;
use follower::pipeline::Pipeline;
use follower::segment::{OrtSegmenter, Segmenter};
use follower::track::{Observation, TrackState, Tracker};
use nalgebra::Vector3;

struct Setup {
    cfg: Config,
    frames: Vec<Vec<u8>>,
    which: String,
    _dir: tempfile::TempDir,
}

fn setup() -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let (model, which) = if let Some(m) = std::env::var_os("FOLLOWER_BENCH_MODEL") {
        (std::path::PathBuf::from(&m), format!("{} (FOLLOWER_BENCH_MODEL)", m.to_string_lossy()))
    } else if let Some(m) = common::shipped_model() {
        (m, "models/follower_siamese_96x72.onnx".into())
    } else {
        (
            common::write(dir.path(), "t1.onnx", &common::onnx::table1(96, 72, 5)),
            "generated Table I network (random weights)".into(),
        )
    };
    let cfg = common::config_with_model(&model);
    let (clip, _) = common::synthetic_clip(&cfg);
    let header = clip.iter().position(|&b| b == b'\n').unwrap() + 1;
    let frames = clip[header..].chunks(6 + 96 * 72).map(|c| c[6..].to_vec()).collect();
    Setup { cfg, frames, which, _dir: dir }
}

fn stages(c: &mut Criterion) {
    let s = setup();
    eprintln!("bench model: {}", s.which);
    let frame = &s.frames[10];
    let mut input = vec![0.0f32; 96 * 72];
    let mut r = AreaResizer::new(96, 72);
    c.bench_function("resize_96x72_identity", |b| {
        b.iter(|| r.resize(&FrameRef::new(black_box(frame), 96, 72, 0.0, 0).unwrap(), &mut input))
    });
    let cam320: Vec<u8> = (0..320 * 240).map(|i| (i % 251) as u8).collect();
    let mut r3 = AreaResizer::new(96, 72);
    c.bench_function("resize_320x240_to_96x72", |b| {
        b.iter(|| r3.resize(&FrameRef::new(black_box(&cam320), 320, 240, 0.0, 0).unwrap(), &mut input))
    });
    let cam640: Vec<u8> = (0..640 * 480).map(|i| (i % 251) as u8).collect();
    let mut r2 = AreaResizer::new(96, 72);
    c.bench_function("resize_640x480_to_96x72", |b| {
        b.iter(|| r2.resize(&FrameRef::new(black_box(&cam640), 640, 480, 0.0, 0).unwrap(), &mut input))
    });

    let mut seg = OrtSegmenter::new(&s.cfg.inference, &s.cfg.base_dir).unwrap();
    r.resize(&FrameRef::new(frame, 96, 72, 0.0, 0).unwrap(), &mut input);
    let mut heat = vec![0.0f32; 96 * 72];
    c.bench_function("segment_bare_inference", |b| b.iter(|| seg.segment(black_box(&input), &mut heat).unwrap()));

    // Measure on a heatmap with a real blob (identity of the clip frame).
    let blobmap = input.clone();
    c.bench_function("measure", |b| b.iter(|| measure::measure(black_box(&blobmap), 96, 72, &s.cfg.measure)));
    let camera = CameraModel::new(96, 72, &s.cfg.camera, &s.cfg.leader);
    c.bench_function("localise", |b| {
        b.iter(|| {
            let f = camera.fix(black_box([50.2, 33.1]), black_box(0.007), None).unwrap();
            camera.measurement_cov(&f.cam_m, &s.cfg.track, None)
        })
    });
    let mut tracker = Tracker::new(s.cfg.track.clone());
    let mut t = 0.0;
    let rmat = nalgebra::Matrix3::identity() * 0.01;
    c.bench_function("track_step", |b| {
        b.iter(|| {
            t += 1.0 / 24.0;
            tracker.step(t, Some(Observation::new(black_box(Vector3::new(2.5, 0.1, -0.1)), rmat)))
        })
    });
    let ctl = Controller::new(s.cfg.control.clone());
    c.bench_function("control", |b| {
        b.iter(|| ctl.update(TrackState::Tracking, Some(black_box(Vector3::new(2.7, 0.2, -0.1)))))
    });

    let mut pipe = Pipeline::from_config(&s.cfg).unwrap();
    let mut k = 0usize;
    c.bench_function("whole_step_frame_to_command", |b| {
        b.iter(|| {
            let f = &s.frames[k % s.frames.len()];
            let rec = pipe.step(FrameRef::new(f, 96, 72, k as f64 / 24.0, k as u64).unwrap());
            k += 1;
            black_box(rec.cmd_body_mps)
        })
    });
}

/// Whole step vs bare inference, interleaved in batches on the same frames, medians.
fn ratio() {
    let s = setup();
    let mut seg = OrtSegmenter::new(&s.cfg.inference, &s.cfg.base_dir).unwrap();
    let mut pipe = Pipeline::from_config(&s.cfg).unwrap();
    let mut r = AreaResizer::new(96, 72);
    let inputs: Vec<Vec<f32>> = s
        .frames
        .iter()
        .map(|f| {
            let mut v = vec![0.0; 96 * 72];
            r.resize(&FrameRef::new(f, 96, 72, 0.0, 0).unwrap(), &mut v);
            v
        })
        .collect();
    let mut heat = vec![0.0f32; 96 * 72];
    let (mut bare, mut whole) = (Vec::new(), Vec::new());
    let batch = 50;
    let mut k = 0usize;
    for _ in 0..40 {
        let t0 = Instant::now();
        for i in 0..batch {
            seg.segment(&inputs[(k + i) % inputs.len()], &mut heat).unwrap();
        }
        bare.push(t0.elapsed().as_secs_f64() / batch as f64);
        let t0 = Instant::now();
        for i in 0..batch {
            let f = &s.frames[(k + i) % s.frames.len()];
            black_box(pipe.step(FrameRef::new(f, 96, 72, (k + i) as f64 / 24.0, (k + i) as u64).unwrap()).cmd_body_mps);
        }
        whole.push(t0.elapsed().as_secs_f64() / batch as f64);
        k += batch;
    }
    bare.sort_by(f64::total_cmp);
    whole.sort_by(f64::total_cmp);
    let (b, w) = (bare[bare.len() / 2], whole[whole.len() / 2]);
    println!(
        "\nwhole step / bare inference = {:.3} (whole step median {:.1} us, bare inference median {:.1} us, model: {}; goal <= 1.2)",
        w / b,
        w * 1e6,
        b * 1e6,
        s.which
    );
}

criterion_group!(benches, stages);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    ratio();
}
