//! The flight core: one frame in, one velocity command out, every intermediate value recorded.
//!
//! [`Pipeline`] owns the resize, the segmenter, measurement, localisation, the filter and the
//! controller, and all their buffers, allocated at start-up. [`Pipeline::step`] runs them on one
//! frame and fills the same [`StepRecord`] every time: no heap allocation per frame in steady
//! state (a counting-allocator test in `tests/` holds it to that). It never fails: a frame that
//! cannot be used (bad buffer, inference error, heatmap with NaN/Inf) is refused in the record
//! ([`StepRecord::refusal`]) and the command is zero.
//!
//! Replay (`follower replay`) and flight (`follower fly`) call the same `step`. Time is an
//! input: the record's time is the frame's, and the core never reads a clock, so a replay's
//! records are those of the flight, bit for bit. Stage timings are the caller's: it passes a
//! [`StageMarks`] to [`Pipeline::step_marked`], which is told each stage boundary, and reads its
//! own clock there (`crate::timing::StageClock`); [`Pipeline::step`] passes none.
//!
//! Attitude de-rotation: when the frame carries the follower's roll and pitch
//! ([`FrameRef::with_attitude`]; `follower fly` attaches the autopilot's fresh ATTITUDE when
//! `link.attitude_derotation` is on, and a replay the attitude recorded with the frame), the
//! camera measurement and its covariance are rotated into the level, yaw-only body frame
//! ([`crate::localise::level_from_body`]) before the filter, so the track, the setpoint and the
//! command are in that frame (x forward on the horizon, y right, z down). Yaw is left alone:
//! the autopilot rotates `MAV_FRAME_BODY_NED` setpoints by yaw only. Without an attitude the
//! frame is the body frame, as before.
//!
//! Range (issue 13): when the model file carries a fitted range model and
//! `inference.range_model` is `"model"`, the chosen blob's range comes from the silhouette
//! pixels the fit predicts from its features ([`crate::range::RangeModel`],
//! [`CameraModel::camera_point_from_silhouette`]), and its depth noise from the fit's spread for
//! that blob; otherwise (or when the fit gives nothing for the blob) range from area with the
//! blob area gain and `track.range_std_frac`, as before. The record says which
//! ([`StepRecord::range_source`], [`StepRecord::range_std_frac`]). `"track"` mode still scores
//! the candidate blobs by range from area (a component has no features).
//!
//! Each fix goes to the filter with its line of sight (the camera's position and the ray, in
//! the filter's frame), so that a fix whose range disagrees with the track can still update
//! it by its bearing ([`crate::track`]; [`StepRecord::bearing_only`]).

use nalgebra::{Matrix3, Vector3};

use crate::control::ControlConfig;
use crate::control::Controller;
use crate::frame::{AreaResizer, FrameRef};
use crate::localise::{level_from_body, CameraModel, Fix};
use crate::localise::{CameraConfig, LeaderConfig};
use crate::measure::MeasureConfig;
use crate::measure::{Blob, BlobFeatures, BlobFinder, Measurement, Reacquire, TrackEvidence};
use crate::range::{RangeEstimator, RangeModel};
use crate::segment::InferenceConfig;
use crate::segment::{GainSource, OrtSegmenter, RangeModelSource, SegmentError, Segmenter, RANGE_MODEL_KEY};
use crate::track::TrackConfig;
use crate::track::{FixOutcome, Observation, TrackState, Tracker};

/// Why a frame gave no detection (an ordinary value, not an error).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Nothing, or fewer than `measure.min_area_px` pixels, above threshold.
    TooSmall,
    /// More than `measure.max_area_frac` of the image above threshold.
    TooLarge,
    /// The range from area falls outside [`track.min_range_m`, `track.max_range_m`].
    RangeOutOfBounds,
    /// No track is confirmed and the range is beyond `track.acquire_max_range_m`.
    BeyondAcquireRange,
    /// The Mahalanobis gate refused the fix.
    Gated,
}

/// Why a frame was refused: nothing from it may move the follower.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// The frame buffer did not match its size, or its timestamp was not finite.
    BadFrame,
    /// The segmenter failed on this frame.
    InferenceFailed,
    /// The heatmap held NaN or Inf.
    NonFiniteHeatmap,
}

impl Rejection {
    pub fn as_str(self) -> &'static str {
        match self {
            Rejection::TooSmall => "too_small",
            Rejection::TooLarge => "too_large",
            Rejection::RangeOutOfBounds => "range_out_of_bounds",
            Rejection::BeyondAcquireRange => "beyond_acquire_range",
            Rejection::Gated => "gated",
        }
    }
}

impl Refusal {
    pub fn as_str(self) -> &'static str {
        match self {
            Refusal::BadFrame => "bad_frame",
            Refusal::InferenceFailed => "inference_failed",
            Refusal::NonFiniteHeatmap => "non_finite_heatmap",
        }
    }
}

/// The stages of one step, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Resize,
    Segment,
    Measure,
    Localise,
    Track,
    Control,
}

/// Told by [`Pipeline::step_marked`] when each stage of a step ends (and once when the step
/// begins): the edge that calls the core measures time with it; the core itself reads no clock.
pub trait StageMarks {
    /// The step begins.
    fn begin(&mut self) {}
    /// `stage` has just ended.
    fn end(&mut self, stage: Stage);
}

/// No marks: a step that nobody times.
pub struct NoMarks;

impl StageMarks for NoMarks {
    fn end(&mut self, _: Stage) {}
}

/// Time spent in each stage of one step, microseconds (wall clock, measured by the caller: for
/// profiling only, never for control).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageTimes {
    pub resize: f64,
    pub segment: f64,
    pub measure: f64,
    pub localise: f64,
    pub track: f64,
    pub control: f64,
    pub total: f64,
}

impl StageTimes {
    pub const NAMES: [&'static str; 7] = ["resize", "segment", "measure", "localise", "track", "control", "total"];
    pub fn values(&self) -> [f64; 7] {
        [self.resize, self.segment, self.measure, self.localise, self.track, self.control, self.total]
    }
}

/// Everything one step computed. Units and frames in the field names.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StepRecord {
    /// Frame timestamp, s.
    pub t_s: f64,
    /// Frame index from the source.
    pub frame: u64,
    /// The follower's [roll, pitch] (rad) from the frame, by which the fix was de-rotated;
    /// `None` when the frame carried none (or a non-finite one): the fix stays in the body frame.
    pub attitude_rad: Option<[f64; 2]>,
    /// A fix from this frame was accepted by the filter (or started a track), in full or for
    /// its bearing alone.
    pub detected: bool,
    /// The fix updated the filter by its bearing alone: its full 3-D fix was gated (its range
    /// disagreed with the track), the point on its line of sight at the track's range was not.
    pub bearing_only: bool,
    /// The track was dropped at the end of this frame: a larger blob had outgrown its blob, or
    /// its fixes were gated, for `measure.reacquire_after_s` on balance
    /// ([`crate::measure::Reacquire`]); the next frame starts a track on the largest blob.
    pub reacquired: bool,
    /// Set when the frame was refused (command zero).
    pub refusal: Option<Refusal>,
    /// Set when the frame gave no usable fix.
    pub rejection: Option<Rejection>,
    /// The blob measured in the heatmap (zero when refused).
    pub blob: Blob,
    /// Pixels of the largest other blob, when it is larger than the measured one: in `"track"`
    /// mode, a rival passed over for the track's prediction; None otherwise.
    pub rival_px: Option<usize>,
    /// Features of that blob (soft mass, hysteresis area, bounding box, moments, border
    /// distance), whether or not it passed the gates; None when it was empty or the frame was
    /// refused. Reported only: nothing in the chain reads them.
    pub blob_features: Option<BlobFeatures>,
    /// Raw fix, camera frame (x right, y down, z forward), m.
    pub leader_cam_m: Option<Vector3<f64>>,
    /// Which estimator gave the raw fix its range: the model's fitted range model, or range
    /// from area with the blob area gain; None when there is no raw fix.
    pub range_source: Option<RangeEstimator>,
    /// The raw fix's relative range std (1 sigma, fraction of the range) that its covariance
    /// was built with, before the `track.min_std_m` floor: the fit's spread / 2 for a fitted
    /// range, `track.range_std_frac` for range from area; None when there is no raw fix.
    pub range_std_frac: Option<f64>,
    /// Raw fix, body frame FRD (the level, yaw-only frame when `attitude_rad` is set), m.
    pub leader_meas_body_m: Option<Vector3<f64>>,
    /// Squared Mahalanobis distance of the fix, when it reached the filter's gate (of the full
    /// 3-D fix, for a bearing-only update too).
    pub mahalanobis_sq: Option<f64>,
    /// Filtered leader position, body FRD, m (when tracking or coasting).
    pub leader_body_m: Option<Vector3<f64>>,
    /// Filtered leader velocity, body FRD, m/s.
    pub leader_vel_body_mps: Option<Vector3<f64>>,
    pub track: TrackState,
    /// Formation setpoint, body FRD, m.
    pub setpoint_body_m: Option<Vector3<f64>>,
    /// Velocity command, body FRD (forward, right, down), m/s. Always finite, |v| <= limit.
    pub cmd_body_mps: Vector3<f64>,
}

impl StepRecord {
    /// Whether the command is non-zero.
    pub fn commanding(&self) -> bool {
        self.cmd_body_mps != Vector3::zeros()
    }
}

/// Why a pipeline could not be built.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Segment(#[from] SegmentError),
    #[error("the segmenter takes {got:?} (w, h) but the config says {want:?} (inference.input_width/input_height)")]
    SizeMismatch { got: (usize, usize), want: (usize, usize) },
}

/// The flight core.
pub struct Pipeline {
    resizer: AreaResizer,
    segmenter: Box<dyn Segmenter>,
    measure_cfg: MeasureConfig,
    /// Label and flood-fill buffers of `measure.blob = "largest"`, sized for the model input.
    blob_finder: BlobFinder,
    /// Whether a larger blob has outgrown the track's ("track" mode's false-lock breaker).
    reacquire: Reacquire,
    camera: CameraModel,
    /// The fitted range model in force (config `"model"` and the model declares one); None:
    /// range from area.
    range_model: Option<RangeModel>,
    tracker: Tracker,
    controller: Controller,
    track_cfg: TrackConfig,
    input: Vec<f32>,
    heatmap: Vec<f32>,
    record: StepRecord,
}

/// What the filter is offered for one blob; see [`locate`].
struct Located {
    fix: Fix,
    /// The leader position in the filter's frame (level when the attitude is known, else body), m.
    filter_m: Vector3<f64>,
    /// The camera's position in that frame (the origin of the fix's line of sight), m.
    camera_m: Vector3<f64>,
    /// Its covariance in that frame, or why the fix is refused.
    cov: Result<Matrix3<f64>, Rejection>,
}

/// Takes a camera-frame fix `cam_m` to the filter, with `level` (level_from_body of the
/// follower's attitude) when known, and `range_std_frac` its relative range std (None: the
/// config's). The range is refused outside [track.min_range_m, track.max_range_m], and beyond
/// `usable_max_range_m` (the acquisition limit while no track is confirmed). One definition for
/// the chosen blob and for the blobs "track" mode scores.
fn locate(
    camera: &CameraModel,
    track: &TrackConfig,
    usable_max_range_m: f64,
    cam_m: Vector3<f64>,
    range_std_frac: Option<f64>,
    level: Option<&Matrix3<f64>>,
) -> Located {
    let fix = Fix { cam_m, body_m: camera.to_body(&cam_m) };
    let z = fix.cam_m.z;
    let cov = if z < track.min_range_m || z > track.max_range_m {
        Err(Rejection::RangeOutOfBounds)
    } else if z > usable_max_range_m {
        Err(Rejection::BeyondAcquireRange)
    } else {
        let c = camera.measurement_cov(&fix.cam_m, track, range_std_frac);
        Ok(level.map_or(c, |r| r * c * r.transpose()))
    };
    let to_filter = |v: Vector3<f64>| level.map_or(v, |r| r * v);
    Located { fix, filter_m: to_filter(fix.body_m), camera_m: to_filter(camera.offset_body_m), cov }
}

/// What the core is built from: the validated sections of the config file that it reads
/// (the loader, `Config::core`, lends them).
#[derive(Debug, Clone, Copy)]
pub struct CoreParams<'a> {
    /// The folder relative paths resolve against.
    pub base_dir: &'a std::path::Path,
    pub camera: &'a CameraConfig,
    pub leader: &'a LeaderConfig,
    pub inference: &'a InferenceConfig,
    pub measure: &'a MeasureConfig,
    pub track: &'a TrackConfig,
    pub control: &'a ControlConfig,
}

impl Pipeline {
    /// Builds the core with the ONNX Runtime segmenter named by `cfg.inference`.
    pub fn new(cfg: CoreParams<'_>) -> Result<Self, PipelineError> {
        let seg = OrtSegmenter::new(cfg.inference, cfg.base_dir)?;
        Self::with_segmenter_params(cfg, Box::new(seg))
    }

    /// Builds the core around any segmenter of the configured input size.
    pub fn with_segmenter_params(cfg: CoreParams<'_>, segmenter: Box<dyn Segmenter>) -> Result<Self, PipelineError> {
        let want = (cfg.inference.input_width, cfg.inference.input_height);
        let got = segmenter.input_size();
        if got != want {
            return Err(PipelineError::SizeMismatch { got, want });
        }
        let (w, h) = want;
        let (gain, source) = crate::segment::blob_area_gain(cfg.inference.blob_area_gain, segmenter.as_ref());
        let source = match source {
            GainSource::Config => "config",
            GainSource::Model => "model",
            GainSource::Default => "default",
        };
        tracing::info!(gain, source, "blob area gain (range from area divides the blob area by it)");
        let (range_model, range_source) = crate::segment::range_model(cfg.inference.range_model, segmenter.as_ref());
        match range_source {
            RangeModelSource::Model => tracing::info!(
                estimator = "fitted",
                source = "model",
                key = if cfg.inference.range_model == crate::range::RangeModelMode::ModelGreenscreen {
                    crate::segment::GREENSCREEN_RANGE_MODEL_KEY
                } else {
                    RANGE_MODEL_KEY
                },
                "range from the model's fitted range model (silhouette pixels from the blob's features, without the blob area gain; \
                 range from area with the gain only where the fit gives nothing, and for \"track\" blob association)"
            ),
            RangeModelSource::ConfigArea => tracing::info!(
                estimator = "area",
                source = "config",
                "range from area with the blob area gain (inference.range_model = \"area\")"
            ),
            RangeModelSource::ModelHasNone => tracing::info!(
                estimator = "area",
                source = "default",
                "range from area with the blob area gain (the model declares no fitted range model)"
            ),
        }
        Ok(Self {
            resizer: AreaResizer::new(w, h),
            segmenter,
            measure_cfg: cfg.measure.clone(),
            blob_finder: BlobFinder::new(w, h),
            reacquire: Reacquire::default(),
            camera: CameraModel::new(w, h, cfg.camera, cfg.leader).with_blob_area_gain(gain),
            range_model,
            tracker: Tracker::new(cfg.track.clone()),
            controller: Controller::new(cfg.control.clone()),
            track_cfg: cfg.track.clone(),
            input: vec![0.0; w * h],
            heatmap: vec![0.0; w * h],
            record: StepRecord::default(),
        })
    }

    /// Model input size (w, h).
    pub fn input_size(&self) -> (usize, usize) {
        self.resizer.out_size()
    }
    /// The last model input (luma / 255, row-major).
    pub fn model_input(&self) -> &[f32] {
        &self.input
    }
    /// The last heatmap (raw network output, row-major).
    pub fn heatmap(&self) -> &[f32] {
        &self.heatmap
    }
    /// The last record.
    pub fn record(&self) -> &StepRecord {
        &self.record
    }
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }
    /// The fitted range model in force, if any (see the module notes).
    pub fn range_model(&self) -> Option<&RangeModel> {
        self.range_model.as_ref()
    }
    pub fn threshold(&self) -> f32 {
        self.measure_cfg.threshold
    }

    /// Refuses a frame that is not a valid `FrameRef` (for sources that hand raw buffers): the
    /// filter still advances to `t_s` if it is finite, and the command is zero.
    pub fn refuse(&mut self, t_s: f64, frame: u64, refusal: Refusal) -> &StepRecord {
        let t = if t_s.is_finite() { t_s } else { self.record.t_s };
        self.begin(t, frame);
        self.record.refusal = Some(refusal);
        self.finish_track(t, None);
        self.record.cmd_body_mps = Vector3::zeros();
        self.record.setpoint_body_m = None;
        &self.record
    }

    fn begin(&mut self, t_s: f64, frame: u64) {
        let r = &mut self.record;
        r.t_s = t_s;
        r.frame = frame;
        r.attitude_rad = None;
        r.detected = false;
        r.bearing_only = false;
        r.reacquired = false;
        r.refusal = None;
        r.rejection = None;
        r.blob = Blob::default();
        r.rival_px = None;
        r.blob_features = None;
        r.leader_cam_m = None;
        r.range_source = None;
        r.range_std_frac = None;
        r.leader_meas_body_m = None;
        r.mahalanobis_sq = None;
        r.leader_body_m = None;
        r.leader_vel_body_mps = None;
        r.setpoint_body_m = None;
        r.cmd_body_mps = Vector3::zeros();
    }

    /// The farthest fix the tracker may take now: `track.max_range_m` while it holds a
    /// confirmed track, `track.acquire_max_range_m` while it has none (a new track starts
    /// only within it).
    fn usable_max_range_m(&self) -> f64 {
        if self.tracker.state().has_estimate() {
            self.track_cfg.max_range_m
        } else {
            self.track_cfg.acquire_max_range_m
        }
    }

    /// Weighs this frame's evidence for the track it started with (when it started with one)
    /// and drops the track when a larger blob has outgrown it ([`Reacquire`]): the record then
    /// says `searching`, with no estimate, and the next frame measures the largest blob.
    fn weigh_track(&mut self, t: f64, held_track: bool) {
        if !held_track {
            self.reacquire.reset();
            return;
        }
        let r = &self.record;
        let gated = r.rejection == Some(Rejection::Gated);
        let evidence = TrackEvidence::of_frame(
            r.blob.pixels,
            r.rival_px,
            r.detected,
            gated,
            self.measure_cfg.reacquire.area_ratio,
        );
        if self.reacquire.observe(t, evidence, &self.measure_cfg.reacquire) {
            tracing::info!(
                frame = r.frame,
                blob_px = r.blob.pixels,
                rival_px = r.rival_px,
                "the track's blob has been outgrown or gated for measure.reacquire_after_s; track dropped, the largest blob is measured next"
            );
            // The next frame has no track, so weigh_track resets the evidence then.
            self.tracker.reset();
            let r = &mut self.record;
            r.reacquired = true;
            r.track = self.tracker.state();
            r.leader_body_m = None;
            r.leader_vel_body_mps = None;
        }
    }

    /// Runs the tracker with a fix (or none) and records its outcome.
    fn finish_track(&mut self, t: f64, fix: Option<Observation>) {
        let outcome = self.tracker.step(t, fix);
        let r = &mut self.record;
        match outcome {
            FixOutcome::Initialised => r.detected = true,
            FixOutcome::Accepted { mahalanobis_sq } => {
                r.detected = true;
                r.mahalanobis_sq = Some(mahalanobis_sq);
            }
            FixOutcome::BearingOnly { mahalanobis_sq } => {
                r.detected = true;
                r.bearing_only = true;
                r.mahalanobis_sq = Some(mahalanobis_sq);
            }
            FixOutcome::Gated { mahalanobis_sq } => {
                r.rejection = Some(Rejection::Gated);
                r.mahalanobis_sq = Some(mahalanobis_sq);
            }
            FixOutcome::None => {}
        }
        r.track = self.tracker.state();
        r.leader_body_m = self.tracker.position();
        r.leader_vel_body_mps = self.tracker.velocity();
    }

    /// One frame through the whole chain.
    pub fn step(&mut self, frame: FrameRef<'_>) -> &StepRecord {
        self.step_marked(frame, &mut NoMarks)
    }

    /// [`Pipeline::step`], telling `marks` where each stage ends.
    pub fn step_marked(&mut self, frame: FrameRef<'_>, marks: &mut impl StageMarks) -> &StepRecord {
        marks.begin();
        let t = frame.t_s();
        self.begin(t, frame.index());
        let attitude = frame.attitude_rad().filter(|a| a.iter().all(|v| v.is_finite()));
        self.record.attitude_rad = attitude;

        self.resizer.resize(&frame, &mut self.input);
        marks.end(Stage::Resize);

        let seg = self.segmenter.segment(&self.input, &mut self.heatmap);
        marks.end(Stage::Segment);
        if let Err(e) = seg {
            tracing::warn!(frame = frame.index(), error = %e, "inference failed; frame refused, command zero");
            self.record.refusal = Some(Refusal::InferenceFailed);
        }

        // Into the level, yaw-only frame when the frame carries the follower's attitude (a 3x3 on
        // the stack: nothing allocated); the range limit of this frame's tracker state.
        let level = attitude.map(|[roll, pitch]| level_from_body(roll, pitch));
        let max_range_m = self.usable_max_range_m();
        let mut fix = None;
        let mut held_track = false;
        if self.record.refusal.is_none() {
            // "track" mode: score each blob by where it would put the leader against the
            // track's prediction (`locate`, as for the chosen blob below). The track is
            // predicted once per frame, and only when there is one.
            let prediction = match self.measure_cfg.blob {
                crate::measure::BlobMode::Track => self.tracker.prediction_at(t),
                _ => None,
            };
            let (camera, track_cfg) = (&self.camera, &self.track_cfg);
            let n_px = self.heatmap.len() as f64;
            let cost = |c: &crate::measure::Component| {
                let prediction = prediction.as_ref()?;
                let cam_m = camera.camera_point(c.centroid_px, c.pixels as f64 / n_px, level.as_ref())?;
                let l = locate(camera, track_cfg, max_range_m, cam_m, None, level.as_ref());
                prediction.gated_distance_sq(&l.filter_m, &l.cov.ok()?)
            };
            // The pixels the leader should cover where the track predicts it (filter frame ->
            // body -> camera): the cap on what `measure.track_join_gap_px` may join.
            let expected_px = prediction.as_ref().and_then(|p| {
                let body = level.as_ref().map_or(p.position_m, |r| r.transpose() * p.position_m);
                let cam = camera.to_camera(&body);
                (cam.z > track_cfg.min_range_m).then(|| camera.leader_pixels(&cam, level.as_ref()))
            });
            let measured = self.blob_finder.measure_preferring(&self.heatmap, &self.measure_cfg, expected_px, cost);
            self.record.rival_px = self.blob_finder.larger_rival_px();
            held_track = prediction.is_some();
            self.record.blob_features = self.blob_finder.features();
            match measured {
                Measurement::NonFinite { index } => {
                    tracing::warn!(frame = frame.index(), index, "heatmap holds NaN/Inf; frame refused, command zero");
                    self.record.refusal = Some(Refusal::NonFiniteHeatmap);
                }
                Measurement::TooSmall(b) => {
                    self.record.blob = b;
                    self.record.rejection = Some(Rejection::TooSmall);
                }
                Measurement::TooLarge(b) => {
                    self.record.blob = b;
                    self.record.rejection = Some(Rejection::TooLarge);
                }
                Measurement::Detected(b) => {
                    self.record.blob = b;
                    fix = b.centroid_px.map(|c| (c, b.area_frac));
                }
            }
        }
        marks.end(Stage::Measure);

        let mut body_fix = None;
        if let Some((c, a)) = fix {
            // The fitted range model on the blob's features when one is in force and gives a
            // position; range from area otherwise.
            let fitted = self.range_model.as_ref().zip(self.record.blob_features.as_ref()).and_then(|(m, f)| {
                let cam_m = self.camera.camera_point_from_silhouette(c, m.silhouette_px(f)?, level.as_ref())?;
                Some((cam_m, RangeEstimator::Fitted, m.log_spread(f) / 2.0))
            });
            let ranged = fitted.or_else(|| {
                let cam_m = self.camera.camera_point(c, a, level.as_ref())?;
                Some((cam_m, RangeEstimator::Area, self.track_cfg.range_std_frac))
            });
            if let Some((cam_m, source, range_std_frac)) = ranged {
                let l = locate(&self.camera, &self.track_cfg, max_range_m, cam_m, Some(range_std_frac), level.as_ref());
                self.record.leader_cam_m = Some(l.fix.cam_m);
                self.record.leader_meas_body_m = Some(l.filter_m);
                self.record.range_source = Some(source);
                self.record.range_std_frac = Some(range_std_frac);
                match l.cov {
                    Ok(r) => body_fix = Some(Observation::new(l.filter_m, r).seen_from(l.camera_m)),
                    Err(rejection) => self.record.rejection = Some(rejection),
                }
            }
        }
        marks.end(Stage::Localise);

        self.finish_track(t, body_fix);
        self.weigh_track(t, held_track);
        marks.end(Stage::Track);

        if self.record.refusal.is_none() {
            let out = self.controller.update(self.record.track, self.record.leader_body_m);
            self.record.setpoint_body_m = out.setpoint_body_m;
            self.record.cmd_body_mps = out.cmd_body_mps;
        }
        marks.end(Stage::Control);
        &self.record
    }

    /// Forgets the track (for a source restart).
    pub fn reset_track(&mut self) {
        self.tracker.reset();
        self.reacquire.reset();
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::config::Config;
    use std::path::Path;

    /// heatmap = luma / 255: a bright disc in the frame is the leader, exactly.
    pub(crate) struct Identity(pub(crate) usize, pub(crate) usize);
    impl Segmenter for Identity {
        fn input_size(&self) -> (usize, usize) {
            (self.0, self.1)
        }
        fn segment(&mut self, input: &[f32], heatmap: &mut [f32]) -> Result<(), SegmentError> {
            heatmap.copy_from_slice(input);
            Ok(())
        }
    }

    /// The core with the default config around [`Identity`].
    pub(crate) fn pipeline() -> Pipeline {
        pipeline_with(Config::defaults(Path::new("/")))
    }

    fn pipeline_with(cfg: Config) -> Pipeline {
        let (w, h) = (cfg.inference.input_width, cfg.inference.input_height);
        Pipeline::with_segmenter(&cfg, Box::new(Identity(w, h))).unwrap()
    }

    /// A dark frame with the leader, at `body` (body frame FRD, m), drawn as a disc of the
    /// pixels it covers there (level in the body frame).
    fn frame_with_leader(p: &Pipeline, body: &Vector3<f64>) -> Vec<u8> {
        frame_with_level_leader(p, body, None)
    }

    /// The same, for a leader level in the frame `level` (level_from_body) turns body into.
    fn frame_with_level_leader(p: &Pipeline, body: &Vector3<f64>, level: Option<&Matrix3<f64>>) -> Vec<u8> {
        let cam = p.camera();
        let (w, h) = (cam.width, cam.height);
        let c = cam.to_camera(body);
        let [u, v] = cam.project(&c);
        let r2 = cam.leader_pixels(&c, level) / std::f64::consts::PI;
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                if (x - u).powi(2) + (y - v).powi(2) <= r2 {
                    240
                } else {
                    60
                }
            })
            .collect()
    }

    #[test]
    fn a_pitched_camera_sees_a_level_leader_lower_and_de_rotation_gives_the_level_position_back() {
        // The leader 3 m ahead, a little right, level with the follower; the follower pitched
        // up 0.15 rad and rolled right 0.1 rad (as when braking in a turn).
        let (roll, pitch) = (0.1, 0.15);
        let level = Vector3::new(3.0, 0.2, 0.0);
        let body = level_from_body(roll, pitch).transpose() * level;
        assert!(body.z > 0.4, "pitched up, the level leader is below the body x axis: {body}");

        let mut p = pipeline();
        let (w, h) = p.input_size();
        let luma = frame_with_level_leader(&p, &body, Some(&level_from_body(roll, pitch)));

        // Without an attitude: lower in the image, and the fix says "below" (z > 0, FRD).
        let r = p.step(FrameRef::new(&luma, w, h, 0.0, 0).unwrap()).clone();
        let [_, cy] = r.blob.centroid_px.unwrap();
        assert!(cy > h as f64 / 2.0 + 5.0, "centroid row {cy} of {h}");
        let raw = r.leader_meas_body_m.unwrap();
        assert!(raw.z > 0.35, "{raw}");
        assert_eq!(r.attitude_rad, None);

        // With it: the level position (depth from area is good to a few per cent; the bearing,
        // hence the height, to a fraction of a pixel).
        let mut p = pipeline();
        let r = p.step(FrameRef::new(&luma, w, h, 0.0, 0).unwrap().with_attitude(Some([roll, pitch]))).clone();
        assert_eq!(r.attitude_rad, Some([roll, pitch]));
        let m = r.leader_meas_body_m.unwrap();
        assert!((m - level).norm() < 0.15 && m.z.abs() < 0.03, "de-rotated {m}, level {level}");
        // Same camera-frame fix either way: only the frame it is expressed in changed.
        let level = level_from_body(roll, pitch);
        assert_eq!(
            r.leader_cam_m,
            Some(p.camera().camera_point(r.blob.centroid_px.unwrap(), r.blob.area_frac, Some(&level)).unwrap())
        );
        assert!(r.detected, "the level fix reached the filter");
    }

    #[test]
    fn a_new_track_starts_only_within_the_acquisition_range_and_a_held_one_is_kept_beyond_it() {
        let cfg = Config::defaults(Path::new("/"));
        assert_eq!(cfg.track.acquire_max_range_m, 5.0, "the default");
        let mut p = pipeline();
        let (w, h) = p.input_size();
        // A leader-sized blob 6 m away, from the start: never a track, never a command.
        let far = frame_with_leader(&p, &Vector3::new(6.0, 0.0, 0.0));
        for k in 0..10 {
            let r = p.step(FrameRef::new(&far, w, h, k as f64 / 24.0, k as u64).unwrap()).clone();
            assert_eq!(r.rejection, Some(Rejection::BeyondAcquireRange), "frame {k}");
            assert!(!r.detected && r.track == TrackState::Searching && r.cmd_body_mps == Vector3::zeros());
            assert!((r.leader_cam_m.unwrap().z - 6.0).abs() < 0.5, "the raw fix is still recorded");
        }
        // Acquired at 4 m, then followed as it drifts out to 6 m at 0.5 m/s.
        let mut p = pipeline();
        let n = 96;
        for k in 0..=n {
            let x = 4.0 + 2.0 * k as f64 / n as f64;
            let luma = frame_with_leader(&p, &Vector3::new(x, 0.0, 0.0));
            let r = p.step(FrameRef::new(&luma, w, h, k as f64 / 24.0, k as u64).unwrap()).clone();
            if k >= 3 {
                assert!(
                    r.detected && r.track == TrackState::Tracking,
                    "frame {k} at {x} m: {:?} {:?}",
                    r.track,
                    r.rejection
                );
            }
            if k == n {
                assert!((r.leader_body_m.unwrap().x - 6.0).abs() < 0.5, "{:?}", r.leader_body_m);
            }
        }
    }

    #[test]
    fn track_mode_stays_on_the_leader_when_a_larger_blob_appears_elsewhere() {
        use crate::measure::BlobMode;
        let cfg = Config::defaults(Path::new("/"));
        assert_eq!(cfg.measure.blob, BlobMode::Track, "the default");
        let mut largest_cfg = cfg.clone();
        largest_cfg.measure.blob = BlobMode::Largest;
        let (mut track, mut largest) = (pipeline_with(cfg), pipeline_with(largest_cfg));
        let (w, h) = track.input_size();
        let body = Vector3::new(3.0, 0.3, 0.0);
        let clean = frame_with_leader(&track, &body);
        let leader_px = clean.iter().filter(|&&v| v == 240).count();
        // A 12x12 patch in the top-left corner: far larger than the leader, far from it.
        let mut cluttered = clean.clone();
        for j in 2..14 {
            for i in 2..14 {
                cluttered[j * w + i] = 250;
            }
        }
        for k in 0..10u64 {
            let luma = if k < 5 { &clean } else { &cluttered };
            let t = k as f64 / 24.0;
            let rt = track.step(FrameRef::new(luma, w, h, t, k).unwrap()).clone();
            let rl = largest.step(FrameRef::new(luma, w, h, t, k).unwrap()).clone();
            if k >= 5 {
                // "track": the leader's blob, accepted; "largest": the patch, gated.
                assert_eq!(rt.blob.pixels, leader_px, "frame {k}");
                assert!(rt.detected && rt.track == TrackState::Tracking, "frame {k}: {rt:?}");
                assert_eq!(rl.blob.pixels, 144, "frame {k}");
                assert_eq!(rl.rejection, Some(Rejection::Gated), "frame {k}: {rl:?}");
                assert_eq!(rl.track, TrackState::Coasting, "frame {k}");
            } else {
                assert_eq!((rt.blob, rt.track), (rl.blob, rl.track), "frame {k}: the same while there is one blob");
            }
        }
    }

    #[test]
    fn a_track_held_on_a_small_blob_lets_go_of_it_when_a_larger_one_outgrows_it() {
        // The track starts on a far, small blob (4 m); from frame 10 a blob four times its
        // size (2 m away, well off to the side) is in every frame too. "track" keeps the small
        // one while it is in the gate; re-acquisition drops it after reacquire_after_s (0.5 s
        // by default) and starts a track on the larger blob.
        let cfg = Config::defaults(Path::new("/"));
        assert_eq!((cfg.measure.reacquire.after_s, cfg.measure.reacquire.area_ratio), (0.5, 1.5), "the defaults");
        let mut off_cfg = cfg.clone();
        off_cfg.measure.reacquire = crate::measure::ReacquireConfig::OFF;
        let (mut on, mut off) = (pipeline_with(cfg.clone()), pipeline_with(off_cfg));
        let (w, h) = on.input_size();
        let small = frame_with_leader(&on, &Vector3::new(4.0, -0.9, 0.0));
        let large = frame_with_leader(&on, &Vector3::new(2.0, 0.5, 0.0));
        let (small_px, large_px) = [&small, &large].map(|f| f.iter().filter(|&&v| v == 240).count()).into();
        assert!(large_px as f64 >= 1.5 * small_px as f64, "{small_px} {large_px}");
        let both: Vec<u8> = small.iter().zip(&large).map(|(&a, &b)| a.max(b)).collect();
        let fps = 32.0; // frame times exact in binary: the 0.5 s is reached exactly
        let (mut dropped_at, mut on_large_at) = (None, None);
        for k in 0..90u64 {
            let luma = if k < 10 { &small } else { &both };
            let t = k as f64 / fps;
            let ro = on.step(FrameRef::new(luma, w, h, t, k).unwrap()).clone();
            let rf = off.step(FrameRef::new(luma, w, h, t, k).unwrap()).clone();
            // Without re-acquisition the track keeps the small blob, the larger one its rival.
            assert_eq!(rf.blob.pixels, small_px, "frame {k}: {rf:?}");
            assert!(!rf.reacquired);
            if k >= 10 {
                assert_eq!(rf.rival_px, Some(large_px), "frame {k}");
            }
            if ro.reacquired {
                assert_eq!(dropped_at, None, "dropped once, at frame {k}");
                dropped_at = Some(k);
                assert_eq!(ro.track, TrackState::Searching, "{ro:?}");
                assert!(ro.leader_body_m.is_none() && !ro.commanding(), "no estimate, no command: {ro:?}");
            }
            match dropped_at {
                None => assert_eq!(ro.blob.pixels, small_px, "frame {k}: {ro:?}"),
                Some(d) if k > d => {
                    assert_eq!(ro.blob.pixels, large_px, "frame {k}: the larger blob, measured after the drop");
                    assert_eq!(ro.rival_px, None);
                    if ro.track == TrackState::Tracking && on_large_at.is_none() {
                        on_large_at = Some(k);
                    }
                }
                Some(_) => {}
            }
        }
        // Frame 10 is the first to disagree and weighs its 1/32 s: the 16th, frame 25, makes 0.5 s.
        let dropped_at = dropped_at.expect("the track was dropped");
        assert_eq!(dropped_at, 10 + (0.5 * fps) as u64 - 1, "dropped at frame {dropped_at}");
        // The new track confirms as any does, then tracks the larger blob.
        let confirm = cfg.track.confirm_fixes as u64;
        assert_eq!(on_large_at, Some(dropped_at + confirm), "tracking the larger blob from frame {on_large_at:?}");
        let last = on.step(FrameRef::new(&both, w, h, 3.0, 90).unwrap()).clone();
        let body = last.leader_body_m.expect("a track");
        assert!((body - Vector3::new(2.0, 0.5, 0.0)).norm() < 0.3, "{body}");
    }

    #[test]
    fn clutter_away_from_the_leader_drags_the_all_centroid_but_not_the_largest_blob() {
        use crate::measure::BlobMode;
        let body = Vector3::new(3.0, 0.1, 0.05);
        let mut cfg = Config::defaults(Path::new("/"));
        cfg.measure.blob = BlobMode::Largest;
        let mut largest = pipeline_with(cfg.clone());
        cfg.measure.blob = BlobMode::All;
        let mut all = pipeline_with(cfg);
        let (w, h) = largest.input_size();
        let clean = frame_with_leader(&largest, &body);
        // A 3x3 bright patch in the top-left corner, far from the leader.
        let mut cluttered = clean.clone();
        for j in 2..5 {
            for i in 2..5 {
                cluttered[j * w + i] = 250;
            }
        }
        let step = |p: &mut Pipeline, luma: &[u8]| p.step(FrameRef::new(luma, w, h, 0.0, 0).unwrap()).blob;
        let (lc, lx) = (step(&mut largest, &clean), step(&mut largest, &cluttered));
        let (ac, ax) = (step(&mut all, &clean), step(&mut all, &cluttered));
        // One component: both modes agree on the clean frame.
        assert_eq!(lc, ac);
        assert!(lc.pixels > 40, "{lc:?}");
        // The clutter is ignored by "largest", bit for bit ...
        assert_eq!(lx, lc);
        // ... and counted by "all": 9 more pixels and a centroid pulled several pixels away.
        assert_eq!(ax.pixels, ac.pixels + 9);
        let ([x0, y0], [x1, y1]) = (ac.centroid_px.unwrap(), ax.centroid_px.unwrap());
        assert!((x1 - x0).hypot(y1 - y0) > 3.0, "{ac:?} -> {ax:?}");
    }

    #[test]
    fn the_record_carries_the_blob_features_and_none_without_a_blob() {
        let mut p = pipeline();
        let (w, h) = p.input_size();
        let luma = frame_with_leader(&p, &Vector3::new(3.0, 0.2, 0.1));
        let r = p.step(FrameRef::new(&luma, w, h, 0.0, 0).unwrap()).clone();
        let f = r.blob_features.expect("a blob has features");
        assert_eq!(f.area_px, r.blob.pixels);
        assert!(f.area_px > 40 && f.hysteresis_px == f.area_px, "{f:?}");
        // A disc: as wide as tall, round moments, clear of the border.
        assert!(f.bbox_w_px.abs_diff(f.bbox_h_px) <= 1 && f.bbox_w_px * f.bbox_h_px >= f.area_px, "{f:?}");
        assert!(f.major_std_px - f.minor_std_px < 0.2 && f.border_px > 0, "{f:?}");
        // The dark frame's heatmap is 60/255 everywhere: no blob, no features, and the last
        // frame's are not kept.
        let dark = vec![60u8; w * h];
        let r = p.step(FrameRef::new(&dark, w, h, 0.1, 1).unwrap());
        assert_eq!((r.rejection, r.blob_features), (Some(Rejection::TooSmall), None));
        p.step(FrameRef::new(&luma, w, h, 0.2, 2).unwrap());
        let r = p.refuse(0.3, 3, Refusal::BadFrame);
        assert_eq!(r.blob_features, None);
    }

    #[test]
    fn a_non_finite_attitude_is_ignored() {
        let mut p = pipeline();
        let (w, h) = p.input_size();
        let luma = frame_with_leader(&p, &Vector3::new(3.0, 0.0, 0.3));
        let plain = p.step(FrameRef::new(&luma, w, h, 0.0, 0).unwrap()).leader_meas_body_m;
        let mut p = pipeline();
        let r = p.step(FrameRef::new(&luma, w, h, 0.0, 0).unwrap().with_attitude(Some([f64::NAN, 0.1])));
        assert_eq!(r.attitude_rad, None);
        assert_eq!(r.leader_meas_body_m, plain);
    }

    /// The identity segmenter, declaring a blob area gain and a fitted range model.
    struct Declaring {
        gain: Option<f64>,
        range: Option<RangeModel>,
    }
    impl Segmenter for Declaring {
        fn input_size(&self) -> (usize, usize) {
            (96, 72)
        }
        fn segment(&mut self, input: &[f32], heatmap: &mut [f32]) -> Result<(), SegmentError> {
            heatmap.copy_from_slice(input);
            Ok(())
        }
        fn blob_area_gain(&self) -> Option<f64> {
            self.gain
        }
        fn range_model(&self) -> Option<RangeModel> {
            self.range
        }
    }

    /// A range model on the blob area alone: n_sil = exp(intercept) area_px.
    fn area_only(intercept: f64, base: f64) -> RangeModel {
        RangeModel {
            intercept,
            coef: [1.0, 0.0, 0.0, 0.0, 0.0],
            spread_base: base,
            spread_per_sqrt_px: 0.0,
            spread_border: 0.0,
        }
    }

    #[test]
    fn a_fitted_range_model_ranges_the_blob_and_the_record_says_so() {
        use crate::range::RangeModelMode;
        let body = Vector3::new(3.0, 0.2, 0.1);
        // The fix of the first frame, for a segmenter declaring `gain` and `range`.
        let first = |gain: Option<f64>, range: Option<RangeModel>, mode: RangeModelMode| {
            let mut cfg = Config::defaults(Path::new("/"));
            cfg.inference.range_model = mode;
            let mut p = Pipeline::with_segmenter(&cfg, Box::new(Declaring { gain, range })).unwrap();
            let luma = frame_with_leader(&p, &body);
            let (w, h) = p.input_size();
            let r = p.step(FrameRef::new(&luma, w, h, 0.0, 0).unwrap()).clone();
            assert!(r.detected, "{r:?}");
            (p.range_model().copied(), r)
        };
        // The gain model as a fit (g = 0.5: coef [1, 0, 0, 0, 0], intercept -ln g) ranges exactly
        // as range from area with that gain.
        let gain_fit = area_only(2f64.ln(), 0.0);
        let (held, area) = first(Some(0.5), None, RangeModelMode::Model);
        assert_eq!((held, area.range_source, area.range_std_frac), (None, Some(RangeEstimator::Area), Some(0.15)));
        let (held, fitted) = first(Some(0.5), Some(gain_fit), RangeModelMode::Model);
        assert_eq!(
            (held, fitted.range_source, fitted.range_std_frac),
            (Some(gain_fit), Some(RangeEstimator::Fitted), Some(0.0))
        );
        let (a, f) = (area.leader_cam_m.unwrap(), fitted.leader_cam_m.unwrap());
        assert!((a - f).norm() < 1e-9 * a.norm(), "{a} vs {f}");
        assert!((f.z - 3.0).abs() < 0.15, "{f}");
        // "area" flies range from area whatever the model declares.
        let (held, bench) = first(Some(0.5), Some(gain_fit), RangeModelMode::Area);
        assert_eq!(
            (held, bench.range_source, bench.range_std_frac, bench.leader_cam_m),
            (None, Some(RangeEstimator::Area), Some(0.15), area.leader_cam_m)
        );
        // The fit, not the gain, sets the range: four times the silhouette is half the range
        // (at the same bearing), and the spread is the fix's range std, halved.
        let (_, quarter) = first(Some(0.5), Some(area_only(8f64.ln(), 0.1)), RangeModelMode::Model);
        let q = quarter.leader_cam_m.unwrap();
        assert!((q - a * 0.5).norm() < 1e-9, "{q} vs {a}");
        assert_eq!((quarter.range_source, quarter.range_std_frac), (Some(RangeEstimator::Fitted), Some(0.05)));
        // A fit that gives nothing for the blob (here: an overflowing prediction) falls back to
        // range from area.
        let huge = RangeModel { intercept: 50.0, coef: [50.0; 5], ..gain_fit };
        let (_, fallback) = first(Some(0.5), Some(huge), RangeModelMode::Model);
        assert_eq!(
            (fallback.range_source, fallback.range_std_frac, fallback.leader_cam_m),
            (Some(RangeEstimator::Area), Some(0.15), area.leader_cam_m)
        );
        // No blob, no range estimate.
        let declaring = Declaring { gain: None, range: Some(gain_fit) };
        let mut p = Pipeline::with_segmenter(&Config::defaults(Path::new("/")), Box::new(declaring)).unwrap();
        let r = p.step(FrameRef::new(&[60u8; 96 * 72], 96, 72, 0.0, 0).unwrap());
        assert_eq!((r.range_source, r.range_std_frac), (None, None));
    }

    #[test]
    fn a_blob_whose_range_disagrees_with_the_track_updates_it_by_its_bearing() {
        let mut p = pipeline();
        let (w, h) = p.input_size();
        let body = Vector3::new(3.0, 0.2, 0.1);
        let luma = frame_with_leader(&p, &body);
        for k in 0..12u64 {
            let r = p.step(FrameRef::new(&luma, w, h, k as f64 / 24.0, k).unwrap());
            assert!(!r.bearing_only);
        }
        assert_eq!(p.record().track, TrackState::Tracking);
        let before = p.record().leader_body_m.unwrap();
        // The same bearing, four times the pixels: range from area says half the range.
        let near = frame_with_leader(&p, &(body * 0.5));
        let r = p.step(FrameRef::new(&near, w, h, 0.5, 12).unwrap()).clone();
        assert!((r.leader_cam_m.unwrap().z - 1.5).abs() < 0.1, "{r:?}");
        assert!(r.detected && r.bearing_only && r.rejection.is_none(), "{r:?}");
        assert!(r.mahalanobis_sq.unwrap() > p.track_cfg.gate_mahalanobis_sq, "the full fix's d^2: {r:?}");
        assert_eq!(r.track, TrackState::Tracking);
        // The track keeps its range.
        let after = r.leader_body_m.unwrap();
        assert!((after.norm() / before.norm() - 1.0).abs() < 0.03, "{before} -> {after}");
        let mut line = Vec::new();
        crate::telemetry::write_record(&mut line, &r).unwrap();
        let line = String::from_utf8(line).unwrap();
        assert!(line.contains("\"detected\":true,\"bearing_only\":true,"), "{line}");
        // The next full fix is a full update again.
        let r = p.step(FrameRef::new(&luma, w, h, 0.5 + 1.0 / 24.0, 13).unwrap());
        assert!(r.detected && !r.bearing_only, "{r:?}");
    }
}
