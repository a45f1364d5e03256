//! Localisation: blob (centroid, area) -> leader position in the camera frame and in the body
//! frame.
//!
//! Geometry (the contract's, shared with the Python renderer):
//! - Image W x H pixels (the model input), pixel (i, j) covers [i, i+1) x [j, j+1), its centre
//!   is (i + 0.5, j + 0.5) (the blob centroid, [`crate::measure`], averages those), and the
//!   image's outer corners are (0, 0) and (W, H). Pinhole with the principal point at (W/2, H/2)
//!   and focal lengths fx = (W/2) / tan(hfov/2), fy = (H/2) / tan(vfov/2), in pixels (the
//!   configured degrees times pi/180).
//! - Camera frame: x right, y down, z forward along the optical axis, metres. A point (X, Y, Z)
//!   projects to u = W/2 + fx X/Z, v = H/2 + fy Y/Z.
//!
//! Range from area. A planar patch of area a with unit normal n, at camera-frame position
//! p = Z q (q = (X/Z, Y/Z, 1), the ray through its image), covers a |n . q| fx fy / Z^2 pixels
//! (the solid angle a |n . p| / |p|^3 times the pixels per steradian there, fx fy |p|^3 / Z^3).
//! The leader is modelled as such faces, seen from behind (front, a_f = width * height *
//! silhouette_fill), from the side (a_s), from above (a_t) and from below (a_b), with normals
//! along the forward, right and down axes of the frame it is assumed level in: the follower's
//! level frame when the frame carries the follower's attitude, its body frame otherwise
//! (formation flight: both level, same heading). With q_l = R q that ray in that frame
//! (R = level_from_body * body_from_camera), the leader shows
//!
//! ```text
//! a(q) = (a_f |q_l.x| + a_s |q_l.y| + a_v |q_l.z|) k(q_l.z / |q_l.x|)
//! ```
//!
//! with a_v = a_t when the ray points down (q_l.z > 0: the leader below, seen from above) and
//! a_b otherwise, and k the elevation gain (`leader.elevation_gain`, given at elevations -0.2,
//! -0.15, ..., 0.2, linear between them): a quadcopter's apparent area is neither symmetric nor
//! linear in elevation. From below its arms, motors and landing gear show beside the discs;
//! seen from just above, the procedural airframe's discs hide behind its arms' plane, so its
//! area stays flat up to 0.05 before it grows (k = 0.865 there). On views the fit never saw
//! (`benches/range/area_model_fit.json`, `followerml fill --json`), range from the exact
//! silhouette was 3.9 % long seen from above and 4.5 % short from below with one symmetric
//! linear term (the model before), 0.3 % long and 0.9 % short with this one; the median
//! |ratio - 1| went from 4.4 % to 1.7 %.
//!
//! For a box, a_s and a_t are its side and top areas. A quadcopter's parts overlap in
//! projection, so its a_s and a_t are fitted to its apparent area over the views a follower has
//! (`followerml fill`; near the axis, where |q_l.x| = 1 and the growth is linear). A
//! straight-ahead leader shows only its front; one 10 % of the range above or below the axis
//! shows 10 % of a_t more, and the procedural airframe's a_t (its propeller discs) is about four
//! times its front, so that is +40 % of area. On the replay clip, where the leader sways up to
//! 15 % of the range up and down and 20 % sideways, the frontal term alone (fill 0.357) made range from the
//! exact silhouette 16 % short (median); with the fitted model it is 3 % short.
//! A network marks
//! more or less than the true silhouette (its blob area gain g = blob area / silhouette area:
//! below 1 when it marks only the leader's core, above when it bleeds into the surroundings;
//! the export measures it and stores it in the model file), so the blob's n = A_t W H pixels
//! stand for g a(q) fx fy / Z^2 and
//!
//! ```text
//! Z = sqrt(g a(q) fx fy / (A_t W H))
//! ```
//!
//! Fitted range model (issue 13): one gain for every blob is crude (a small, dim or cut-off blob
//! loses more of the leader to the threshold than a large one), so when the model file carries
//! a fitted range model ([`crate::range`]), the pipeline predicts the silhouette's pixels n_sil
//! from the blob's features and ranges with [`CameraModel::camera_point_from_silhouette`],
//! Z = sqrt(a(q) fx fy / n_sil) with a(q) *without* the gain (the fit replaces it); the fix's
//! depth noise is then the fit's spread for that blob ([`CameraModel::measurement_cov`] takes a
//! relative range std per fix). [`CameraModel::camera_point`] and [`CameraModel::fix`] are the
//! area estimate, unchanged.
//!
//! Bearing from the centroid (cx, cy), inverting the projection at that depth:
//! X = (cx - W/2) Z / fx, Y = (cy - H/2) Z / fy. The leader's "position" is the centre of its
//! bounding box, which the mass centroid of a level, symmetric silhouette approximates.
//!
//! Body frame (FRD: x forward, y right, z down, origin at the follower's reference point):
//! p_body = R_bc p_cam + t, where R_bc = R_z(yaw) R_y(pitch) R_x(roll) B is the configured
//! mounting (see [`mount_rotation`]; B maps a forward-looking camera's axes, so
//! that with zero angles forward = z_cam, right = x_cam, down = y_cam) and t is the camera's
//! offset in the body frame.
//!
//! Attitude de-rotation (optional, `link.attitude_derotation`): a multicopter tilts to move,
//! and the camera tilts with it, so a level leader straight ahead appears lower in the image
//! when the follower pitches up (and higher when it pitches down to accelerate). Given the
//! follower's roll and pitch, [`level_from_body`] turns a body-frame vector into the level
//! frame that keeps the body's heading (x forward on the horizon, y right, z down). Yaw is left
//! alone on purpose: the velocity setpoints go out in `MAV_FRAME_BODY_NED`, which the autopilot
//! rotates by yaw only, so that level, yaw-only frame is the one the commands are meant in.
//!
//! The error of Z grows with range (dZ/Z = -1/2 dA/A, and the area of a distant blob is a few
//! pixels), which [`CameraModel::measurement_cov`] expresses for the filter.
//!
//! One forward model: `scripts/followerml/forward.py` is the only Python copy of these formulas
//! (the renderer, the simulator and the Python benchmark use it), built with the same
//! arithmetic. `tests/fixtures/forward_model_golden.json` (written by `python -m
//! followerml.forward golden`) holds 42 cases over image size, field of view, pixel (corners
//! included), area, gain, mounting, attitude and area model; `tests/forward_model.rs` checks
//! these functions against it, and `scripts/tests/test_forward_model.py` the Python copy, both
//! to 1e-9 relative and both with the same hand-derived cases.

use nalgebra::{Matrix3, Vector3};

use crate::track::TrackConfig;
use nalgebra::Rotation3;

/// `[camera]`, validated (owned here; `crate::config` loads it).
#[derive(Debug, Clone)]
pub struct CameraConfig {
    /// Horizontal / vertical field of view, radians.
    pub hfov_rad: f64,
    pub vfov_rad: f64,
    /// Rotation taking camera-frame vectors (x right, y down, z forward) to body FRD.
    pub body_from_camera: Matrix3<f64>,
    /// Camera optical centre in body FRD, metres.
    pub offset_body_m: Vector3<f64>,
}

#[derive(Debug, Clone)]
pub struct LeaderConfig {
    pub width_m: f64,
    pub height_m: f64,
    pub silhouette_fill: f64,
    pub side_area_m2: f64,
    /// Seen from above (the level-frame ray points down) and from below, m^2.
    pub top_area_m2: f64,
    pub bottom_area_m2: f64,
    /// The linear model's correction at elevations [`ELEVATION_KNOTS`] (see [`Faces::shown`]).
    pub elevation_gain: [f64; ELEVATION_KNOTS.len()],
}

/// The elevations (q_d / |q_f| of the level-frame ray, down positive) where `elevation_gain`
/// is given: -0.2 to 0.2 in steps of 0.05.
pub const ELEVATION_KNOTS: [f64; 9] = [-0.2, -0.15, -0.1, -0.05, 0.0, 0.05, 0.1, 0.15, 0.2];

impl LeaderConfig {
    /// Effective frontal area, m^2 (width * height * fill).
    pub fn effective_area_m2(&self) -> f64 {
        self.width_m * self.height_m * self.silhouette_fill
    }

    /// The apparent-area model's coefficients, m^2: front (width * height * fill), side, top
    /// and bottom (the growth per unit |q_r| of the level-frame ray, and per unit q_d when it
    /// points down, seen from above, and up, seen from below): see [`crate::localise`].
    pub fn face_areas_m2(&self) -> Faces {
        Faces {
            front: self.effective_area_m2(),
            side: self.side_area_m2,
            top: self.top_area_m2,
            bottom: self.bottom_area_m2,
            elevation_gain: self.elevation_gain,
        }
    }
}

/// The leader's faces of the apparent-area model, m^2 (see the module notes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Faces {
    pub front: f64,
    pub side: f64,
    /// Seen from above: the level-frame ray to the leader points down (q_d > 0).
    pub top: f64,
    /// Seen from below (q_d < 0).
    pub bottom: f64,
    /// The correction at [`ELEVATION_KNOTS`] (1 everywhere: the linear model alone).
    pub elevation_gain: [f64; ELEVATION_KNOTS.len()],
}

impl Faces {
    /// a(q) for the level-frame ray `l` (forward, right, down): the linear model times the
    /// elevation gain at e = l.z / |l.x| (linear between the knots, the end value beyond).
    pub fn shown(&self, l: &Vector3<f64>) -> f64 {
        let vertical = if l.z > 0.0 { self.top } else { self.bottom };
        let linear = self.front * l.x.abs() + self.side * l.y.abs() + vertical * l.z.abs();
        linear * elevation_gain_at(&self.elevation_gain, l.z / l.x.abs().max(1e-9))
    }

    /// Every face times `k` (the elevation gain is a ratio: unchanged).
    pub fn scaled(&self, k: f64) -> Self {
        Self { front: self.front * k, side: self.side * k, top: self.top * k, bottom: self.bottom * k, ..*self }
    }
}

/// `gain` (at [`ELEVATION_KNOTS`]) at elevation `e`: linear between the knots, the end values
/// beyond them (NaN gives the first).
pub fn elevation_gain_at(gain: &[f64; ELEVATION_KNOTS.len()], e: f64) -> f64 {
    const FIRST: f64 = ELEVATION_KNOTS[0];
    const STEP: f64 = 0.05;
    let last = ELEVATION_KNOTS.len() - 1;
    let x = ((e - FIRST) / STEP).clamp(0.0, last as f64);
    let x = if x.is_nan() { 0.0 } else { x };
    let i = (x.floor() as usize).min(last - 1);
    let frac = x - i as f64;
    gain[i] + frac * (gain[i + 1] - gain[i])
}

/// The mounting rotation: body_from_camera = R_z(yaw) R_y(pitch) R_x(roll) * B, where B maps the
/// camera axes (x right, y down, z forward) onto a forward-looking camera's body axes
/// (forward = z_cam, right = x_cam, down = y_cam). Positive pitch tilts the camera up
/// (aerospace convention: rotation about body y, right-handed).
pub fn mount_rotation(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> Matrix3<f64> {
    #[rustfmt::skip]
    let b = Matrix3::new(
        0.0, 0.0, 1.0,
        1.0, 0.0, 0.0,
        0.0, 1.0, 0.0,
    );
    let r = Rotation3::from_euler_angles(roll_rad, pitch_rad, yaw_rad);
    r.matrix() * b
}

/// The rotation from the body frame (FRD) to the level, yaw-only frame, for roll and pitch in
/// rad (the autopilot's ATTITUDE convention: Z-Y-X Euler angles, roll about x, pitch about y,
/// positive pitch = nose up): R = R_y(pitch) R_x(roll), p_level = R p_body, and a covariance
/// turns into R C R^T.
pub fn level_from_body(roll_rad: f64, pitch_rad: f64) -> Matrix3<f64> {
    let (sr, cr) = roll_rad.sin_cos();
    let (sp, cp) = pitch_rad.sin_cos();
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cr, -sr, 0.0, sr, cr);
    let ry = Matrix3::new(cp, 0.0, sp, 0.0, 1.0, 0.0, -sp, 0.0, cp);
    ry * rx
}

/// Intrinsics and mounting, fixed at start-up.
#[derive(Debug, Clone)]
pub struct CameraModel {
    pub width: usize,
    pub height: usize,
    /// Focal lengths, pixels.
    pub fx: f64,
    pub fy: f64,
    pub body_from_camera: Matrix3<f64>,
    pub offset_body_m: Vector3<f64>,
    /// The leader's projected areas as the model's blob sees them, m^2: front, side and top
    /// (normals forward, right, down in the level or body frame), each times the model's blob
    /// area gain.
    pub leader_faces_m2: Faces,
    /// The model's blob area gain g that `leader_faces_m2` is multiplied by (1 until
    /// [`Self::with_blob_area_gain`]), dimensionless; [`Self::camera_point_from_silhouette`]
    /// takes it back out.
    pub blob_area_gain: f64,
}

/// A leader position fix from one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    /// Camera frame (x right, y down, z forward), metres.
    pub cam_m: Vector3<f64>,
    /// Body frame FRD, metres.
    pub body_m: Vector3<f64>,
}

impl CameraModel {
    pub fn new(width: usize, height: usize, cam: &CameraConfig, leader: &LeaderConfig) -> Self {
        let fx = (width as f64 / 2.0) / (cam.hfov_rad / 2.0).tan();
        let fy = (height as f64 / 2.0) / (cam.vfov_rad / 2.0).tan();
        Self {
            width,
            height,
            fx,
            fy,
            body_from_camera: cam.body_from_camera,
            offset_body_m: cam.offset_body_m,
            leader_faces_m2: leader.face_areas_m2(),
            blob_area_gain: 1.0,
        }
    }

    /// The same camera for a model whose blob area gain is `gain` (see the module notes).
    pub fn with_blob_area_gain(mut self, gain: f64) -> Self {
        self.leader_faces_m2 = self.leader_faces_m2.scaled(gain);
        self.blob_area_gain *= gain;
        self
    }

    /// The area the leader shows along the camera-frame ray `q` (z component 1), m^2: a(q) of
    /// the module notes, times the blob area gain. `level` is level_from_body of the follower's
    /// attitude, if known.
    pub fn shown_area_m2(&self, q: &Vector3<f64>, level: Option<&Matrix3<f64>>) -> f64 {
        let body = self.body_from_camera * q;
        let l = level.map_or(body, |r| r * body);
        self.leader_faces_m2.shown(&l)
    }

    /// The pixels the leader covers at camera-frame position `cam` (in front of the camera):
    /// the forward model that [`Self::camera_point`] inverts.
    pub fn leader_pixels(&self, cam: &Vector3<f64>, level: Option<&Matrix3<f64>>) -> f64 {
        let q = cam / cam.z;
        self.shown_area_m2(&q, level) * self.fx * self.fy / (cam.z * cam.z)
    }

    /// Camera-frame position from centroid (pixels) and area fraction, for a follower whose
    /// attitude gives `level` (None: assume it level); None if the area is not positive.
    pub fn camera_point(
        &self,
        centroid_px: [f64; 2],
        area_frac: f64,
        level: Option<&Matrix3<f64>>,
    ) -> Option<Vector3<f64>> {
        if area_frac.is_nan() || area_frac <= 0.0 {
            return None;
        }
        let (w, h) = (self.width as f64, self.height as f64);
        let q = Vector3::new((centroid_px[0] - w / 2.0) / self.fx, (centroid_px[1] - h / 2.0) / self.fy, 1.0);
        let z = (self.shown_area_m2(&q, level) * self.fx * self.fy / (area_frac * w * h)).sqrt();
        Some(q * z)
    }

    /// Camera-frame position from the centroid (pixels) and the pixels the leader's true
    /// silhouette covers (`silhouette_px`, e.g. [`crate::range::RangeModel::silhouette_px`]):
    /// the position at the range where the leader's shown area a(q), without the blob area
    /// gain, covers that many pixels, Z = sqrt(a(q) fx fy / silhouette_px). The same as
    /// [`Self::camera_point`] with area_frac = g silhouette_px / (W H). None if `silhouette_px`
    /// is not positive.
    pub fn camera_point_from_silhouette(
        &self,
        centroid_px: [f64; 2],
        silhouette_px: f64,
        level: Option<&Matrix3<f64>>,
    ) -> Option<Vector3<f64>> {
        if silhouette_px.is_nan() || silhouette_px <= 0.0 {
            return None;
        }
        let n = (self.width * self.height) as f64;
        self.camera_point(centroid_px, self.blob_area_gain * silhouette_px / n, level)
    }

    /// Camera frame -> body frame.
    pub fn to_body(&self, cam: &Vector3<f64>) -> Vector3<f64> {
        self.body_from_camera * cam + self.offset_body_m
    }

    /// Body frame -> camera frame (the inverse of [`Self::to_body`]).
    pub fn to_camera(&self, body: &Vector3<f64>) -> Vector3<f64> {
        self.body_from_camera.transpose() * (body - self.offset_body_m)
    }

    /// Both frames at once (see [`Self::camera_point`]).
    pub fn fix(&self, centroid_px: [f64; 2], area_frac: f64, level: Option<&Matrix3<f64>>) -> Option<Fix> {
        let cam_m = self.camera_point(centroid_px, area_frac, level)?;
        Some(Fix { cam_m, body_m: self.to_body(&cam_m) })
    }

    /// Projects a camera-frame point to pixels (for tests and overlays).
    pub fn project(&self, cam: &Vector3<f64>) -> [f64; 2] {
        [self.width as f64 / 2.0 + self.fx * cam.x / cam.z, self.height as f64 / 2.0 + self.fy * cam.y / cam.z]
    }

    /// Projects a body-frame point into the image (pixels), if it is in front of the camera.
    pub fn project_body(&self, body: &Vector3<f64>) -> Option<[f64; 2]> {
        let cam = self.to_camera(body);
        (cam.z > 1e-6).then(|| self.project(&cam))
    }

    /// Measurement covariance of a fix, in the body frame: in the camera frame, lateral
    /// sigma = centroid_std_px * Z / f (a pixel of centroid error is Z/f metres), depth
    /// sigma = range_std_frac * Z, each at least min_std_m; then rotated, R_b = R_bc R_c R_bc^T.
    /// `range_std_frac` (the relative range std of this fix, e.g. a fitted range model's
    /// spread / 2) overrides `track.range_std_frac` when given; the floor still applies.
    pub fn measurement_cov(&self, cam: &Vector3<f64>, t: &TrackConfig, range_std_frac: Option<f64>) -> Matrix3<f64> {
        let z = cam.z.abs();
        let sx = (t.centroid_std_px * z / self.fx).max(t.min_std_m);
        let sy = (t.centroid_std_px * z / self.fy).max(t.min_std_m);
        let sz = (range_std_frac.unwrap_or(t.range_std_frac) * z).max(t.min_std_m);
        let rc = Matrix3::from_diagonal(&Vector3::new(sx * sx, sy * sy, sz * sz));
        self.body_from_camera * rc * self.body_from_camera.transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::mount_rotation;
    use super::*;
    use crate::config::Config;
    use std::path::Path;

    fn model() -> CameraModel {
        let c = Config::defaults(Path::new("/"));
        CameraModel::new(96, 72, &c.camera, &c.leader)
    }

    #[test]
    fn to_camera_inverts_to_body_for_a_mounted_offset_camera() {
        let mut m = model();
        m.body_from_camera = mount_rotation(0.05, 20f64.to_radians(), -0.1);
        m.offset_body_m = Vector3::new(0.1, -0.02, 0.05);
        for cam in [Vector3::new(0.0, 0.0, 2.0), Vector3::new(0.3, -0.2, 1.5)] {
            assert!((m.to_camera(&m.to_body(&cam)) - cam).norm() < 1e-12);
        }
    }

    #[test]
    fn focal_lengths_follow_the_contract() {
        let m = model();
        assert!((m.fx - 48.0 / (18.5f64).to_radians().tan()).abs() < 1e-9);
        assert!((m.fy - 36.0 / (14.0f64).to_radians().tan()).abs() < 1e-9);
    }

    #[test]
    fn area_and_centroid_invert_the_projection() {
        let m = model();
        let tilted = level_from_body(0.1, -0.2);
        for p in [Vector3::new(0.0, 0.0, 2.0), Vector3::new(0.3, -0.2, 1.5), Vector3::new(-0.8, 0.4, 4.0)] {
            for level in [None, Some(&tilted)] {
                let n = m.leader_pixels(&p, level);
                let c = m.project(&p);
                let got = m.camera_point(c, n / (96.0 * 72.0), level).unwrap();
                assert!((got - p).norm() < 1e-9, "{got} vs {p}");
            }
        }
        assert!(m.camera_point([48.0, 36.0], 0.0, None).is_none());
    }

    proptest::proptest! {
        /// Whatever the position in view, the mounting and the follower's attitude, the fix
        /// from the pixels the leader covers is the leader's position.
        #[test]
        fn camera_point_inverts_the_forward_model(u in 0.0f64..96.0, v in 0.0f64..72.0, z in 0.5f64..12.0,
                                                  roll in -0.5f64..0.5, pitch in -0.5f64..0.5,
                                                  mount_pitch in -0.5f64..0.5, attitude in proptest::bool::ANY) {
            let mut m = model();
            m.body_from_camera = mount_rotation(0.0, mount_pitch, 0.0);
            let p = Vector3::new((u - 48.0) * z / m.fx, (v - 36.0) * z / m.fy, z);
            let level = level_from_body(roll, pitch);
            let level = attitude.then_some(&level);
            let n = m.leader_pixels(&p, level);
            proptest::prop_assert!(n > 0.0 && n.is_finite());
            let got = m.camera_point(m.project(&p), n / (96.0 * 72.0), level).unwrap();
            proptest::prop_assert!((got - p).norm() < 1e-9 * z, "{} vs {}", got, p);
        }
    }

    #[test]
    fn an_off_axis_leader_shows_its_top_bottom_and_side() {
        // The linear model alone (the elevation gain is checked below).
        let mut m = model();
        m.leader_faces_m2.elevation_gain = [1.0; ELEVATION_KNOTS.len()];
        let f = m.leader_faces_m2;
        let px = |p: Vector3<f64>| m.leader_pixels(&p, None);
        // Straight ahead: the front only, a_f fx fy / Z^2.
        let ahead = px(Vector3::new(0.0, 0.0, 2.0));
        assert!((ahead - f.front * m.fx * m.fy / 4.0).abs() < 1e-9);
        // 10 % of the range above the axis: a_f + 0.1 a_b (seen from below); below it,
        // a_f + 0.1 a_t (seen from above).
        let above = px(Vector3::new(0.0, -0.2, 2.0));
        assert!((above / ahead - (1.0 + 0.1 * f.bottom / f.front)).abs() < 1e-9);
        let below = px(Vector3::new(0.0, 0.2, 2.0));
        assert!((below / ahead - (1.0 + 0.1 * f.top / f.front)).abs() < 1e-9);
        // To the side: the side face instead.
        assert!((px(Vector3::new(0.4, 0.0, 2.0)) / ahead - (1.0 + 0.2 * f.side / f.front)).abs() < 1e-9);
        // The defaults (procedural airframe): top and bottom are several times the front, so
        // an off-axis leader measured with the front alone would come out much too near; from
        // below, arms and landing gear show beside the discs.
        assert!(f.top > 3.0 * f.front && f.bottom > f.top && f.side > 0.0, "{f:?}");
        // A follower pitched down 0.1 rad sees a leader straight ahead of its body 0.1 rad below
        // its level plane: de-rotated, the top shows; pitched up, the bottom.
        for (pitch, face) in [(-0.1, f.top), (0.1, f.bottom)] {
            let pitched = level_from_body(0.0, pitch);
            let r = m.leader_pixels(&Vector3::new(0.0, 0.0, 2.0), Some(&pitched)) / ahead;
            assert!((r - (0.1f64.cos() + 0.1f64.sin() * face / f.front)).abs() < 1e-9, "{r}");
        }
    }

    #[test]
    fn the_elevation_gain_interpolates_between_knots_and_holds_beyond() {
        let gain = [0.9, 1.1, 1.0, 1.2, 1.0, 0.8, 1.0, 1.05, 1.3];
        for (k, &e) in ELEVATION_KNOTS.iter().enumerate() {
            assert!((elevation_gain_at(&gain, e) - gain[k]).abs() < 1e-12, "knot {e}");
        }
        assert!((elevation_gain_at(&gain, 0.025) - 0.9).abs() < 1e-12);
        assert!((elevation_gain_at(&gain, -0.1875) - 0.95).abs() < 1e-12);
        for (e, want) in [(-0.5, 0.9), (0.21, 1.3), (9.0, 1.3), (f64::NEG_INFINITY, 0.9), (f64::NAN, 0.9)] {
            assert_eq!(elevation_gain_at(&gain, e), want, "{e}");
        }
        // In the model: a leader 0.05 of the range below the axis (seen from above) shows the
        // linear model's area times the gain there; the default airframe's is below 1 (seen
        // from just above, its discs hide behind the arms' plane).
        let mut m = model();
        let linear = {
            let mut l = m.clone();
            l.leader_faces_m2.elevation_gain = [1.0; ELEVATION_KNOTS.len()];
            l.leader_pixels(&Vector3::new(0.0, 0.1, 2.0), None)
        };
        let shown = m.leader_pixels(&Vector3::new(0.0, 0.1, 2.0), None);
        assert!((shown / linear - m.leader_faces_m2.elevation_gain[5]).abs() < 1e-12);
        assert!(m.leader_faces_m2.elevation_gain[5] < 1.0);
        m.leader_faces_m2.elevation_gain = gain;
        let p = Vector3::new(0.3, -0.3, 2.0);
        let got = m.camera_point(m.project(&p), m.leader_pixels(&p, None) / (96.0 * 72.0), None).unwrap();
        assert!((got - p).norm() < 1e-9, "the range inverts the gained model: {got}");
    }

    #[test]
    fn image_centre_is_straight_ahead_in_body_frame() {
        let m = model();
        let f = m.fix([48.0, 36.0], 0.01, None).unwrap();
        assert!(f.body_m.x > 0.0 && f.body_m.y.abs() < 1e-12 && f.body_m.z.abs() < 1e-12);
        // Right of centre is body +y, below centre is body +z (down).
        let f = m.fix([60.0, 50.0], 0.01, None).unwrap();
        assert!(f.body_m.y > 0.0 && f.body_m.z > 0.0);
    }

    #[test]
    fn mounting_rotation_and_offset_apply() {
        let mut m = model();
        m.body_from_camera = mount_rotation(0.0, 20f64.to_radians(), 0.0);
        m.offset_body_m = Vector3::new(0.1, 0.0, 0.05);
        // Straight along a camera pitched up 20 deg: forward and up (negative z).
        let p = m.to_body(&Vector3::new(0.0, 0.0, 2.0));
        assert!((p.x - (0.1 + 2.0 * 20f64.to_radians().cos())).abs() < 1e-12);
        assert!((p.z - (0.05 - 2.0 * 20f64.to_radians().sin())).abs() < 1e-12);
    }

    #[test]
    fn level_from_body_undoes_roll_and_pitch() {
        // A point straight ahead on the horizon, seen from a body pitched up by 0.2 rad,
        // appears below the body x axis (z > 0 in FRD); de-rotation puts it back.
        let pitch: f64 = 0.2;
        let p = level_from_body(0.0, pitch) * Vector3::new(pitch.cos() * 3.0, 0.0, pitch.sin() * 3.0);
        assert!((p - Vector3::new(3.0, 0.0, 0.0)).norm() < 1e-12, "{p}");
        // Roll right by 0.3 rad: a point to the right on the horizon appears above body y.
        let roll: f64 = 0.3;
        let p = level_from_body(roll, 0.0) * Vector3::new(0.0, roll.cos() * 2.0, -roll.sin() * 2.0);
        assert!((p - Vector3::new(0.0, 2.0, 0.0)).norm() < 1e-12, "{p}");
        // Z-Y-X Euler angles with yaw zero: nalgebra's roll-pitch-yaw rotation agrees.
        let (roll, pitch) = (0.25, -0.4);
        let r = level_from_body(roll, pitch);
        let euler = *nalgebra::Rotation3::from_euler_angles(roll, pitch, 0.0).matrix();
        assert!((r - euler).norm() < 1e-12, "{r} vs {euler}");
        // A rotation: orthonormal, determinant 1; zero attitude is the identity.
        assert!((r * r.transpose() - Matrix3::identity()).norm() < 1e-12 && (r.determinant() - 1.0).abs() < 1e-12);
        assert_eq!(level_from_body(0.0, 0.0), Matrix3::identity());
    }

    #[test]
    fn measurement_noise_grows_with_range_and_is_spd() {
        let m = model();
        let t = Config::defaults(Path::new("/")).track;
        let near = m.measurement_cov(&Vector3::new(0.0, 0.0, 1.0), &t, None);
        let far = m.measurement_cov(&Vector3::new(0.0, 0.0, 4.0), &t, None);
        assert!(far.trace() > near.trace());
        assert!(far.cholesky().is_some());
        // Depth noise is along body x for a forward camera.
        assert!(far[(0, 0)] > far[(1, 1)] && far[(0, 0)] > far[(2, 2)]);
        assert!((far[(0, 0)] - (t.range_std_frac * 4.0).powi(2)).abs() < 1e-12);
        // A fix's own relative range std overrides the config's, down to the floor.
        let own = m.measurement_cov(&Vector3::new(0.0, 0.0, 4.0), &t, Some(0.05));
        assert!((own[(0, 0)] - 0.2f64.powi(2)).abs() < 1e-12, "{own}");
        assert_eq!((own[(1, 1)], own[(2, 2)]), (far[(1, 1)], far[(2, 2)]), "the bearing noise is the same");
        let floored = m.measurement_cov(&Vector3::new(0.0, 0.0, 4.0), &t, Some(0.0));
        assert!((floored[(0, 0)] - t.min_std_m.powi(2)).abs() < 1e-15 && floored.cholesky().is_some(), "{floored}");
    }

    #[test]
    fn the_silhouette_fix_inverts_the_forward_model_without_the_gain() {
        let tilted = level_from_body(0.1, -0.2);
        for gain in [1.0, 0.4, 2.5] {
            let m = model().with_blob_area_gain(gain);
            assert_eq!(m.blob_area_gain, gain);
            // leader_pixels counts the pixels of the blob (gain included): the silhouette's are
            // that divided by the gain.
            for p in [Vector3::new(0.0, 0.0, 2.0), Vector3::new(0.3, -0.2, 1.5), Vector3::new(-0.8, 0.4, 4.0)] {
                for level in [None, Some(&tilted)] {
                    let silhouette = m.leader_pixels(&p, level) / gain;
                    let got = m.camera_point_from_silhouette(m.project(&p), silhouette, level).unwrap();
                    assert!((got - p).norm() < 1e-9, "gain {gain}: {got} vs {p}");
                    // The same position as the gain-free camera's from the same pixels.
                    let plain = model().camera_point(m.project(&p), silhouette / (96.0 * 72.0), level).unwrap();
                    assert!((got - plain).norm() < 1e-9, "gain {gain}: {got} vs {plain}");
                }
            }
            for bad in [0.0, -1.0, f64::NAN] {
                assert_eq!(m.camera_point_from_silhouette([48.0, 36.0], bad, None), None);
            }
        }
        // Applied twice, the gains multiply, as the faces do.
        assert!((model().with_blob_area_gain(0.5).with_blob_area_gain(3.0).blob_area_gain - 1.5).abs() < 1e-15);
    }
}
