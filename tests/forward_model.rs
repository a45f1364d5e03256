//! One forward model: the Rust localisation (src/localise.rs, with the config's degrees and
//! `mount_rotation`) against the golden cases in tests/fixtures/forward_model_golden.json, which
//! `python -m followerml.forward golden` computes with the Python copy
//! (scripts/followerml/forward.py; scripts/tests/test_forward_model.py checks that side), to
//! 1e-9 relative; and hand-derived cases, the same as on the Python side, so that the golden
//! file is not only the two copies agreeing with each other.
//!
//! Each case goes through the binary's own path: a `[camera]` / `[leader]` TOML parsed and
//! validated by `Config::from_toml_str`, `CameraModel::new(...).with_blob_area_gain(g)` as the
//! pipeline builds it, `level_from_body` of the attitude, `CameraModel::fix`.

use std::path::Path;

use follower::config::Config;
use follower::localise::{elevation_gain_at, level_from_body, CameraModel};
use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

const REL: f64 = 1e-9;

fn golden() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/forward_model_golden.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("the golden file is JSON")
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn vec3(v: &Value) -> Vector3<f64> {
    let a = v.as_array().expect("a 3-vector");
    Vector3::new(num(&a[0]), num(&a[1]), num(&a[2]))
}

fn px2(v: &Value) -> [f64; 2] {
    let a = v.as_array().expect("a pixel position");
    [num(&a[0]), num(&a[1])]
}

fn mat3(v: &Value) -> Matrix3<f64> {
    let r: Vec<Vector3<f64>> = v.as_array().expect("a 3x3 matrix, row-major").iter().map(vec3).collect();
    Matrix3::from_rows(&[r[0].transpose(), r[1].transpose(), r[2].transpose()])
}

/// A camera model the way the binary builds one, from the TOML a user would write.
fn camera(w: usize, h: usize, camera_toml: &str, leader_toml: &str, gain: f64) -> CameraModel {
    let text = format!("[camera]\n{camera_toml}\n[leader]\n{leader_toml}\n");
    let cfg = Config::from_toml_str(&text, Path::new("/golden/config/follower.toml"))
        .unwrap_or_else(|e| panic!("{e}\n{text}"));
    CameraModel::new(w, h, &cfg.camera, &cfg.leader).with_blob_area_gain(gain)
}

fn case_camera(inp: &Value) -> CameraModel {
    let o = vec3(&inp["offset_body_m"]);
    let cam = format!(
        "hfov_deg = {:?}\nvfov_deg = {:?}\nmount_roll_deg = {:?}\nmount_pitch_deg = {:?}\nmount_yaw_deg = {:?}\noffset_body_m = [{:?}, {:?}, {:?}]",
        num(&inp["hfov_deg"]),
        num(&inp["vfov_deg"]),
        num(&inp["mount_roll_deg"]),
        num(&inp["mount_pitch_deg"]),
        num(&inp["mount_yaw_deg"]),
        o.x,
        o.y,
        o.z
    );
    let l = &inp["leader"];
    let gain: Vec<String> =
        l["elevation_gain"].as_array().expect("elevation_gain").iter().map(|v| format!("{:?}", num(v))).collect();
    let leader = ["width_m", "height_m", "silhouette_fill", "side_area_m2", "top_area_m2", "bottom_area_m2"]
        .map(|k| format!("{k} = {:?}", num(&l[k])))
        .join("\n")
        + &format!("\nelevation_gain = [{}]", gain.join(", "));
    let w = inp["width"].as_u64().unwrap() as usize;
    let h = inp["height"].as_u64().unwrap() as usize;
    camera(w, h, &cam, &leader, num(&inp["blob_area_gain"]))
}

/// Records `what` when `got` is not `want` to REL, relative.
fn chk(bad: &mut Vec<String>, what: &str, got: f64, want: f64) {
    if (got - want).abs() > REL * want.abs() {
        bad.push(format!("{what}: {got:e} vs {want:e}"));
    }
}

/// Vectors and matrices, relative to the expected one's norm (components that are zero in exact
/// arithmetic come out as a few 1e-17 either way).
fn chk_norm(bad: &mut Vec<String>, what: &str, diff: f64, scale: f64) {
    if diff > REL * scale {
        bad.push(format!("{what}: off by {diff:e} (norm {scale:e})"));
    }
}

/// Checks one case; the outputs that differ.
fn check_case(case: &Value) -> Vec<String> {
    let (inp, exp) = (&case["inputs"], &case["expected"]);
    let m = case_camera(inp);
    let level = inp["attitude_rad"].as_array().map(|a| level_from_body(num(&a[0]), num(&a[1])));
    let mut bad = Vec::new();
    let b = &mut bad;
    chk(b, "fx", m.fx, num(&exp["fx"]));
    chk(b, "fy", m.fy, num(&exp["fy"]));
    let r_bc = mat3(&exp["body_from_camera"]);
    chk_norm(b, "body_from_camera", (m.body_from_camera - r_bc).norm(), r_bc.norm());
    match (&level, exp["level_from_body"].is_null()) {
        (None, true) => {}
        (Some(l), false) => {
            let want = mat3(&exp["level_from_body"]);
            chk_norm(b, "level_from_body", (l - want).norm(), want.norm());
        }
        _ => b.push("level_from_body: known in one, unknown in the other".into()),
    }
    let faces: Vec<f64> = exp["leader_faces_m2"].as_array().expect("leader_faces_m2").iter().map(num).collect();
    let f = m.leader_faces_m2;
    let diff = [f.front, f.side, f.top, f.bottom].iter().zip(&faces).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    if faces.len() == 4 {
        chk_norm(b, "leader_faces_m2", diff, faces.iter().map(|v| v * v).sum::<f64>().sqrt());
    } else {
        b.push(format!("leader_faces_m2: {} values, not front, side, top, bottom", faces.len()));
    }
    let ray = vec3(&exp["ray_cam"]);
    let ray_level = vec3(&exp["ray_level"]);
    let body_ray = m.body_from_camera * ray;
    let l_ray = level.map_or(body_ray, |l| l * body_ray);
    chk_norm(b, "ray_level", (l_ray - ray_level).norm(), ray_level.norm());
    let e = l_ray.z / l_ray.x.abs().max(1e-9);
    chk(b, "elevation_gain_at_ray", elevation_gain_at(&f.elevation_gain, e), num(&exp["elevation_gain_at_ray"]));
    chk(b, "shown_area_m2", m.shown_area_m2(&ray, level.as_ref()), num(&exp["shown_area_m2"]));

    let c = px2(&inp["centroid_px"]);
    let area = num(&inp["area_frac"]);
    match (m.fix(c, area, level.as_ref()), exp["cam_m"].is_null()) {
        (None, true) => {}
        (Some(f), false) => {
            let cam = vec3(&exp["cam_m"]);
            let body = vec3(&exp["body_m"]);
            chk_norm(b, "ray_cam", (f.cam_m / f.cam_m.z - ray).norm(), ray.norm());
            chk(b, "range_m", f.cam_m.z, num(&exp["range_m"]));
            chk_norm(b, "cam_m", (f.cam_m - cam).norm(), cam.norm());
            chk_norm(b, "body_m", (f.body_m - body).norm(), body.norm());
            let px = m.leader_pixels(&f.cam_m, level.as_ref());
            chk(b, "pixels", px, num(&exp["pixels"]));
            // The forward direction inverts the range: those are the blob's pixels.
            chk(b, "pixels = area_frac W H", px, area * (m.width * m.height) as f64);
        }
        (got, _) => b.push(format!("fix: Rust {got:?}, golden {}", exp["cam_m"])),
    }
    bad
}

#[test]
fn rust_matches_the_golden_cases() {
    let g = golden();
    assert_eq!(num(&g["tolerance_rel"]), REL);
    let cases = g["cases"].as_array().expect("cases");
    assert!(cases.len() >= 40, "{} cases", cases.len());
    let failures: Vec<String> = cases
        .iter()
        .filter_map(|c| {
            let bad = check_case(c);
            (!bad.is_empty()).then(|| format!("{}: {}", c["name"], bad.join("; ")))
        })
        .collect();
    assert!(
        failures.is_empty(),
        "{} of {} cases differ from the golden file:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}

/// The golden file spans what it claims: both image sizes, image corners, attitude known and
/// unknown, mount pitch, gains other than 1, the area model with and without side/top terms.
#[test]
fn golden_cases_span_the_inputs() {
    let g = golden();
    let cases = g["cases"].as_array().unwrap();
    let inputs = || cases.iter().map(|c| &c["inputs"]);
    for size in [(96, 72), (192, 144)] {
        assert!(inputs().any(|i| (i["width"].as_u64(), i["height"].as_u64()) == (Some(size.0), Some(size.1))));
    }
    assert!(inputs().any(|i| px2(&i["centroid_px"]) == [0.0, 0.0]));
    assert!(inputs().any(|i| px2(&i["centroid_px"]) == [num(&i["width"]), num(&i["height"])]));
    assert!(inputs().any(|i| i["attitude_rad"].is_null()) && inputs().any(|i| !i["attitude_rad"].is_null()));
    assert!(inputs().any(|i| num(&i["mount_pitch_deg"]) != 0.0));
    assert!(inputs().any(|i| num(&i["blob_area_gain"]) != 1.0));
    assert!(
        inputs().any(|i| num(&i["leader"]["top_area_m2"]) == 0.0)
            && inputs().any(|i| num(&i["leader"]["top_area_m2"]) > 0.0)
    );
    // Top and bottom apart, with rays that see each (down: q_l.z > 0, up: < 0).
    let apart = |i: &Value| num(&i["leader"]["top_area_m2"]) != num(&i["leader"]["bottom_area_m2"]);
    let ray_z = |c: &Value| num(&c["expected"]["ray_level"][2]);
    assert!(cases.iter().any(|c| apart(&c["inputs"]) && ray_z(c) > 1e-3));
    assert!(cases.iter().any(|c| apart(&c["inputs"]) && ray_z(c) < -1e-3));
    // The elevation gain between knots, and beyond the last.
    let gain_at = |c: &Value| num(&c["expected"]["elevation_gain_at_ray"]);
    let knots: Vec<f64> = cases[0]["inputs"]["leader"]["elevation_gain"].as_array().unwrap().iter().map(num).collect();
    assert!(cases.iter().any(|c| knots.iter().all(|k| (gain_at(c) - k).abs() > 1e-6)));
    assert!(cases.iter().any(|c| ray_z(c).abs() > 0.2 * num(&c["expected"]["ray_level"][0]).abs()));
    assert!(inputs().any(|i| num(&i["area_frac"]) <= 0.0));
}

// -- hand-derived cases (the same five in scripts/tests/test_forward_model.py) ----------------

const DEFAULT_LEADER: &str =
    "width_m = 0.5\nheight_m = 0.15\nsilhouette_fill = 0.344\nside_area_m2 = 0.0088\ntop_area_m2 = 0.104\nbottom_area_m2 = 0.115\nelevation_gain = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]";

fn near(got: f64, want: f64) {
    assert!((got - want).abs() <= 1e-12 * want.abs().max(1.0), "{got} vs {want}");
}

fn near3(got: Vector3<f64>, want: Vector3<f64>) {
    assert!((got - want).norm() <= 1e-12 * want.norm().max(1.0), "{got} vs {want}");
}

/// The image centre at zero attitude (unknown, or known and zero), forward camera: the front
/// only, Z = sqrt(a_f fx fy / (A W H)), on the optical axis and straight ahead in the body.
#[test]
fn hand_centre_pixel_zero_attitude() {
    let m = camera(96, 72, "hfov_deg = 37.0\nvfov_deg = 28.0", DEFAULT_LEADER, 1.0);
    let fx = 48.0 / 18.5f64.to_radians().tan();
    let fy = 36.0 / 14.0f64.to_radians().tan();
    let a_f = 0.5 * 0.15 * 0.344;
    let z = (a_f * fx * fy / (0.01 * 96.0 * 72.0)).sqrt();
    for level in [None, Some(level_from_body(0.0, 0.0))] {
        let f = m.fix([48.0, 36.0], 0.01, level.as_ref()).unwrap();
        near(f.cam_m.z, z);
        near3(f.cam_m, Vector3::new(0.0, 0.0, z));
        near3(f.body_m, Vector3::new(z, 0.0, 0.0));
    }
}

/// 90 degrees of horizontal field: the right edge of the image (u = W) is 45 degrees right,
/// q = (1, 0, 1); a box of front 0.5 x 0.15 and side 0.025 m^2 shows 0.075 + 0.025 = 0.1 m^2
/// there, times the gain 1.3: Z = sqrt(1.3 * 0.1 * fx fy / (A W H)) with fx = 48.
#[test]
fn hand_right_edge_shows_the_side() {
    let m = camera(
        96,
        72,
        "hfov_deg = 90.0\nvfov_deg = 70.0",
        "width_m = 0.5\nheight_m = 0.15\nsilhouette_fill = 1.0\nside_area_m2 = 0.025\ntop_area_m2 = 0.3\nelevation_gain = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]",
        1.3,
    );
    let fy = 36.0 / 35.0f64.to_radians().tan();
    near(m.fx, 48.0);
    let z = (1.3 * 0.1 * 48.0 * fy / (0.02 * 96.0 * 72.0)).sqrt();
    let f = m.fix([96.0, 36.0], 0.02, None).unwrap();
    near3(f.cam_m, Vector3::new(z, 0.0, z));
    near3(f.body_m, Vector3::new(z, z, 0.0));
}

/// The camera tilted up 10 degrees on a follower pitched 10 degrees nose down looks level:
/// the centre ray is level forward, the front only shows (the range of the first case), the
/// body position is Z (cos 10, 0, -sin 10) (ahead and up), and level again once de-rotated.
#[test]
fn hand_tilted_camera_on_a_pitched_follower_looks_level() {
    let m = camera(96, 72, "hfov_deg = 37.0\nvfov_deg = 28.0\nmount_pitch_deg = 10.0", DEFAULT_LEADER, 1.0);
    let t = 10f64.to_radians();
    let level = level_from_body(0.0, -t);
    let fx = 48.0 / 18.5f64.to_radians().tan();
    let fy = 36.0 / 14.0f64.to_radians().tan();
    let z = (0.5 * 0.15 * 0.344 * fx * fy / (0.01 * 96.0 * 72.0)).sqrt();
    let f = m.fix([48.0, 36.0], 0.01, Some(&level)).unwrap();
    near3(f.cam_m, Vector3::new(0.0, 0.0, z));
    near3(f.body_m, Vector3::new(z * t.cos(), 0.0, -z * t.sin()));
    near3(level * f.body_m, Vector3::new(z, 0.0, 0.0));
}

/// A follower pitched down 0.1 rad sees the leader straight ahead of its body 0.1 rad below its
/// level plane, from above: a = a_f cos 0.1 + a_t sin 0.1.
#[test]
fn hand_pitched_follower_sees_the_top() {
    let m = camera(96, 72, "hfov_deg = 37.0\nvfov_deg = 28.0", DEFAULT_LEADER, 1.0);
    let level = level_from_body(0.0, -0.1);
    let a = 0.5 * 0.15 * 0.344 * 0.1f64.cos() + 0.104 * 0.1f64.sin();
    near(m.shown_area_m2(&Vector3::new(0.0, 0.0, 1.0), Some(&level)), a);
    let z = (a * m.fx * m.fy / (0.004 * 96.0 * 72.0)).sqrt();
    near(m.fix([48.0, 36.0], 0.004, Some(&level)).unwrap().cam_m.z, z);
}

/// Pitched up 0.1 rad, the leader straight ahead of the body is above the level plane and
/// shows its bottom: a = a_f cos 0.1 + a_b sin 0.1.
#[test]
fn hand_follower_pitched_up_sees_the_bottom() {
    let m = camera(96, 72, "hfov_deg = 37.0\nvfov_deg = 28.0", DEFAULT_LEADER, 1.0);
    let level = level_from_body(0.0, 0.1);
    let a = 0.5 * 0.15 * 0.344 * 0.1f64.cos() + 0.115 * 0.1f64.sin();
    near(m.shown_area_m2(&Vector3::new(0.0, 0.0, 1.0), Some(&level)), a);
}
