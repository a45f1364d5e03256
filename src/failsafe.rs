//! The failsafe: a small, pure state machine that decides, many times a second, whether the
//! velocity the flight core proposes may go to the autopilot, or zero must go instead, or a
//! configured action must be taken.
//!
//! Design:
//! - It is pure: every input, the time included, is an argument of [`Failsafe::update`]; it
//!   reads no clock and does no I/O, so every combination of inputs is unit-tested below. The
//!   link's sender thread calls it before each setpoint it sends (at least 10 Hz, and on every
//!   frame), because that thread keeps running when the frame loop is stuck in a camera read.
//! - Inputs: the age of the newest frame, the leader track's state, the age of the autopilot's
//!   newest HEARTBEAT and what it reports (armed, control mode).
//! - Outputs: [`Output::Follow`] (send the proposed velocity), [`Output::Zero`] (send zero), or
//!   [`Output::StopStreaming`] (send nothing, so that the autopilot's own offboard-loss failsafe
//!   takes over), a [`Reason`] naming why, and a one-shot request to land.
//! - Timeouts are named fields of [`FailsafeSettings`] (from `[failsafe]` in the config), never
//!   numbers in the logic.
//!
//! The priorities, first match wins:
//! 1. no autopilot HEARTBEAT yet, or none for `autopilot_timeout_s`: zero;
//! 2. the autopilot is disarmed, or not in the control mode (PX4 OFFBOARD, ArduPilot Copter
//!    GUIDED): zero. The pilot engages by switching to that mode; when they leave it, the
//!    failsafe gives zero at once, and it follows again only once the pilot switches back;
//! 3. no frame yet, or the newest frame is older than `frame_timeout_s` (2 frame periods by
//!    default), or the track is `searching` / `lost`: the leader is missing. Zero, and once the
//!    leader has been missing (while in control) for `lost_leader_timeout_s`, the configured
//!    action: keep hovering (zero), request LAND once, or stop streaming;
//! 4. otherwise (track `tracking` or `coasting`, fresh frames, in control): follow.

use crate::validate::{positive_at_most, Invalid};
use serde::Deserialize;
use std::fmt;

/// The leader track's state, as the flight core reports it (mirrors `track::TrackState`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackInput {
    /// No leader seen yet (or since the last loss).
    Searching,
    /// The leader is detected and tracked.
    Tracking,
    /// Detections missed; the filter predicts (still a usable estimate).
    Coasting,
    /// Coasted too long: the track is gone.
    Lost,
}

impl From<crate::track::TrackState> for TrackInput {
    fn from(t: crate::track::TrackState) -> Self {
        use crate::track::TrackState;
        match t {
            // A track still being confirmed gives the controller nothing: like searching.
            TrackState::Searching | TrackState::Confirming => TrackInput::Searching,
            TrackState::Tracking => TrackInput::Tracking,
            TrackState::Coasting => TrackInput::Coasting,
            TrackState::Lost => TrackInput::Lost,
        }
    }
}

/// The autopilot's flight mode, from its HEARTBEAT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeInput {
    /// Not known (no HEARTBEAT, or an autopilot this binary does not know).
    Unknown,
    /// Any mode in which this binary is not in control.
    Other,
    /// The offboard control mode: PX4 OFFBOARD (custom main mode 6) or ArduPilot Copter
    /// GUIDED (custom mode 4).
    Control,
}

/// Everything the failsafe looks at, sampled at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Monotonic time of this sample (s, any origin; only differences matter).
    pub now_s: f64,
    /// Age of the newest frame the core has processed (s); `None` before the first frame.
    pub frame_age_s: Option<f64>,
    /// The track state of the newest frame.
    pub track: TrackInput,
    /// Age of the autopilot's newest HEARTBEAT (s); `None` before the first one.
    pub heartbeat_age_s: Option<f64>,
    /// The autopilot reports itself armed (`MAV_MODE_FLAG_SAFETY_ARMED`).
    pub armed: bool,
    /// The autopilot's mode.
    pub mode: ModeInput,
}

/// What to send to the autopilot now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// Send the velocity the core proposes (after the link's final range check).
    Follow,
    /// Send zero velocity.
    Zero,
    /// Send no setpoint at all, so that the autopilot's offboard-loss failsafe takes over.
    StopStreaming,
}

/// Why the output is what it is. Its text goes to the log and, on change, to the ground
/// station as STATUSTEXT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    /// Following the leader.
    Following,
    /// No autopilot HEARTBEAT received yet.
    NoAutopilot,
    /// The autopilot's HEARTBEAT stopped.
    AutopilotLost,
    /// The autopilot is disarmed.
    Disarmed,
    /// The autopilot is not in OFFBOARD / GUIDED: the pilot has not engaged (or left).
    NotInControlMode,
    /// No frame has arrived yet.
    NoFrames,
    /// Frames stopped arriving (camera stall, lost device, stuck input).
    FramesStalled,
    /// The track is searching for the leader.
    LeaderSearching,
    /// The track lost the leader.
    LeaderLost,
    /// The leader has been missing for `lost_leader_timeout_s`: hovering.
    LostLeaderHover,
    /// The leader has been missing for `lost_leader_timeout_s`: LAND requested.
    LostLeaderLand,
    /// The leader has been missing for `lost_leader_timeout_s`: setpoints stopped.
    LostLeaderStopStreaming,
}

impl Reason {
    /// A short text for the log and for STATUSTEXT (which holds 50 characters).
    pub fn text(self) -> &'static str {
        match self {
            Reason::Following => "following leader",
            Reason::NoAutopilot => "zero: no autopilot heartbeat yet",
            Reason::AutopilotLost => "zero: autopilot heartbeat lost",
            Reason::Disarmed => "zero: autopilot disarmed",
            Reason::NotInControlMode => "zero: not in OFFBOARD/GUIDED",
            Reason::NoFrames => "zero: no camera frame yet",
            Reason::FramesStalled => "zero: camera frames stalled",
            Reason::LeaderSearching => "zero: searching for leader",
            Reason::LeaderLost => "zero: leader lost",
            Reason::LostLeaderHover => "failsafe: leader lost, hovering",
            Reason::LostLeaderLand => "failsafe: leader lost, LAND requested",
            Reason::LostLeaderStopStreaming => "failsafe: leader lost, setpoints stopped",
        }
    }
}

impl fmt::Display for Reason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.text())
    }
}

/// One decision of the failsafe.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decision {
    /// What to send.
    pub output: Output,
    /// Why.
    pub reason: Reason,
    /// True exactly once per lost-leader episode when the action is `land`: the link then
    /// asks the autopilot to land.
    pub request_land: bool,
}

/// What to do once the leader has been missing for `lost_leader_timeout_s` while in control.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LostLeaderAction {
    /// Keep streaming zero velocity: the autopilot holds position (the default).
    Hover,
    /// Ask the autopilot to land (a mode change, so `fly` allows it only with `--engage`).
    Land,
    /// Stop streaming setpoints, so that the autopilot's offboard-loss failsafe takes over
    /// (PX4: `COM_OBL_RC_ACT` after `COM_OF_LOSS_T`; ArduPilot: it stops after 3 s).
    StopStreaming,
}

impl LostLeaderAction {
    /// The config spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            LostLeaderAction::Hover => "hover",
            LostLeaderAction::Land => "land",
            LostLeaderAction::StopStreaming => "stop_streaming",
        }
    }
}

/// `[failsafe]` in the config file, as written (validated by [`FailsafeConfig::validate`]).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailsafeConfig {
    /// Zero velocity when no new frame has arrived for this many frame periods of the source's
    /// nominal rate (frame periods, default 2.0; the issue's "within 2 frame periods").
    pub frame_timeout_periods: f64,
    /// Declare the autopilot lost after this long without its HEARTBEAT (s, default 5.0:
    /// about 5 missed heartbeats at 1 Hz).
    pub autopilot_timeout_s: f64,
    /// Take `lost_leader_action` once the leader has been missing for this long while the
    /// autopilot is in the control mode (s, default 3.0).
    pub lost_leader_timeout_s: f64,
    /// `"hover"` (default), `"land"` or `"stop_streaming"`.
    pub lost_leader_action: LostLeaderAction,
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        FailsafeConfig {
            frame_timeout_periods: 2.0,
            autopilot_timeout_s: 5.0,
            lost_leader_timeout_s: 3.0,
            lost_leader_action: LostLeaderAction::Hover,
        }
    }
}

/// The validated `[failsafe]` section. The frame timeout is still in frame periods: the fly
/// loop turns it into seconds with [`FailsafeParams::settings`] once it knows the source rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FailsafeParams {
    /// See [`FailsafeConfig::frame_timeout_periods`].
    pub frame_timeout_periods: f64,
    /// See [`FailsafeConfig::autopilot_timeout_s`].
    pub autopilot_timeout_s: f64,
    /// See [`FailsafeConfig::lost_leader_timeout_s`].
    pub lost_leader_timeout_s: f64,
    /// See [`FailsafeConfig::lost_leader_action`].
    pub lost_leader_action: LostLeaderAction,
}

/// The longest timeout accepted (s). Timeouts become `Duration`s in the link's sender thread,
/// and a huge one would panic there (issue 7: `frame_timeout_periods = 1e300` killed the
/// sender, and with it the heartbeat and the zero on a stall); nothing sensible waits an hour.
pub const MAX_TIMEOUT_S: f64 = 3600.0;

/// The most frame periods `failsafe.frame_timeout_periods` accepts.
pub const MAX_FRAME_TIMEOUT_PERIODS: f64 = 100.0;

impl FailsafeConfig {
    /// Checks every field; the error names the key.
    pub fn validate(&self) -> Result<FailsafeParams, Invalid> {
        let frame_timeout_periods = positive_at_most(
            "failsafe.frame_timeout_periods",
            self.frame_timeout_periods,
            MAX_FRAME_TIMEOUT_PERIODS,
            "frame periods",
        )?;
        if frame_timeout_periods < 1.0 {
            return Err(Invalid::new(
                "failsafe.frame_timeout_periods",
                format!("must be at least 1 frame period, got {frame_timeout_periods}"),
            ));
        }
        let timeout = |key: &str, v: f64| positive_at_most(key, v, MAX_TIMEOUT_S, "s");
        Ok(FailsafeParams {
            frame_timeout_periods,
            autopilot_timeout_s: timeout("failsafe.autopilot_timeout_s", self.autopilot_timeout_s)?,
            lost_leader_timeout_s: timeout("failsafe.lost_leader_timeout_s", self.lost_leader_timeout_s)?,
            lost_leader_action: self.lost_leader_action,
        })
    }
}

impl FailsafeParams {
    /// The settings for a source of `fps` frames per second (nominal).
    pub fn settings(&self, fps: f64) -> FailsafeSettings {
        let fps = if fps.is_finite() && fps > 0.0 { fps } else { 30.0 };
        FailsafeSettings {
            frame_timeout_s: self.frame_timeout_periods / fps,
            autopilot_timeout_s: self.autopilot_timeout_s,
            lost_leader_timeout_s: self.lost_leader_timeout_s,
            lost_leader_action: self.lost_leader_action,
        }
    }
}

/// The named timeouts and the action, in seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FailsafeSettings {
    /// Frames older than this are stale (s).
    pub frame_timeout_s: f64,
    /// A HEARTBEAT older than this means the autopilot is lost (s).
    pub autopilot_timeout_s: f64,
    /// Leader missing (while in control) for this long triggers the action (s).
    pub lost_leader_timeout_s: f64,
    /// The action.
    pub lost_leader_action: LostLeaderAction,
}

/// The state machine. Its memory: since when the autopilot has been in control, since when
/// the leader has been missing, and whether LAND was already requested in this episode.
#[derive(Debug, Clone)]
pub struct Failsafe {
    settings: FailsafeSettings,
    control_since_s: Option<f64>,
    missing_since_s: Option<f64>,
    land_requested: bool,
}

impl Failsafe {
    /// A failsafe with these settings, in its initial state.
    pub fn new(settings: FailsafeSettings) -> Self {
        Failsafe { settings, control_since_s: None, missing_since_s: None, land_requested: false }
    }

    /// The settings.
    pub fn settings(&self) -> &FailsafeSettings {
        &self.settings
    }

    /// Decides what to send now. Call it before every setpoint.
    pub fn update(&mut self, i: &Inputs) -> Decision {
        let s = self.settings;
        let zero = |reason| Decision { output: Output::Zero, reason, request_land: false };
        // NaN ages (which a caller should never produce) count as stale: `<` is false.
        let heartbeat_fresh = matches!(i.heartbeat_age_s, Some(a) if a < s.autopilot_timeout_s);
        let in_control = heartbeat_fresh && i.armed && i.mode == ModeInput::Control;
        if in_control {
            self.control_since_s.get_or_insert(i.now_s);
        } else {
            self.control_since_s = None;
            self.land_requested = false;
        }

        let frame_fresh = matches!(i.frame_age_s, Some(a) if a < s.frame_timeout_s);
        let leader_seen = frame_fresh && matches!(i.track, TrackInput::Tracking | TrackInput::Coasting);
        if leader_seen {
            self.missing_since_s = None;
            self.land_requested = false;
        } else {
            self.missing_since_s.get_or_insert(i.now_s);
        }

        if !heartbeat_fresh {
            return zero(if i.heartbeat_age_s.is_none() { Reason::NoAutopilot } else { Reason::AutopilotLost });
        }
        if !i.armed {
            return zero(Reason::Disarmed);
        }
        if i.mode != ModeInput::Control {
            return zero(Reason::NotInControlMode);
        }
        if leader_seen {
            return Decision { output: Output::Follow, reason: Reason::Following, request_land: false };
        }
        // The leader is missing while in control. How long, counted from the later of "went
        // missing" and "entered control"?
        let since = match (self.missing_since_s, self.control_since_s) {
            (Some(m), Some(c)) => m.max(c),
            (Some(m), None) => m,
            (None, _) => i.now_s,
        };
        let missing_for = i.now_s - since;
        if missing_for >= s.lost_leader_timeout_s {
            return match s.lost_leader_action {
                LostLeaderAction::Hover => zero(Reason::LostLeaderHover),
                LostLeaderAction::Land => {
                    let first = !self.land_requested;
                    self.land_requested = true;
                    Decision { output: Output::Zero, reason: Reason::LostLeaderLand, request_land: first }
                }
                LostLeaderAction::StopStreaming => Decision {
                    output: Output::StopStreaming,
                    reason: Reason::LostLeaderStopStreaming,
                    request_land: false,
                },
            };
        }
        zero(match (i.frame_age_s, frame_fresh, i.track) {
            (None, _, _) => Reason::NoFrames,
            (Some(_), false, _) => Reason::FramesStalled,
            (_, true, TrackInput::Lost) => Reason::LeaderLost,
            _ => Reason::LeaderSearching,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FRAME_TIMEOUT: f64 = 2.0 / 30.0;
    const AP_TIMEOUT: f64 = 5.0;
    const LOST_TIMEOUT: f64 = 3.0;

    fn settings(action: LostLeaderAction) -> FailsafeSettings {
        FailsafeSettings {
            frame_timeout_s: FRAME_TIMEOUT,
            autopilot_timeout_s: AP_TIMEOUT,
            lost_leader_timeout_s: LOST_TIMEOUT,
            lost_leader_action: action,
        }
    }

    const TRACKS: [TrackInput; 4] =
        [TrackInput::Searching, TrackInput::Tracking, TrackInput::Coasting, TrackInput::Lost];
    const MODES: [ModeInput; 3] = [ModeInput::Unknown, ModeInput::Other, ModeInput::Control];
    const ACTIONS: [LostLeaderAction; 3] =
        [LostLeaderAction::Hover, LostLeaderAction::Land, LostLeaderAction::StopStreaming];
    /// None, fresh, just under the timeout, just over, far over, NaN.
    fn frame_ages() -> [Option<f64>; 6] {
        [None, Some(0.0), Some(FRAME_TIMEOUT * 0.99), Some(FRAME_TIMEOUT * 1.01), Some(10.0), Some(f64::NAN)]
    }
    fn hb_ages() -> [Option<f64>; 5] {
        [None, Some(0.2), Some(AP_TIMEOUT * 0.99), Some(AP_TIMEOUT * 1.01), Some(f64::NAN)]
    }

    /// The expected decision, written independently of the implementation from the module's
    /// priority list, for a failsafe that was in control with the leader in view, and has now
    /// seen these inputs for a short time (`long_missing` false) or for longer than
    /// `lost_leader_timeout_s` (true).
    fn oracle(i: &Inputs, action: LostLeaderAction, long_missing: bool) -> (Output, Reason) {
        let hb_ok = i.heartbeat_age_s.is_some_and(|a| a < AP_TIMEOUT);
        if !hb_ok {
            return (
                Output::Zero,
                if i.heartbeat_age_s.is_none() { Reason::NoAutopilot } else { Reason::AutopilotLost },
            );
        }
        if !i.armed {
            return (Output::Zero, Reason::Disarmed);
        }
        if i.mode != ModeInput::Control {
            return (Output::Zero, Reason::NotInControlMode);
        }
        let fresh = i.frame_age_s.is_some_and(|a| a < FRAME_TIMEOUT);
        let seen = fresh && (i.track == TrackInput::Tracking || i.track == TrackInput::Coasting);
        if seen {
            return (Output::Follow, Reason::Following);
        }
        if long_missing {
            return match action {
                LostLeaderAction::Hover => (Output::Zero, Reason::LostLeaderHover),
                LostLeaderAction::Land => (Output::Zero, Reason::LostLeaderLand),
                LostLeaderAction::StopStreaming => (Output::StopStreaming, Reason::LostLeaderStopStreaming),
            };
        }
        let r = if i.frame_age_s.is_none() {
            Reason::NoFrames
        } else if !fresh {
            Reason::FramesStalled
        } else if i.track == TrackInput::Lost {
            Reason::LeaderLost
        } else {
            Reason::LeaderSearching
        };
        (Output::Zero, r)
    }

    /// Every combination of frame age, track, heartbeat age, armed, mode and action, each
    /// evaluated on a failsafe that was in control with the leader in view, then (a) just
    /// after, and (b) long after, the leader went missing.
    #[test]
    fn every_combination_of_inputs_matches_the_priority_list() {
        let mut n = 0;
        for action in ACTIONS {
            for frame_age_s in frame_ages() {
                for track in TRACKS {
                    for heartbeat_age_s in hb_ages() {
                        for armed in [false, true] {
                            for mode in MODES {
                                for long in [false, true] {
                                    let mut fs = Failsafe::new(settings(action));
                                    // History: in control, following, at t = 0.
                                    let good = Inputs {
                                        now_s: 0.0,
                                        frame_age_s: Some(0.0),
                                        track: TrackInput::Tracking,
                                        heartbeat_age_s: Some(0.1),
                                        armed: true,
                                        mode: ModeInput::Control,
                                    };
                                    assert_eq!(fs.update(&good).output, Output::Follow);
                                    let t = if long { LOST_TIMEOUT + 0.5 } else { 0.01 };
                                    let i = Inputs { now_s: 0.0, frame_age_s, track, heartbeat_age_s, armed, mode };
                                    // First sample of the new inputs at t = 0.005 (starts the
                                    // missing timer if the leader is missing), then at t.
                                    let _ = fs.update(&Inputs { now_s: 0.005, ..i });
                                    let d = fs.update(&Inputs { now_s: t, ..i });
                                    let (o, r) = oracle(&i, action, long);
                                    assert_eq!(
                                        (d.output, d.reason),
                                        (o, r),
                                        "inputs {i:?} action {action:?} long {long}"
                                    );
                                    // Invariant: only Follow when everything is good.
                                    if d.output == Output::Follow {
                                        assert!(armed && mode == ModeInput::Control);
                                    }
                                    n += 1;
                                }
                            }
                        }
                    }
                }
            }
        }
        assert_eq!(n, 3 * 6 * 4 * 5 * 2 * 3 * 2);
    }

    fn controlled(now_s: f64, track: TrackInput, frame_age_s: Option<f64>) -> Inputs {
        Inputs { now_s, frame_age_s, track, heartbeat_age_s: Some(0.1), armed: true, mode: ModeInput::Control }
    }

    #[test]
    fn zero_within_two_frame_periods_of_a_frame_stall() {
        let mut fs = Failsafe::new(settings(LostLeaderAction::Hover));
        assert_eq!(fs.update(&controlled(0.0, TrackInput::Tracking, Some(0.0))).output, Output::Follow);
        let d = fs.update(&controlled(0.1, TrackInput::Tracking, Some(FRAME_TIMEOUT)));
        assert_eq!((d.output, d.reason), (Output::Zero, Reason::FramesStalled));
    }

    #[test]
    fn land_is_requested_once_per_episode() {
        let mut fs = Failsafe::new(settings(LostLeaderAction::Land));
        fs.update(&controlled(0.0, TrackInput::Tracking, Some(0.0)));
        let mut requests = 0;
        for k in 1..100 {
            let d = fs.update(&controlled(k as f64 * 0.1, TrackInput::Lost, Some(0.0)));
            requests += d.request_land as u32;
            // Missing since the first lost sample, at t = 0.1.
            if (k - 1) as f64 * 0.1 < LOST_TIMEOUT - 1e-9 {
                assert_eq!(d.reason, Reason::LeaderLost, "k {k}");
            } else {
                assert_eq!(d.reason, Reason::LostLeaderLand);
            }
        }
        assert_eq!(requests, 1);
        // Leader back, then missing again: a new episode may request again.
        assert_eq!(fs.update(&controlled(20.0, TrackInput::Tracking, Some(0.0))).output, Output::Follow);
        let mut again = 0;
        for k in 0..50 {
            again += fs.update(&controlled(20.1 + k as f64 * 0.1, TrackInput::Lost, Some(0.0))).request_land as u32;
        }
        assert_eq!(again, 1);
    }

    #[test]
    fn lost_leader_timer_starts_when_control_starts() {
        // Leader missing for a long time before the pilot engages: the action waits for
        // lost_leader_timeout_s after engagement.
        let mut fs = Failsafe::new(settings(LostLeaderAction::StopStreaming));
        let mut i = controlled(0.0, TrackInput::Searching, Some(0.0));
        i.mode = ModeInput::Other;
        for k in 0..100 {
            assert_eq!(fs.update(&Inputs { now_s: k as f64 * 0.1, ..i }).reason, Reason::NotInControlMode);
        }
        let t0 = 10.0;
        assert_eq!(fs.update(&controlled(t0, TrackInput::Searching, Some(0.0))).reason, Reason::LeaderSearching);
        assert_eq!(
            fs.update(&controlled(t0 + LOST_TIMEOUT - 0.1, TrackInput::Searching, Some(0.0))).output,
            Output::Zero
        );
        assert_eq!(
            fs.update(&controlled(t0 + LOST_TIMEOUT, TrackInput::Searching, Some(0.0))).output,
            Output::StopStreaming
        );
        // The pilot leaves the mode: streaming (of zero) resumes at once.
        let mut other = controlled(t0 + LOST_TIMEOUT + 0.1, TrackInput::Searching, Some(0.0));
        other.mode = ModeInput::Other;
        assert_eq!(fs.update(&other).output, Output::Zero);
    }

    #[test]
    fn leaving_the_mode_gives_zero_and_coming_back_follows() {
        let mut fs = Failsafe::new(settings(LostLeaderAction::Hover));
        assert_eq!(fs.update(&controlled(0.0, TrackInput::Tracking, Some(0.0))).output, Output::Follow);
        let mut i = controlled(0.1, TrackInput::Tracking, Some(0.0));
        i.mode = ModeInput::Other;
        assert_eq!(fs.update(&i).reason, Reason::NotInControlMode);
        assert_eq!(fs.update(&controlled(0.2, TrackInput::Tracking, Some(0.0))).output, Output::Follow);
    }

    #[test]
    fn heartbeat_recovery_resumes() {
        let mut fs = Failsafe::new(settings(LostLeaderAction::Hover));
        let mut i = controlled(0.0, TrackInput::Tracking, Some(0.0));
        assert_eq!(fs.update(&i).output, Output::Follow);
        i.heartbeat_age_s = Some(AP_TIMEOUT + 0.1);
        i.now_s = 5.1;
        assert_eq!(fs.update(&i).reason, Reason::AutopilotLost);
        i.heartbeat_age_s = Some(0.0);
        i.now_s = 5.2;
        assert_eq!(fs.update(&i).output, Output::Follow);
    }

    #[test]
    fn config_defaults_and_validation_name_the_key() {
        let c: FailsafeConfig = toml::from_str("").unwrap();
        let p = c.validate().unwrap();
        assert_eq!(p.frame_timeout_periods, 2.0);
        assert_eq!(p.lost_leader_action, LostLeaderAction::Hover);
        let s = p.settings(30.0);
        assert!((s.frame_timeout_s - 2.0 / 30.0).abs() < 1e-12);
        let c: FailsafeConfig = toml::from_str("lost_leader_action = \"stop_streaming\"").unwrap();
        assert_eq!(c.validate().unwrap().lost_leader_action, LostLeaderAction::StopStreaming);
        assert!(toml::from_str::<FailsafeConfig>("bogus = 1").is_err());
        assert!(toml::from_str::<FailsafeConfig>("lost_leader_action = \"panic\"").is_err());
        for (k, v) in
            [("autopilot_timeout_s", "-1.0"), ("lost_leader_timeout_s", "nan"), ("frame_timeout_periods", "0.5")]
        {
            let c: FailsafeConfig = toml::from_str(&format!("{k} = {v}")).unwrap();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(&format!("failsafe.{k}")), "{e}");
        }
    }

    /// Issue 7 (config fuzz target): `frame_timeout_periods = 1e300` validated, and the link's
    /// sender thread then panicked turning it into a `Duration` (no more HEARTBEAT, keepalive or
    /// zero on a stall). Huge timeouts are refused now; every accepted one is a `Duration` at
    /// any frame rate a source may report.
    #[test]
    fn issue7_huge_timeouts_are_refused_and_accepted_ones_are_durations() {
        for (k, v) in [
            ("frame_timeout_periods", "1e300"),
            ("frame_timeout_periods", "101"),
            ("autopilot_timeout_s", "1e300"),
            ("lost_leader_timeout_s", "3601"),
        ] {
            let c: FailsafeConfig = toml::from_str(&format!("{k} = {v}")).unwrap();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(&format!("failsafe.{k}")) && e.contains("at most"), "{k}: {e}");
        }
        let c = FailsafeConfig {
            frame_timeout_periods: MAX_FRAME_TIMEOUT_PERIODS,
            autopilot_timeout_s: MAX_TIMEOUT_S,
            lost_leader_timeout_s: MAX_TIMEOUT_S,
            ..Default::default()
        };
        let p = c.validate().unwrap();
        for fps in [1.0 / u32::MAX as f64, 1e-3, 1.0, 30.0, 240.0] {
            let s = p.settings(fps);
            for t in [s.frame_timeout_s, s.autopilot_timeout_s, s.lost_leader_timeout_s] {
                assert!(std::time::Duration::try_from_secs_f64(t).is_ok(), "{t} s at {fps} fps");
            }
        }
    }
}
