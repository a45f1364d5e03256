//! follower: vision-based quadcopter formation control.
//!
//! One quadcopter follows another with a webcam (Dunn & Tron, "Temporal Siamese Networks for
//! Clutter Mitigation Applied to Vision-Based Quadcopter Formation Control"). This crate is the
//! product: a library that the `follower` binary, the tests and the benches all call.
//!
//! The per-frame chain is a pure core, with time taken from the frame, never from the clock:
//!
//! ```text
//! FrameRef (8-bit luma, any size, t in s)
//!   -> frame::AreaResizer      to the model input (area-averaged down, linear up), full field of view, /255
//!   -> segment::Segmenter      heatmap (ONNX Runtime through `ort`, or a test double)
//!   -> measure                 eqs. 6-9: threshold, mass-normalised centroid, area fraction
//!   -> localise::CameraModel   pinhole + leader size -> camera frame -> body frame (FRD)
//!      (range::RangeModel      the model's fitted silhouette size, when its file has one)
//!   -> track::Tracker          constant-velocity Kalman filter, gate, coast, lost
//!   -> control::Controller     formation setpoint, attractive potential, dead zone, saturation
//! ```
//!
//! [`pipeline::Pipeline`] owns all of it and fills one preallocated [`pipeline::StepRecord`] per
//! frame. Edges sit behind small traits: [`source::FrameSource`] (recorded video here, a V4L2
//! camera in `camera`), [`segment::Segmenter`] (the inference runtime).
//!
//! Module map: the flight core (`config` .. `pipeline`), recorded-video sources (`source`),
//! the replay tool (`telemetry`, `overlay`, `replay`, `cli`), stage timings measured around
//! the core (`timing`). The live edges (camera, MAVLink
//! link, failsafe, flight recorder, `fly`) are declared below the core.

pub mod civil;
pub mod cli;
pub mod config;
pub mod control;
pub mod frame;
pub mod localise;
pub mod measure;
pub mod overlay;
pub mod pipeline;
pub mod range;
pub mod replay;
pub mod run;
pub mod segment;
pub mod source;
pub mod telemetry;
pub mod timing;
pub mod track;
pub mod validate;

// Live flight edges (issue 4) are declared below this line.
pub mod camera;
pub mod failsafe;
pub mod fly;
pub mod link;
pub mod recorder;

// On the drone (issue 6): the preflight check and systemd notifications.
pub mod check;
pub mod sdnotify;

// Speed and hardening (issue 7): CPU affinity of the pipeline thread.
pub mod affinity;
