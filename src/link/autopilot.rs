//! What the autopilot's HEARTBEAT says, and the per-autopilot spelling of the few commands this
//! binary sends. Pure functions over message fields, unit-tested against the platform rules:
//!
//! - PX4 packs its mode into `custom_mode`: main mode in bits 16..23, sub mode in bits 24..31.
//!   OFFBOARD is main mode 6. It is set with `MAV_CMD_DO_SET_MODE` (176), param1 = 1
//!   (`MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`), param2 = main mode, param3 = sub mode (not the
//!   packed `custom_mode`), and confirmed by the next HEARTBEAT.
//! - ArduPilot Copter's `custom_mode` is the mode number: GUIDED is 4, LAND is 9. Other
//!   ArduPilot vehicles number their modes differently (Plane's 4 is not GUIDED), so only the
//!   multirotor and helicopter vehicle types count as Copter.
//! - Armed is `MAV_MODE_FLAG_SAFETY_ARMED` in `base_mode`.

use crate::failsafe::ModeInput;
use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavType, HEARTBEAT_DATA};

/// The component id of an autopilot (`MAV_COMP_ID_AUTOPILOT1`).
pub const AUTOPILOT_COMPONENT_ID: u8 = 1;
/// PX4 main mode OFFBOARD.
pub const PX4_MAIN_MODE_OFFBOARD: u32 = 6;
/// PX4 main mode AUTO (its sub modes include LAND).
pub const PX4_MAIN_MODE_AUTO: u32 = 4;
/// PX4 AUTO sub mode LAND.
pub const PX4_AUTO_SUB_MODE_LAND: u32 = 6;
/// ArduPilot Copter mode GUIDED.
pub const ARDUCOPTER_MODE_GUIDED: u32 = 4;
/// ArduPilot Copter mode LAND.
pub const ARDUCOPTER_MODE_LAND: u32 = 9;

/// Which flight stack sent the HEARTBEAT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AutopilotKind {
    /// PX4.
    Px4,
    /// ArduPilot Copter (a multirotor or helicopter vehicle type).
    ArduCopter,
    /// ArduPilot on another vehicle: never controlled by this binary.
    ArduPilotOther,
    /// Any other autopilot: never controlled by this binary.
    Other,
}

impl AutopilotKind {
    /// A name for logs.
    pub fn name(self) -> &'static str {
        match self {
            AutopilotKind::Px4 => "PX4",
            AutopilotKind::ArduCopter => "ArduCopter",
            AutopilotKind::ArduPilotOther => "ArduPilot (not Copter)",
            AutopilotKind::Other => "unsupported autopilot",
        }
    }

    /// The name of the offboard control mode.
    pub fn control_mode_name(self) -> &'static str {
        match self {
            AutopilotKind::Px4 => "OFFBOARD",
            AutopilotKind::ArduCopter => "GUIDED",
            _ => "none",
        }
    }
}

fn is_copter_type(t: MavType) -> bool {
    matches!(
        t,
        MavType::MAV_TYPE_QUADROTOR
            | MavType::MAV_TYPE_COAXIAL
            | MavType::MAV_TYPE_HELICOPTER
            | MavType::MAV_TYPE_HEXAROTOR
            | MavType::MAV_TYPE_OCTOROTOR
            | MavType::MAV_TYPE_TRICOPTER
            | MavType::MAV_TYPE_DODECAROTOR
            | MavType::MAV_TYPE_DECAROTOR
            | MavType::MAV_TYPE_GENERIC_MULTIROTOR
    )
}

/// True when a HEARTBEAT with these header and fields comes from a flight controller (and not
/// from a ground station, a camera, another companion computer, ...).
pub fn is_autopilot_heartbeat(component_id: u8, hb: &HEARTBEAT_DATA) -> bool {
    component_id == AUTOPILOT_COMPONENT_ID
        && hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
        && !matches!(
            hb.mavtype,
            MavType::MAV_TYPE_GCS
                | MavType::MAV_TYPE_ONBOARD_CONTROLLER
                | MavType::MAV_TYPE_GIMBAL
                | MavType::MAV_TYPE_CAMERA
                | MavType::MAV_TYPE_ANTENNA_TRACKER
                | MavType::MAV_TYPE_ADSB
        )
}

/// The kind of autopilot.
pub fn kind_of(hb: &HEARTBEAT_DATA) -> AutopilotKind {
    match hb.autopilot {
        MavAutopilot::MAV_AUTOPILOT_PX4 => AutopilotKind::Px4,
        MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA if is_copter_type(hb.mavtype) => AutopilotKind::ArduCopter,
        MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => AutopilotKind::ArduPilotOther,
        _ => AutopilotKind::Other,
    }
}

/// Armed, from `base_mode`.
pub fn is_armed(hb: &HEARTBEAT_DATA) -> bool {
    hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
}

/// The mode as the failsafe sees it.
pub fn mode_of(hb: &HEARTBEAT_DATA) -> ModeInput {
    if !hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) {
        return ModeInput::Other;
    }
    match kind_of(hb) {
        AutopilotKind::Px4 if (hb.custom_mode >> 16) & 0xff == PX4_MAIN_MODE_OFFBOARD => ModeInput::Control,
        AutopilotKind::ArduCopter if hb.custom_mode == ARDUCOPTER_MODE_GUIDED => ModeInput::Control,
        AutopilotKind::Px4 | AutopilotKind::ArduCopter => ModeInput::Other,
        AutopilotKind::ArduPilotOther | AutopilotKind::Other => ModeInput::Unknown,
    }
}

/// A human name for the mode, for logs and STATUSTEXT.
pub fn mode_name(kind: AutopilotKind, custom_mode: u32) -> String {
    match kind {
        AutopilotKind::Px4 => {
            let main = (custom_mode >> 16) & 0xff;
            let sub = (custom_mode >> 24) & 0xff;
            let name = match main {
                1 => "MANUAL",
                2 => "ALTCTL",
                3 => "POSCTL",
                4 => match sub {
                    2 => "AUTO.TAKEOFF",
                    3 => "AUTO.LOITER",
                    4 => "AUTO.MISSION",
                    5 => "AUTO.RTL",
                    6 => "AUTO.LAND",
                    _ => "AUTO",
                },
                5 => "ACRO",
                6 => "OFFBOARD",
                7 => "STABILIZED",
                8 => "RATTITUDE",
                _ => "",
            };
            if name.is_empty() {
                format!("PX4 mode {main}.{sub}")
            } else {
                name.to_string()
            }
        }
        AutopilotKind::ArduCopter => {
            let name = match custom_mode {
                0 => "STABILIZE",
                1 => "ACRO",
                2 => "ALT_HOLD",
                3 => "AUTO",
                4 => "GUIDED",
                5 => "LOITER",
                6 => "RTL",
                7 => "CIRCLE",
                9 => "LAND",
                11 => "DRIFT",
                13 => "SPORT",
                15 => "AUTOTUNE",
                16 => "POSHOLD",
                17 => "BRAKE",
                21 => "SMART_RTL",
                _ => "",
            };
            if name.is_empty() {
                format!("Copter mode {custom_mode}")
            } else {
                name.to_string()
            }
        }
        _ => format!("mode {custom_mode}"),
    }
}

/// `MAV_CMD_DO_SET_MODE` parameters (param1, param2, param3) that request the control mode,
/// or `None` for an autopilot this binary does not control.
pub fn engage_params(kind: AutopilotKind) -> Option<[f32; 3]> {
    match kind {
        AutopilotKind::Px4 => Some([1.0, PX4_MAIN_MODE_OFFBOARD as f32, 0.0]),
        AutopilotKind::ArduCopter => Some([1.0, ARDUCOPTER_MODE_GUIDED as f32, 0.0]),
        _ => None,
    }
}

/// `MAV_CMD_DO_SET_MODE` parameters that request LAND.
pub fn land_params(kind: AutopilotKind) -> Option<[f32; 3]> {
    match kind {
        AutopilotKind::Px4 => Some([1.0, PX4_MAIN_MODE_AUTO as f32, PX4_AUTO_SUB_MODE_LAND as f32]),
        AutopilotKind::ArduCopter => Some([1.0, ARDUCOPTER_MODE_LAND as f32, 0.0]),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::MavState;

    fn hb(autopilot: MavAutopilot, mavtype: MavType, base: u8, custom_mode: u32) -> HEARTBEAT_DATA {
        HEARTBEAT_DATA {
            custom_mode,
            mavtype,
            autopilot,
            base_mode: MavModeFlag::from_bits_truncate(base),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }
    }
    const CUSTOM: u8 = 1;
    const ARMED: u8 = 128;

    #[test]
    fn px4_offboard_is_main_mode_6() {
        let q = MavType::MAV_TYPE_QUADROTOR;
        let px4 = MavAutopilot::MAV_AUTOPILOT_PX4;
        let offboard = 6 << 16;
        assert_eq!(mode_of(&hb(px4, q, CUSTOM | ARMED, offboard)), ModeInput::Control);
        assert_eq!(mode_name(AutopilotKind::Px4, offboard), "OFFBOARD");
        // POSCTL, and AUTO.LAND (main 4, sub 6: 6 in the sub byte is not OFFBOARD).
        assert_eq!(mode_of(&hb(px4, q, CUSTOM, 3 << 16)), ModeInput::Other);
        assert_eq!(mode_of(&hb(px4, q, CUSTOM, (4 << 16) | (6 << 24))), ModeInput::Other);
        assert_eq!(mode_name(AutopilotKind::Px4, (4 << 16) | (6 << 24)), "AUTO.LAND");
        // custom_mode 6 without the shift is main mode 0.
        assert_eq!(mode_of(&hb(px4, q, CUSTOM, 6)), ModeInput::Other);
        // Custom mode flag off: not trusted.
        assert_eq!(mode_of(&hb(px4, q, ARMED, offboard)), ModeInput::Other);
        assert!(is_armed(&hb(px4, q, CUSTOM | ARMED, offboard)));
        assert!(!is_armed(&hb(px4, q, CUSTOM, offboard)));
        assert_eq!(engage_params(AutopilotKind::Px4), Some([1.0, 6.0, 0.0]));
        assert_eq!(land_params(AutopilotKind::Px4), Some([1.0, 4.0, 6.0]));
    }

    #[test]
    fn ardupilot_guided_only_on_copters() {
        let apm = MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
        for t in [MavType::MAV_TYPE_QUADROTOR, MavType::MAV_TYPE_HEXAROTOR, MavType::MAV_TYPE_HELICOPTER] {
            assert_eq!(kind_of(&hb(apm, t, CUSTOM, 4)), AutopilotKind::ArduCopter);
            assert_eq!(mode_of(&hb(apm, t, CUSTOM, 4)), ModeInput::Control);
            assert_eq!(mode_of(&hb(apm, t, CUSTOM, 5)), ModeInput::Other);
        }
        // ArduPlane mode 4 is not GUIDED.
        let plane = hb(apm, MavType::MAV_TYPE_FIXED_WING, CUSTOM, 4);
        assert_eq!(kind_of(&plane), AutopilotKind::ArduPilotOther);
        assert_eq!(mode_of(&plane), ModeInput::Unknown);
        assert_eq!(engage_params(AutopilotKind::ArduCopter), Some([1.0, 4.0, 0.0]));
        assert_eq!(land_params(AutopilotKind::ArduCopter), Some([1.0, 9.0, 0.0]));
        assert_eq!(engage_params(AutopilotKind::ArduPilotOther), None);
        assert_eq!(mode_name(AutopilotKind::ArduCopter, 4), "GUIDED");
    }

    #[test]
    fn ground_stations_and_companions_are_not_autopilots() {
        let gcs = hb(MavAutopilot::MAV_AUTOPILOT_INVALID, MavType::MAV_TYPE_GCS, 0, 0);
        assert!(!is_autopilot_heartbeat(1, &gcs));
        let px4 = hb(MavAutopilot::MAV_AUTOPILOT_PX4, MavType::MAV_TYPE_QUADROTOR, CUSTOM, 0);
        assert!(is_autopilot_heartbeat(1, &px4));
        assert!(!is_autopilot_heartbeat(191, &px4));
        let other = hb(MavAutopilot::MAV_AUTOPILOT_GENERIC, MavType::MAV_TYPE_QUADROTOR, CUSTOM, 4);
        assert_eq!(kind_of(&other), AutopilotKind::Other);
        assert_eq!(mode_of(&other), ModeInput::Unknown);
    }
}
