//! Control: formation setpoint and velocity command, in the body frame (FRD).
//!
//! The follower sits at the body origin. With the leader's filtered position p_L and the
//! formation offset d (where the follower should be relative to the leader, default
//! [-2, 0, 0] m: 2 m behind, same height), the setpoint is s = p_L + d: the vector from the
//! follower to where it should be.
//!
//! The command is the negative gradient of the attractive quadratic potential
//! U(x) = k/2 |x - s|^2 at the follower's position x = 0: v = -grad U(0) = k s. It is
//! - zero inside the dead zone |s| < diameter / 2 (default 0.16 m diameter), so the follower
//!   does not hunt around the setpoint on measurement noise;
//! - scaled down to the speed limit in norm (default 0.2 m/s), keeping its direction;
//! - zero whenever the track is not `tracking` or `coasting`, or the frame was refused;
//! - never anything but finite: a non-finite setpoint gives zero.

use nalgebra::Vector3;

use crate::track::TrackState;

/// `[control]`, validated (owned here; `crate::config` loads it).
#[derive(Debug, Clone)]
pub struct ControlConfig {
    pub formation_offset_m: Vector3<f64>,
    pub gain_per_s: f64,
    /// Dead-zone radius, metres (half the configured diameter).
    pub dead_zone_radius_m: f64,
    pub max_speed_mps: f64,
}

/// The controller: a plain struct, no I/O, no clock.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControlConfig,
}

/// One control output.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    /// s = p_L + d, body FRD, metres; None without a valid track.
    pub setpoint_body_m: Option<Vector3<f64>>,
    /// Velocity command, body FRD, m/s.
    pub cmd_body_mps: Vector3<f64>,
}

impl Controller {
    pub fn new(cfg: ControlConfig) -> Self {
        Self { cfg }
    }

    pub fn config(&self) -> &ControlConfig {
        &self.cfg
    }

    /// The command for a leader estimate in the given track state.
    pub fn update(&self, state: TrackState, leader_body_m: Option<Vector3<f64>>) -> ControlOutput {
        match leader_body_m {
            Some(p) if state.has_estimate() => {
                let s = p + self.cfg.formation_offset_m;
                ControlOutput { setpoint_body_m: Some(s), cmd_body_mps: self.velocity(&s) }
            }
            _ => ControlOutput::default(),
        }
    }

    /// v = k s, zero in the dead zone, saturated in norm.
    pub fn velocity(&self, setpoint: &Vector3<f64>) -> Vector3<f64> {
        let dist = setpoint.norm();
        if !dist.is_finite() || dist < self.cfg.dead_zone_radius_m {
            return Vector3::zeros();
        }
        let v = setpoint * self.cfg.gain_per_s;
        let speed = v.norm();
        if speed > self.cfg.max_speed_mps {
            v * (self.cfg.max_speed_mps / speed)
        } else {
            v
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use proptest::prelude::*;
    use std::path::Path;

    fn ctl() -> Controller {
        Controller::new(Config::defaults(Path::new("/")).control)
    }

    #[test]
    fn leader_exactly_in_formation_gives_zero() {
        let out = ctl().update(TrackState::Tracking, Some(Vector3::new(2.0, 0.0, 0.0)));
        assert_eq!(out.setpoint_body_m, Some(Vector3::zeros()));
        assert_eq!(out.cmd_body_mps, Vector3::zeros());
    }

    #[test]
    fn leader_far_ahead_saturates_forward() {
        let out = ctl().update(TrackState::Coasting, Some(Vector3::new(5.0, 0.0, 0.0)));
        assert!((out.cmd_body_mps - Vector3::new(0.2, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn small_error_is_proportional() {
        // 0.2 m to the right of the setpoint: 0.5 * 0.2 = 0.1 m/s right.
        let out = ctl().update(TrackState::Tracking, Some(Vector3::new(2.0, 0.2, 0.0)));
        assert!((out.cmd_body_mps - Vector3::new(0.0, 0.1, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn no_command_without_a_valid_track() {
        let p = Some(Vector3::new(5.0, 1.0, 0.0));
        for s in [TrackState::Searching, TrackState::Lost] {
            let out = ctl().update(s, p);
            assert_eq!(out.cmd_body_mps, Vector3::zeros());
            assert_eq!(out.setpoint_body_m, None);
        }
        assert_eq!(ctl().update(TrackState::Tracking, None).cmd_body_mps, Vector3::zeros());
    }

    #[test]
    fn non_finite_setpoints_give_zero() {
        assert_eq!(ctl().velocity(&Vector3::new(f64::NAN, 0.0, 0.0)), Vector3::zeros());
        assert_eq!(ctl().velocity(&Vector3::new(f64::INFINITY, 0.0, 0.0)), Vector3::zeros());
    }

    proptest! {
        #[test]
        fn command_never_exceeds_the_speed_limit(x in -1e6f64..1e6, y in -1e6f64..1e6, z in -1e6f64..1e6,
                                                 tracking in any::<bool>()) {
            let state = if tracking { TrackState::Tracking } else { TrackState::Coasting };
            let out = ctl().update(state, Some(Vector3::new(x, y, z)));
            prop_assert!(out.cmd_body_mps.norm() <= 0.2 + 1e-12);
            prop_assert!(out.cmd_body_mps.iter().all(|v| v.is_finite()));
        }

        #[test]
        fn command_is_zero_inside_the_dead_zone(r in 0.0f64..0.0799, theta in 0.0f64..6.3, phi in -1.6f64..1.6) {
            let s = Vector3::new(r * phi.cos() * theta.cos(), r * phi.cos() * theta.sin(), r * phi.sin());
            let leader = s - Vector3::new(-2.0, 0.0, 0.0);
            let out = ctl().update(TrackState::Tracking, Some(leader));
            prop_assert_eq!(out.cmd_body_mps, Vector3::zeros());
        }
    }
}
