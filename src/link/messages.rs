//! The MAVLink messages this binary sends, built by pure functions, and the last check every
//! velocity passes before it is put on the wire.
//!
//! - HEARTBEAT at 1 Hz: `MAV_TYPE_ONBOARD_CONTROLLER`, `MAV_AUTOPILOT_INVALID`, sent as
//!   component 191 (`MAV_COMP_ID_ONBOARD_COMPUTER`) with the autopilot's system id.
//! - `SET_POSITION_TARGET_LOCAL_NED` in `MAV_FRAME_BODY_NED` (8): x forward, y right, z down,
//!   rotated by yaw only (PX4's rule for frame 8). `type_mask` 3527 (0x0DC7) uses the velocity
//!   only; 1479 (0x05C7) adds the yaw rate.
//! - `STATUSTEXT` (50 characters at most, cut at a character boundary).
//! - `COMMAND_LONG` for `MAV_CMD_DO_SET_MODE` (only with `--engage`, or the `land` action) and
//!   `MAV_CMD_SET_MESSAGE_INTERVAL` (to ask for ATTITUDE).

use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavSeverity, MavState, MavType, PositionTargetTypemask,
    COMMAND_LONG_DATA, HEARTBEAT_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA,
};

/// `type_mask` for velocity only: ignore position, acceleration, yaw and yaw rate.
pub const TYPE_MASK_VELOCITY: u16 = 3527;
/// `type_mask` for velocity and yaw rate.
pub const TYPE_MASK_VELOCITY_YAW_RATE: u16 = 1479;
/// `MAV_FRAME_BODY_NED`.
pub const FRAME_BODY_NED: u8 = 8;
/// Our component id, `MAV_COMP_ID_ONBOARD_COMPUTER`.
pub const COMPONENT_ID: u8 = 191;
/// The `ATTITUDE` message id.
pub const ATTITUDE_MESSAGE_ID: u32 = 30;
/// The longest STATUSTEXT text.
pub const STATUSTEXT_LEN: usize = 50;

/// The companion computer's HEARTBEAT.
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A velocity setpoint in the body frame (FRD, m/s) with an optional yaw rate (rad/s).
/// `yaw_rate_rps` = `None` sends mask 3527, `Some` sends 1479.
pub fn velocity_setpoint(
    time_boot_ms: u32,
    target_system: u8,
    target_component: u8,
    v_frd_mps: [f32; 3],
    yaw_rate_rps: Option<f32>,
) -> MavMessage {
    let mask = if yaw_rate_rps.is_some() { TYPE_MASK_VELOCITY_YAW_RATE } else { TYPE_MASK_VELOCITY };
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        vx: v_frd_mps[0],
        vy: v_frd_mps[1],
        vz: v_frd_mps[2],
        afx: 0.0,
        afy: 0.0,
        afz: 0.0,
        yaw: 0.0,
        yaw_rate: yaw_rate_rps.unwrap_or(0.0),
        type_mask: PositionTargetTypemask::from_bits_retain(mask),
        target_system,
        target_component,
        // Deprecated in the MAVLink spec for BODY_FRD (12), but frame 8 is what PX4
        // multicopters accept for body-relative velocity (and ArduPilot accepts it too).
        #[allow(deprecated)]
        coordinate_frame: MavFrame::MAV_FRAME_BODY_NED,
    })
}

/// A STATUSTEXT, cut to 50 bytes at a character boundary.
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    let mut end = text.len().min(STATUSTEXT_LEN);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity, text: text[..end].into() })
}

/// A COMMAND_LONG.
pub fn command_long(target_system: u8, target_component: u8, command: MavCmd, params: [f32; 7]) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command,
        target_system,
        target_component,
        confirmation: 0,
    })
}

/// `MAV_CMD_DO_SET_MODE` with (param1, param2, param3) from `autopilot::engage_params` or
/// `autopilot::land_params`.
pub fn set_mode(target_system: u8, target_component: u8, p: [f32; 3]) -> MavMessage {
    command_long(target_system, target_component, MavCmd::MAV_CMD_DO_SET_MODE, [p[0], p[1], p[2], 0.0, 0.0, 0.0, 0.0])
}

/// `MAV_CMD_SET_MESSAGE_INTERVAL` asking for ATTITUDE at `rate_hz`.
pub fn request_attitude(target_system: u8, target_component: u8, rate_hz: f64) -> MavMessage {
    let interval_us = (1e6 / rate_hz).round() as f32;
    command_long(
        target_system,
        target_component,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        [ATTITUDE_MESSAGE_ID as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// Why a proposed velocity was refused by [`check_velocity`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GuardFault {
    /// A component is NaN or infinite.
    NonFinite,
    /// The speed exceeds the configured maximum.
    TooFast,
    /// The yaw rate is non-finite or exceeds its maximum.
    BadYawRate,
}

impl GuardFault {
    /// Text for the log and STATUSTEXT.
    pub fn text(self) -> &'static str {
        match self {
            GuardFault::NonFinite => "zero: non-finite velocity refused",
            GuardFault::TooFast => "zero: velocity above max refused",
            GuardFault::BadYawRate => "zero: bad yaw rate refused",
        }
    }
}

/// The last check before the wire: the velocity must be finite and no faster than
/// `max_speed_mps`, the yaw rate finite and within `max_yaw_rate_rps`. A command that fails
/// is not clamped: it means something upstream is wrong, so the caller sends zero instead.
pub fn check_velocity(
    v: [f64; 3],
    yaw_rate: f64,
    max_speed_mps: f64,
    max_yaw_rate_rps: f64,
) -> Result<([f32; 3], f32), GuardFault> {
    if !v.iter().all(|c| c.is_finite()) {
        return Err(GuardFault::NonFinite);
    }
    let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    // A hair of slack for the core's own float rounding at the saturation limit.
    if speed > max_speed_mps * (1.0 + 1e-6) {
        return Err(GuardFault::TooFast);
    }
    if !yaw_rate.is_finite() || yaw_rate.abs() > max_yaw_rate_rps * (1.0 + 1e-6) {
        return Err(GuardFault::BadYawRate);
    }
    let mut out = [v[0] as f32, v[1] as f32, v[2] as f32];
    // f32 rounding may nudge the norm over the limit by an ulp: scale back into range.
    let n32 = (out[0] * out[0] + out[1] * out[1] + out[2] * out[2]).sqrt();
    if n32 > max_speed_mps as f32 && n32 > 0.0 {
        let k = max_speed_mps as f32 / n32;
        out = [out[0] * k, out[1] * k, out[2] * k];
    }
    Ok((out, yaw_rate as f32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::{MavHeader, MavlinkVersion, Message};

    fn bytes(msg: &MavMessage, sysid: u32) -> Vec<u8> {
        let mut buf = Vec::new();
        let header = MavHeader { system_id: sysid, component_id: COMPONENT_ID, sequence: 7 };
        mavlink::write_versioned_msg(&mut buf, MavlinkVersion::V2, header, msg).unwrap();
        buf
    }

    #[test]
    fn heartbeat_fields_and_bytes() {
        let b = bytes(&heartbeat(), 1);
        // MAVLink 2 frame: STX, len, incompat, compat, seq, sysid, compid, msgid (3 bytes).
        assert_eq!(&b[..10], &[0xFD, 9, 0, 0, 7, 1, 191, 0, 0, 0]);
        // Payload (wire order): custom_mode u32, type, autopilot, base_mode, system_status,
        // mavlink_version.
        assert_eq!(&b[10..19], &[0, 0, 0, 0, 18, 8, 0, 4, 3]);
        assert_eq!(heartbeat().message_id(), 0);
    }

    #[test]
    fn setpoint_frame_mask_and_values() {
        let m = velocity_setpoint(1234, 1, 1, [0.1, -0.05, 0.02], None);
        match &m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                assert_eq!(d.coordinate_frame as u8, FRAME_BODY_NED);
                assert_eq!(d.type_mask.bits(), 3527);
                assert_eq!((d.vx, d.vy, d.vz), (0.1, -0.05, 0.02));
                assert_eq!((d.target_system, d.target_component), (1, 1));
            }
            _ => unreachable!(),
        }
        let b = bytes(&m, 1);
        assert_eq!(&b[7..10], &[84, 0, 0]); // message id 84
        let m = velocity_setpoint(0, 1, 1, [0.0; 3], Some(0.1));
        match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                assert_eq!(d.type_mask.bits(), 1479);
                assert_eq!(d.yaw_rate, 0.1);
            }
            _ => unreachable!(),
        }
    }

    #[test]
    fn statustext_is_cut_at_50_bytes_on_a_char_boundary() {
        let long = "é".repeat(40); // 80 bytes
        match statustext(MavSeverity::MAV_SEVERITY_INFO, &long) {
            MavMessage::STATUSTEXT(d) => {
                let s = d.text.to_str().unwrap();
                assert_eq!(s.len(), 50);
                assert!(s.chars().all(|c| c == 'é'));
            }
            _ => unreachable!(),
        }
    }

    #[test]
    fn set_mode_and_interval_commands() {
        match set_mode(3, 1, [1.0, 6.0, 0.0]) {
            MavMessage::COMMAND_LONG(c) => {
                assert_eq!(c.command as u32, 176);
                assert_eq!((c.param1, c.param2, c.param3), (1.0, 6.0, 0.0));
                assert_eq!((c.target_system, c.target_component), (3, 1));
            }
            _ => unreachable!(),
        }
        match request_attitude(1, 1, 50.0) {
            MavMessage::COMMAND_LONG(c) => {
                assert_eq!(c.command as u32, 511);
                assert_eq!((c.param1, c.param2), (30.0, 20000.0));
            }
            _ => unreachable!(),
        }
    }

    #[test]
    fn guard_refuses_wild_commands() {
        assert!(check_velocity([0.1, 0.1, 0.0], 0.0, 0.2, 0.5).is_ok());
        assert_eq!(check_velocity([f64::NAN, 0.0, 0.0], 0.0, 0.2, 0.5), Err(GuardFault::NonFinite));
        assert_eq!(check_velocity([f64::INFINITY, 0.0, 0.0], 0.0, 0.2, 0.5), Err(GuardFault::NonFinite));
        assert_eq!(check_velocity([0.2, 0.2, 0.0], 0.0, 0.2, 0.5), Err(GuardFault::TooFast));
        assert_eq!(check_velocity([0.0; 3], f64::NAN, 0.2, 0.5), Err(GuardFault::BadYawRate));
        assert_eq!(check_velocity([0.0; 3], 0.6, 0.2, 0.5), Err(GuardFault::BadYawRate));
        // Exactly at the limit passes and stays within it in f32.
        let s = 0.2 / 3f64.sqrt();
        let (v, _) = check_velocity([s, s, s], 0.0, 0.2, 0.5).unwrap();
        assert!((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() <= 0.2f32);
    }
}
