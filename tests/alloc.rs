//! No heap allocation per frame in steady state: a counting global allocator watches
//! `Pipeline::step` on the real ONNX Runtime path (Table I network), for frames at the model
//! size and at another size (the area resize), after a few warm-up frames, and with and
//! without an attitude to de-rotate by; and the blob selection of both `measure.blob` modes
//! (the default "largest" labels 8-connected components with buffers sized once) on frames of
//! many components, one image-filling component and none, with the blob features (a hysteresis
//! growth on the flood fill's stack) and their telemetry lines, once more with a model that
//! declares a fitted range model (range from the blob features).
//!
//! It counts Rust allocations on the calling thread (ONNX Runtime's own C++ allocator is not
//! the global allocator, and with one intra-op thread it plans its memory once on the first run).
//! `tests/alloc_flight.rs` counts the whole flight loop, on every thread.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use follower::frame::FrameRef;
use follower::measure::BlobMode;
use follower::pipeline::{Pipeline, Rejection};
use follower::range::RangeEstimator;

struct Counting;

thread_local! {
    static ON: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if ON.with(|o| o.get()) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if ON.with(|o| o.get()) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn count<R>(f: impl FnOnce() -> R) -> (R, u64) {
    COUNT.with(|c| c.set(0));
    ON.with(|o| o.set(true));
    let r = f();
    ON.with(|o| o.set(false));
    (r, COUNT.with(|c| c.get()))
}

#[test]
fn the_counter_sees_allocations() {
    let (_v, n) = count(|| vec![1u8; 1000]);
    assert!(n >= 1, "the counting allocator must see a Vec");
}

#[test]
fn steady_state_step_allocates_nothing() {
    let d = tempfile::tempdir().unwrap();
    let model = common::write(d.path(), "t1.onnx", &common::onnx::table1(96, 72, 3));
    let cfg = common::config_with_model(&model);
    assert_eq!(cfg.measure.blob, BlobMode::Track, "the shipped config associates blobs with the track");
    let mut pipe = Pipeline::from_config(&cfg).unwrap();
    let cfg_clip = cfg.clone();
    let (clip, _) = common::synthetic_clip(&cfg_clip);
    let header = clip.iter().position(|&b| b == b'\n').unwrap() + 1;
    let frames: Vec<&[u8]> = clip[header..].chunks(6 + 96 * 72).map(|c| &c[6..]).collect();
    let big: Vec<u8> = (0..320 * 240).map(|i| (i % 253) as u8).collect();

    for (k, f) in frames.iter().take(5).enumerate() {
        pipe.step(FrameRef::new(f, 96, 72, k as f64 / 24.0, k as u64).unwrap());
    }
    pipe.step(FrameRef::new(&big, 320, 240, 5.0 / 24.0, 5).unwrap());

    let (_, n) = count(|| {
        for (k, f) in frames.iter().enumerate().skip(6) {
            let r = pipe.step(FrameRef::new(f, 96, 72, k as f64 / 24.0, k as u64).unwrap());
            std::hint::black_box(r.cmd_body_mps);
        }
    });
    assert_eq!(n, 0, "Pipeline::step allocated {n} times over {} frames at 96x72", frames.len() - 6);

    let (_, n) = count(|| {
        for k in 0..20u64 {
            let r = pipe.step(FrameRef::new(&big, 320, 240, 7.0 + k as f64 / 24.0, 200 + k).unwrap());
            std::hint::black_box(r.cmd_body_mps);
        }
    });
    assert_eq!(n, 0, "Pipeline::step allocated {n} times over 20 frames at 320x240");

    // Telemetry writing into a preallocated buffer allocates nothing either.
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 16);
    let (_, n) = count(|| {
        for _ in 0..20 {
            buf.clear();
            follower::telemetry::write_record(&mut buf, pipe.record()).unwrap();
        }
    });
    assert_eq!(n, 0, "telemetry allocated {n} times");
}

#[test]
fn every_branch_of_the_chain_allocates_nothing() {
    // Identity model on the synthetic clip: detections, tracking, coasting, lost, re-acquisition
    // and non-zero commands all happen inside the counted window.
    let d = tempfile::tempdir().unwrap();
    let model = common::write(d.path(), "id.onnx", &common::onnx::elementwise("Identity", 96, 72));
    let cfg = common::config_with_model(&model);
    let mut pipe = Pipeline::from_config(&cfg).unwrap();
    let (clip, _) = common::synthetic_clip(&cfg);
    let header = clip.iter().position(|&b| b == b'\n').unwrap() + 1;
    let frames: Vec<&[u8]> = clip[header..].chunks(6 + 96 * 72).map(|c| &c[6..]).collect();
    pipe.step(FrameRef::new(frames[0], 96, 72, 0.0, 0).unwrap());
    let mut states = std::collections::BTreeSet::new();
    let mut commands = 0;
    let mut seen = Vec::with_capacity(frames.len());
    let (_, n) = count(|| {
        for (k, f) in frames.iter().enumerate().skip(1) {
            // Every other frame carries an attitude: the de-rotation branch is counted too.
            let attitude = (k % 2 == 0).then_some([0.05, 0.12]);
            let r = pipe.step(FrameRef::new(f, 96, 72, k as f64 / 24.0, k as u64).unwrap().with_attitude(attitude));
            seen.push(r.track);
            commands += r.commanding() as usize;
        }
    });
    for s in &seen {
        states.insert(s.as_str());
    }
    assert_eq!(n, 0, "Pipeline::step allocated {n} times");
    assert!(commands > 50, "the clip must drive commands ({commands})");
    for s in ["tracking", "coasting", "lost"] {
        assert!(states.contains(s), "state {s} not exercised: {states:?}");
    }
}

/// 96x72 frames for the blob selection: the leader (a disc) among clutter of many components
/// (specks, diagonal chains, blobs at the borders), a frame lit everywhere (one component over
/// the whole image: the flood fill's deepest stack), lit rows joined into one component, pairs
/// of lit rows (24 components, two thirds of the image), and a dark frame.
fn blob_frames() -> Vec<Vec<u8>> {
    let (w, h) = (96usize, 72usize);
    let mut frames = Vec::new();
    for k in 0..24usize {
        let mut img = vec![40u8; w * h];
        let (u, v) = (30.0 + 1.5 * k as f64, 36.0 + 8.0 * (k as f64 * 0.4).sin());
        for j in 0..h {
            for i in 0..w {
                if (i as f64 + 0.5 - u).powi(2) + (j as f64 + 0.5 - v).powi(2) <= 20.0 {
                    img[j * w + i] = 240;
                }
            }
        }
        // Specks, a diagonal chain and blobs touching the image borders.
        for s in 0..12 {
            img[((k * 131 + s * 577) * 7) % (w * h)] = 250;
        }
        for d in 0..6 {
            img[(5 + d) * w + 80 + d] = 230;
        }
        for j in 0..3 {
            img[j * w] = 235;
            img[(h - 1 - j) * w + w - 1] = 235;
            img[(h - 1) * w + j] = 235;
        }
        frames.push(img);
    }
    frames.push(vec![250u8; w * h]);
    frames.push((0..w * h).map(|i| if (i / w) % 2 == 0 || i % w == 7 { 250 } else { 0 }).collect());
    frames.push((0..w * h).map(|i| if (i / w) % 3 != 2 { 250 } else { 0 }).collect());
    frames.push(vec![0u8; w * h]);
    frames
}

#[test]
fn blob_selection_allocates_nothing_in_either_mode() {
    let d = tempfile::tempdir().unwrap();
    let model = common::write(d.path(), "id.onnx", &common::onnx::elementwise("Identity", 96, 72));
    let frames = blob_frames();
    // The same identity model with a fitted range model in its metadata: the fixes of the
    // "track" round are ranged by it (its blob features, its spread).
    let fitted = common::write(
        d.path(),
        "id_fit.onnx",
        &common::onnx::with_metadata(
            common::onnx::elementwise("Identity", 96, 72),
            follower::segment::RANGE_MODEL_KEY,
            r#"{"version": 1, "features": ["ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px", "touches_border"],
                "intercept": 0.1, "coef": [0.7, 0.2, 0.1, 0.05, 0.3], "spread": {"base": 0.08, "per_sqrt_px": 0.5, "border": 0.3}}"#,
        ),
    );
    // (mode, model, measure.join_gap_px, measure.track_join_gap_px): the last case joins groups
    // everywhere and around the track.
    for (mode, model, join_gap, track_join_gap) in [
        (BlobMode::Largest, &model, 0, 0),
        (BlobMode::Track, &model, 0, 0),
        (BlobMode::All, &model, 0, 0),
        (BlobMode::Track, &fitted, 0, 0),
        (BlobMode::Track, &model, 1, 2),
    ] {
        let mut cfg = common::config_with_model(model);
        cfg.measure.blob = mode;
        (cfg.measure.join_gap_px, cfg.measure.track_join_gap_px) = (join_gap, track_join_gap);
        // Not the default ("area"): fly the model's fit when it has one.
        cfg.inference.range_model = follower::range::RangeModelMode::Model;
        let mut pipe = Pipeline::from_config(&cfg).unwrap();
        pipe.step(FrameRef::new(&frames[0], 96, 72, 0.0, 0).unwrap());
        let mut seen = Vec::with_capacity(4 * frames.len());
        // Each record's telemetry line too, blob features included, into a buffer of room.
        let mut line: Vec<u8> = Vec::with_capacity(1 << 12);
        let mut with_features = 0;
        let mut fitted_fixes = 0;
        let (_, n) = count(|| {
            for round in 0..4 {
                for (k, f) in frames.iter().enumerate() {
                    let i = (round * frames.len() + k + 1) as u64;
                    let r = pipe.step(FrameRef::new(f, 96, 72, i as f64 / 24.0, i).unwrap());
                    seen.push((k, r.blob.pixels, r.detected, r.rejection));
                    fitted_fixes += (r.range_source == Some(RangeEstimator::Fitted)) as usize;
                    with_features += r.blob_features.is_some() as usize;
                    line.clear();
                    follower::telemetry::write_record(&mut line, r).unwrap();
                }
            }
        });
        assert_eq!(
            n,
            0,
            "Pipeline::step and its telemetry allocated {n} times with measure.blob = {mode:?}, joins {join_gap}/{track_join_gap} ({})",
            model.display()
        );
        assert_eq!(
            fitted_fixes > 0,
            model == &fitted,
            "{mode:?} {}: {fitted_fixes} fixes ranged by the fit",
            model.display()
        );
        // Every frame but the dark one has a blob, hence features (the image-filling ones too).
        assert_eq!(with_features, 4 * (frames.len() - 1), "{mode:?}");

        // The branches really ran: detections among clutter, an image-filling component and
        // lit rows refused as too large, a dark frame too small.
        let bright = |k: usize| frames[k].iter().filter(|&&v| v as f32 / 255.0 >= cfg.measure.threshold).count();
        let last = frames.len() - 1;
        assert!(seen.iter().any(|s| s.0 < 24 && s.2), "{mode:?}: no detection among the clutter");
        for &(k, pixels, _, rejection) in &seen {
            if k < 24 {
                // The leader disc is about 61 px; the clutter adds at least 20 px to the image.
                match mode {
                    BlobMode::Largest | BlobMode::Track => {
                        assert!(
                            pixels < bright(k) && (50..=70).contains(&pixels),
                            "frame {k}: {pixels} of {}",
                            bright(k)
                        )
                    }
                    BlobMode::All => assert_eq!(pixels, bright(k), "frame {k}"),
                }
            } else if k == last {
                assert_eq!((pixels, rejection), (0, Some(Rejection::TooSmall)), "frame {k}");
            } else {
                assert_eq!(rejection, Some(Rejection::TooLarge), "frame {k} ({mode:?}, {pixels} px)");
            }
        }
    }
}
