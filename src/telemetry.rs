//! Telemetry: one JSON object per frame (JSON lines), the schema shared by `follower replay`
//! and the flight recorder.
//!
//! Keys, in this order (null where not defined for the frame):
//! - `t` (s, from the frame), `frame` (index), `detected` (a fix reached the filter and was
//!   accepted, in full or for its bearing alone), `bearing_only` (true when the filter took
//!   the fix for its bearing alone: its range disagreed with the track; [`crate::track`]),
//!   `reacquired` (true when the track was dropped at the end of the frame because a larger
//!   blob had outgrown its own, or its fixes were gated, for `measure.reacquire_after_s`;
//!   [`crate::measure::Reacquire`]),
//!   `refused` (null, or why the frame was refused: "bad_frame", "inference_failed",
//!   "non_finite_heatmap"), `rejected` (null, or why there was no fix: "too_small",
//!   "too_large", "range_out_of_bounds", "beyond_acquire_range", "gated");
//! - `centroid_px` [x, y] (pixels of the model input), `area_frac` (A_t), `pixels` (count above
//!   threshold), `rival_px` (pixels of the largest other blob when it is larger than this one:
//!   in "track" mode, one passed over for the track's prediction; else null);
//! - `blob_features` (null when there is no blob or the frame was refused): {`area_px`,
//!   `soft_mass`, `hysteresis_px`, `bbox_w_px`, `bbox_h_px`, `major_std_px`, `minor_std_px`,
//!   `major_angle_rad`, `border_px`}, pixels of the model input and radians, as documented on
//!   [`crate::measure::BlobFeatures`];
//! - `leader_cam_m` [x, y, z] (raw fix, camera frame), `range_source` (which estimator gave
//!   the raw fix its range: "fitted", the model's fitted range model, or "area", range from area
//!   with the blob area gain; null without a raw fix), `range_std_frac` (the raw fix's relative
//!   range std, 1 sigma, before the `track.min_std_m` floor; null without a raw fix),
//!   `leader_body_m` [x, y, z] (filtered, body FRD), `track` ("searching" | "confirming" |
//!   "tracking" | "coasting" | "lost"),
//!   `setpoint_body_m` [x, y, z], `cmd_body_mps` [vx, vy, vz] (body FRD), last.
//!
//! Numbers are written with Rust's shortest round-trip formatting, so the text is a pure
//! function of the record, and the record a pure function of the frames: two replays of a
//! video, and a replay of a recorded flight, write the same bytes. Wall-clock stage timings are
//! not telemetry (issue 14: they went from here to the summaries, [`crate::timing`]). Writing allocates nothing (a `BufWriter` underneath).
//!
//! Issue 13 added `bearing_only`, `range_source` and `range_std_frac`, so that a fitted range
//! model and the bearing-only updates can be told apart from range from area and full fixes in
//! a replay or a flight log. Issue 12's track re-acquisition added `reacquired` and `rival_px`.

use std::io::{self, Write};

use nalgebra::Vector3;

use crate::pipeline::StepRecord;

fn num(w: &mut impl Write, v: f64) -> io::Result<()> {
    if v.is_finite() {
        write!(w, "{v}")
    } else {
        w.write_all(b"null")
    }
}

fn vec3(w: &mut impl Write, v: Option<&Vector3<f64>>) -> io::Result<()> {
    match v {
        None => w.write_all(b"null"),
        Some(v) => {
            w.write_all(b"[")?;
            num(w, v.x)?;
            w.write_all(b",")?;
            num(w, v.y)?;
            w.write_all(b",")?;
            num(w, v.z)?;
            w.write_all(b"]")
        }
    }
}

fn string(w: &mut impl Write, s: Option<&str>) -> io::Result<()> {
    match s {
        // Only fixed identifiers are written: no escaping needed.
        Some(s) => write!(w, "\"{s}\""),
        None => w.write_all(b"null"),
    }
}

/// Writes one record as a JSON object followed by a newline.
pub fn write_record(w: &mut impl Write, r: &StepRecord) -> io::Result<()> {
    w.write_all(b"{\"t\":")?;
    num(w, r.t_s)?;
    write!(
        w,
        ",\"frame\":{},\"detected\":{},\"bearing_only\":{},\"reacquired\":{},\"refused\":",
        r.frame, r.detected, r.bearing_only, r.reacquired
    )?;
    string(w, r.refusal.map(|x| x.as_str()))?;
    w.write_all(b",\"rejected\":")?;
    string(w, r.rejection.map(|x| x.as_str()))?;
    w.write_all(b",\"centroid_px\":")?;
    match r.blob.centroid_px {
        Some([x, y]) if r.refusal.is_none() => {
            w.write_all(b"[")?;
            num(w, x)?;
            w.write_all(b",")?;
            num(w, y)?;
            w.write_all(b"]")?;
        }
        _ => w.write_all(b"null")?,
    }
    w.write_all(b",\"area_frac\":")?;
    if r.refusal.is_none() {
        num(w, r.blob.area_frac)?;
        write!(w, ",\"pixels\":{},\"rival_px\":", r.blob.pixels)?;
        match r.rival_px {
            Some(n) => write!(w, "{n}")?,
            None => w.write_all(b"null")?,
        }
    } else {
        w.write_all(b"null,\"pixels\":null,\"rival_px\":null")?;
    }
    w.write_all(b",\"blob_features\":")?;
    match r.blob_features.as_ref().filter(|_| r.refusal.is_none()) {
        None => w.write_all(b"null")?,
        Some(f) => {
            write!(w, "{{\"area_px\":{},\"soft_mass\":", f.area_px)?;
            num(w, f.soft_mass)?;
            write!(
                w,
                ",\"hysteresis_px\":{},\"bbox_w_px\":{},\"bbox_h_px\":{},\"major_std_px\":",
                f.hysteresis_px, f.bbox_w_px, f.bbox_h_px
            )?;
            num(w, f.major_std_px)?;
            w.write_all(b",\"minor_std_px\":")?;
            num(w, f.minor_std_px)?;
            w.write_all(b",\"major_angle_rad\":")?;
            num(w, f.major_angle_rad)?;
            write!(w, ",\"border_px\":{}}}", f.border_px)?;
        }
    }
    w.write_all(b",\"leader_cam_m\":")?;
    vec3(w, r.leader_cam_m.as_ref())?;
    w.write_all(b",\"range_source\":")?;
    string(w, r.range_source.map(|x| x.as_str()))?;
    w.write_all(b",\"range_std_frac\":")?;
    match r.range_std_frac {
        Some(v) => num(w, v)?,
        None => w.write_all(b"null")?,
    }
    w.write_all(b",\"leader_body_m\":")?;
    vec3(w, r.leader_body_m.as_ref())?;
    write!(w, ",\"track\":\"{}\",\"setpoint_body_m\":", r.track.as_str())?;
    vec3(w, r.setpoint_body_m.as_ref())?;
    w.write_all(b",\"cmd_body_mps\":")?;
    vec3(w, Some(&r.cmd_body_mps))?;
    w.write_all(b"}\n")
}

/// A telemetry file: buffered, flushed on [`TelemetryWriter::flush`] and on drop.
pub struct TelemetryWriter<W: Write> {
    out: io::BufWriter<W>,
    lines: u64,
}

impl<W: Write> TelemetryWriter<W> {
    pub fn new(w: W) -> Self {
        Self { out: io::BufWriter::with_capacity(1 << 16, w), lines: 0 }
    }
    pub fn write(&mut self, r: &StepRecord) -> io::Result<()> {
        write_record(&mut self.out, r)?;
        self.lines += 1;
        Ok(())
    }
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
    pub fn lines(&self) -> u64 {
        self.lines
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{Refusal, Rejection};
    use crate::track::TrackState;

    fn line(r: &StepRecord) -> String {
        let mut v = Vec::new();
        write_record(&mut v, r).unwrap();
        String::from_utf8(v).unwrap()
    }

    #[test]
    fn a_record_is_one_json_line_with_every_key() {
        let mut r =
            StepRecord { t_s: 0.5, frame: 12, detected: true, track: TrackState::Tracking, ..Default::default() };
        r.blob.centroid_px = Some([48.25, 30.0]);
        r.blob.area_frac = 0.01;
        r.blob.pixels = 69;
        r.leader_cam_m = Some(Vector3::new(0.1, -0.2, 2.5));
        r.leader_body_m = Some(Vector3::new(2.5, 0.1, -0.2));
        r.setpoint_body_m = Some(Vector3::new(0.5, 0.1, -0.2));
        r.cmd_body_mps = Vector3::new(0.18, 0.036, -0.072);
        let s = line(&r);
        assert!(s.ends_with("}\n") && s.matches('\n').count() == 1);
        let v: serde_json::Value = serde_json::from_str(&s).unwrap();
        for k in [
            "t",
            "frame",
            "detected",
            "bearing_only",
            "reacquired",
            "rival_px",
            "range_source",
            "range_std_frac",
            "centroid_px",
            "area_frac",
            "leader_cam_m",
            "leader_body_m",
            "track",
            "setpoint_body_m",
            "cmd_body_mps",
        ] {
            assert!(v.get(k).is_some(), "missing {k} in {s}");
        }
        assert_eq!(v["t"], 0.5);
        assert_eq!(v["centroid_px"][0], 48.25);
        assert_eq!(v["leader_body_m"][2], -0.2);
        assert_eq!(v["track"], "tracking");
        assert_eq!(v["cmd_body_mps"][1], 0.036);
        assert!(v.get("stage_us").is_none(), "no wall-clock figure: a replay writes the flight's bytes");
        assert!(v["refused"].is_null() && v["rejected"].is_null());
        assert!(v["blob_features"].is_null(), "no features recorded: null");
        assert_eq!(v["bearing_only"], false);
        assert!(v["range_source"].is_null() && v["range_std_frac"].is_null(), "no raw fix's range recorded: null");
        // cmd_body_mps stays the last key.
        assert!(s.rfind(",\"cmd_body_mps\":").unwrap() > s.rfind("\"blob_features\"").unwrap());
    }

    #[test]
    fn blob_features_are_an_object_of_every_feature() {
        use crate::measure::BlobFeatures;
        let f = BlobFeatures {
            area_px: 69,
            soft_mass: 80.25,
            hysteresis_px: 75,
            bbox_w_px: 11,
            bbox_h_px: 8,
            major_std_px: 3.5,
            minor_std_px: 2.25,
            major_angle_rad: -0.125,
            border_px: 0,
        };
        let mut r = StepRecord { blob_features: Some(f), ..Default::default() };
        let v: serde_json::Value = serde_json::from_str(&line(&r)).unwrap();
        let o = &v["blob_features"];
        assert_eq!(o.as_object().unwrap().len(), 9, "{o}");
        assert_eq!(
            (o["area_px"].as_u64(), o["hysteresis_px"].as_u64(), o["border_px"].as_u64()),
            (Some(69), Some(75), Some(0))
        );
        assert_eq!((o["bbox_w_px"].as_u64(), o["bbox_h_px"].as_u64()), (Some(11), Some(8)));
        assert_eq!((o["soft_mass"].as_f64(), o["major_std_px"].as_f64()), (Some(80.25), Some(3.5)));
        assert_eq!((o["minor_std_px"].as_f64(), o["major_angle_rad"].as_f64()), (Some(2.25), Some(-0.125)));
        // A refused frame reports none, whatever the record holds.
        r.refusal = Some(Refusal::InferenceFailed);
        let v: serde_json::Value = serde_json::from_str(&line(&r)).unwrap();
        assert!(v["blob_features"].is_null());
    }

    #[test]
    fn the_range_estimator_and_bearing_only_updates_are_reported() {
        use crate::range::RangeEstimator;
        let mut r = StepRecord { detected: true, bearing_only: true, ..Default::default() };
        r.leader_cam_m = Some(Vector3::new(0.1, -0.2, 2.5));
        r.range_source = Some(RangeEstimator::Fitted);
        r.range_std_frac = Some(0.0625);
        let s = line(&r);
        let v: serde_json::Value = serde_json::from_str(&s).unwrap();
        assert_eq!((v["detected"].as_bool(), v["bearing_only"].as_bool()), (Some(true), Some(true)));
        assert_eq!((v["range_source"].as_str(), v["range_std_frac"].as_f64()), (Some("fitted"), Some(0.0625)));
        // The documented order: bearing_only after detected, the range keys after leader_cam_m.
        let at = |k: &str| s.find(&format!("\"{k}\":")).unwrap();
        assert!(at("detected") < at("bearing_only") && at("bearing_only") < at("reacquired"), "{s}");
        assert!(at("reacquired") < at("refused") && at("pixels") < at("rival_px"), "{s}");
        assert!(
            at("leader_cam_m") < at("range_source")
                && at("range_source") < at("range_std_frac")
                && at("range_std_frac") < at("leader_body_m"),
            "{s}"
        );
        assert!(at("range_std_frac") < at("cmd_body_mps"));
        r.range_source = Some(RangeEstimator::Area);
        r.range_std_frac = Some(f64::NAN);
        let v: serde_json::Value = serde_json::from_str(&line(&r)).unwrap();
        assert_eq!(v["range_source"], "area");
        assert!(v["range_std_frac"].is_null(), "a non-finite number is null");
    }

    #[test]
    fn undefined_values_are_null_and_reasons_are_named() {
        let r = StepRecord { refusal: Some(Refusal::NonFiniteHeatmap), ..Default::default() };
        let v: serde_json::Value = serde_json::from_str(&line(&r)).unwrap();
        assert_eq!(v["refused"], "non_finite_heatmap");
        assert!(v["centroid_px"].is_null() && v["area_frac"].is_null() && v["leader_cam_m"].is_null());
        assert!(v["setpoint_body_m"].is_null());
        assert!(v["cmd_body_mps"].as_array().unwrap().iter().all(|x| x.as_f64() == Some(0.0)));
        assert_eq!(v["track"], "searching");
        let r = StepRecord { rejection: Some(Rejection::Gated), t_s: f64::NAN, ..Default::default() };
        let v: serde_json::Value = serde_json::from_str(&line(&r)).unwrap();
        assert_eq!(v["rejected"], "gated");
        assert!(v["t"].is_null());
    }
}
