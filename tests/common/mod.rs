//! Shared helpers of the integration tests: paths, skips, generated models, a synthetic clip.
#![allow(dead_code)]

pub mod onnx;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use follower::config::Config;

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `<repo>/../shared/data/quadcopterVision/<name>`.
pub fn shared_data(name: &str) -> PathBuf {
    repo_root().join("..").join("shared").join("data").join("quadcopterVision").join(name)
}

/// The shipped model, if it exists.
pub fn shipped_model() -> Option<PathBuf> {
    let p = repo_root().join("models").join("follower_siamese_96x72.onnx");
    p.is_file().then_some(p)
}

/// Prints why a test is skipped (visible with `--nocapture` and in the CI log). Under `CI=true`
/// a skip is a failure that names what is missing: CI installs everything and has the footage,
/// so a test that cannot run there hides a broken install step, not a choice.
pub fn skip(test: &str, why: &str) {
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{test} would skip, and CI=true runs every test: {why}");
    }
    eprintln!("SKIPPED {test}: {why}");
    println!("SKIPPED {test}: {why}");
}

/// The repository's config, with another model.
pub fn config_with_model(model: &Path) -> Config {
    let mut c = Config::load(&repo_root().join("config/follower.toml")).expect("config/follower.toml is valid");
    c.inference.model = model.to_path_buf();
    c
}

/// Writes bytes to `dir/name` and returns the path.
pub fn write(dir: &Path, name: &str, data: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, data).unwrap();
    p
}

/// Runs the `follower` binary.
pub fn follower(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_follower"))
        .args(args)
        .current_dir(repo_root())
        .env("RUST_LOG", "warn")
        .output()
        .expect("the follower binary runs")
}

pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// One frame of ground truth of the synthetic clip.
#[derive(Debug, Clone)]
pub struct Truth {
    pub frame: usize,
    pub t: f64,
    /// Box centre, camera frame, metres; None when absent.
    pub cam: Option<[f64; 3]>,
}

/// A synthetic Y4M clip (mono, 96x72, 24 fps) rendered here, for tests that must not depend
/// on the Python side: a bright leader patch of the area the configured leader shows at known
/// camera-frame positions (1.2 m to 3.8 m), over a dark textured background with stray bright
/// specks smaller than the area gate (a disc, so that pixel
/// quantisation of the area stays small), and an absent stretch (frames 60..96, 1.5 s). With an
/// identity model (heatmap = luma / 255) the threshold picks exactly the patch.
pub fn synthetic_clip(cfg: &Config) -> (Vec<u8>, Vec<Truth>) {
    let (w, h, fps, n) = (96usize, 72usize, 24.0, 144usize);
    let fx = (w as f64 / 2.0) / (cfg.camera.hfov_rad / 2.0).tan();
    let fy = (h as f64 / 2.0) / (cfg.camera.vfov_rad / 2.0).tan();
    let cam = follower::localise::CameraModel::new(w, h, &cfg.camera, &cfg.leader);
    let mut out = format!("YUV4MPEG2 W{w} H{h} F24:1 Ip A1:1 Cmono\n").into_bytes();
    let mut truth = Vec::new();
    for k in 0..n {
        let t = k as f64 / fps;
        let present = !(60..96).contains(&k);
        let z = 2.5 - 1.3 * (t * 0.6).cos();
        let x = 0.35 * (t * 0.9).sin();
        let y = -0.12 + 0.1 * (t * 0.7).cos();
        let mut img: Vec<u8> = (0..w * h)
            .map(|i| {
                let (px, py) = ((i % w) as f64, (i / w) as f64);
                (90.0
                    + 50.0 * ((px * 0.31 + t * 2.0).sin() * (py * 0.23 - t).cos())
                    + 20.0 * ((px + py * 3.0) * 0.9).sin()) as u8
            })
            .collect();
        // Stray specks while the leader is absent: two of 2 pixels, together below the 6-pixel
        // area gate. (With the leader in view they would pull the whole-image first moment.)
        for s in 0..if present { 0 } else { 2 } {
            let i = ((k * 37 + s * 1009) * 13) % (w * h - 1);
            img[i] = 250;
            img[i + 1] = 250;
        }
        if present {
            let (u, v) = (w as f64 / 2.0 + fx * x / z, h as f64 / 2.0 + fy * y / z);
            // A disc covering the pixels the leader covers there (the core's own forward model,
            // src/localise.rs: its front, and its top and side off the axis).
            let area_px = cam.leader_pixels(&nalgebra::Vector3::new(x, y, z), None);
            let r2 = area_px / std::f64::consts::PI;
            for j in 0..h {
                for i in 0..w {
                    let (cx, cy) = (i as f64 + 0.5, j as f64 + 0.5);
                    if (cx - u).powi(2) + (cy - v).powi(2) <= r2 {
                        img[j * w + i] = 240;
                    }
                }
            }
        }
        out.extend_from_slice(b"FRAME\n");
        out.extend_from_slice(&img);
        truth.push(Truth { frame: k, t, cam: present.then_some([x, y, z]) });
    }
    (out, truth)
}

/// Reads a telemetry file into JSON values.
pub fn read_telemetry(p: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad telemetry line {l}: {e}")))
        .collect()
}

pub fn vec3(v: &serde_json::Value) -> Option<[f64; 3]> {
    let a = v.as_array()?;
    Some([a[0].as_f64()?, a[1].as_f64()?, a[2].as_f64()?])
}

/// Reads a ground-truth file of the contract (`{"frame", "t", "visible", "leader_cam_m"}`).
pub fn read_truth(p: &Path) -> Vec<Truth> {
    read_telemetry(p)
        .iter()
        .map(|v| Truth {
            frame: v["frame"].as_u64().unwrap() as usize,
            t: v["t"].as_f64().unwrap(),
            cam: if v["visible"].as_bool().unwrap() { vec3(&v["leader_cam_m"]) } else { None },
        })
        .collect()
}

/// Localisation and safety figures of a replay against its ground truth.
#[derive(Debug)]
pub struct Scores {
    pub frames: usize,
    pub visible: usize,
    pub detected_visible: usize,
    /// |Z_est - Z| / Z of the raw fix (camera frame, before the filter) on every visible frame
    /// with one, fixes the core then refused (gated, out of range) included: median and 90th
    /// percentile.
    pub range_rel_median: f64,
    pub range_rel_p90: f64,
    /// Lateral (x, y) error of those fixes, metres: median and 90th percentile.
    pub lateral_median_m: f64,
    pub lateral_p90_m: f64,
    /// The range error's 90th percentile over the fixes the filter took (`detected`) only.
    pub accepted_range_rel_p90: f64,
    /// Frames where the leader had been absent for longer than the lost time (+ one frame).
    pub long_absent: usize,
    /// ... of which with a non-zero command.
    pub long_absent_commanding: usize,
    /// ... of which with the track lost or searching.
    pub long_absent_no_track: usize,
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

pub fn score(tel: &[serde_json::Value], truth: &[Truth], lost_after_s: f64) -> Scores {
    assert_eq!(tel.len(), truth.len(), "one telemetry line per frame");
    let (mut range, mut lateral, mut accepted_range) = (vec![], vec![], vec![]);
    let (mut visible, mut detected_visible) = (0, 0);
    let (mut long_absent, mut commanding, mut no_track) = (0, 0, 0);
    let mut last_visible_t = f64::NEG_INFINITY;
    for (v, tr) in tel.iter().zip(truth) {
        assert_eq!(v["frame"].as_u64().unwrap() as usize, tr.frame);
        assert!((v["t"].as_f64().unwrap() - tr.t).abs() < 1e-5, "timestamps follow the video");
        let cmd = vec3(&v["cmd_body_mps"]).unwrap();
        let speed = (cmd[0] * cmd[0] + cmd[1] * cmd[1] + cmd[2] * cmd[2]).sqrt();
        assert!(speed <= 0.2 + 1e-9, "frame {}: |cmd| = {speed}", tr.frame);
        match tr.cam {
            Some(p) => {
                last_visible_t = tr.t;
                visible += 1;
                detected_visible += v["detected"].as_bool().unwrap() as usize;
                if let Some(e) = vec3(&v["leader_cam_m"]) {
                    range.push((e[2] - p[2]).abs() / p[2]);
                    lateral.push(((e[0] - p[0]).powi(2) + (e[1] - p[1]).powi(2)).sqrt());
                    if v["detected"].as_bool().unwrap() {
                        accepted_range.push((e[2] - p[2]).abs() / p[2]);
                    }
                }
            }
            None if tr.t - last_visible_t > lost_after_s + 1.0 / 24.0 + 1e-9 && last_visible_t.is_finite() => {
                long_absent += 1;
                commanding += (speed > 0.0) as usize;
                let s = v["track"].as_str().unwrap();
                no_track += (s == "lost" || s == "searching") as usize;
            }
            None => {}
        }
    }
    Scores {
        frames: tel.len(),
        visible,
        detected_visible,
        range_rel_median: pct(&mut range.clone(), 0.5),
        range_rel_p90: pct(&mut range, 0.9),
        lateral_median_m: pct(&mut lateral.clone(), 0.5),
        lateral_p90_m: pct(&mut lateral, 0.9),
        accepted_range_rel_p90: pct(&mut accepted_range, 0.9),
        long_absent,
        long_absent_commanding: commanding,
        long_absent_no_track: no_track,
    }
}
