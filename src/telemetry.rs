//! Telemetry: one JSON object per frame (JSON lines), the schema shared by `follower replay`
//! and the flight recorder.
//!
//! Keys, in this order (null where not defined for the frame):
//! - `t` (s, from the frame), `frame` (index), `detected` (a fix reached the filter and was
//!   accepted), `refused` (null, or why the frame was refused: "bad_frame",
//!   "inference_failed", "non_finite_heatmap"), `rejected` (null, or why there was no fix:
//!   "too_small", "too_large", "range_out_of_bounds", "gated");
//! - `centroid_px` [x, y] (pixels of the model input), `area_frac` (A_t), `pixels` (count above
//!   threshold);
//! - `leader_cam_m` [x, y, z] (raw fix, camera frame), `leader_body_m` [x, y, z] (filtered,
//!   body FRD), `track` ("searching" | "tracking" | "coasting" | "lost"),
//!   `setpoint_body_m` [x, y, z], `cmd_body_mps` [vx, vy, vz] (body FRD);
//! - `stage_us` {resize, segment, measure, localise, track, control, total} (microseconds;
//!   last, and the only key that differs between two replays of the same video).
//!
//! Numbers are written with Rust's shortest round-trip formatting, so the text is a pure
//! function of the record. Writing allocates nothing (a `BufWriter` underneath).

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
    write!(w, ",\"frame\":{},\"detected\":{},\"refused\":", r.frame, r.detected)?;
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
        write!(w, ",\"pixels\":{}", r.blob.pixels)?;
    } else {
        w.write_all(b"null,\"pixels\":null")?;
    }
    w.write_all(b",\"leader_cam_m\":")?;
    vec3(w, r.leader_cam_m.as_ref())?;
    w.write_all(b",\"leader_body_m\":")?;
    vec3(w, r.leader_body_m.as_ref())?;
    write!(w, ",\"track\":\"{}\",\"setpoint_body_m\":", r.track.as_str())?;
    vec3(w, r.setpoint_body_m.as_ref())?;
    w.write_all(b",\"cmd_body_mps\":")?;
    vec3(w, Some(&r.cmd_body_mps))?;
    w.write_all(b",\"stage_us\":{")?;
    let s = &r.stage_us;
    for (k, (name, v)) in crate::pipeline::StageTimes::NAMES.iter().zip(s.values()).enumerate() {
        if k > 0 {
            w.write_all(b",")?;
        }
        write!(w, "\"{name}\":")?;
        num(w, v)?;
    }
    w.write_all(b"}}\n")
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
        let mut r = StepRecord { t_s: 0.5, frame: 12, detected: true, track: TrackState::Tracking, ..Default::default() };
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
            "centroid_px",
            "area_frac",
            "leader_cam_m",
            "leader_body_m",
            "track",
            "setpoint_body_m",
            "cmd_body_mps",
            "stage_us",
        ] {
            assert!(v.get(k).is_some(), "missing {k} in {s}");
        }
        assert_eq!(v["t"], 0.5);
        assert_eq!(v["centroid_px"][0], 48.25);
        assert_eq!(v["leader_body_m"][2], -0.2);
        assert_eq!(v["track"], "tracking");
        assert_eq!(v["cmd_body_mps"][1], 0.036);
        assert_eq!(v["stage_us"]["total"], 0.0);
        assert!(v["refused"].is_null() && v["rejected"].is_null());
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
