//! The link's decisions, as a pure state machine (issue 14): what goes to the autopilot, and
//! when, given the time, the core's proposals, the autopilot's last state and the link's events.
//!
//! [`Supervisor`] holds the failsafe, the setpoint stream (keepalive, stale frames, the
//! `time_boot_ms` stamp), autopilot found / lost / mode / acknowledgement events, the
//! `--engage` state machine, the ATTITUDE requests, the STATUSTEXT queue and its rate limit, and
//! the shutdown tail. It reads no clock and does no I/O: every method takes `now` and pushes
//! [`Action`]s (send this message, log this, record this event) into a caller's buffer, which
//! the link's threads carry out (`super::Shared::execute`); the only thing it is told back is
//! whether a setpoint went out ([`Supervisor::setpoint_sent`]), since a setpoint that did not is
//! a gap in the stream. The threads only move bytes. Every timing is a named constant here or a
//! `[link]` / `[failsafe]` setting.
//!
//! Mode policy, pinned by the tests below: with `--engage` the control mode (GUIDED / OFFBOARD)
//! is requested only until it is first confirmed, at most `link.engage_max_attempts` times, and
//! never again once the pilot has picked another mode meanwhile. Once the pilot leaves the mode
//! the follower never requests it again; the failsafe keeps the setpoints zero while the mode
//! is not selected, and the follower commands again as soon as the pilot selects GUIDED or
//! OFFBOARD again.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavSeverity};

use super::autopilot;
use super::messages::{self, GuardFault};
use super::{view_of, ApState, LinkOptions, LinkParams, Proposal};
use crate::failsafe::{Decision, Failsafe, Inputs, ModeInput, Output, Reason, TrackInput};

/// How long zero velocity streams when the link stops (end of input, a signal, a source
/// error) before the transport closes: [`SHUTDOWN_BURST`] zeros [`SHUTDOWN_BURST_GAP`] apart,
/// then at the keepalive rate, the last one this long after the first, so a lost datagram or a
/// TCP hop cannot leave the autopilot on the last command.
pub const SHUTDOWN_ZERO_S: Duration = Duration::from_millis(300);
/// The zeros sent back to back when stopping, after which the goodbye STATUSTEXT goes out.
pub const SHUTDOWN_BURST: u32 = 3;
/// The gap between the first [`SHUTDOWN_BURST`] zeros when stopping.
pub const SHUTDOWN_BURST_GAP: Duration = Duration::from_millis(10);
/// HEARTBEAT period (MAVLink's 1 Hz).
pub const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);
/// How often ATTITUDE is requested while de-rotation is on and none fresh has arrived.
pub const ATTITUDE_REQUEST_PERIOD: Duration = Duration::from_secs(2);
/// The longest the sender sleeps between two looks at the state.
pub const MAX_SLEEP: Duration = Duration::from_millis(25);
/// STATUSTEXTs waiting beyond this many are dropped (and counted).
pub const TEXT_QUEUE_MAX: usize = 32;
/// While texts wait for the rate limit, the sender wakes again after at least this long and
/// at most [`TEXT_WAIT_MAX`].
pub const TEXT_WAIT_MIN: Duration = Duration::from_millis(1);
pub const TEXT_WAIT_MAX: Duration = Duration::from_secs(1);

/// What a sent message counts as, in the link's counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sent {
    /// A velocity setpoint (report whether it went out with [`Supervisor::setpoint_sent`]).
    Setpoint {
        /// Non-zero velocity.
        nonzero: bool,
        /// Sent by the keepalive, not for a new frame.
        keepalive: bool,
    },
    Heartbeat,
    StatusText,
    /// A command (mode request, ATTITUDE request).
    Command,
}

/// Log levels of [`Action::Log`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info,
    Warn,
    Error,
}

/// One thing the link's threads must do.
// `Send` is large, but actions live in one reused `Vec`: boxing the message would allocate a
// `Box` per setpoint, which the flight loop must not do (tests/alloc_flight.rs).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Send `msg` to the autopilot.
    Send { msg: MavMessage, what: Sent },
    /// Record a link event (`LinkEvent`), `t_s` seconds after the link opened.
    Event { t_s: f64, frame: Option<u64>, kind: &'static str, text: String },
    /// Write a log line.
    Log { level: Level, frame: Option<u64>, text: String },
    /// A STATUSTEXT was dropped: the queue was full.
    TextDropped,
}

/// Why a setpoint is what it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SendReason {
    Failsafe(Reason),
    Guard(GuardFault),
    Shutdown,
}

impl SendReason {
    pub fn text(self) -> &'static str {
        match self {
            SendReason::Failsafe(r) => r.text(),
            SendReason::Guard(g) => g.text(),
            SendReason::Shutdown => "zero: shutting down",
        }
    }
    pub fn severity(self) -> MavSeverity {
        match self {
            SendReason::Failsafe(Reason::Following) => MavSeverity::MAV_SEVERITY_INFO,
            SendReason::Failsafe(
                Reason::NoAutopilot
                | Reason::Disarmed
                | Reason::NotInControlMode
                | Reason::NoFrames
                | Reason::LeaderSearching,
            ) => MavSeverity::MAV_SEVERITY_NOTICE,
            SendReason::Failsafe(Reason::LostLeaderLand | Reason::LostLeaderStopStreaming | Reason::AutopilotLost)
            | SendReason::Guard(_) => MavSeverity::MAV_SEVERITY_CRITICAL,
            SendReason::Failsafe(_) | SendReason::Shutdown => MavSeverity::MAV_SEVERITY_WARNING,
        }
    }
}

/// The shutdown tail in progress.
#[derive(Debug, Clone, Copy)]
struct Tail {
    first: Instant,
    next: Instant,
    sent: u32,
}

/// How the shutdown tail went, once it is over: the caller drains the transport and closes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TailDone {
    /// From the first zero to the last.
    pub held: Duration,
    /// Zero setpoints decided during the tail.
    pub setpoints: u32,
}

/// What [`Supervisor::tick`] says the sender should do next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Call `tick` again at this time, or sooner on a proposal, a text or a stop.
    At(Instant),
    /// The shutdown tail is over: drain the transport and end.
    Done(TailDone),
}

/// The link's decisions. See the module documentation.
pub struct Supervisor {
    params: LinkParams,
    opts: LinkOptions,
    keepalive: Duration,
    frame_timeout: Duration,
    /// When the link opened: events' and keepalives' time base.
    t0: Instant,
    failsafe: Failsafe,
    /// The newest proposal and when it arrived.
    proposal: Option<(Proposal, Instant)>,
    /// Frames stopped (camera lost): everything is stale until the next proposal.
    stalled: bool,
    last_setpoint: Option<Instant>,
    last_reason: Option<SendReason>,
    last_was_follow: bool,
    /// Since when setpoints have streamed without a gap while the autopilot was alive.
    stream_since: Option<Instant>,
    /// Whether the autopilot was alive when the setpoint waiting for [`Supervisor::setpoint_sent`]
    /// was decided.
    pending_alive: Option<bool>,
    last_track: Option<TrackInput>,
    next_heartbeat: Instant,
    was_alive: bool,
    last_mode: Option<(bool, u32, ModeInput)>,
    last_ack_n: u64,
    engage_done: bool,
    engage_attempts: u32,
    engage_last: Option<Instant>,
    engage_mode_at_start: Option<u32>,
    attitude_last_request: Option<Instant>,
    texts: VecDeque<(MavSeverity, String)>,
    tokens: f64,
    last_refill: Instant,
    stopping: bool,
    tail: Option<Tail>,
}

impl Supervisor {
    /// A supervisor for a link opened at `now`; "follower started" is queued.
    pub fn new(params: &LinkParams, opts: LinkOptions, now: Instant) -> Self {
        let mut s = Supervisor {
            params: params.clone(),
            opts,
            keepalive: Duration::from_secs_f64(params.keepalive_period_s),
            frame_timeout: Duration::from_secs_f64(opts.failsafe.frame_timeout_s),
            t0: now,
            failsafe: Failsafe::new(opts.failsafe),
            proposal: None,
            stalled: false,
            last_setpoint: None,
            last_reason: None,
            last_was_follow: false,
            stream_since: None,
            pending_alive: None,
            last_track: None,
            next_heartbeat: now,
            was_alive: false,
            last_mode: None,
            last_ack_n: 0,
            engage_done: !opts.engage,
            engage_attempts: 0,
            engage_last: None,
            engage_mode_at_start: None,
            attitude_last_request: None,
            texts: VecDeque::with_capacity(TEXT_QUEUE_MAX),
            tokens: params.statustext_max_per_s.max(1.0),
            last_refill: now,
            stopping: false,
            tail: None,
        };
        let mut sink = Vec::new();
        s.say(MavSeverity::MAV_SEVERITY_INFO, "follower started".into(), &mut sink);
        s
    }

    /// The newest frame index proposed, for events.
    pub fn frame(&self) -> Option<u64> {
        self.proposal.map(|(p, _)| p.frame)
    }

    /// Whether the shutdown has begun (from then on only zero goes out).
    pub fn stopping(&self) -> bool {
        self.stopping
    }

    fn t_s(&self, now: Instant) -> f64 {
        now.saturating_duration_since(self.t0).as_secs_f64()
    }

    fn event(&self, now: Instant, kind: &'static str, text: String, out: &mut Vec<Action>) {
        out.push(Action::Event { t_s: self.t_s(now), frame: self.frame(), kind, text });
    }

    fn log(&self, level: Level, text: String, out: &mut Vec<Action>) {
        out.push(Action::Log { level, frame: self.frame(), text });
    }

    /// Queues a STATUSTEXT (sent at the rate limit by [`Supervisor::tick`]); beyond
    /// [`TEXT_QUEUE_MAX`] waiting it is dropped.
    pub fn say(&mut self, severity: MavSeverity, text: String, out: &mut Vec<Action>) {
        if self.texts.len() >= TEXT_QUEUE_MAX {
            out.push(Action::TextDropped);
            return;
        }
        self.texts.push_back((severity, text));
    }

    /// Texts waiting for the rate limit.
    pub fn texts_waiting(&self) -> usize {
        self.texts.len()
    }

    fn alive(&self, ap: &ApState, now: Instant) -> bool {
        ap.usable_heartbeat_age_s(&view_of(ap, now)).is_some_and(|a| a < self.opts.failsafe.autopilot_timeout_s)
    }

    /// The core's proposal for a new frame: the failsafe decides and the setpoint goes out at
    /// once. Nothing after the shutdown began.
    pub fn propose(&mut self, now: Instant, ap: &ApState, p: Proposal, out: &mut Vec<Action>) {
        if self.stopping {
            return;
        }
        self.proposal = Some((p, now));
        self.stalled = false;
        self.decide(now, ap, true, out);
    }

    /// Frames stopped (camera lost, input ended): zero goes out now, not a frame timeout later.
    pub fn frames_stalled(&mut self, now: Instant, ap: &ApState, out: &mut Vec<Action>) {
        if self.stopping || self.stalled {
            return;
        }
        self.stalled = true;
        self.decide(now, ap, false, out);
    }

    /// Whether the setpoint of the last [`Action::Send`] with [`Sent::Setpoint`] went out.
    pub fn setpoint_sent(&mut self, now: Instant, sent: bool) {
        if let Some(alive) = self.pending_alive.take() {
            // A setpoint that did not go out is a gap in the stream.
            if alive && sent {
                self.stream_since.get_or_insert(now);
            } else {
                self.stream_since = None;
            }
        }
    }

    /// The serial port went away (`why`): the stream has a gap; the texts wait until it is
    /// back.
    pub fn port_lost(&mut self, now: Instant, why: &str, out: &mut Vec<Action>) {
        // A gap in the stream: PX4 wants a fresh second of it before OFFBOARD.
        self.stream_since = None;
        let text = format!("MAVLink port lost: {why}; reopening");
        self.log(Level::Error, text.clone(), out);
        self.event(now, "port_lost", text, out);
        self.say(MavSeverity::MAV_SEVERITY_CRITICAL, "MAVLink port lost: zero until back".into(), out);
    }

    /// The serial port is open again (`address`): HEARTBEAT and setpoints are due at once
    /// (zero until the autopilot's next HEARTBEAT).
    pub fn port_back(&mut self, now: Instant, address: &str, out: &mut Vec<Action>) {
        self.last_setpoint = None;
        self.next_heartbeat = now;
        self.log(Level::Info, format!("MAVLink port back ({address})"), out);
        self.event(now, "port_back", "MAVLink port back".into(), out);
        self.say(MavSeverity::MAV_SEVERITY_NOTICE, "MAVLink port back".into(), out);
    }

    /// Begins the shutdown: from now on only zero goes out, for [`SHUTDOWN_ZERO_S`].
    pub fn stop(&mut self) {
        self.stopping = true;
    }

    /// `time_boot_ms` for a setpoint: the frame's own time for a frame's setpoint (the frame
    /// clock: V4L2 time since boot for a camera, index / rate for a Y4M stream, which is what the
    /// simulator's lockstep matches), and that time plus the time since the frame for a
    /// keepalive.
    fn stamp_ms(&self, now: Instant, new_frame: bool) -> u32 {
        let ms = match self.proposal {
            Some((p, at)) if p.t_s.is_finite() => {
                let extra = if new_frame { 0.0 } else { now.saturating_duration_since(at).as_secs_f64() };
                ((p.t_s + extra) * 1000.0).round()
            }
            _ => self.t_s(now) * 1000.0,
        };
        (ms.max(0.0) as u64 & 0xffff_ffff) as u32
    }

    /// One setpoint decision, for a new frame (`new_frame`) or the keepalive, a stale frame or
    /// the shutdown.
    fn decide(&mut self, now: Instant, ap: &ApState, new_frame: bool, out: &mut Vec<Action>) {
        let v = view_of(ap, now);
        // Leader acquired / lost, from the frames' track state.
        if new_frame {
            if let Some((p, _)) = self.proposal {
                let tracked = matches!(p.track, TrackInput::Tracking | TrackInput::Coasting);
                let was = self.last_track.is_some_and(|t| matches!(t, TrackInput::Tracking | TrackInput::Coasting));
                if tracked && !was {
                    self.say(MavSeverity::MAV_SEVERITY_INFO, "leader acquired".into(), out);
                    self.event(now, "leader", "acquired".into(), out);
                } else if !tracked && was {
                    self.say(MavSeverity::MAV_SEVERITY_WARNING, "leader lost".into(), out);
                    self.event(now, "leader", "lost".into(), out);
                }
                self.last_track = Some(p.track);
            }
        }

        let frame_age = match (self.proposal, self.stalled) {
            (_, true) => Some(f64::INFINITY),
            (Some((_, at)), false) => Some(now.saturating_duration_since(at).as_secs_f64()),
            (None, false) => None,
        };
        let yaw_on = self.params.yaw_rate_control;
        let (vel, reason, yaw) = if self.stopping {
            (Some([0f32; 3]), SendReason::Shutdown, yaw_on.then_some(0.0))
        } else {
            let track = self.proposal.map_or(TrackInput::Searching, |(p, _)| p.track);
            let d: Decision = self.failsafe.update(&Inputs {
                now_s: self.t_s(now),
                frame_age_s: frame_age,
                track,
                heartbeat_age_s: ap.usable_heartbeat_age_s(&v),
                armed: v.armed,
                mode: v.mode,
            });
            if d.request_land {
                match (autopilot::land_params(ap.kind), ap.system_id) {
                    (Some(p), Some(sys)) => {
                        out.push(Action::Send {
                            msg: messages::set_mode(sys, ap.component_id, p),
                            what: Sent::Command,
                        });
                        self.event(now, "land_request", format!("{} LAND requested", ap.kind.name()), out);
                    }
                    _ => self.event(now, "land_request", "LAND not available for this autopilot".into(), out),
                }
            }
            match d.output {
                Output::Follow => {
                    let p = self.proposal.map(|(p, _)| p);
                    let yaw_rate = match (yaw_on, p.and_then(|p| p.leader_body_m)) {
                        (true, Some(l)) => (self.params.yaw_rate_gain_per_s * l[1].atan2(l[0]))
                            .clamp(-self.params.max_yaw_rate_rps, self.params.max_yaw_rate_rps),
                        _ => 0.0,
                    };
                    let cmd = p.map_or([0.0; 3], |p| p.cmd_body_mps);
                    match messages::check_velocity(cmd, yaw_rate, self.opts.max_speed_mps, self.params.max_yaw_rate_rps)
                    {
                        Ok((vel, y)) => (Some(vel), SendReason::Failsafe(d.reason), yaw_on.then_some(y)),
                        Err(g) => (Some([0.0; 3]), SendReason::Guard(g), yaw_on.then_some(0.0)),
                    }
                }
                Output::Zero => (Some([0.0; 3]), SendReason::Failsafe(d.reason), yaw_on.then_some(0.0)),
                Output::StopStreaming => (None, SendReason::Failsafe(d.reason), None),
            }
        };
        if self.last_reason != Some(reason) {
            let level = if reason == SendReason::Failsafe(Reason::Following) { Level::Info } else { Level::Warn };
            self.log(level, reason.text().to_string(), out);
            self.event(now, "reason", reason.text().to_string(), out);
            self.say(reason.severity(), reason.text().to_string(), out);
            self.last_reason = Some(reason);
        }
        match vel {
            Some(vel) => {
                let target = ap.system_id.unwrap_or(self.params.system_id);
                let msg = messages::velocity_setpoint(self.stamp_ms(now, new_frame), target, ap.component_id, vel, yaw);
                out.push(Action::Send {
                    msg,
                    what: Sent::Setpoint { nonzero: vel != [0.0; 3], keepalive: !new_frame },
                });
                self.pending_alive = Some(self.alive(ap, now));
            }
            None => {
                self.pending_alive = None;
                self.stream_since = None;
            }
        }
        self.last_setpoint = Some(now);
        self.last_was_follow = reason == SendReason::Failsafe(Reason::Following);
    }

    /// STATUSTEXTs at the rate limit, unless the port is down (they wait in the queue).
    fn send_texts(&mut self, now: Instant, port_down: bool, out: &mut Vec<Action>) {
        if port_down {
            return;
        }
        let rate = self.params.statustext_max_per_s;
        self.tokens =
            (self.tokens + now.saturating_duration_since(self.last_refill).as_secs_f64() * rate).min(rate.max(1.0));
        self.last_refill = now;
        while self.tokens >= 1.0 {
            let Some((sev, text)) = self.texts.pop_front() else { break };
            self.tokens -= 1.0;
            out.push(Action::Send { msg: messages::statustext(sev, &text), what: Sent::StatusText });
            self.event(now, "statustext", text, out);
        }
    }

    /// The sender's turn at `now`, with the autopilot as last heard (`ap`) and whether the
    /// transport is down: the HEARTBEAT when due, found / lost / mode / ack events, the
    /// keepalive or stale-frame setpoint, `--engage`, the ATTITUDE request and the STATUSTEXTs;
    /// during the shutdown, the tail of zeros. Says when to call it next.
    pub fn tick(&mut self, now: Instant, ap: &ApState, port_down: bool, out: &mut Vec<Action>) -> Next {
        if self.stopping {
            return self.tail_tick(now, ap, port_down, out);
        }
        let v = view_of(ap, now);
        let alive = self.alive(ap, now);

        if now >= self.next_heartbeat {
            out.push(Action::Send { msg: messages::heartbeat(), what: Sent::Heartbeat });
            self.next_heartbeat += HEARTBEAT_PERIOD;
            if self.next_heartbeat <= now {
                self.next_heartbeat = now + HEARTBEAT_PERIOD;
            }
        }

        // Autopilot found / lost / mode changes / acks.
        if alive != self.was_alive {
            if alive {
                let text = format!("autopilot found: {} sysid {}", ap.kind.name(), ap.system_id.unwrap_or(0));
                self.log(Level::Info, text.clone(), out);
                self.event(now, "autopilot_found", text.clone(), out);
                self.say(MavSeverity::MAV_SEVERITY_INFO, text, out);
                self.attitude_last_request = None;
            } else {
                let text = if ap.port_lost {
                    "autopilot lost: MAVLink port gone".to_string()
                } else {
                    format!("autopilot lost: no heartbeat for {:.1} s", v.heartbeat_age_s.unwrap_or(0.0))
                };
                self.log(Level::Warn, text.clone(), out);
                self.event(now, "autopilot_lost", text, out);
                self.last_mode = None;
            }
            self.was_alive = alive;
        }
        if alive {
            let m = (ap.armed, ap.custom_mode, ap.mode);
            if self.last_mode != Some(m) {
                let text = format!(
                    "autopilot {} {}",
                    if ap.armed { "armed" } else { "disarmed" },
                    autopilot::mode_name(ap.kind, ap.custom_mode)
                );
                self.log(Level::Info, text.clone(), out);
                self.event(now, "mode", text, out);
                self.last_mode = Some(m);
            }
        }
        if let Some((cmd, result, n)) = ap.last_ack {
            if n != self.last_ack_n {
                self.last_ack_n = n;
                self.event(now, "command_ack", format!("command {cmd} result {result}"), out);
            }
        }

        // Keepalive: at least every keepalive period, and at once when the frame that allowed
        // a non-zero command goes stale.
        let due = self.last_setpoint.is_none_or(|t| now.saturating_duration_since(t) >= self.keepalive);
        let stale = self.last_was_follow
            && (self.stalled
                || self.proposal.is_none_or(|(_, at)| now.saturating_duration_since(at) >= self.frame_timeout));
        if due || stale {
            self.decide(now, ap, false, out);
        }

        self.engage(now, ap, alive, out);

        // ATTITUDE for de-rotation: ask until it arrives.
        if self.params.attitude_derotation && alive {
            let fresh = v.attitude.is_some_and(|(_, age)| age <= self.params.attitude_max_age_s);
            if !fresh
                && self
                    .attitude_last_request
                    .is_none_or(|t| now.saturating_duration_since(t) >= ATTITUDE_REQUEST_PERIOD)
            {
                if let Some(sys) = ap.system_id {
                    out.push(Action::Send {
                        msg: messages::request_attitude(sys, ap.component_id, self.params.attitude_rate_hz),
                        what: Sent::Command,
                    });
                    self.event(
                        now,
                        "attitude_request",
                        format!("ATTITUDE at {} Hz", self.params.attitude_rate_hz),
                        out,
                    );
                }
                self.attitude_last_request = Some(now);
            }
        }

        self.send_texts(now, port_down, out);
        Next::At(self.next_due(now))
    }

    /// When the next [`Supervisor::tick`] is due, as seen at `now` (MAX_SLEEP at most): the
    /// heartbeat, the keepalive, the frame timeout of a live command, the next STATUSTEXT.
    /// A proposal that leaves this no earlier than the sender's wait need not wake it.
    pub fn next_due(&self, now: Instant) -> Instant {
        let mut deadline = self.next_heartbeat.min(now + MAX_SLEEP);
        if let Some(t) = self.last_setpoint {
            deadline = deadline.min(t + self.keepalive);
        }
        if self.last_was_follow {
            if let Some((_, at)) = self.proposal {
                deadline = deadline.min(at + self.frame_timeout);
            }
        }
        if !self.texts.is_empty() {
            let rate = self.params.statustext_max_per_s;
            let wait =
                Duration::from_secs_f64(((1.0 - self.tokens) / rate).max(0.0)).clamp(TEXT_WAIT_MIN, TEXT_WAIT_MAX);
            deadline = deadline.min(now + wait);
        }
        deadline
    }

    /// `--engage`: request the mode at most `engage_max_attempts` times, only before it has
    /// ever been confirmed, and give up for good if the pilot changes mode meanwhile.
    fn engage(&mut self, now: Instant, ap: &ApState, alive: bool, out: &mut Vec<Action>) {
        if self.engage_done || !alive {
            return;
        }
        let v = view_of(ap, now);
        let secs = |t: Instant| now.saturating_duration_since(t).as_secs_f64();
        if v.mode == ModeInput::Control {
            self.engage_done = true;
            let text = format!("engaged: {} confirmed", ap.kind.control_mode_name());
            self.event(now, "engaged", text.clone(), out);
            self.say(MavSeverity::MAV_SEVERITY_INFO, text, out);
        } else if self.engage_mode_at_start.is_some_and(|m| m != ap.custom_mode) {
            self.engage_done = true;
            let text = "engage cancelled: pilot changed mode".to_string();
            self.event(now, "engage_cancelled", text.clone(), out);
            self.say(MavSeverity::MAV_SEVERITY_WARNING, text, out);
        } else if v.armed
            && self.stream_since.is_some_and(|t| secs(t) >= self.params.engage_stream_s)
            && self.engage_last.is_none_or(|t| secs(t) >= self.params.engage_retry_s)
        {
            match (autopilot::engage_params(ap.kind), ap.system_id) {
                (Some(p), Some(sys)) if self.engage_attempts < self.params.engage_max_attempts => {
                    self.engage_attempts += 1;
                    self.engage_last = Some(now);
                    self.engage_mode_at_start.get_or_insert(ap.custom_mode);
                    out.push(Action::Send { msg: messages::set_mode(sys, ap.component_id, p), what: Sent::Command });
                    let text = format!(
                        "engage: requesting {} ({}/{})",
                        ap.kind.control_mode_name(),
                        self.engage_attempts,
                        self.params.engage_max_attempts
                    );
                    self.event(now, "engage_request", text.clone(), out);
                    self.say(MavSeverity::MAV_SEVERITY_NOTICE, text, out);
                }
                (Some(_), _) => {
                    self.engage_done = true;
                    let text = "engage failed: mode not confirmed".to_string();
                    self.event(now, "engage_failed", text.clone(), out);
                    self.say(MavSeverity::MAV_SEVERITY_WARNING, text, out);
                }
                (None, _) => {
                    self.engage_done = true;
                    let text = format!("engage refused: {}", ap.kind.name());
                    self.event(now, "engage_failed", text.clone(), out);
                    self.say(MavSeverity::MAV_SEVERITY_WARNING, text, out);
                }
            }
        }
    }

    /// The shutdown tail: zero for [`SHUTDOWN_ZERO_S`] ([`SHUTDOWN_BURST`] of them
    /// [`SHUTDOWN_BURST_GAP`] apart, so that a lost UDP datagram cannot leave the last command
    /// standing, then every keepalive period, the last one [`SHUTDOWN_ZERO_S`] after the first),
    /// the goodbye STATUSTEXT after the burst.
    fn tail_tick(&mut self, now: Instant, ap: &ApState, port_down: bool, out: &mut Vec<Action>) -> Next {
        let mut tail = *self.tail.get_or_insert(Tail { first: now, next: now, sent: 0 });
        if now < tail.next {
            return Next::At(tail.next);
        }
        self.decide(now, ap, false, out);
        tail.sent += 1;
        if tail.sent == SHUTDOWN_BURST {
            self.say(MavSeverity::MAV_SEVERITY_NOTICE, "follower stopping: zero velocity".into(), out);
            self.tokens = self.tokens.max(2.0);
            self.send_texts(now, port_down, out);
        }
        let end = tail.first + SHUTDOWN_ZERO_S;
        if tail.next >= end {
            self.tail = Some(tail);
            return Next::Done(TailDone { held: now.saturating_duration_since(tail.first), setpoints: tail.sent });
        }
        let gap = if tail.sent < SHUTDOWN_BURST { SHUTDOWN_BURST_GAP } else { self.keepalive };
        tail.next = (tail.next + gap).min(end);
        self.tail = Some(tail);
        Next::At(tail.next)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::failsafe::{FailsafeSettings, LostLeaderAction};
    use crate::link::autopilot::AutopilotKind;
    use crate::link::autopilot::{ARDUCOPTER_MODE_GUIDED as ARDUCOPTER_GUIDED, PX4_MAIN_MODE_OFFBOARD};
    use crate::link::LinkConfig;

    const PX4_OFFBOARD_CUSTOM_MODE: u32 = PX4_MAIN_MODE_OFFBOARD << 16;
    use std::path::Path;

    /// The shipped link defaults, and the tests' failsafe (frames time out after 0.1 s, the
    /// autopilot after 5 s, the leader after 3 s; hover), at most 2 m/s.
    pub(crate) fn test_link(engage: bool) -> (LinkParams, LinkOptions) {
        let params = LinkConfig::default().validate(Path::new("/")).unwrap();
        let failsafe = FailsafeSettings {
            frame_timeout_s: 0.1,
            autopilot_timeout_s: 5.0,
            lost_leader_timeout_s: 3.0,
            lost_leader_action: LostLeaderAction::Hover,
        };
        (params, LinkOptions { engage, failsafe, max_speed_mps: 2.0 })
    }

    /// A supervisor at `t0` with [`test_link`] (`engage`: `--engage`).
    fn supervisor(engage: bool, t0: Instant) -> Supervisor {
        let (params, opts) = test_link(engage);
        Supervisor::new(&params, opts, t0)
    }

    fn settings(s: &Supervisor) -> FailsafeSettings {
        s.opts.failsafe
    }

    /// The autopilot as last heard at `heard`: armed ArduCopter in `custom_mode`.
    fn arducopter(heard: Instant, armed: bool, custom_mode: u32) -> ApState {
        let mut ap = ApState::unknown();
        ap.system_id = Some(1);
        ap.component_id = 1;
        ap.kind = AutopilotKind::ArduCopter;
        ap.armed = armed;
        ap.custom_mode = custom_mode;
        ap.mode = if custom_mode == ARDUCOPTER_GUIDED { ModeInput::Control } else { ModeInput::Other };
        ap.last_heartbeat = Some(heard);
        ap.heartbeats = 1;
        ap
    }

    fn following(frame: u64, t_s: f64) -> Proposal {
        Proposal {
            frame,
            t_s,
            cmd_body_mps: [0.5, 0.0, 0.0],
            leader_body_m: Some([2.0, 0.0, 0.0]),
            track: TrackInput::Tracking,
        }
    }

    /// Carries out actions as the threads would: every send goes out.
    fn settle(s: &mut Supervisor, now: Instant, out: &mut Vec<Action>) -> Vec<Action> {
        for a in out.iter() {
            if let Action::Send { what: Sent::Setpoint { .. }, .. } = a {
                s.setpoint_sent(now, true);
            }
        }
        std::mem::take(out)
    }

    fn setpoints(actions: &[Action]) -> Vec<[f32; 3]> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Send { msg: MavMessage::SET_POSITION_TARGET_LOCAL_NED(m), .. } => Some([m.vx, m.vy, m.vz]),
                _ => None,
            })
            .collect()
    }

    fn mode_requests(actions: &[Action]) -> usize {
        actions.iter().filter(|a| matches!(a, Action::Send { msg: MavMessage::COMMAND_LONG(_), .. })).count()
    }

    fn events<'a>(actions: &'a [Action], kind: &str) -> Vec<&'a str> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Event { kind: k, text, .. } if *k == kind => Some(text.as_str()),
                _ => None,
            })
            .collect()
    }

    /// Flies `seconds` at 20 Hz frames, the sender ticking every 10 ms, the autopilot's
    /// heartbeat refreshed by `ap_at` (time -> state). Returns every action.
    fn fly(
        s: &mut Supervisor,
        start: Instant,
        seconds: f64,
        mut ap_at: impl FnMut(Instant) -> ApState,
        proposal: impl Fn(u64, f64) -> Proposal,
    ) -> Vec<Action> {
        let mut all = Vec::new();
        let mut out = Vec::new();
        let steps = (seconds * 100.0).round() as u64;
        for k in 0..steps {
            let now = start + Duration::from_millis(10 * k);
            let ap = ap_at(now);
            if k % 5 == 0 {
                let f = k / 5;
                s.propose(now, &ap, proposal(f, f as f64 * 0.05), &mut out);
                all.extend(settle(s, now, &mut out));
            }
            s.tick(now, &ap, false, &mut out);
            all.extend(settle(s, now, &mut out));
        }
        all
    }

    #[test]
    fn engage_requests_the_mode_after_a_steady_stream_and_stops_once_confirmed() {
        let t0 = Instant::now();
        let mut s = supervisor(true, t0);
        let stream_s = s.params.engage_stream_s;
        // Armed in LOITER (5), heartbeats every 10 ms: the stream must run engage_stream_s first.
        let early = fly(&mut s, t0, stream_s - 0.1, |t| arducopter(t, true, 5), following);
        assert_eq!(mode_requests(&early), 0, "no request before engage_stream_s of stream");
        assert!(setpoints(&early).iter().all(|v| *v == [0.0; 3]), "zero outside GUIDED");
        let t1 = t0 + Duration::from_secs_f64(stream_s - 0.1);
        let asked = fly(&mut s, t1, 0.3, |t| arducopter(t, true, 5), following);
        assert_eq!(mode_requests(&asked), 1, "one request, then the retry period");
        assert_eq!(events(&asked, "engage_request").len(), 1);
        // The autopilot confirms GUIDED: engaged, and the setpoints follow.
        let t2 = t1 + Duration::from_millis(300);
        let on = fly(&mut s, t2, 1.0, |t| arducopter(t, true, ARDUCOPTER_GUIDED), following);
        assert_eq!(events(&on, "engaged"), ["engaged: GUIDED confirmed"]);
        assert!(setpoints(&on).iter().any(|v| v[0] > 0.0), "follows in GUIDED");
        assert_eq!(mode_requests(&on), 0);
    }

    #[test]
    fn after_the_pilot_leaves_the_mode_it_is_never_requested_again_and_following_resumes_when_the_pilot_selects_it() {
        let t0 = Instant::now();
        let mut s = supervisor(true, t0);
        let mut t = t0;
        let mut leg = |s: &mut Supervisor, secs: f64, mode: u32| {
            let a = fly(s, t, secs, |h| arducopter(h, true, mode), following);
            t += Duration::from_secs_f64(secs);
            a
        };
        leg(&mut s, 3.0, ARDUCOPTER_GUIDED);
        // The pilot switches to LOITER: zero, and no request for 30 s.
        let left = leg(&mut s, 30.0, 5);
        assert_eq!(mode_requests(&left), 0, "the mode is never requested after the pilot left it");
        let sp = setpoints(&left);
        assert!(sp.len() > 500 && sp.iter().skip(2).all(|v| *v == [0.0; 3]), "zero outside the mode");
        // The pilot selects GUIDED again: following resumes, still no request.
        let back = leg(&mut s, 2.0, ARDUCOPTER_GUIDED);
        assert_eq!(mode_requests(&back), 0);
        assert!(setpoints(&back).iter().filter(|v| v[0] > 0.0).count() > 20, "follows again in GUIDED");
    }

    #[test]
    fn engage_is_cancelled_for_good_when_the_pilot_changes_mode_before_it_is_confirmed() {
        let t0 = Instant::now();
        let mut s = supervisor(true, t0);
        let stream_s = s.params.engage_stream_s;
        fly(&mut s, t0, stream_s + 0.2, |t| arducopter(t, true, 5), following);
        // The pilot picks ALT_HOLD (2) instead of letting GUIDED come: cancelled, never retried.
        let t1 = t0 + Duration::from_secs_f64(stream_s + 0.2);
        let after = fly(&mut s, t1, 10.0, |t| arducopter(t, true, 2), following);
        assert_eq!(events(&after, "engage_cancelled").len(), 1);
        assert_eq!(mode_requests(&after), 0);
    }

    #[test]
    fn the_autopilot_is_found_then_lost_when_its_heartbeat_stops_and_found_again() {
        let t0 = Instant::now();
        let mut s = supervisor(false, t0);
        let timeout = settings(&s).autopilot_timeout_s;
        let found = fly(&mut s, t0, 1.0, |t| arducopter(t, true, ARDUCOPTER_GUIDED), following);
        assert_eq!(events(&found, "autopilot_found"), ["autopilot found: ArduCopter sysid 1"]);
        assert!(setpoints(&found).iter().any(|v| v[0] > 0.0));
        // Silence: the last heartbeat stays at t1; lost once its age passes the timeout.
        let t1 = t0 + Duration::from_secs(1);
        let silent = fly(&mut s, t1, timeout + 1.0, |_| arducopter(t1, true, ARDUCOPTER_GUIDED), following);
        let lost = events(&silent, "autopilot_lost");
        assert_eq!(lost.len(), 1, "{lost:?}");
        assert!(lost[0].starts_with("autopilot lost: no heartbeat for"), "{lost:?}");
        // Lost at the timeout, not before: the first lost event's time.
        let t_lost = silent
            .iter()
            .find_map(|a| match a {
                Action::Event { t_s, kind: "autopilot_lost", .. } => Some(*t_s),
                _ => None,
            })
            .unwrap();
        assert!((t_lost - (1.0 + timeout)).abs() <= 0.011, "lost at {t_lost} s");
        let last_second: Vec<_> = setpoints(&silent).into_iter().rev().take(20).collect();
        assert!(last_second.iter().all(|v| *v == [0.0; 3]), "zero once lost");
        let t2 = t1 + Duration::from_secs_f64(timeout + 1.0);
        let again = fly(&mut s, t2, 0.5, |t| arducopter(t, true, ARDUCOPTER_GUIDED), following);
        assert_eq!(events(&again, "autopilot_found").len(), 1);
    }

    #[test]
    fn without_frames_the_keepalive_streams_zero_at_its_period_and_a_heartbeat_every_second() {
        let t0 = Instant::now();
        let mut s = supervisor(false, t0);
        let keepalive = s.keepalive;
        let mut out = Vec::new();
        let mut sends = Vec::new();
        // The sender ticks only when it asked to be woken: the deadlines it returns.
        let mut now = t0;
        let end = t0 + Duration::from_secs(3);
        while now < end {
            let ap = arducopter(now, true, ARDUCOPTER_GUIDED);
            let next = s.tick(now, &ap, false, &mut out);
            for a in settle(&mut s, now, &mut out) {
                if let Action::Send { what, .. } = a {
                    sends.push((now, what));
                }
            }
            let Next::At(t) = next else { panic!("not stopping") };
            assert!(t > now && t <= now + MAX_SLEEP, "wakes within MAX_SLEEP");
            now = t;
        }
        let keepalives: Vec<Instant> = sends
            .iter()
            .filter(|(_, w)| matches!(w, Sent::Setpoint { keepalive: true, .. }))
            .map(|(t, _)| *t)
            .collect();
        let expect = (3.0 / keepalive.as_secs_f64()).floor() as usize;
        assert!(keepalives.len().abs_diff(expect) <= 1, "{} keepalives, {expect} expected", keepalives.len());
        for w in keepalives.windows(2) {
            let gap = w[1] - w[0];
            assert!(gap >= keepalive && gap <= keepalive + MAX_SLEEP, "keepalive gap {gap:?}");
        }
        let heartbeats: Vec<Instant> = sends.iter().filter(|(_, w)| *w == Sent::Heartbeat).map(|(t, _)| *t).collect();
        assert_eq!(heartbeats.len(), 3, "at 0, 1 and 2 s");
        assert_eq!(heartbeats[1] - heartbeats[0], HEARTBEAT_PERIOD);
    }

    #[test]
    fn a_stale_follow_frame_is_zeroed_at_the_frame_timeout_not_at_the_next_keepalive() {
        let t0 = Instant::now();
        let mut s = supervisor(false, t0);
        let ap = arducopter(t0, true, ARDUCOPTER_GUIDED);
        let mut out = Vec::new();
        s.tick(t0, &ap, false, &mut out);
        settle(&mut s, t0, &mut out);
        s.propose(t0, &ap, following(0, 0.0), &mut out);
        assert!(setpoints(&settle(&mut s, t0, &mut out))[0][0] > 0.0);
        let Next::At(wake) = s.tick(t0, &ap, false, &mut out) else { panic!() };
        settle(&mut s, t0, &mut out);
        let timeout = Duration::from_secs_f64(settings(&s).frame_timeout_s);
        assert!(wake <= t0 + timeout, "woken by the frame timeout");
        let at = t0 + timeout;
        s.tick(at, &arducopter(at, true, ARDUCOPTER_GUIDED), false, &mut out);
        assert_eq!(setpoints(&settle(&mut s, at, &mut out)), [[0.0; 3]], "zero as soon as the frame is stale");
    }

    #[test]
    fn statustexts_go_out_at_the_rate_limit_and_wait_while_the_port_is_down() {
        let t0 = Instant::now();
        let mut s = supervisor(false, t0);
        let rate = s.params.statustext_max_per_s;
        let mut out = Vec::new();
        for k in 0..10 {
            s.say(MavSeverity::MAV_SEVERITY_INFO, format!("text {k}"), &mut out);
        }
        let ap = arducopter(t0, true, ARDUCOPTER_GUIDED);
        s.tick(t0, &ap, true, &mut out);
        let texts =
            |a: &[Action]| a.iter().filter(|a| matches!(a, Action::Send { what: Sent::StatusText, .. })).count();
        assert_eq!(texts(&settle(&mut s, t0, &mut out)), 0, "nothing while the port is down");
        s.tick(t0, &ap, false, &mut out);
        let burst = texts(&settle(&mut s, t0, &mut out));
        assert_eq!(burst as f64, rate.max(1.0).floor(), "a full bucket");
        let t1 = t0 + Duration::from_secs(1);
        s.tick(t1, &arducopter(t1, true, ARDUCOPTER_GUIDED), false, &mut out);
        assert_eq!(texts(&settle(&mut s, t1, &mut out)) as f64, rate.floor(), "then the rate per second");
        let room = TEXT_QUEUE_MAX - s.texts_waiting();
        for k in 0..room + 3 {
            s.say(MavSeverity::MAV_SEVERITY_INFO, format!("more {k}"), &mut out);
        }
        assert_eq!(out.iter().filter(|a| **a == Action::TextDropped).count(), 3, "beyond the queue: dropped");
        assert_eq!(s.texts_waiting(), TEXT_QUEUE_MAX);
    }

    #[test]
    fn the_shutdown_tail_is_a_burst_then_the_keepalive_rate_for_its_whole_length_all_zero() {
        let t0 = Instant::now();
        let mut s = supervisor(false, t0);
        let ap = arducopter(t0, true, ARDUCOPTER_GUIDED);
        let mut out = Vec::new();
        s.propose(t0, &ap, following(0, 0.0), &mut out);
        settle(&mut s, t0, &mut out);
        s.stop();
        s.propose(t0, &ap, following(1, 0.05), &mut out);
        assert!(out.is_empty(), "no proposal once stopping");
        let mut now = t0;
        let mut sent_at = Vec::new();
        let done = loop {
            let next = s.tick(now, &arducopter(now, true, ARDUCOPTER_GUIDED), false, &mut out);
            for v in setpoints(&settle(&mut s, now, &mut out)) {
                assert_eq!(v, [0.0; 3]);
                sent_at.push(now);
            }
            match next {
                Next::At(t) => now = t,
                Next::Done(d) => break d,
            }
        };
        assert_eq!(done.setpoints as usize, sent_at.len());
        assert_eq!(done.held, SHUTDOWN_ZERO_S);
        assert_eq!(sent_at[1] - sent_at[0], SHUTDOWN_BURST_GAP);
        assert_eq!(sent_at[3] - sent_at[2], s.keepalive.min(SHUTDOWN_ZERO_S - 2 * SHUTDOWN_BURST_GAP));
        assert_eq!(*sent_at.last().unwrap() - sent_at[0], SHUTDOWN_ZERO_S);
    }

    #[test]
    fn px4_offboard_is_requested_the_same_way() {
        let t0 = Instant::now();
        let mut s = supervisor(true, t0);
        let px4 = |t: Instant, custom_mode: u32| {
            let mut ap = arducopter(t, true, custom_mode);
            ap.kind = AutopilotKind::Px4;
            ap.mode = if custom_mode == PX4_OFFBOARD_CUSTOM_MODE { ModeInput::Control } else { ModeInput::Other };
            ap
        };
        let stream_s = s.params.engage_stream_s;
        let a = fly(&mut s, t0, stream_s + 0.5, |t| px4(t, 0x0003_0000), following);
        assert_eq!(mode_requests(&a), 1);
        let t1 = t0 + Duration::from_secs_f64(stream_s + 0.5);
        let b = fly(&mut s, t1, 0.5, |t| px4(t, PX4_OFFBOARD_CUSTOM_MODE), following);
        assert_eq!(events(&b, "engaged"), ["engaged: OFFBOARD confirmed"]);
    }
}
