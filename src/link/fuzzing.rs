//! The link's receive path without sockets or threads, for the fuzz target `mavlink_receive`
//! (fuzz/) and for regression tests of what it found.
//!
//! [`ReceiveHarness`] feeds bytes "from the autopilot" through exactly the code the reader
//! thread runs: the UDP transport's datagram decoder ([`super::transport::decode_datagram`]),
//! or, for a serial port, the same `mavlink` frame reader over a byte stream (skipping frames
//! that pass their checksum but do not decode, as `SerialTransport::recv` does), with or
//! without MAVLink 2 signing; then the link's state tracking ([`super::apply_message`]); then
//! the failsafe decision the sender would take on that view, with fresh frames and a tracked
//! leader (the case in which the autopilot's side alone decides).
//!
//! [`ReceiveHarness::check`] states the invariants the fuzz target asserts after every input.

use super::transport::decode_datagram;
use super::{apply_message, view_of, ApState, AutopilotView};
use crate::failsafe::{Decision, Failsafe, FailsafeSettings, Inputs, LostLeaderAction, ModeInput, Output, TrackInput};
use mavlink::dialects::common::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion, SigningConfig, SigningData};
use std::time::{Duration, Instant};

/// The autopilot's side of a link, fed by hand.
pub struct ReceiveHarness {
    ap: ApState,
    wanted: Option<u8>,
    verify: Option<SigningData>,
    failsafe: Failsafe,
    t0: Instant,
    /// Messages that reached the state tracking.
    pub messages: u64,
}

impl ReceiveHarness {
    /// A link that accepts any autopilot (`autopilot_system_id` = 0) or only `wanted`; with a
    /// key, only input signed with it.
    pub fn new(wanted: Option<u8>, signing_key: Option<[u8; 32]>) -> Self {
        ReceiveHarness {
            ap: ApState::unknown(),
            wanted,
            verify: signing_key.map(|k| SigningData::from_config(SigningConfig::new(k, 0, false, false))),
            failsafe: Failsafe::new(FailsafeSettings {
                frame_timeout_s: 0.1,
                autopilot_timeout_s: 5.0,
                lost_leader_timeout_s: 3.0,
                lost_leader_action: LostLeaderAction::Hover,
            }),
            t0: Instant::now(),
            messages: 0,
        }
    }

    fn apply(&mut self, h: MavHeader, m: MavMessage) {
        self.messages += 1;
        apply_message(&mut self.ap, self.wanted, h, &m, Instant::now());
    }

    /// One UDP datagram, decoded as the UDP transport does. Returns whether any message passed.
    pub fn datagram(&mut self, bytes: &[u8]) -> bool {
        let mut got: Vec<(MavHeader, MavMessage)> = Vec::new();
        let any = decode_datagram(bytes, self.verify.as_ref(), &mut |h, m| got.push((h, m)));
        for (h, m) in got {
            self.apply(h, m);
        }
        any
    }

    /// Bytes as they arrive on a serial port, decoded frame after frame until they run out.
    pub fn stream(&mut self, bytes: &[u8]) {
        let mut reader = MavlinkReader::new(bytes);
        // Every frame consumes at least its start byte: this bound is never reached.
        for _ in 0..=bytes.len() {
            let r = match &self.verify {
                Some(v) => reader.read_message_signed::<MavMessage>(MavlinkVersion::V2, Some(v)),
                None => reader.read_any_message_signed::<MavMessage>(None),
            };
            match r {
                Ok((h, m)) => self.apply(h, m),
                Err(MessageReadError::Parse(_)) => continue,
                Err(MessageReadError::Io(_)) => return,
            }
        }
    }

    /// The link's view of the autopilot now.
    pub fn view(&self) -> AutopilotView {
        view_of(&self.ap, Instant::now())
    }

    /// The failsafe's decision on the current view, with a fresh frame and a tracked leader.
    pub fn decide(&mut self) -> Decision {
        let now = Instant::now();
        let v = view_of(&self.ap, now);
        self.failsafe.update(&Inputs {
            now_s: now.duration_since(self.t0).as_secs_f64(),
            frame_age_s: Some(0.0),
            track: TrackInput::Tracking,
            heartbeat_age_s: self.ap.usable_heartbeat_age_s(&v),
            armed: v.armed,
            mode: v.mode,
        })
    }

    /// The invariants of the receive path, whatever the input: the view is consistent, and the
    /// failsafe lets a velocity through only for an armed autopilot in the control mode whose
    /// HEARTBEAT is fresh. Returns what is wrong, if anything.
    pub fn check(&mut self) -> Result<(), String> {
        let v = self.view();
        if v.system_id.is_some() != (v.heartbeats > 0) {
            return Err(format!("a system id without a heartbeat or the reverse: {v:?}"));
        }
        if let Some(w) = self.wanted {
            if v.system_id.is_some_and(|s| s != w) {
                return Err(format!("locked on to {:?}, configured {w}", v.system_id));
            }
        }
        if let Some(a) = v.heartbeat_age_s {
            if !(a.is_finite() && a >= 0.0 && a < Duration::from_secs(3600).as_secs_f64()) {
                return Err(format!("heartbeat age {a}"));
            }
        }
        if let Some((att, age)) = v.attitude {
            if !(att.roll.is_finite() && att.pitch.is_finite() && age.is_finite() && age >= 0.0) {
                return Err(format!("attitude {att:?} age {age}"));
            }
            if v.system_id.is_none() {
                return Err("an ATTITUDE accepted before any autopilot HEARTBEAT".into());
            }
        }
        if v.heartbeat_age_s.is_none() && (v.armed || v.mode != ModeInput::Unknown || v.custom_mode != 0) {
            return Err(format!("a mode without a heartbeat: {v:?}"));
        }
        let d = self.decide();
        if d.output == Output::Follow && !(v.armed && v.mode == ModeInput::Control && v.heartbeat_age_s.is_some()) {
            return Err(format!("the failsafe follows on {v:?}: {d:?}"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;
    use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA};

    fn frame(sysid: u8, comp: u8, msg: &MavMessage) -> Vec<u8> {
        let mut b = Vec::new();
        mavlink::write_versioned_msg(
            &mut b,
            MavlinkVersion::V2,
            MavHeader { system_id: sysid.into(), component_id: comp, sequence: 0 },
            msg,
        )
        .unwrap();
        b
    }

    fn px4_offboard_armed() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 6 << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    #[test]
    fn an_armed_px4_in_offboard_is_followed_and_garbage_changes_nothing() {
        let mut h = ReceiveHarness::new(None, None);
        h.check().unwrap();
        assert_ne!(h.decide().output, Output::Follow);
        assert!(!h.datagram(&[0xFD, 9, 0, 0, 0, 1, 1, 0, 0]));
        let hb = frame(7, 1, &px4_offboard_armed());
        assert!(h.datagram(&hb));
        h.check().unwrap();
        assert_eq!(h.view().system_id, Some(7));
        assert_eq!(h.decide().output, Output::Follow);
        // Another system's heartbeat, our own companion's heartbeat, an attitude: no change of lock.
        h.stream(&[frame(9, 1, &px4_offboard_armed()), frame(7, 191, &messages::heartbeat())].concat());
        assert_eq!(h.view().system_id, Some(7));
        let att = MavMessage::ATTITUDE(ATTITUDE_DATA { roll: f32::NAN, ..Default::default() });
        h.stream(&frame(7, 1, &att));
        assert!(h.view().attitude.is_none(), "a NaN attitude is not taken");
        h.check().unwrap();
    }

    #[test]
    fn with_a_key_unsigned_input_is_refused() {
        let mut h = ReceiveHarness::new(None, Some([3; 32]));
        assert!(!h.datagram(&frame(7, 1, &px4_offboard_armed())));
        h.stream(&frame(7, 1, &px4_offboard_armed()));
        assert_eq!(h.messages, 0);
        assert_eq!(h.view().system_id, None);
        h.check().unwrap();
    }
}
