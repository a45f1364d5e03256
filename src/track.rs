//! Tracking: a constant-velocity Kalman filter on the leader's position relative to the
//! follower, in the body frame (FRD, metres).
//!
//! State x = [p; v] (6), with p the leader position and v its rate of change. Between frames,
//! dt = t_frame - t_previous (seconds, from the frame timestamps):
//!
//! ```text
//! F = [I  dt I; 0  I]
//! Q = sigma_a^2 [dt^4/4 I  dt^3/2 I; dt^3/2 I  dt^2 I]   (white-noise acceleration)
//! ```
//!
//! A fix z = p_body with covariance R (from [`crate::localise::CameraModel::measurement_cov`],
//! growing with range) is gated by its squared Mahalanobis distance d^2 = y^T S^-1 y,
//! y = z - H x, S = H P H^T + R. The update uses the Joseph form and re-symmetrises P, so P
//! stays symmetric positive definite.
//!
//! Bearing only when the range disagrees: the bearing of a fix (a pixel or two of centroid) is
//! far better than its range (from the blob's area, which the network's misses and bleeds
//! change), so a fix whose range is wrong should still steer the track sideways rather than
//! be thrown away. A fix carries its line of sight ([`Bearing`]: the camera's position o in the
//! filter frame, the unit ray u to the fix). When the full fix is gated, the filter tries the
//! bearing-only fix: the point on the ray at the predicted track's distance along it,
//! r = (x_pred - o) . u, z' = o + r u (r > 0: the track in front of the camera), with
//! covariance R' = s^2 (I - u u^T) R (I - u u^T) + L^2 u u^T, L = 10 max(r, 1) m (the range
//! essentially unknown) and s = r / |z - o|: the fix's spread across the ray is an angle
//! times its own range, so at the track's range it scales by their ratio (a fix at twice the
//! range would otherwise pull the track sideways half as hard as it should, one at half the
//! range twice as hard). If z' is inside the gate it updates the track
//! ([`FixOutcome::BearingOnly`]); otherwise the fix is an outlier and the filter coasts as if
//! there were none ([`FixOutcome::Gated`]).
//!
//! A run of fixes whose full 3-D fix is gated for `reinit_after_s` (every frame with a fix,
//! none accepted in full: bearing-only updates count in the run) means the leader is somewhere
//! the filter did not expect (a false track, a jump, or a range that has drifted): the track
//! restarts on the latest fix, if that fix is one the run vouches for. A bearing-only fix is,
//! `reinit_after_s` after the first bearing-only update of the run: the range has drifted, and
//! the fix has the track's bearing. A fix gated in bearing too is when the fixes gated in
//! bearing have themselves run for `reinit_after_s`. Each kind counts its own run: otherwise a
//! run of bearing-only updates (the leader's blob cut by the image border, say) would hand the
//! track to the first blob elsewhere that the next frame offers, and a run of gated fixes (the
//! leader, after the track drifted) would hand it to a blob whose bearing the grown gate let in
//! for a frame or two. On the labelled webcam frames both happened, with a patch of background
//! in a top corner as the other blob.
//!
//! A new track is not acted on at once: it is `confirming` until `confirm_fixes` consecutive
//! frames have given fixes that the filter accepted (in full or for their bearing). A single false detection (a blob of
//! clutter for one frame) therefore never moves the drone; the cost is a delay of
//! `confirm_fixes - 1` frames when the leader appears.
//!
//! States: `searching` (no track yet), `confirming` (a new track collecting fixes; no
//! estimate for the controller), `tracking` (a fix was accepted this frame, in full or for its
//! bearing), `coasting`
//! (no accepted fix this frame, the last one within `lost_after_s`), `lost` (none for longer;
//! the estimate is dropped and the next fix starts a new track).
//!
//! The model ignores the follower's own rotation between frames; at the 0.2 m/s speed limit
//! and the frame rate the filter runs at, its process noise absorbs it.

use nalgebra::{Matrix3, Matrix6, SMatrix, Vector3, Vector6};

/// `[track]`, validated (owned here; `crate::config` loads it).
#[derive(Debug, Clone)]
pub struct TrackConfig {
    pub min_range_m: f64,
    pub max_range_m: f64,
    pub acquire_max_range_m: f64,
    pub accel_std_mps2: f64,
    pub centroid_std_px: f64,
    pub range_std_frac: f64,
    pub min_std_m: f64,
    pub init_velocity_std_mps: f64,
    pub gate_mahalanobis_sq: f64,
    pub lost_after_s: f64,
    pub reinit_after_s: f64,
    pub confirm_fixes: u32,
}

/// Track state, as written to telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TrackState {
    #[default]
    Searching,
    Confirming,
    Tracking,
    Coasting,
    Lost,
}

impl TrackState {
    pub fn as_str(self) -> &'static str {
        match self {
            TrackState::Searching => "searching",
            TrackState::Confirming => "confirming",
            TrackState::Tracking => "tracking",
            TrackState::Coasting => "coasting",
            TrackState::Lost => "lost",
        }
    }
    /// Whether the estimate is valid (the controller may act on it).
    pub fn has_estimate(self) -> bool {
        matches!(self, TrackState::Tracking | TrackState::Coasting)
    }
    /// Whether the filter holds a state it predicts and updates (a confirmed track, or a
    /// candidate being confirmed).
    fn filter_active(self) -> bool {
        self.has_estimate() || self == TrackState::Confirming
    }
}

/// What happened to the fix offered this frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum FixOutcome {
    /// No fix was offered.
    #[default]
    None,
    /// It started a new track.
    Initialised,
    /// It updated the track; d^2 given.
    Accepted { mahalanobis_sq: f64 },
    /// The full fix was gated (its d^2 given), but its bearing alone was inside the gate and
    /// updated the track (see the module notes).
    BearingOnly { mahalanobis_sq: f64 },
    /// It was rejected by the gate, in full and for its bearing; d^2 (of the full fix) given.
    Gated { mahalanobis_sq: f64 },
}

/// A fix's line of sight, in the filter's frame (the fix's own: body, or level).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bearing {
    /// The camera's position (its offset in the body frame, rotated as the fix is), m.
    pub origin_m: Vector3<f64>,
    /// Unit direction from the camera to the fix.
    pub direction: Vector3<f64>,
}

/// A fix offered to the filter: the leader's position, its covariance and, when known, the line
/// of sight it was measured along.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// The leader's position in the filter's frame (body FRD, or level), m.
    pub position_m: Vector3<f64>,
    /// Its covariance, m^2.
    pub covariance: Matrix3<f64>,
    /// The line of sight, for a bearing-only update when the range disagrees; None: the fix is
    /// taken in full or not at all.
    pub bearing: Option<Bearing>,
}

impl Observation {
    /// A fix without a line of sight.
    pub fn new(position_m: Vector3<f64>, covariance: Matrix3<f64>) -> Self {
        Self { position_m, covariance, bearing: None }
    }

    /// The same fix, seen from a camera at `origin_m` (same frame): the bearing is the unit
    /// ray from there to the fix. Without a bearing when the fix is at the camera (or not finite).
    pub fn seen_from(self, origin_m: Vector3<f64>) -> Self {
        let d = self.position_m - origin_m;
        let n = d.norm();
        let bearing = (n > 1e-9 && n.is_finite()).then(|| Bearing { origin_m, direction: d / n });
        Self { bearing, ..self }
    }
}

/// The filter and its state machine.
#[derive(Debug, Clone)]
pub struct Tracker {
    cfg: TrackConfig,
    state: TrackState,
    x: Vector6<f64>,
    p: Matrix6<f64>,
    /// Time of the filter's estimate.
    t: f64,
    /// Time of the last accepted fix.
    t_fix: f64,
    /// Start of the current run of frames with no fix accepted in full that began with a
    /// bearing-only update (fixes gated in bearing too continue it but do not start it), if any.
    bearing_run_since: Option<f64>,
    /// Start of the current run of frames whose fixes were gated in bearing too, if any.
    rejected_since: Option<f64>,
    /// Consecutive accepted fixes of the track being confirmed.
    confirmations: u32,
}

type Matrix36 = SMatrix<f64, 3, 6>;

/// The track's position predicted to some time, with the gate to meet fixes with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// Predicted leader position, body frame FRD (m).
    pub position_m: Vector3<f64>,
    /// Its covariance (m^2).
    pub covariance: Matrix3<f64>,
    gate_sq: f64,
}

impl Prediction {
    /// The squared Mahalanobis distance of a fix (body position, covariance) from the
    /// prediction, when it is inside the gate (`track.gate_mahalanobis_sq`), as the filter's
    /// update would compute it; None when it would be gated. Changes nothing.
    pub fn gated_distance_sq(&self, z: &Vector3<f64>, r: &Matrix3<f64>) -> Option<f64> {
        let (d2, _) = mahalanobis_sq(&(z - self.position_m), &(self.covariance + r))?;
        (d2 <= self.gate_sq).then_some(d2)
    }
}

/// The squared Mahalanobis distance y^T S^-1 y of an innovation `y` with covariance `s`, and
/// S^-1; None when S is singular.
fn mahalanobis_sq(y: &Vector3<f64>, s: &Matrix3<f64>) -> Option<(f64, Matrix3<f64>)> {
    let s_inv = s.try_inverse()?;
    Some(((y.transpose() * s_inv * y)[(0, 0)], s_inv))
}

impl Tracker {
    pub fn new(cfg: TrackConfig) -> Self {
        Self {
            cfg,
            state: TrackState::Searching,
            x: Vector6::zeros(),
            p: Matrix6::identity(),
            t: 0.0,
            t_fix: 0.0,
            bearing_run_since: None,
            rejected_since: None,
            confirmations: 0,
        }
    }

    pub fn state(&self) -> TrackState {
        self.state
    }
    /// Filtered leader position (body FRD, m), when the state has an estimate.
    pub fn position(&self) -> Option<Vector3<f64>> {
        self.state.has_estimate().then(|| self.x.fixed_rows::<3>(0).into_owned())
    }
    pub fn velocity(&self) -> Option<Vector3<f64>> {
        self.state.has_estimate().then(|| self.x.fixed_rows::<3>(3).into_owned())
    }
    pub fn covariance(&self) -> &Matrix6<f64> {
        &self.p
    }

    /// Advances to time `t` (seconds) and offers a fix, if any. Returns what became of it.
    pub fn step(&mut self, t: f64, fix: Option<Observation>) -> FixOutcome {
        if self.state.filter_active() {
            // Timestamps going backwards (a source restart) predict nothing rather than rewind.
            let dt = (t - self.t).max(0.0);
            self.predict(dt);
            self.t = self.t.max(t);
        }
        let outcome = match (self.state.filter_active(), fix) {
            (_, None) => FixOutcome::None,
            (false, Some(o)) => {
                self.initialise(t, o.position_m, o.covariance);
                FixOutcome::Initialised
            }
            (true, Some(o)) => {
                let reinit = self.cfg.reinit_after_s;
                let outcome = self.update(t, &o);
                let restart = match outcome {
                    // Taken for the bearing alone (the range disagrees), reinit_after_s after the
                    // first of a run of such updates: the range has drifted; restart on it.
                    FixOutcome::BearingOnly { .. } => t - *self.bearing_run_since.get_or_insert(t) >= reinit,
                    // Gated in bearing too: only a run of such fixes says the leader is there.
                    FixOutcome::Gated { .. } => t - *self.rejected_since.get_or_insert(t) >= reinit,
                    _ => false,
                };
                if restart {
                    self.initialise(t, o.position_m, o.covariance);
                    FixOutcome::Initialised
                } else {
                    outcome
                }
            }
        };
        if !matches!(outcome, FixOutcome::Gated { .. } | FixOutcome::BearingOnly { .. }) {
            self.bearing_run_since = None;
        }
        if !matches!(outcome, FixOutcome::Gated { .. }) {
            self.rejected_since = None;
        }
        self.state = match outcome {
            FixOutcome::Initialised => {
                self.confirmations = 1;
                self.confirmed_or_confirming()
            }
            FixOutcome::Accepted { .. } | FixOutcome::BearingOnly { .. } if self.state == TrackState::Confirming => {
                self.confirmations += 1;
                self.confirmed_or_confirming()
            }
            FixOutcome::Accepted { .. } | FixOutcome::BearingOnly { .. } => TrackState::Tracking,
            FixOutcome::None | FixOutcome::Gated { .. } => match self.state {
                // A candidate that misses a frame was not the leader: forget it.
                TrackState::Searching | TrackState::Confirming => TrackState::Searching,
                TrackState::Lost => TrackState::Lost,
                _ if t - self.t_fix > self.cfg.lost_after_s => TrackState::Lost,
                _ => TrackState::Coasting,
            },
        };
        outcome
    }

    /// The track predicted to time `t` (the filter itself unchanged), None when there is no
    /// track. The measurement asks it, once per frame, which of the heatmap's blobs the track
    /// expects ([`Prediction::gated_distance_sq`]).
    pub fn prediction_at(&self, t: f64) -> Option<Prediction> {
        if !self.state.filter_active() {
            return None;
        }
        let dt = (t - self.t).max(0.0);
        let (x, p) = if dt == 0.0 { (self.x, self.p) } else { self.propagated(dt) };
        Some(Prediction {
            position_m: x.fixed_rows::<3>(0).into_owned(),
            covariance: p.fixed_view::<3, 3>(0, 0).into_owned(),
            gate_sq: self.cfg.gate_mahalanobis_sq,
        })
    }

    fn confirmed_or_confirming(&self) -> TrackState {
        if self.confirmations >= self.cfg.confirm_fixes {
            TrackState::Tracking
        } else {
            TrackState::Confirming
        }
    }

    /// Forgets the track (back to searching).
    pub fn reset(&mut self) {
        self.state = TrackState::Searching;
    }

    fn initialise(&mut self, t: f64, z: Vector3<f64>, r: Matrix3<f64>) {
        self.x = Vector6::new(z.x, z.y, z.z, 0.0, 0.0, 0.0);
        self.p = Matrix6::zeros();
        self.p.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        let v = self.cfg.init_velocity_std_mps.powi(2);
        self.p.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * v));
        self.t = t;
        self.t_fix = t;
        self.bearing_run_since = None;
        self.rejected_since = None;
    }

    fn predict(&mut self, dt: f64) {
        if dt == 0.0 {
            return;
        }
        (self.x, self.p) = self.propagated(dt);
    }

    /// State and covariance propagated `dt` (> 0) seconds ahead (constant velocity, white
    /// acceleration noise); the covariance is symmetrised.
    fn propagated(&self, dt: f64) -> (Vector6<f64>, Matrix6<f64>) {
        let mut f = Matrix6::identity();
        f.fixed_view_mut::<3, 3>(0, 3).copy_from(&(Matrix3::identity() * dt));
        let q = self.cfg.accel_std_mps2.powi(2);
        let i3 = Matrix3::<f64>::identity();
        let mut qm = Matrix6::zeros();
        qm.fixed_view_mut::<3, 3>(0, 0).copy_from(&(i3 * (q * dt.powi(4) / 4.0)));
        qm.fixed_view_mut::<3, 3>(0, 3).copy_from(&(i3 * (q * dt.powi(3) / 2.0)));
        qm.fixed_view_mut::<3, 3>(3, 0).copy_from(&(i3 * (q * dt.powi(3) / 2.0)));
        qm.fixed_view_mut::<3, 3>(3, 3).copy_from(&(i3 * (q * dt * dt)));
        let p = f * self.p * f.transpose() + qm;
        (f * self.x, (p + p.transpose()) * 0.5)
    }

    /// The full fix if it is inside the gate, else its bearing alone if that is (see the module
    /// notes), else nothing.
    fn update(&mut self, t: f64, o: &Observation) -> FixOutcome {
        let d2 = match self.gated_update(t, &o.position_m, &o.covariance) {
            Ok(d2) => return FixOutcome::Accepted { mahalanobis_sq: d2 },
            Err(d2) => d2,
        };
        if let Some((z, r)) = o.bearing.as_ref().and_then(|b| self.bearing_fix(b, &o.position_m, &o.covariance)) {
            if self.gated_update(t, &z, &r).is_ok() {
                return FixOutcome::BearingOnly { mahalanobis_sq: d2 };
            }
        }
        FixOutcome::Gated { mahalanobis_sq: d2 }
    }

    /// The bearing-only fix of a fix with covariance `r` seen along `b`: the point of the ray
    /// at the predicted position's distance along it, with `r` kept across the ray (scaled
    /// from the fix's range to that distance) and the range left essentially unknown along it.
    /// None when the track is not in front of the camera along the ray, or the fix's range is
    /// not positive.
    fn bearing_fix(&self, b: &Bearing, z: &Vector3<f64>, r: &Matrix3<f64>) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let u = b.direction;
        let range = (self.x.fixed_rows::<3>(0) - b.origin_m).dot(&u);
        let fix_range = (z - b.origin_m).norm();
        if !(range > 0.0 && range.is_finite() && fix_range > 1e-9 && fix_range.is_finite()) {
            return None;
        }
        let uu = u * u.transpose();
        let across = Matrix3::identity() - uu;
        let l = 10.0 * range.max(1.0);
        let scale = range / fix_range;
        let rb = across * r * across.transpose() * (scale * scale) + uu * (l * l);
        Some((b.origin_m + u * range, (rb + rb.transpose()) * 0.5))
    }

    /// Updates with fix `z` (covariance `r`) when its d^2 is inside the gate: Ok(d^2), else
    /// Err(d^2) with the filter unchanged (infinite when S is singular).
    fn gated_update(&mut self, t: f64, z: &Vector3<f64>, r: &Matrix3<f64>) -> Result<f64, f64> {
        let mut h = Matrix36::zeros();
        h.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
        let y = z - h * self.x;
        let s = h * self.p * h.transpose() + r;
        let Some((d2, s_inv)) = mahalanobis_sq(&y, &s) else { return Err(f64::INFINITY) };
        if d2.is_nan() || d2 > self.cfg.gate_mahalanobis_sq {
            return Err(d2);
        }
        let k = self.p * h.transpose() * s_inv;
        self.x += k * y;
        let ikh = Matrix6::identity() - k * h;
        self.p = ikh * self.p * ikh.transpose() + k * r * k.transpose();
        self.symmetrise();
        self.t_fix = t;
        Ok(d2)
    }

    fn symmetrise(&mut self) {
        self.p = (self.p + self.p.transpose()) * 0.5;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use proptest::prelude::*;
    use std::path::Path;

    /// The defaults without confirmation, so the tests below exercise the filter itself;
    /// confirmation has its own test with the default config.
    fn cfg() -> TrackConfig {
        TrackConfig { confirm_fixes: 1, ..Config::defaults(Path::new("/")).track }
    }
    fn r(s: f64) -> Matrix3<f64> {
        Matrix3::identity() * (s * s)
    }
    /// A fix without a line of sight.
    fn obs((z, r): (Vector3<f64>, Matrix3<f64>)) -> Option<Observation> {
        Some(Observation::new(z, r))
    }

    #[test]
    fn gated_distance_predicts_without_changing_the_track() {
        let mut t = Tracker::new(cfg());
        let z = Vector3::new(2.0, 0.0, 0.0);
        assert_eq!(t.prediction_at(0.0), None, "no track: nothing to compare with");
        t.step(0.0, obs((z, r(0.1))));
        t.step(0.1, obs((Vector3::new(2.0, 0.1, 0.0), r(0.1))));
        let before = t.clone();
        let predicted = t.prediction_at(0.2).expect("a track");
        let near = predicted.gated_distance_sq(&Vector3::new(2.0, 0.2, 0.0), &r(0.1)).expect("inside the gate");
        let nearer = predicted.gated_distance_sq(&Vector3::new(2.0, 0.15, 0.0), &r(0.1)).expect("inside the gate");
        assert!(near >= 0.0 && nearer >= 0.0 && near.min(nearer) < 1.0, "{near} {nearer}");
        assert_eq!(predicted.gated_distance_sq(&Vector3::new(2.0, 5.0, 0.0), &r(0.1)), None, "5 m away is gated");
        // The same d2 as the update would compute, and the filter is untouched.
        let mut probe = t.clone();
        let FixOutcome::Accepted { mahalanobis_sq } = probe.step(0.2, obs((Vector3::new(2.0, 0.2, 0.0), r(0.1))))
        else {
            panic!()
        };
        assert!((mahalanobis_sq - near).abs() < 1e-9, "{mahalanobis_sq} vs {near}");
        assert_eq!((t.x, t.p, t.state), (before.x, before.p, before.state));
    }

    #[test]
    fn states_follow_fixes_and_time() {
        let mut t = Tracker::new(cfg());
        assert_eq!(t.state(), TrackState::Searching);
        assert_eq!(t.step(0.0, None), FixOutcome::None);
        assert_eq!(t.state(), TrackState::Searching);
        assert_eq!(t.position(), None);
        assert_eq!(t.step(0.1, obs((Vector3::new(2.0, 0.0, 0.0), r(0.1)))), FixOutcome::Initialised);
        assert_eq!(t.state(), TrackState::Tracking);
        assert!(matches!(t.step(0.2, obs((Vector3::new(2.0, 0.0, 0.0), r(0.1)))), FixOutcome::Accepted { .. }));
        t.step(0.5, None);
        assert_eq!(t.state(), TrackState::Coasting);
        assert!(t.position().is_some());
        t.step(1.19, None);
        assert_eq!(t.state(), TrackState::Coasting);
        t.step(1.21, None);
        assert_eq!(t.state(), TrackState::Lost);
        assert_eq!(t.position(), None);
        t.step(1.3, None);
        assert_eq!(t.state(), TrackState::Lost);
        assert_eq!(t.step(1.4, obs((Vector3::new(3.0, 1.0, 0.0), r(0.1)))), FixOutcome::Initialised);
        assert_eq!(t.state(), TrackState::Tracking);
        assert_eq!(t.position(), Some(Vector3::new(3.0, 1.0, 0.0)));
    }

    #[test]
    fn a_new_track_needs_consecutive_fixes_before_it_counts() {
        let defaults = Config::defaults(Path::new("/")).track;
        assert_eq!(defaults.confirm_fixes, 3);
        let mut t = Tracker::new(defaults);
        let fix = obs((Vector3::new(2.0, 0.0, 0.0), r(0.1)));
        // One frame of clutter: a candidate that is dropped at the next frame without a fix.
        assert_eq!(t.step(0.0, fix), FixOutcome::Initialised);
        assert_eq!(t.state(), TrackState::Confirming);
        assert_eq!(t.position(), None);
        t.step(0.04, None);
        assert_eq!(t.state(), TrackState::Searching);
        // Three consecutive accepted fixes confirm it.
        t.step(0.08, fix);
        t.step(0.12, fix);
        assert_eq!(t.state(), TrackState::Confirming);
        assert_eq!(t.position(), None);
        assert!(matches!(t.step(0.16, fix), FixOutcome::Accepted { .. }));
        assert_eq!(t.state(), TrackState::Tracking);
        assert!(t.position().is_some());
    }

    #[test]
    fn outliers_are_gated_and_the_track_coasts() {
        let mut t = Tracker::new(cfg());
        for k in 0..10 {
            t.step(k as f64 * 0.05, obs((Vector3::new(2.0, 0.0, 0.0), r(0.05))));
        }
        let out = t.step(0.5, obs((Vector3::new(2.0, 3.0, 0.0), r(0.05))));
        assert!(matches!(out, FixOutcome::Gated { mahalanobis_sq } if mahalanobis_sq > 100.0), "{out:?}");
        assert_eq!(t.state(), TrackState::Coasting);
        assert!((t.position().unwrap() - Vector3::new(2.0, 0.0, 0.0)).norm() < 0.05);
    }

    #[test]
    fn persistent_gated_fixes_restart_the_track() {
        let mut t = Tracker::new(cfg());
        for k in 0..10 {
            t.step(k as f64 * 0.05, obs((Vector3::new(2.0, 0.0, 0.0), r(0.05))));
        }
        let far = Vector3::new(4.0, 1.0, 0.0);
        let mut outcomes = vec![];
        for k in 10..18 {
            outcomes.push(t.step(k as f64 * 0.05, obs((far, r(0.05)))));
        }
        // Gated at 0.50, 0.55, 0.60, 0.65, 0.70; restarted at 0.75 (0.25 s after the first).
        assert!(outcomes[..5].iter().all(|o| matches!(o, FixOutcome::Gated { .. })), "{outcomes:?}");
        assert_eq!(outcomes[5], FixOutcome::Initialised);
        assert!(matches!(outcomes[6], FixOutcome::Accepted { .. }));
        assert_eq!(t.position().map(|p| (p - far).norm() < 1e-6), Some(true));
        // A frame without a fix breaks the run.
        let mut t = Tracker::new(cfg());
        t.step(0.0, obs((Vector3::new(2.0, 0.0, 0.0), r(0.05))));
        for k in 1..10 {
            let fix = (k % 3 != 0).then_some(Observation::new(far, r(0.05)));
            assert_ne!(t.step(k as f64 * 0.1, fix), FixOutcome::Initialised, "k = {k}");
        }
    }

    #[test]
    fn converges_on_a_moving_leader_and_learns_its_velocity() {
        let mut t = Tracker::new(cfg());
        let v = Vector3::new(0.3, -0.2, 0.1);
        for k in 0..120 {
            let time = k as f64 / 24.0;
            let p = Vector3::new(2.0, 0.0, 0.0) + v * time;
            // Deterministic "noise" of +-2 cm.
            let n = Vector3::new(((k * 7) % 5) as f64 - 2.0, ((k * 3) % 5) as f64 - 2.0, ((k * 11) % 5) as f64 - 2.0)
                * 0.01;
            t.step(time, obs((p + n, r(0.03))));
        }
        let time = 119.0 / 24.0;
        assert!((t.position().unwrap() - (Vector3::new(2.0, 0.0, 0.0) + v * time)).norm() < 0.05);
        assert!((t.velocity().unwrap() - v).norm() < 0.1);
    }

    #[test]
    fn backwards_time_does_not_rewind() {
        let mut t = Tracker::new(cfg());
        t.step(1.0, obs((Vector3::new(2.0, 0.0, 0.0), r(0.05))));
        t.step(0.5, None);
        assert_eq!(t.state(), TrackState::Coasting);
        assert!(t.covariance().cholesky().is_some());
    }

    /// The leader 3 m ahead, a little right, seen from a camera offset from the body origin,
    /// tracked for 0.5 s with fixes whose range is good to 2 % (as a fitted range model gives).
    const CAMERA: Vector3<f64> = Vector3::new(0.1, 0.0, -0.05);
    fn leader() -> Vector3<f64> {
        Vector3::new(3.0, 0.2, 0.0)
    }
    /// The covariance of a fix at `p` seen from CAMERA: 1 cm across the ray per metre of range,
    /// `range_frac` of the range along it.
    fn ray_cov(p: &Vector3<f64>, range_frac: f64) -> Matrix3<f64> {
        let d = p - CAMERA;
        let u = d.normalize();
        let (across, along) = (0.01 * d.norm(), range_frac * d.norm());
        Matrix3::identity() * across.powi(2) + u * u.transpose() * (along.powi(2) - across.powi(2))
    }
    fn seen(p: Vector3<f64>) -> Option<Observation> {
        Some(Observation::new(p, ray_cov(&p, 0.02)).seen_from(CAMERA))
    }
    fn tracked() -> Tracker {
        let mut t = Tracker::new(cfg());
        for k in 0..=10 {
            t.step(k as f64 * 0.05, seen(leader()));
        }
        assert_eq!(t.state(), TrackState::Tracking);
        t
    }
    /// The distance from CAMERA along the ray to `towards`, of the point `p`.
    fn along(p: &Vector3<f64>, towards: &Vector3<f64>) -> f64 {
        (p - CAMERA).dot(&(towards - CAMERA).normalize())
    }

    #[test]
    fn a_fix_at_the_right_bearing_but_twice_the_range_updates_the_bearing_only() {
        let mut t = tracked();
        // The leader has moved 10 cm right; its fix has the right bearing and twice the range.
        let moved = leader() + Vector3::new(0.0, 0.1, 0.0);
        let doubled = CAMERA + (moved - CAMERA) * 2.0;
        let before = t.position().unwrap();
        // Without its line of sight, that fix is gated, as before.
        let mut plain = t.clone();
        let out = plain.step(0.55, Some(Observation::new(doubled, ray_cov(&doubled, 0.02))));
        assert!(matches!(out, FixOutcome::Gated { mahalanobis_sq } if mahalanobis_sq > 100.0), "{out:?}");
        assert_eq!(plain.state(), TrackState::Coasting);
        // With it: a bearing-only update, reporting the full fix's d^2.
        let out = t.step(0.55, seen(doubled));
        assert!(matches!(out, FixOutcome::BearingOnly { mahalanobis_sq } if mahalanobis_sq > 100.0), "{out:?}");
        assert_eq!(t.state(), TrackState::Tracking);
        let after = t.position().unwrap();
        // Sideways towards the fix's ray, as far as a full fix with the right range would have
        // moved it (the cross-ray spread is scaled to the track's range), ...
        let mut full = plain.clone();
        full.step(0.55, Some(Observation::new(moved, ray_cov(&moved, 0.02))));
        let full_y = full.position().unwrap().y;
        assert!(after.y - before.y > 0.01 && after.y < moved.y, "{before} -> {after}");
        assert!(((after.y - before.y) / (full_y - before.y) - 1.0).abs() < 0.2, "{} vs {}", after.y, full_y);
        // ... and the range along the ray within a few per cent of before, not doubled.
        let (r0, r1) = (along(&before, &doubled), along(&after, &doubled));
        assert!((r1 / r0 - 1.0).abs() < 0.03, "range {r0} -> {r1}");
        assert!(t.covariance().cholesky().is_some());
    }

    #[test]
    fn a_fix_off_in_bearing_too_is_gated() {
        let mut t = tracked();
        let mut coasted = t.clone();
        coasted.step(0.55, None);
        // Twice the range and 1 m to the side of the track.
        let off = CAMERA + (leader() + Vector3::new(0.0, 1.0, 0.0) - CAMERA) * 2.0;
        let out = t.step(0.55, seen(off));
        assert!(matches!(out, FixOutcome::Gated { .. }), "{out:?}");
        assert_eq!(t.state(), TrackState::Coasting);
        // Gated: the filter is where it would be without the fix.
        assert_eq!((t.x, t.p), (coasted.x, coasted.p));
        // A ray that points away from the track (the track behind the camera along it) gives no
        // bearing-only fix either.
        let mut t = tracked();
        let behind = CAMERA - (leader() - CAMERA);
        assert!(matches!(t.step(0.55, seen(behind)), FixOutcome::Gated { .. }));
    }

    #[test]
    fn a_range_that_keeps_disagreeing_restarts_the_track() {
        let mut t = tracked();
        let doubled = CAMERA + (leader() - CAMERA) * 2.0;
        let outcomes: Vec<_> = (11..18).map(|k| t.step(k as f64 * 0.05, seen(doubled))).collect();
        // Taken for the bearing at 0.55 .. 0.75; restarted at 0.80 (0.25 s after the first).
        assert!(outcomes[..5].iter().all(|o| matches!(o, FixOutcome::BearingOnly { .. })), "{outcomes:?}");
        assert_eq!(outcomes[5], FixOutcome::Initialised);
        assert!(matches!(outcomes[6], FixOutcome::Accepted { .. }), "{outcomes:?}");
        assert!((t.position().unwrap() - doubled).norm() < 1e-6);
        // Bearing-only updates keep the track alive meanwhile, and a full fix between them
        // breaks the run.
        let mut t = tracked();
        for k in 11..30 {
            let fix = if k % 4 == 0 { seen(leader()) } else { seen(doubled) };
            let out = t.step(k as f64 * 0.05, fix);
            assert!(!matches!(out, FixOutcome::Initialised | FixOutcome::Gated { .. }), "k = {k}: {out:?}");
            assert_eq!(t.state(), TrackState::Tracking, "k = {k}");
        }
    }

    #[test]
    fn a_run_of_bearing_only_updates_does_not_hand_the_track_to_a_fix_elsewhere() {
        // The webcam case: the leader's fixes are taken for their bearing for 0.2 s (its blob cut
        // by the border reads too far), then it vanishes and a blob elsewhere is offered.
        let doubled = CAMERA + (leader() - CAMERA) * 2.0;
        let elsewhere = CAMERA + (leader() + Vector3::new(0.0, 1.0, 0.0) - CAMERA) * 2.0;
        let mut t = tracked();
        for k in 11..15 {
            assert!(matches!(t.step(k as f64 * 0.05, seen(doubled)), FixOutcome::BearingOnly { .. }), "k = {k}");
        }
        // 0.75 s: 0.2 s after the run began, the fix elsewhere is gated; at 0.80 s, 0.25 s after
        // it began, it is gated still (its own run is 0.05 s old) ...
        let outcomes: Vec<_> = (15..21).map(|k| t.step(k as f64 * 0.05, seen(elsewhere))).collect();
        assert!(outcomes[..5].iter().all(|o| matches!(o, FixOutcome::Gated { .. })), "{outcomes:?}");
        // ... and after reinit_after_s of fixes gated in bearing (0.75 .. 1.00 s) the track restarts on it.
        assert_eq!(outcomes[5], FixOutcome::Initialised, "{outcomes:?}");
        assert!((t.position().unwrap() - elsewhere).norm() < 1e-6);
        // Gated fixes before a run of bearing-only updates do not count into it: the run starts
        // at the first bearing-only update (0.60 s) and restarts the track 0.25 s later.
        let mut t = tracked();
        assert!(matches!(t.step(0.55, seen(elsewhere)), FixOutcome::Gated { .. }));
        let outcomes: Vec<_> = (12..18).map(|k| t.step(k as f64 * 0.05, seen(doubled))).collect();
        assert!(outcomes[..5].iter().all(|o| matches!(o, FixOutcome::BearingOnly { .. })), "{outcomes:?}");
        assert_eq!(outcomes[5], FixOutcome::Initialised, "0.60 .. 0.85 s: {outcomes:?}");
        // Gated fixes inside a bearing-only run continue it.
        let mut t = tracked();
        let fixes = [doubled, elsewhere, doubled, elsewhere, doubled, doubled];
        let outcomes: Vec<_> =
            fixes.iter().enumerate().map(|(i, z)| t.step((11 + i) as f64 * 0.05, seen(*z))).collect();
        assert_eq!(outcomes[5], FixOutcome::Initialised, "0.55 .. 0.80 s: {outcomes:?}");
        assert!((t.position().unwrap() - doubled).norm() < 1e-6);
    }

    #[test]
    fn bearing_only_updates_confirm_a_new_track() {
        let defaults = Config::defaults(Path::new("/")).track;
        assert_eq!(defaults.confirm_fixes, 3);
        let mut t = Tracker::new(defaults);
        assert_eq!(t.step(0.0, seen(leader())), FixOutcome::Initialised);
        let doubled = CAMERA + (leader() - CAMERA) * 2.0;
        assert!(matches!(t.step(0.04, seen(doubled)), FixOutcome::BearingOnly { .. }));
        assert_eq!(t.state(), TrackState::Confirming);
        assert!(matches!(t.step(0.08, seen(doubled)), FixOutcome::BearingOnly { .. }));
        assert_eq!(t.state(), TrackState::Tracking);
    }

    #[test]
    fn an_observation_seen_from_a_camera_carries_its_unit_ray() {
        let o = Observation::new(Vector3::new(3.1, 0.4, -0.05), r(0.1)).seen_from(CAMERA);
        let b = o.bearing.unwrap();
        assert_eq!(b.origin_m, CAMERA);
        assert!((b.direction - Vector3::new(3.0, 0.4, 0.0).normalize()).norm() < 1e-15);
        assert_eq!(Observation::new(CAMERA, r(0.1)).seen_from(CAMERA).bearing, None, "a fix at the camera has no ray");
    }

    proptest! {
        /// Under any sequence of fixes (with and without a line of sight, so that bearing-only
        /// updates happen too), gaps and dt, P stays symmetric positive definite.
        #[test]
        fn covariance_stays_symmetric_positive_definite(
            steps in proptest::collection::vec(
                (0.001f64..0.5, proptest::option::of((-5.0f64..5.0, -5.0f64..5.0, 0.3f64..10.0, 0.005f64..2.0, proptest::bool::ANY))),
                1..60),
            origin in (-0.3f64..0.3, -0.3f64..0.3, -0.3f64..0.3),
        ) {
            let mut tr = Tracker::new(cfg());
            let origin = Vector3::new(origin.0, origin.1, origin.2);
            let mut time = 0.0;
            for (dt, fix) in steps {
                time += dt;
                let fix = fix.map(|(x, y, z, s, ray)| {
                    let o = Observation::new(Vector3::new(z, x, y), Matrix3::from_diagonal(&Vector3::new(s * s, 0.5 * s * s, 2.0 * s * s)));
                    if ray { o.seen_from(origin) } else { o }
                });
                tr.step(time, fix);
                let p = tr.covariance();
                prop_assert!((p - p.transpose()).abs().max() <= 1e-12 * p.abs().max().max(1.0));
                prop_assert!(p.cholesky().is_some(), "P not positive definite: {p}");
                prop_assert!(p.iter().all(|v| v.is_finite()));
            }
        }
    }
}
