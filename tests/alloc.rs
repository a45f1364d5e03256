//! No heap allocation per frame in steady state: a counting global allocator watches
//! `Pipeline::step` on the real ONNX Runtime path (Table I network), for frames at the model
//! size and at another size (the area resize), after a few warm-up frames, and with and
//! without an attitude to de-rotate by.
//!
//! It counts Rust allocations on the calling thread (ONNX Runtime's own C++ allocator is not
//! the global allocator, and with one intra-op thread it plans its memory once on the first run).

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use follower::frame::FrameRef;
use follower::pipeline::Pipeline;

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
