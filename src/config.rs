//! Configuration: `config/follower.toml`, parsed in two layers.
//!
//! 1. A raw layer ([`RawConfig`] and one `Raw*` struct per TOML section) mirrors the file with
//!    serde. Every struct has `#[serde(deny_unknown_fields)]`, so a misspelt key is an error
//!    rather than a silently ignored setting, and `#[serde(default)]`, so a section or key left
//!    out takes its documented default.
//! 2. [`RawConfig::validate`] turns it once into typed values ([`Config`]), checking every
//!    number (finite, positive where a size, limits not inverted). Errors name the key
//!    (`camera.hfov_deg`). Nothing downstream looks a setting up by string.
//!
//! Relative paths in the file (`inference.model`, `inference.onnxruntime_library`) resolve
//! against the parent of the folder holding the config file: for `config/follower.toml` that is
//! the repository root, so the same file works from any current directory.
//!
//! Other sections (the live edges: `[source]`, `[link]`, `[failsafe]`, `[recorder]`) are added
//! to [`RawConfig`] and [`Config`] at the places marked below; each owns its raw struct and its
//! `validate()` in its own module.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

// The core modules own their validated sections; this loader builds them (and re-exports them
// for its users). No core module depends on this one (tests/module_graph.rs).
pub use crate::control::ControlConfig;
use crate::localise::ELEVATION_KNOTS;
pub use crate::localise::{mount_rotation, CameraConfig, LeaderConfig};
pub use crate::measure::MeasureConfig;
use crate::measure::{BlobMode, ReacquireConfig};
use crate::range::RangeModelMode;
pub use crate::segment::{InferenceConfig, BLOB_AREA_GAIN_RANGE};
pub use crate::track::TrackConfig;

/// A configuration error; the message names the offending key where there is one.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config file {path} is not valid: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config key `{key}`: {message}")]
    Invalid { key: String, message: String },
}

impl ConfigError {
    /// An invalid value for `key`.
    pub fn invalid(key: impl Into<String>, message: impl fmt::Display) -> Self {
        ConfigError::Invalid { key: key.into(), message: message.to_string() }
    }
}

// Validation: the checks are `crate::validate`'s, the same for every section.
use crate::validate::{finite, finite3, in_range, non_negative, ordered, positive, Invalid};

impl From<Invalid> for ConfigError {
    fn from(e: Invalid) -> Self {
        ConfigError::Invalid { key: e.key, message: e.message }
    }
}

// ---------------------------------------------------------------------------------------------
// Raw layer: mirrors the TOML file. Defaults here are the documented defaults.
// ---------------------------------------------------------------------------------------------

/// The whole file. Sections are optional; keys inside are optional (defaults apply).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawConfig {
    pub camera: RawCamera,
    pub leader: RawLeader,
    pub inference: RawInference,
    pub measure: RawMeasure,
    pub track: RawTrack,
    pub control: RawControl,
    // -- Live-flight sections (issue 4) go here: source, link, failsafe, recorder. --
    // Each is validated by its own module when `follower fly` starts.
    pub source: crate::camera::SourceConfig,
    pub link: crate::link::LinkConfig,
    pub failsafe: crate::failsafe::FailsafeConfig,
    pub recorder: crate::recorder::RecorderConfig,
}

/// `[camera]`: intrinsics (as seen in the model-input image) and mounting on the airframe.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawCamera {
    /// Horizontal field of view, degrees (default 37).
    pub hfov_deg: f64,
    /// Vertical field of view, degrees (default 28).
    pub vfov_deg: f64,
    /// Camera mount roll about body x (forward), degrees (default 0).
    pub mount_roll_deg: f64,
    /// Camera mount pitch about body y (right), degrees, positive tilts the camera up (default 0).
    pub mount_pitch_deg: f64,
    /// Camera mount yaw about body z (down), degrees, positive turns it right (default 0).
    pub mount_yaw_deg: f64,
    /// Camera optical centre in the body frame (FRD), metres (default [0, 0, 0]).
    pub offset_body_m: [f64; 3],
}

impl Default for RawCamera {
    fn default() -> Self {
        Self {
            hfov_deg: 37.0,
            vfov_deg: 28.0,
            mount_roll_deg: 0.0,
            mount_pitch_deg: 0.0,
            mount_yaw_deg: 0.0,
            offset_body_m: [0.0; 3],
        }
    }
}

/// `[leader]`: the assumed size of the leader, which sets range from apparent area.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawLeader {
    /// Leader width seen from behind, metres (default 0.50).
    pub width_m: f64,
    /// Leader height seen from behind, metres (default 0.15).
    pub height_m: f64,
    /// Fraction of the width x height box the level leader's silhouette covers from behind
    /// (default 0.344, what `python -m followerml fill` reports for the procedural airframe; (0, 1]).
    pub silhouette_fill: f64,
    /// Growth of the apparent area per unit |q_r| (seen from the side), where (q_f, q_r, q_d) is the
    /// ray to the leader in the follower's level frame (else body frame), forward-right-down, m^2
    /// (default 0.0088, the procedural airframe; at least 0).
    pub side_area_m2: f64,
    /// Growth of the apparent area per unit q_d of that ray when it points down (the leader
    /// below, seen from above: the propeller discs), m^2 (default 0.093, the procedural
    /// airframe; at least 0).
    pub top_area_m2: f64,
    /// The same when the ray points up (the leader above, seen from below: discs, arms and
    /// landing gear), m^2 (default 0.115, the procedural airframe; at least 0).
    pub bottom_area_m2: f64,
    /// The linear model's correction factor at elevations q_d / |q_f| = -0.2, -0.15, ..., 0.2
    /// (nine values in (0, 4]; linear between them, the end values beyond; default the
    /// procedural airframe's, all 1 for the linear model alone).
    pub elevation_gain: Vec<f64>,
}

/// `leader.elevation_gain`: nine finite factors in (0, 4].
fn elevation_gain(key: &str, v: &[f64]) -> Result<[f64; ELEVATION_KNOTS.len()], Invalid> {
    let gain: [f64; ELEVATION_KNOTS.len()] = v.try_into().map_err(|_| {
        let n = ELEVATION_KNOTS.len();
        Invalid::new(key, format!("must hold {n} values (elevations -0.2 to 0.2 by 0.05), got {}", v.len()))
    })?;
    for g in gain {
        if !(g.is_finite() && g > 0.0 && g <= 4.0) {
            return Err(Invalid::new(key, format!("each value must be in (0, 4], got {g}")));
        }
    }
    Ok(gain)
}

/// The procedural airframe's elevation gain (`followerml fill`).
pub const PROCEDURAL_ELEVATION_GAIN: [f64; ELEVATION_KNOTS.len()] =
    [0.933, 1.089, 1.068, 1.033, 1.024, 0.865, 0.948, 1.008, 1.05];

impl Default for RawLeader {
    fn default() -> Self {
        Self {
            width_m: 0.50,
            height_m: 0.15,
            silhouette_fill: 0.344,
            side_area_m2: 0.0088,
            top_area_m2: 0.093,
            bottom_area_m2: 0.115,
            elevation_gain: PROCEDURAL_ELEVATION_GAIN.to_vec(),
        }
    }
}

/// `[inference]`: the segmentation model and the ONNX Runtime library.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawInference {
    /// ONNX model file (default "models/follower_siamese_96x72.onnx").
    pub model: String,
    /// ONNX Runtime shared library; empty = discover (ORT_DYLIB_PATH, the project's .venv,
    /// then the system's libonnxruntime.so.1). Default "".
    pub onnxruntime_library: String,
    /// Model input tensor name (default "frame").
    pub input_name: String,
    /// Model output tensor name (default "heatmap").
    pub output_name: String,
    /// Model input width, pixels (default 96).
    pub input_width: u32,
    /// Model input height, pixels (default 72).
    pub input_height: u32,
    /// ONNX Runtime intra-op threads; 1 runs all compute on the calling thread (default 1).
    pub intra_threads: u32,
    /// CPUs the thread running the flight core is pinned to (`sched_setaffinity`), e.g. `[4]`
    /// for a big core of a big.LITTLE board; empty (default) leaves it to the scheduler.
    pub cpu_affinity: Vec<u32>,
    /// The model's blob area gain: thresholded blob area / the leader's true silhouette area.
    /// `"model"` (default) reads it from the model file's metadata
    /// (`follower.blob_area_gain`, written by the export) and takes 1.0 when the file has none;
    /// a number in [0.05, 20] overrides it. Range from area divides the blob area by it.
    pub blob_area_gain: RawGain,
    /// Which range estimator flies: `"area"` (default) range from area with the blob area gain;
    /// `"model"` the model file's fitted range model
    /// (metadata `follower.range_model`, [`crate::range::RangeModel`]) when it has one, else
    /// range from area with the blob area gain; `"model_greenscreen"` the same with the range
    /// model fitted on the authors' real quadcopter (`follower.range_model_greenscreen`).
    pub range_model: String,
}

/// A number, or the word `"model"`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum RawGain {
    Number(f64),
    Word(String),
}

impl Default for RawInference {
    fn default() -> Self {
        Self {
            model: "models/follower_siamese_96x72.onnx".into(),
            onnxruntime_library: String::new(),
            input_name: "frame".into(),
            output_name: "heatmap".into(),
            input_width: 96,
            input_height: 72,
            intra_threads: 1,
            cpu_affinity: Vec::new(),
            blob_area_gain: RawGain::Word("model".into()),
            range_model: RangeModelMode::default().as_str().into(),
        }
    }
}

/// `[measure]`: from heatmap to blob (eqs. 6-9).
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawMeasure {
    /// Threshold h_m on P = min(H, 1) (default 0.85, in (0, 1]).
    pub threshold: f64,
    /// A blob of fewer pixels than this is "no detection", pixels (default 6).
    pub min_area_px: u32,
    /// A larger area fraction than this is "no detection" (something covers the lens),
    /// fraction of the image (default 0.5, in (0, 1]). Counts every pixel above threshold,
    /// whatever `blob` is.
    pub max_area_frac: f64,
    /// Which thresholded pixels make the blob: `"all"` (every pixel above threshold, the
    /// paper's eqs. 6-9), `"largest"` (only the largest 8-connected component; ties: the
    /// larger mass) or `"track"` (while a track is held, the component nearest its prediction
    /// inside the tracker's gate; otherwise the largest). See [`crate::measure::BlobMode`] and
    /// the default in `config/follower.toml`.
    pub blob: String,
    /// Low threshold h_low of the hysteresis blob in the blob features (telemetry only; it
    /// changes no measurement): the chosen blob grown 8-connected through P >= h_low
    /// (in (0, threshold]; when absent, 0.5 or the threshold if that is lower). See
    /// [`crate::measure::BlobFeatures`].
    pub hysteresis_threshold: Option<f64>,
    /// Thresholded pixels this many pixels apart (or closer) belong to one group: 0 is
    /// 8-connected; 1 joins groups separated by a one-pixel gap (a leader whose arms, body and
    /// propellers the threshold cuts apart). 0..=3 (default 0).
    pub join_gap_px: u32,
    /// In "track" mode, while a track predicts the leader: thresholded groups up to this many
    /// pixels from the chosen one join it while the joined blob covers at most 1.5 times the
    /// pixels the leader should cover at the predicted position. 0..=3 (default 2).
    pub track_join_gap_px: u32,
    /// In "track" mode: after this long (s) with a blob at least `reacquire_area_ratio` times
    /// the track's on every frame, the track lets go of its blob and restarts on that one
    /// ([`crate::measure::Reacquire`]); 0 turns it off. >= 0 (default in `config/follower.toml`).
    pub reacquire_after_s: f64,
    /// How much larger (pixels over pixels) that blob must be, >= 1.
    pub reacquire_area_ratio: f64,
}

/// `measure.hysteresis_threshold` when the file leaves it out (or the threshold, if lower).
pub const DEFAULT_HYSTERESIS: f64 = 0.5;

/// `measure.reacquire_after_s` and `measure.reacquire_area_ratio` when the file leaves them out.
pub const DEFAULT_REACQUIRE: ReacquireConfig = ReacquireConfig { after_s: 0.5, area_ratio: 1.5 };

impl Default for RawMeasure {
    fn default() -> Self {
        Self {
            threshold: 0.85,
            min_area_px: 6,
            max_area_frac: 0.5,
            blob: BlobMode::default().as_str().into(),
            hysteresis_threshold: None,
            join_gap_px: 0,
            track_join_gap_px: 2,
            reacquire_after_s: DEFAULT_REACQUIRE.after_s,
            reacquire_area_ratio: DEFAULT_REACQUIRE.area_ratio,
        }
    }
}

/// `[track]`: the constant-velocity Kalman filter.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawTrack {
    /// Nearest plausible range (camera depth), metres; nearer fixes are refused (default 0.3).
    pub min_range_m: f64,
    /// Farthest plausible range, metres; farther fixes are refused (default 12).
    pub max_range_m: f64,
    /// Farthest range at which a new track may start, metres: without a confirmed track,
    /// farther fixes are refused (default 5; in (min_range_m, max_range_m]).
    pub acquire_max_range_m: f64,
    /// White-noise acceleration of the relative motion, m/s^2 standard deviation (default 1.5).
    pub accel_std_mps2: f64,
    /// Bearing noise of the centroid, pixels standard deviation (default 2.5).
    pub centroid_std_px: f64,
    /// Range-from-area noise, as a fraction of range (1 sigma; default 0.15); a fix ranged by a
    /// fitted range model takes the fit's spread instead.
    pub range_std_frac: f64,
    /// Floor on any measurement standard deviation, metres (default 0.02).
    pub min_std_m: f64,
    /// Velocity uncertainty when a track starts, m/s standard deviation (default 1.0).
    pub init_velocity_std_mps: f64,
    /// Mahalanobis gate: squared distance above which a fix is an outlier (default 16.27,
    /// chi-square 3 dof at 99.9 %); a fix outside it may still update the track by its bearing
    /// alone (see [`crate::track`]).
    pub gate_mahalanobis_sq: f64,
    /// Coast this long without an accepted fix, then declare the track lost, seconds
    /// (default 1.0).
    pub lost_after_s: f64,
    /// Fixes gated out on every frame for this long (bearing-only updates included) restart the
    /// track on the latest one (the leader reappeared elsewhere), seconds (default 0.25; below
    /// lost_after_s).
    pub reinit_after_s: f64,
    /// Consecutive accepted fixes a new track needs before the controller acts on it
    /// (default 3; at least 1). One frame of clutter then never moves the drone.
    pub confirm_fixes: u32,
}

impl Default for RawTrack {
    fn default() -> Self {
        Self {
            min_range_m: 0.3,
            max_range_m: 12.0,
            acquire_max_range_m: 5.0,
            accel_std_mps2: 1.5,
            centroid_std_px: 2.5,
            range_std_frac: 0.15,
            min_std_m: 0.02,
            init_velocity_std_mps: 1.0,
            gate_mahalanobis_sq: 16.27,
            lost_after_s: 1.0,
            reinit_after_s: 0.25,
            confirm_fixes: 3,
        }
    }
}

/// `[control]`: formation setpoint and velocity law.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawControl {
    /// Where the follower should be relative to the leader, body FRD, metres
    /// (default [-2.0, 0.0, 0.0]: 2 m behind, same height).
    pub formation_offset_m: [f64; 3],
    /// Gain k of the attractive potential U = k/2 |x - s|^2, 1/s (default 0.5).
    pub gain_per_s: f64,
    /// Diameter of the dead zone around the setpoint, metres (default 0.16).
    pub dead_zone_diameter_m: f64,
    /// Speed limit (norm of the command), m/s (default 0.2).
    pub max_speed_mps: f64,
}

impl Default for RawControl {
    fn default() -> Self {
        Self { formation_offset_m: [-2.0, 0.0, 0.0], gain_per_s: 0.5, dead_zone_diameter_m: 0.16, max_speed_mps: 0.2 }
    }
}

// ---------------------------------------------------------------------------------------------
// Typed layer.
// ---------------------------------------------------------------------------------------------

/// The validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Folder that relative paths resolve against (the config file's folder's parent).
    pub base_dir: PathBuf,
    pub camera: CameraConfig,
    pub leader: LeaderConfig,
    pub inference: InferenceConfig,
    pub measure: MeasureConfig,
    pub track: TrackConfig,
    pub control: ControlConfig,
    // -- Live-flight sections (issue 4) go here: source, link, failsafe, recorder. --
    /// The raw file as read, for sections validated by their own modules.
    pub raw: RawConfig,
}

fn resolve(base: &Path, p: &str) -> PathBuf {
    let p = Path::new(p);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

impl RawConfig {
    /// Parse TOML text; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse { path: origin.to_path_buf(), message: e.to_string() })
    }

    /// Validate into typed values; relative paths resolve against `base_dir`.
    pub fn validate(self, base_dir: &Path) -> Result<Config, ConfigError> {
        let c = &self.camera;
        let hfov = in_range("camera.hfov_deg", c.hfov_deg, 1.0, 170.0)?;
        let vfov = in_range("camera.vfov_deg", c.vfov_deg, 1.0, 170.0)?;
        let roll = in_range("camera.mount_roll_deg", c.mount_roll_deg, -180.0, 180.0)?;
        let pitch = in_range("camera.mount_pitch_deg", c.mount_pitch_deg, -90.0, 90.0)?;
        let yaw = in_range("camera.mount_yaw_deg", c.mount_yaw_deg, -180.0, 180.0)?;
        let camera = CameraConfig {
            hfov_rad: hfov.to_radians(),
            vfov_rad: vfov.to_radians(),
            body_from_camera: mount_rotation(roll.to_radians(), pitch.to_radians(), yaw.to_radians()),
            offset_body_m: finite3("camera.offset_body_m", c.offset_body_m)?,
        };

        let l = &self.leader;
        let leader = LeaderConfig {
            width_m: positive("leader.width_m", l.width_m)?,
            height_m: positive("leader.height_m", l.height_m)?,
            silhouette_fill: positive("leader.silhouette_fill", l.silhouette_fill)?,
            side_area_m2: non_negative("leader.side_area_m2", l.side_area_m2)?,
            top_area_m2: non_negative("leader.top_area_m2", l.top_area_m2)?,
            bottom_area_m2: non_negative("leader.bottom_area_m2", l.bottom_area_m2)?,
            elevation_gain: elevation_gain("leader.elevation_gain", &l.elevation_gain)?,
        };
        if leader.silhouette_fill > 1.0 {
            return Err(ConfigError::invalid(
                "leader.silhouette_fill",
                format!("must be in (0, 1], got {}", leader.silhouette_fill),
            ));
        }

        let i = &self.inference;
        if i.model.trim().is_empty() {
            return Err(ConfigError::invalid("inference.model", "must name an ONNX file"));
        }
        for (key, name) in [("inference.input_name", &i.input_name), ("inference.output_name", &i.output_name)] {
            if name.is_empty() {
                return Err(ConfigError::invalid(key, "must not be empty"));
            }
        }
        for (key, v) in [("inference.input_width", i.input_width), ("inference.input_height", i.input_height)] {
            if !(8..=4096).contains(&v) {
                return Err(ConfigError::invalid(key, format!("must be in [8, 4096] pixels, got {v}")));
            }
        }
        if !(1..=64).contains(&i.intra_threads) {
            return Err(ConfigError::invalid(
                "inference.intra_threads",
                format!("must be in [1, 64], got {}", i.intra_threads),
            ));
        }
        let inference = InferenceConfig {
            model: resolve(base_dir, &i.model),
            onnxruntime_library: if i.onnxruntime_library.trim().is_empty() {
                None
            } else {
                Some(resolve(base_dir, &i.onnxruntime_library))
            },
            input_name: i.input_name.clone(),
            output_name: i.output_name.clone(),
            input_width: i.input_width as usize,
            input_height: i.input_height as usize,
            intra_threads: i.intra_threads as usize,
            cpu_affinity: crate::affinity::validate_cpu_list(&i.cpu_affinity)
                .map_err(|m| ConfigError::invalid("inference.cpu_affinity", m))?,
            blob_area_gain: match &i.blob_area_gain {
                RawGain::Word(w) if w == "model" => None,
                RawGain::Word(w) => {
                    return Err(ConfigError::invalid(
                        "inference.blob_area_gain",
                        format!("expected \"model\" or a number, got \"{w}\""),
                    ))
                }
                RawGain::Number(g) => {
                    Some(in_range("inference.blob_area_gain", *g, BLOB_AREA_GAIN_RANGE.0, BLOB_AREA_GAIN_RANGE.1)?)
                }
            },
            range_model: RangeModelMode::from_name(&i.range_model).ok_or_else(|| {
                let want = RangeModelMode::NAMES.map(|n| format!("\"{n}\"")).join(" or ");
                ConfigError::invalid(
                    "inference.range_model",
                    format!("unknown variant \"{}\", expected {want}", i.range_model),
                )
            })?,
        };

        let m = &self.measure;
        let threshold = finite("measure.threshold", m.threshold)?;
        if !(threshold > 0.0 && threshold <= 1.0) {
            return Err(ConfigError::invalid("measure.threshold", format!("must be in (0, 1], got {threshold}")));
        }
        let max_area_frac = positive("measure.max_area_frac", m.max_area_frac)?;
        if max_area_frac > 1.0 {
            return Err(ConfigError::invalid(
                "measure.max_area_frac",
                format!("must be in (0, 1], got {max_area_frac}"),
            ));
        }
        if m.min_area_px == 0 {
            return Err(ConfigError::invalid("measure.min_area_px", "must be >= 1 pixel"));
        }
        let pixels = (inference.input_width * inference.input_height) as f64;
        ordered(
            "measure.min_area_px",
            m.min_area_px as f64,
            "measure.max_area_frac (in pixels)",
            max_area_frac * pixels,
        )?;
        let blob = BlobMode::from_name(&m.blob).ok_or_else(|| {
            let want = BlobMode::NAMES.map(|n| format!("\"{n}\"")).join(" or ");
            ConfigError::invalid("measure.blob", format!("unknown variant \"{}\", expected {want}", m.blob))
        })?;
        let hysteresis_threshold = finite(
            "measure.hysteresis_threshold",
            m.hysteresis_threshold.unwrap_or(DEFAULT_HYSTERESIS.min(threshold)),
        )?;
        // Checked as the f32 the finder compares with too (a tiny positive f64 rounds to 0).
        if !(hysteresis_threshold > 0.0 && hysteresis_threshold as f32 > 0.0 && hysteresis_threshold <= threshold) {
            return Err(ConfigError::invalid(
                "measure.hysteresis_threshold",
                format!("must be in (0, measure.threshold = {threshold}], got {hysteresis_threshold}"),
            ));
        }
        let join_gap_px = crate::validate::int_in_range("measure.join_gap_px", m.join_gap_px, 0, 3)? as usize;
        let track_join_gap_px =
            crate::validate::int_in_range("measure.track_join_gap_px", m.track_join_gap_px, 0, 3)? as usize;
        let reacquire = ReacquireConfig {
            after_s: non_negative("measure.reacquire_after_s", m.reacquire_after_s)?,
            area_ratio: in_range("measure.reacquire_area_ratio", m.reacquire_area_ratio, 1.0, 100.0)?,
        };
        let measure = MeasureConfig {
            join_gap_px,
            track_join_gap_px,
            reacquire,
            threshold: threshold as f32,
            min_area_px: m.min_area_px as usize,
            max_area_frac,
            blob,
            hysteresis_threshold: hysteresis_threshold as f32,
        };

        let t = &self.track;
        let track = TrackConfig {
            min_range_m: positive("track.min_range_m", t.min_range_m)?,
            max_range_m: positive("track.max_range_m", t.max_range_m)?,
            acquire_max_range_m: positive("track.acquire_max_range_m", t.acquire_max_range_m)?,
            accel_std_mps2: positive("track.accel_std_mps2", t.accel_std_mps2)?,
            centroid_std_px: positive("track.centroid_std_px", t.centroid_std_px)?,
            range_std_frac: positive("track.range_std_frac", t.range_std_frac)?,
            min_std_m: positive("track.min_std_m", t.min_std_m)?,
            init_velocity_std_mps: positive("track.init_velocity_std_mps", t.init_velocity_std_mps)?,
            gate_mahalanobis_sq: positive("track.gate_mahalanobis_sq", t.gate_mahalanobis_sq)?,
            lost_after_s: positive("track.lost_after_s", t.lost_after_s)?,
            reinit_after_s: positive("track.reinit_after_s", t.reinit_after_s)?,
            confirm_fixes: if t.confirm_fixes >= 1 {
                t.confirm_fixes
            } else {
                return Err(ConfigError::invalid("track.confirm_fixes", "must be at least 1"));
            },
        };
        ordered("track.min_range_m", track.min_range_m, "track.max_range_m", track.max_range_m)?;
        ordered("track.min_range_m", track.min_range_m, "track.acquire_max_range_m", track.acquire_max_range_m)?;
        if track.acquire_max_range_m > track.max_range_m {
            return Err(ConfigError::invalid(
                "track.acquire_max_range_m",
                format!("must be at most track.max_range_m ({}), got {}", track.max_range_m, track.acquire_max_range_m),
            ));
        }
        ordered("track.reinit_after_s", track.reinit_after_s, "track.lost_after_s", track.lost_after_s)?;

        let k = &self.control;
        let control = ControlConfig {
            formation_offset_m: finite3("control.formation_offset_m", k.formation_offset_m)?,
            gain_per_s: positive("control.gain_per_s", k.gain_per_s)?,
            dead_zone_radius_m: non_negative("control.dead_zone_diameter_m", k.dead_zone_diameter_m)? / 2.0,
            max_speed_mps: positive("control.max_speed_mps", k.max_speed_mps)?,
        };

        Ok(Config { base_dir: base_dir.to_path_buf(), camera, leader, inference, measure, track, control, raw: self })
    }
}

impl Config {
    /// The sections the flight core is built from.
    pub fn core(&self) -> crate::pipeline::CoreParams<'_> {
        crate::pipeline::CoreParams {
            base_dir: &self.base_dir,
            camera: &self.camera,
            leader: &self.leader,
            inference: &self.inference,
            measure: &self.measure,
            track: &self.track,
            control: &self.control,
        }
    }

    /// Read and validate a config file. Relative paths in it resolve against the parent of the
    /// file's folder (the repository root for `config/follower.toml`).
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|e| ConfigError::Read { path: path.to_path_buf(), source: e })?;
        Self::from_toml_str(&text, path)
    }

    /// Parse and validate TOML text as if it were read from `origin`.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Config, ConfigError> {
        RawConfig::from_toml_str(text, origin)?.validate(&base_dir_for(origin))
    }

    /// The defaults, with relative paths resolved against `base_dir`.
    pub fn defaults(base_dir: &Path) -> Config {
        RawConfig::default().validate(base_dir).expect("the built-in defaults are valid")
    }
}

/// The folder relative paths resolve against: the parent of the config file's folder.
pub fn base_dir_for(config_path: &Path) -> PathBuf {
    let abs = if config_path.is_absolute() {
        config_path.to_path_buf()
    } else {
        std::env::current_dir().map(|d| d.join(config_path)).unwrap_or_else(|_| config_path.to_path_buf())
    };
    let folder = abs.parent().map(Path::to_path_buf).unwrap_or_default();
    folder.parent().map(Path::to_path_buf).unwrap_or(folder)
}

/// `config/follower.toml` in the current folder or above the executable.
pub fn default_config_path() -> Option<PathBuf> {
    let rel = Path::new("config").join("follower.toml");
    let mut dirs: Vec<PathBuf> = std::env::current_dir().ok().into_iter().collect();
    if let Ok(exe) = std::env::current_exe() {
        dirs.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    dirs.into_iter().map(|d| d.join(&rel)).find(|p| p.is_file())
}

/// The flags every subcommand shares, resolved once, the same way for all (issue 14.5):
/// `--config` (default: [`default_config_path`], else the built-in defaults relative to the
/// current folder) and `--model` (overrides `inference.model`, relative to the current folder).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SharedArgs {
    /// Config file (default: config/follower.toml of the repository).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// ONNX model, overriding `inference.model` (relative to the current folder).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

/// Where a resolved config came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ConfigOrigin {
    /// This file (`--config`, or the repository's `config/follower.toml`).
    File(PathBuf),
    /// No file: the built-in defaults.
    Defaults,
}

impl SharedArgs {
    /// The validated config these flags name, with the `--model` override applied.
    pub fn resolve(&self) -> Result<(Config, ConfigOrigin), ResolveError> {
        let (mut cfg, origin) = match self.config.clone().or_else(default_config_path) {
            Some(p) => (Config::load(&p)?, ConfigOrigin::File(p)),
            None => {
                let cwd = std::env::current_dir().map_err(ResolveError::NoCurrentDir)?;
                (Config::defaults(&cwd), ConfigOrigin::Defaults)
            }
        };
        if let Some(m) = &self.model {
            cfg.inference.model = std::env::current_dir().map(|d| d.join(m)).unwrap_or_else(|_| m.clone());
        }
        Ok((cfg, origin))
    }
}

/// Why [`SharedArgs::resolve`] found no config.
#[derive(Debug, thiserror::Error)]
pub enum ResolveError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("no current folder: {0}")]
    NoCurrentDir(std::io::Error),
}

// The core is built from its own parameter structs (`Pipeline::new`); these build it from a
// whole config, for its callers' convenience, here at the top where the config lives.
impl crate::pipeline::Pipeline {
    /// Builds the core with the ONNX Runtime segmenter named by the config.
    pub fn from_config(cfg: &Config) -> Result<Self, crate::pipeline::PipelineError> {
        Self::new(cfg.core())
    }

    /// Builds the core around any segmenter of the configured input size.
    pub fn with_segmenter(
        cfg: &Config,
        segmenter: Box<dyn crate::segment::Segmenter>,
    ) -> Result<Self, crate::pipeline::PipelineError> {
        Self::with_segmenter_params(cfg.core(), segmenter)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::from_toml_str(text, Path::new("/repo/config/follower.toml"))
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    #[test]
    fn empty_file_gives_the_defaults() {
        let c = parse("").unwrap();
        assert_eq!(c.inference.model, Path::new("/repo/models/follower_siamese_96x72.onnx"));
        assert_eq!(c.control.formation_offset_m, Vector3::new(-2.0, 0.0, 0.0));
        assert!((c.control.dead_zone_radius_m - 0.08).abs() < 1e-12);
        assert_eq!(c.measure.threshold, 0.85);
        assert_eq!(c.measure.blob, BlobMode::Track);
        assert_eq!(c.measure.hysteresis_threshold, 0.5);
    }

    #[test]
    fn measure_blob_takes_all_or_largest_and_names_the_key_otherwise() {
        assert_eq!(parse("[measure]\nblob = \"all\"\n").unwrap().measure.blob, BlobMode::All);
        assert_eq!(parse("[measure]\nblob = \"largest\"\n").unwrap().measure.blob, BlobMode::Largest);
        assert_eq!(parse("[measure]\nblob = \"track\"\n").unwrap().measure.blob, BlobMode::Track);
        for bad in ["\"biggest\"", "\"Largest\"", "\"\""] {
            let e = err(&format!("[measure]\nblob = {bad}\n"));
            assert!(
                e.contains("measure.blob")
                    && e.contains("unknown variant")
                    && e.contains("\"all\" or \"largest\" or \"track\""),
                "{e}"
            );
        }
        let e = err("[measure]\nblob = 1\n");
        assert!(e.contains("blob"), "{e}");
    }

    #[test]
    fn measure_join_gap_is_0_to_3_pixels() {
        assert_eq!(parse("").unwrap().measure.join_gap_px, 0, "the default: 8-connected");
        assert_eq!(parse("[measure]\njoin_gap_px = 1\n").unwrap().measure.join_gap_px, 1);
        let e = err("[measure]\njoin_gap_px = 4\n");
        assert!(e.contains("measure.join_gap_px") && e.contains("[0, 3]"), "{e}");
        assert!(err("[measure]\njoin_gap_px = -1\n").contains("join_gap_px"));
        let r = parse("").unwrap().measure.reacquire;
        assert_eq!(r, DEFAULT_REACQUIRE, "the default");
        let r = parse("[measure]\nreacquire_after_s = 0\nreacquire_area_ratio = 1\n").unwrap().measure.reacquire;
        assert_eq!((r.after_s, r.area_ratio), (0.0, 1.0), "off, and any larger rival");
        for (key, bad) in [("reacquire_after_s", "-0.1"), ("reacquire_after_s", "nan"), ("reacquire_area_ratio", "0.9")]
        {
            let e = err(&format!("[measure]\n{key} = {bad}\n"));
            assert!(e.contains(&format!("measure.{key}")), "{key} = {bad}: {e}");
        }
        assert_eq!(parse("").unwrap().measure.track_join_gap_px, 2, "the default");
        assert_eq!(parse("[measure]\ntrack_join_gap_px = 0\n").unwrap().measure.track_join_gap_px, 0, "off");
        assert_eq!(parse("[measure]\ntrack_join_gap_px = 2\n").unwrap().measure.track_join_gap_px, 2);
        let e = err("[measure]\ntrack_join_gap_px = 4\n");
        assert!(e.contains("measure.track_join_gap_px") && e.contains("[0, 3]"), "{e}");
    }

    #[test]
    fn inference_range_model_takes_model_or_area_and_names_the_key_otherwise() {
        assert_eq!(parse("").unwrap().inference.range_model, RangeModelMode::Area, "the default");
        assert_eq!(
            parse("[inference]\nrange_model = \"model\"\n").unwrap().inference.range_model,
            RangeModelMode::Model
        );
        assert_eq!(parse("[inference]\nrange_model = \"area\"\n").unwrap().inference.range_model, RangeModelMode::Area);
        assert_eq!(
            parse("[inference]\nrange_model = \"model_greenscreen\"\n").unwrap().inference.range_model,
            RangeModelMode::ModelGreenscreen
        );
        for bad in ["\"fitted\"", "\"Model\"", "\"\""] {
            let e = err(&format!("[inference]\nrange_model = {bad}\n"));
            assert!(
                e.contains("inference.range_model")
                    && e.contains("unknown variant")
                    && e.contains("\"model\" or \"model_greenscreen\" or \"area\""),
                "{bad}: {e}"
            );
        }
        for bad in ["1", "true", "[\"model\"]"] {
            let e = err(&format!("[inference]\nrange_model = {bad}\n"));
            assert!(e.contains("range_model"), "{bad}: {e}");
        }
    }

    #[test]
    fn the_shipped_config_file_is_valid_and_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/follower.toml");
        let c = Config::load(&path).unwrap();
        let d = Config::defaults(Path::new(env!("CARGO_MANIFEST_DIR")));
        assert_eq!(format!("{:?}", c.raw.camera), format!("{:?}", d.raw.camera));
        assert_eq!(format!("{:?}", c.raw.leader), format!("{:?}", d.raw.leader));
        assert_eq!(format!("{:?}", c.raw.inference), format!("{:?}", d.raw.inference));
        // Validated: the file sets measure.hysteresis_threshold, the defaults derive it (the same 0.5).
        assert_eq!(format!("{:?}", c.measure), format!("{:?}", d.measure));
        assert_eq!(format!("{:?}", c.raw.track), format!("{:?}", d.raw.track));
        assert_eq!(format!("{:?}", c.raw.control), format!("{:?}", d.raw.control));
        assert_eq!(c.inference.model, d.inference.model);
    }

    #[test]
    fn unknown_keys_are_errors_naming_the_key() {
        let e = err("[camera]\nhfov_degs = 40\n");
        assert!(e.contains("hfov_degs"), "{e}");
        let e = err("[cameras]\n");
        assert!(e.contains("cameras"), "{e}");
    }

    #[test]
    fn nan_negative_and_inverted_limits_are_errors_naming_the_key() {
        assert!(err("[camera]\nhfov_deg = nan\n").contains("camera.hfov_deg"));
        assert!(err("[leader]\nwidth_m = -0.5\n").contains("leader.width_m"));
        assert!(err("[leader]\nsilhouette_fill = 1.5\n").contains("leader.silhouette_fill"));
        assert!(err("[track]\nmin_range_m = 5.0\nmax_range_m = 2.0\n").contains("track.min_range_m"));
        assert!(err("[track]\nreinit_after_s = 2.0\n").contains("track.reinit_after_s"));
        assert!(err("[track]\nconfirm_fixes = 0\n").contains("track.confirm_fixes"));
        assert!(err("[track]\nacquire_max_range_m = 20.0\n").contains("track.acquire_max_range_m"));
        assert!(err("[track]\nacquire_max_range_m = 0.2\n").contains("track.acquire_max_range_m"));
        assert!(err("[leader]\ntop_area_m2 = -0.1\n").contains("leader.top_area_m2"));
        assert!(err("[leader]\nbottom_area_m2 = -0.1\n").contains("leader.bottom_area_m2"));
        assert!(err("[leader]\nelevation_gain = [1.0, 1.0]\n").contains("leader.elevation_gain"));
        assert!(err("[leader]\nelevation_gain = [1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0]\n")
            .contains("leader.elevation_gain"));
        assert!(err("[leader]\nelevation_gain = [1.0, 1.0, 1.0, 1.0, nan, 1.0, 1.0, 1.0, 1.0]\n")
            .contains("leader.elevation_gain"));
        assert!(err("[control]\nmax_speed_mps = inf\n").contains("control.max_speed_mps"));
        assert!(err("[control]\nformation_offset_m = [0, nan, 0]\n").contains("control.formation_offset_m[1]"));
        assert!(err("[control]\ndead_zone_diameter_m = -1\n").contains("control.dead_zone_diameter_m"));
        assert!(err("[measure]\nthreshold = 0\n").contains("measure.threshold"));
        assert!(err("[measure]\nmin_area_px = 5000\n").contains("measure.min_area_px"));
        for bad in ["0", "-0.1", "nan", "inf", "0.9", "1e-50"] {
            let e = err(&format!("[measure]\nhysteresis_threshold = {bad}\n"));
            assert!(e.contains("measure.hysteresis_threshold"), "{bad}: {e}");
        }
        // Above a lowered threshold (the default 0.5 included) it is refused too; at it, taken.
        // Left out, it follows a threshold below its default; set above the threshold, it is refused.
        assert_eq!(parse("[measure]\nthreshold = 0.4\n").unwrap().measure.hysteresis_threshold, 0.4);
        assert!(
            err("[measure]\nthreshold = 0.4\nhysteresis_threshold = 0.5\n").contains("measure.hysteresis_threshold")
        );
        let c = parse("[measure]\nthreshold = 0.4\nhysteresis_threshold = 0.4\n").unwrap();
        assert_eq!((c.measure.threshold, c.measure.hysteresis_threshold), (0.4, 0.4));
        assert!(err("[inference]\nintra_threads = 0\n").contains("inference.intra_threads"));
        assert_eq!(parse("[inference]\nblob_area_gain = \"model\"\n").unwrap().inference.blob_area_gain, None);
        assert_eq!(parse("[inference]\nblob_area_gain = 0.5\n").unwrap().inference.blob_area_gain, Some(0.5));
        for bad in ["0.0", "-1.0", "nan", "21.0", "\"auto\""] {
            let e = err(&format!("[inference]\nblob_area_gain = {bad}\n"));
            assert!(e.contains("inference.blob_area_gain"), "{bad}: {e}");
        }
        assert!(err("[inference]\ncpu_affinity = [4, 4]\n").contains("inference.cpu_affinity"));
        assert!(err("[inference]\ncpu_affinity = [5000]\n").contains("inference.cpu_affinity"));
        assert!(err("[inference]\ncpu_affinity = [-1]\n").contains("cpu_affinity"));
    }

    #[test]
    fn wrong_types_are_parse_errors() {
        let e = err("[camera]\nhfov_deg = \"wide\"\n");
        assert!(e.contains("hfov_deg") || e.contains("invalid type"), "{e}");
    }

    #[test]
    fn relative_paths_resolve_against_the_config_folders_parent() {
        let c =
            parse("[inference]\nmodel = \"m/x.onnx\"\nonnxruntime_library = \"lib/libonnxruntime.so.1\"\n").unwrap();
        assert_eq!(c.inference.model, Path::new("/repo/m/x.onnx"));
        assert_eq!(c.inference.onnxruntime_library.as_deref(), Some(Path::new("/repo/lib/libonnxruntime.so.1")));
        let c = parse("[inference]\nmodel = \"/abs/x.onnx\"\n").unwrap();
        assert_eq!(c.inference.model, Path::new("/abs/x.onnx"));
    }

    #[test]
    fn level_mount_maps_camera_axes_to_frd() {
        let r = mount_rotation(0.0, 0.0, 0.0);
        // camera forward (z) -> body forward (x); camera right (x) -> body right (y); down -> down.
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((r * Vector3::x() - Vector3::y()).norm() < 1e-12);
        assert!((r * Vector3::y() - Vector3::z()).norm() < 1e-12);
        // Pitched up 90 deg, the optical axis points up (body -z).
        let r = mount_rotation(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        assert!((r * Vector3::z() - (-Vector3::z())).norm() < 1e-12);
        // Yawed right 90 deg, the optical axis points right (body +y).
        let r = mount_rotation(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert!((r * Vector3::z() - Vector3::y()).norm() < 1e-12);
    }
}
