//! What the link knows and is told: the core's proposal for a frame, the autopilot as the
//! reader sees it ([`ApState`], and how one message changes it: [`apply_message`]), the view of
//! it the rest of the flight reads ([`AutopilotView`]), and the link's events.

use std::sync::Arc;
use std::time::Instant;

use mavlink::dialects::common::MavMessage;
use mavlink::MavHeader;

use super::autopilot::{self, AutopilotKind};
use crate::failsafe::{ModeInput, TrackInput};

/// What the flight core proposes for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Proposal {
    /// The frame index (for events and logs).
    pub frame: u64,
    /// The frame's timestamp (s, the source's clock): the setpoint's `time_boot_ms`.
    pub t_s: f64,
    /// Velocity command, body frame FRD (m/s).
    pub cmd_body_mps: [f64; 3],
    /// Leader position in the body frame FRD (m), for yaw-rate control; `None` if unknown.
    pub leader_body_m: Option<[f64; 3]>,
    /// The track state.
    pub track: TrackInput,
}

impl From<&crate::pipeline::StepRecord> for Proposal {
    /// What one step of the flight core proposes to the link.
    fn from(rec: &crate::pipeline::StepRecord) -> Self {
        Proposal {
            frame: rec.frame,
            t_s: rec.t_s,
            cmd_body_mps: rec.cmd_body_mps.into(),
            leader_body_m: rec.leader_body_m.map(Into::into),
            track: rec.track.into(),
        }
    }
}

/// The follower's attitude from ATTITUDE (rad). With `attitude_derotation` on, `follower fly`
/// hands the fresh roll and pitch to the flight core with each frame, which de-rotates the
/// camera measurement itself (`crate::localise::level_from_body`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    /// Roll (rad).
    pub roll: f64,
    /// Pitch (rad).
    pub pitch: f64,
    /// Yaw (rad).
    pub yaw: f64,
}

/// The autopilot as the link sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotView {
    /// Its system id, once locked on.
    pub system_id: Option<u8>,
    /// Its component id.
    pub component_id: u8,
    /// PX4, ArduCopter, ...
    pub kind: AutopilotKind,
    /// Armed.
    pub armed: bool,
    /// Mode for the failsafe.
    pub mode: ModeInput,
    /// Raw `custom_mode`.
    pub custom_mode: u32,
    /// Age of the newest HEARTBEAT (s).
    pub heartbeat_age_s: Option<f64>,
    /// HEARTBEATs received from it.
    pub heartbeats: u64,
    /// Newest ATTITUDE and its age (s).
    pub attitude: Option<(Attitude, f64)>,
}

/// A link event, for the flight recorder and the log.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkEvent {
    /// Seconds since the link opened (monotonic).
    pub t_s: f64,
    /// The newest frame index the core had proposed, if any.
    pub frame: Option<u64>,
    /// A short machine-readable kind: `autopilot_found`, `autopilot_lost`, `mode`, `reason`,
    /// `engage_request`, `engaged`, `land_request`, `statustext`, `attitude_request`,
    /// `shutdown`, ...
    pub kind: &'static str,
    /// Human-readable detail.
    pub text: String,
}

/// Where link events go.
pub type EventSink = Arc<dyn Fn(LinkEvent) + Send + Sync>;

/// What the reader knows of the autopilot: the input the [`Supervisor`] decides from.
#[derive(Debug, Clone, Copy)]
pub struct ApState {
    pub(super) system_id: Option<u8>,
    pub(super) component_id: u8,
    pub(super) kind: AutopilotKind,
    pub(super) armed: bool,
    pub(super) mode: ModeInput,
    pub(super) custom_mode: u32,
    pub(super) last_heartbeat: Option<Instant>,
    pub(super) heartbeats: u64,
    pub(super) attitude: Option<(Attitude, Instant)>,
    pub(super) last_ack: Option<(u32, u32, u64)>,
    /// The serial port was lost and no HEARTBEAT has arrived since: the autopilot counts as
    /// lost whatever the age of the one before.
    pub(super) port_lost: bool,
}

impl ApState {
    /// Before the first HEARTBEAT: nothing known about the autopilot.
    pub(super) fn unknown() -> Self {
        ApState {
            system_id: None,
            component_id: autopilot::AUTOPILOT_COMPONENT_ID,
            kind: AutopilotKind::Other,
            armed: false,
            mode: ModeInput::Unknown,
            custom_mode: 0,
            last_heartbeat: None,
            heartbeats: 0,
            attitude: None,
            last_ack: None,
            port_lost: false,
        }
    }

    /// The HEARTBEAT age the failsafe and the found / lost logic use (see `port_lost`).
    pub(super) fn usable_heartbeat_age_s(&self, v: &AutopilotView) -> Option<f64> {
        if self.port_lost {
            v.heartbeat_age_s.map(|_| f64::INFINITY)
        } else {
            v.heartbeat_age_s
        }
    }
}

pub(super) fn view_of(ap: &ApState, now: Instant) -> AutopilotView {
    AutopilotView {
        system_id: ap.system_id,
        component_id: ap.component_id,
        kind: ap.kind,
        armed: ap.armed,
        mode: ap.mode,
        custom_mode: ap.custom_mode,
        heartbeat_age_s: ap.last_heartbeat.map(|t| now.saturating_duration_since(t).as_secs_f64()),
        heartbeats: ap.heartbeats,
        attitude: ap.attitude.map(|(a, t)| (a, now.saturating_duration_since(t).as_secs_f64())),
    }
}

/// What one message from the autopilot changes in the link's view of it (`wanted_sysid`:
/// `link.autopilot_system_id`). Pure apart from `now`; the fuzzing harness calls it too.
pub(super) fn apply_message(
    ap: &mut ApState,
    wanted_sysid: Option<u8>,
    header: MavHeader,
    msg: &MavMessage,
    now: Instant,
) {
    let Ok(sysid) = u8::try_from(header.system_id) else { return };
    match msg {
        MavMessage::HEARTBEAT(hb) => {
            if !autopilot::is_autopilot_heartbeat(header.component_id, hb) {
                return;
            }
            let wanted = wanted_sysid.or(ap.system_id);
            if wanted.is_some_and(|w| w != sysid) {
                return;
            }
            ap.system_id = Some(sysid);
            ap.component_id = header.component_id;
            ap.kind = autopilot::kind_of(hb);
            ap.armed = autopilot::is_armed(hb);
            ap.mode = autopilot::mode_of(hb);
            ap.custom_mode = hb.custom_mode;
            ap.last_heartbeat = Some(now);
            ap.heartbeats += 1;
            ap.port_lost = false;
        }
        MavMessage::ATTITUDE(a) if ap.system_id == Some(sysid) && header.component_id == ap.component_id => {
            let att = Attitude { roll: a.roll as f64, pitch: a.pitch as f64, yaw: a.yaw as f64 };
            if att.roll.is_finite() && att.pitch.is_finite() {
                ap.attitude = Some((att, now));
            }
        }
        MavMessage::COMMAND_ACK(a) if ap.system_id == Some(sysid) => {
            let n = ap.last_ack.map_or(1, |(_, _, n)| n + 1);
            ap.last_ack = Some((a.command as u32, a.result as u32, n));
        }
        _ => {}
    }
}
