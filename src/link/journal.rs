//! The link's journal (issue 14.4): everything its [`Supervisor`] is told, in the order it is
//! told, and every message the link sends, so that `follower replay FLIGHT_DIR` re-runs the
//! link's decisions of a recorded flight and writes the messages it would have sent.
//!
//! Two JSON-lines files in the flight folder, written by the flight recorder through a
//! [`LinkTap`]:
//! - `link_inputs.jsonl`: one line per input, `{"n", "t_ns", "in", ...}`, `n` counting from 0
//!   (a gap means the recorder's queue dropped lines, and the flight cannot be re-run exactly),
//!   `t_ns` nanoseconds since the link opened. The inputs: an autopilot message that changes the
//!   link's view of it (HEARTBEAT, ATTITUDE, COMMAND_ACK, as its MAVLink 2 frame in hex), a
//!   frame's proposal, frames stalled, a STATUSTEXT to say, the serial port lost or back, the
//!   stop, a turn of the sender thread, and a message that failed to go out.
//! - `setpoints.jsonl`: one line per message that went out, `{"t_s", "sysid", "msg", ...fields}`.
//!
//! The flight's threads write an input while they hold the lock the supervisor runs under
//! (the reader too, for the messages), so the journal's order is the order of effect, and the
//! re-run ([`LinkReplay`]) is exact: the same supervisor, fed the same inputs at the same
//! times, decides the same messages, and [`write_sent_line`] formats them the same way.
//! Formatting allocates nothing (lines go into reused strings); a STATUSTEXT's or a port loss's
//! text is an allocation of the event itself.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavSeverity};
use mavlink::{MavHeader, Message};

use super::supervisor::{Action, Next, Sent, Supervisor};
use super::{apply_message, transport, ApState, LinkOptions, LinkParams, Proposal};
use crate::failsafe::TrackInput;

/// One input of the supervisor (see the module documentation).
// Large (a MAVLink message), but moved through a preallocated queue: boxing would allocate.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum LinkInput {
    /// A message from the autopilot that [`super::ApState`] reads.
    Message { header: MavHeader, msg: MavMessage },
    /// A frame's proposal.
    Propose(Proposal),
    /// Frames stopped.
    Stalled,
    /// A STATUSTEXT queued.
    Say { severity: MavSeverity, text: String },
    /// The serial port went away.
    PortLost { why: String },
    /// The serial port is back.
    PortBack,
    /// The shutdown began.
    Stop,
    /// A turn of the sender thread (`port_down`: the transport said its port is down).
    Tick { port_down: bool },
    /// The message of the last `Send` action did not go out.
    SendFailed,
}

/// Whether the journal records this message from the autopilot: the kinds `apply_message`
/// reads (the others change nothing the supervisor sees).
pub fn journals(msg: &MavMessage) -> bool {
    matches!(msg, MavMessage::HEARTBEAT(_) | MavMessage::ATTITUDE(_) | MavMessage::COMMAND_ACK(_))
}

/// Where the link's journal goes (the flight recorder). Called with the link's decision lock
/// held: an implementation must not block.
pub trait LinkTap: Send + Sync {
    /// Input number `n` (from 0; a gap means inputs were dropped), `t_ns` after the link opened.
    fn input(&self, n: u64, t_ns: u64, input: LinkInput);
    /// A message that went out, with the system id of its header.
    fn sent(&self, t_ns: u64, system_id: u32, msg: &MavMessage);
}

/// Nanoseconds from `t0` to `now`.
pub fn ns_since(t0: Instant, now: Instant) -> u64 {
    now.saturating_duration_since(t0).as_nanos().min(u128::from(u64::MAX)) as u64
}

fn track_name(t: TrackInput) -> &'static str {
    match t {
        TrackInput::Searching => "searching",
        TrackInput::Tracking => "tracking",
        TrackInput::Coasting => "coasting",
        TrackInput::Lost => "lost",
    }
}

fn track_of(name: &str) -> Option<TrackInput> {
    Some(match name {
        "searching" => TrackInput::Searching,
        "tracking" => TrackInput::Tracking,
        "coasting" => TrackInput::Coasting,
        "lost" => TrackInput::Lost,
        _ => return None,
    })
}

/// A JSON string literal of `s`.
fn write_json_str(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

fn write_vec3(out: &mut String, v: [f64; 3]) {
    let _ = write!(out, "[{},{},{}]", v[0], v[1], v[2]);
}

/// The proposal's fields, as in `link_inputs.jsonl` (Rust's shortest round-trip floats).
pub fn write_proposal(out: &mut String, p: &Proposal) {
    let _ = write!(out, "\"frame\":{},\"t_s\":{},\"cmd\":", p.frame, p.t_s);
    write_vec3(out, p.cmd_body_mps);
    out.push_str(",\"leader\":");
    match p.leader_body_m {
        Some(l) => write_vec3(out, l),
        None => out.push_str("null"),
    }
    let _ = write!(out, ",\"track\":\"{}\"", track_name(p.track));
}

/// One `link_inputs.jsonl` line (with its newline) into `out`, which is cleared first.
pub fn write_input_line(out: &mut String, n: u64, t_ns: u64, input: &LinkInput) {
    out.clear();
    let _ = write!(out, "{{\"n\":{n},\"t_ns\":{t_ns},\"in\":");
    match input {
        LinkInput::Message { header, msg } => {
            let mut frame = [0u8; transport::MAX_FRAME];
            let mut rest: &mut [u8] = &mut frame;
            let _ = mavlink::write_versioned_msg(&mut rest, mavlink::MavlinkVersion::V2, *header, msg);
            let len = transport::MAX_FRAME - rest.len();
            out.push_str("\"msg\",\"name\":\"");
            out.push_str(msg.message_name());
            out.push_str("\",\"frame\":\"");
            for b in &frame[..len] {
                let _ = write!(out, "{b:02x}");
            }
            out.push('"');
        }
        LinkInput::Propose(p) => {
            out.push_str("\"propose\",");
            write_proposal(out, p);
        }
        LinkInput::Stalled => out.push_str("\"stalled\""),
        LinkInput::Say { severity, text } => {
            let _ = write!(out, "\"say\",\"severity\":{},\"text\":", *severity as u8);
            write_json_str(out, text);
        }
        LinkInput::PortLost { why } => {
            out.push_str("\"port_lost\",\"why\":");
            write_json_str(out, why);
        }
        LinkInput::PortBack => out.push_str("\"port_back\""),
        LinkInput::Stop => out.push_str("\"stop\""),
        LinkInput::Tick { port_down } => {
            let _ = write!(out, "\"tick\",\"port_down\":{port_down}");
        }
        LinkInput::SendFailed => out.push_str("\"send_failed\""),
    }
    out.push_str("}\n");
}

fn severity_of(v: u64) -> Option<MavSeverity> {
    use MavSeverity::*;
    Some(match v {
        0 => MAV_SEVERITY_EMERGENCY,
        1 => MAV_SEVERITY_ALERT,
        2 => MAV_SEVERITY_CRITICAL,
        3 => MAV_SEVERITY_ERROR,
        4 => MAV_SEVERITY_WARNING,
        5 => MAV_SEVERITY_NOTICE,
        6 => MAV_SEVERITY_INFO,
        7 => MAV_SEVERITY_DEBUG,
        _ => return None,
    })
}

fn vec3_of(v: &serde_json::Value) -> Option<[f64; 3]> {
    let a = v.as_array()?;
    (a.len() == 3).then_some([a[0].as_f64()?, a[1].as_f64()?, a[2].as_f64()?])
}

/// Parses one `link_inputs.jsonl` line: `(n, t_ns, input)`.
pub fn parse_input_line(line: &str) -> Result<(u64, u64, LinkInput), String> {
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("not JSON: {e}"))?;
    let int = |k: &str| v.get(k).and_then(|x| x.as_u64()).ok_or_else(|| format!("no integer \"{k}\""));
    let text = |k: &str| v.get(k).and_then(|x| x.as_str()).ok_or_else(|| format!("no string \"{k}\""));
    let (n, t_ns) = (int("n")?, int("t_ns")?);
    let input = match text("in")? {
        "msg" => {
            let hex = text("frame")?;
            let bytes: Option<Vec<u8>> = (0..hex.len() / 2)
                .map(|i| hex.get(2 * i..2 * i + 2).and_then(|b| u8::from_str_radix(b, 16).ok()))
                .collect();
            let bytes = bytes.filter(|_| hex.len() % 2 == 0).ok_or("\"frame\" is not hexadecimal")?;
            let mut got = None;
            transport::decode_datagram(&bytes, None, &mut |header, msg| {
                got.get_or_insert(LinkInput::Message { header, msg });
            });
            got.ok_or("\"frame\" is not a MAVLink frame")?
        }
        "propose" => LinkInput::Propose(Proposal {
            frame: int("frame")?,
            t_s: v.get("t_s").and_then(|x| x.as_f64()).ok_or("no \"t_s\"")?,
            cmd_body_mps: v.get("cmd").and_then(vec3_of).ok_or("no \"cmd\"")?,
            leader_body_m: match v.get("leader") {
                Some(serde_json::Value::Null) => None,
                Some(l) => Some(vec3_of(l).ok_or("bad \"leader\"")?),
                None => return Err("no \"leader\"".into()),
            },
            track: track_of(text("track")?).ok_or("bad \"track\"")?,
        }),
        "stalled" => LinkInput::Stalled,
        "say" => LinkInput::Say {
            severity: severity_of(int("severity")?).ok_or("bad \"severity\"")?,
            text: text("text")?.to_string(),
        },
        "port_lost" => LinkInput::PortLost { why: text("why")?.to_string() },
        "port_back" => LinkInput::PortBack,
        "stop" => LinkInput::Stop,
        "tick" => LinkInput::Tick {
            port_down: v.get("port_down").and_then(|x| x.as_bool()).ok_or("no boolean \"port_down\"")?,
        },
        "send_failed" => LinkInput::SendFailed,
        other => return Err(format!("unknown input \"{other}\"")),
    };
    Ok((n, t_ns, input))
}

/// One `setpoints.jsonl` line (with its newline) into `out`, which is cleared first: the time
/// since the link opened (s), the header's system id, the message's name and its fields.
pub fn write_sent_line(out: &mut String, t_ns: u64, system_id: u32, msg: &MavMessage) {
    out.clear();
    let _ = write!(
        out,
        "{{\"t_s\":{},\"sysid\":{system_id},\"msg\":\"{}\"",
        Duration::from_nanos(t_ns).as_secs_f64(),
        msg.message_name()
    );
    match msg {
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) => {
            let _ = write!(
                out,
                ",\"time_boot_ms\":{},\"target_system\":{},\"target_component\":{},\"coordinate_frame\":\"{:?}\",\
                 \"type_mask\":{},\"x\":{},\"y\":{},\"z\":{},\"vx\":{},\"vy\":{},\"vz\":{},\"afx\":{},\"afy\":{},\
                 \"afz\":{},\"yaw\":{},\"yaw_rate\":{}",
                m.time_boot_ms,
                m.target_system,
                m.target_component,
                m.coordinate_frame,
                m.type_mask.bits(),
                m.x,
                m.y,
                m.z,
                m.vx,
                m.vy,
                m.vz,
                m.afx,
                m.afy,
                m.afz,
                m.yaw,
                m.yaw_rate
            );
        }
        MavMessage::HEARTBEAT(m) => {
            let _ = write!(
                out,
                ",\"custom_mode\":{},\"type\":\"{:?}\",\"autopilot\":\"{:?}\",\"base_mode\":{},\"system_status\":\"{:?}\"",
                m.custom_mode,
                m.mavtype,
                m.autopilot,
                m.base_mode.bits(),
                m.system_status
            );
        }
        MavMessage::STATUSTEXT(m) => {
            let _ = write!(out, ",\"severity\":\"{:?}\",\"text\":", m.severity);
            let end = m.text.iter().position(|&b| b == 0).unwrap_or(m.text.len());
            match std::str::from_utf8(&m.text[..end]) {
                Ok(s) => write_json_str(out, s),
                Err(_) => out.push_str("null"),
            }
        }
        MavMessage::COMMAND_LONG(m) => {
            let _ = write!(
                out,
                ",\"target_system\":{},\"target_component\":{},\"command\":\"{:?}\",\"confirmation\":{},\
                 \"params\":[{},{},{},{},{},{},{}]",
                m.target_system,
                m.target_component,
                m.command,
                m.confirmation,
                m.param1,
                m.param2,
                m.param3,
                m.param4,
                m.param5,
                m.param6,
                m.param7
            );
        }
        // The link sends nothing else; any other message is named only.
        _ => {}
    }
    out.push_str("}\n");
}

/// Why a journal cannot be re-run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("link_inputs.jsonl line {line}: {why}")]
    Line { line: usize, why: String },
    #[error(
        "link_inputs.jsonl skips from input {from} to {to}: the recorder's queue dropped lines, so the \
         link cannot be re-run exactly"
    )]
    Gap { from: u64, to: u64 },
    #[error(
        "frame {frame}: the replayed core proposes {replayed}, the flight proposed {flown}: the replay \
         does not run the core that flew (another model or config?)"
    )]
    Diverged { frame: u64, replayed: String, flown: String },
    #[error(
        "the flight proposed frame {flown} next, but the replay's next frame is {replayed}: frames.y4m lacks \
         frame {flown} (the recorder dropped it), so the link cannot be re-run exactly past it"
    )]
    FrameOrder { flown: u64, replayed: u64 },
    #[error("cannot write the setpoints: {0}")]
    Write(#[from] std::io::Error),
}

/// Re-runs a flight's link from its journal: the supervisor the flight ran, fed the journal's
/// inputs at their times, with the replayed core's proposals in place of the flight's (checked
/// equal to them), writing each message it would have sent as a `setpoints.jsonl` line.
pub struct LinkReplay<W: std::io::Write> {
    sup: Supervisor,
    ap: ApState,
    wanted_sysid: Option<u8>,
    /// `link.system_id`: the header's until the autopilot's is known.
    system_id: u8,
    t0: Instant,
    inputs: VecDeque<(u64, LinkInput)>,
    actions: Vec<Action>,
    out: W,
    line: String,
    /// Messages written.
    pub sent: u64,
    done: bool,
}

impl<W: std::io::Write> LinkReplay<W> {
    /// A replay of `journal` (the text of `link_inputs.jsonl`) for the link the flight opened
    /// with `params` and `opts`, writing to `out`.
    pub fn new(params: &LinkParams, opts: LinkOptions, journal: &str, out: W) -> Result<Self, ReplayError> {
        let mut inputs = VecDeque::new();
        let mut expect = 0u64;
        for (k, line) in journal.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let (n, t_ns, input) = match parse_input_line(line) {
                Ok(x) => x,
                // A power cut can leave the last line partial: the journal ends there.
                Err(_) if k + 1 == journal.lines().count() && !journal.ends_with('\n') => break,
                Err(why) => return Err(ReplayError::Line { line: k + 1, why }),
            };
            if n != expect {
                return Err(ReplayError::Gap { from: expect, to: n });
            }
            expect += 1;
            inputs.push_back((t_ns, input));
        }
        let t0 = Instant::now();
        Ok(LinkReplay {
            sup: Supervisor::new(params, opts, t0),
            ap: ApState::unknown(),
            wanted_sysid: params.autopilot_system_id,
            system_id: params.system_id,
            t0,
            inputs,
            actions: Vec::with_capacity(32),
            out,
            line: String::with_capacity(512),
            sent: 0,
            done: false,
        })
    }

    /// The replayed core's proposal for its next frame: the journal is re-run up to the
    /// flight's proposal of that frame, which must be the same.
    pub fn propose(&mut self, p: Proposal) -> Result<(), ReplayError> {
        while let Some((t_ns, input)) = self.inputs.pop_front() {
            if let LinkInput::Propose(flown) = &input {
                if flown.frame != p.frame {
                    if flown.frame > p.frame {
                        // The flight's recorder dropped this frame's step: not proposed then.
                        self.inputs.push_front((t_ns, input));
                        return Ok(());
                    }
                    return Err(ReplayError::FrameOrder { flown: flown.frame, replayed: p.frame });
                }
                if *flown != p {
                    let (mut a, mut b) = (String::new(), String::new());
                    write_proposal(&mut a, &p);
                    write_proposal(&mut b, flown);
                    return Err(ReplayError::Diverged { frame: p.frame, replayed: a, flown: b });
                }
            }
            if matches!(input, LinkInput::Propose(_)) {
                // The replayed core's proposal (equal to the flight's, checked above).
                return self.apply(t_ns, LinkInput::Propose(p));
            }
            self.apply(t_ns, input)?;
        }
        Ok(())
    }

    /// Re-runs the rest of the journal (after the last frame: stall, stop, the tail).
    pub fn finish(&mut self) -> Result<(), ReplayError> {
        while let Some((t_ns, input)) = self.inputs.pop_front() {
            self.apply(t_ns, input)?;
        }
        self.out.flush()?;
        Ok(())
    }

    fn apply(&mut self, t_ns: u64, input: LinkInput) -> Result<(), ReplayError> {
        let now = self.t0 + Duration::from_nanos(t_ns);
        let ap = self.ap;
        match input {
            LinkInput::Message { header, msg } => apply_message(&mut self.ap, self.wanted_sysid, header, &msg, now),
            LinkInput::Propose(p) => self.sup.propose(now, &ap, p, &mut self.actions),
            LinkInput::Stalled => self.sup.frames_stalled(now, &ap, &mut self.actions),
            LinkInput::Say { severity, text } => self.sup.say(severity, text, &mut self.actions),
            LinkInput::PortLost { why } => {
                self.ap.port_lost = true;
                self.sup.port_lost(now, &why, &mut self.actions)
            }
            LinkInput::PortBack => self.sup.port_back(now, "", &mut self.actions),
            LinkInput::Stop => self.sup.stop(),
            LinkInput::Tick { port_down } => {
                if !self.done {
                    if let Next::Done(_) = self.sup.tick(now, &ap, port_down, &mut self.actions) {
                        self.done = true;
                    }
                }
            }
            // Consumed by `execute` right after the action it belongs to.
            LinkInput::SendFailed => {}
        }
        self.execute(now)
    }

    fn execute(&mut self, now: Instant) -> Result<(), ReplayError> {
        let mut actions = std::mem::take(&mut self.actions);
        for a in actions.drain(..) {
            if let Action::Send { msg, what } = a {
                let failed = matches!(self.inputs.front(), Some((_, LinkInput::SendFailed)));
                if failed {
                    self.inputs.pop_front();
                } else {
                    let sysid = u32::from(self.ap.system_id.unwrap_or(self.system_id));
                    write_sent_line(&mut self.line, ns_since(self.t0, now), sysid, &msg);
                    self.out.write_all(self.line.as_bytes())?;
                    self.sent += 1;
                }
                if let Sent::Setpoint { .. } = what {
                    self.sup.setpoint_sent(now, !failed);
                }
            }
        }
        self.actions = actions;
        Ok(())
    }
}

/// Most inputs a [`DeferredTap`] holds before its target is attached; beyond, they are dropped
/// (and the journal has a gap).
pub const DEFERRED_MAX: usize = 4096;

enum Pending {
    Input(u64, u64, LinkInput),
    Sent(u64, u32, MavMessage),
}

/// The link's end of the journal: numbers the inputs and holds them until the flight
/// recorder, which starts after the link, is attached ([`DeferredTap::attach`]);
/// [`DeferredTap::close`] says there will be none.
#[derive(Default)]
pub struct DeferredTap {
    state: std::sync::Mutex<DeferredState>,
}

#[derive(Default)]
struct DeferredState {
    target: Option<std::sync::Arc<dyn LinkTap>>,
    pending: Vec<Pending>,
    closed: bool,
    next_n: u64,
}

impl DeferredTap {
    fn state(&self) -> std::sync::MutexGuard<'_, DeferredState> {
        crate::civil::lock(&self.state)
    }

    /// From now on the journal goes to `target`, starting with what was held.
    pub fn attach(&self, target: std::sync::Arc<dyn LinkTap>) {
        let mut s = self.state();
        for p in s.pending.drain(..) {
            match p {
                Pending::Input(n, t, i) => target.input(n, t, i),
                Pending::Sent(t, id, m) => target.sent(t, id, &m),
            }
        }
        s.pending = Vec::new();
        s.target = Some(target);
    }

    /// No target will come: drop what is held and hold nothing more.
    pub fn close(&self) {
        let mut s = self.state();
        s.pending = Vec::new();
        s.closed = true;
    }

    /// An input of the supervisor.
    pub fn input(&self, t_ns: u64, input: LinkInput) {
        let mut s = self.state();
        let n = s.next_n;
        s.next_n += 1;
        if let Some(t) = &s.target {
            t.input(n, t_ns, input);
        } else if !s.closed && s.pending.len() < DEFERRED_MAX {
            s.pending.push(Pending::Input(n, t_ns, input));
        }
    }

    /// A message that went out.
    pub fn sent(&self, t_ns: u64, system_id: u32, msg: &MavMessage) {
        let mut s = self.state();
        if let Some(t) = &s.target {
            t.sent(t_ns, system_id, msg);
        } else if !s.closed && s.pending.len() < DEFERRED_MAX {
            s.pending.push(Pending::Sent(t_ns, system_id, msg.clone()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};

    fn guided_heartbeat() -> LinkInput {
        LinkInput::Message {
            header: MavHeader { system_id: 7, component_id: 1, sequence: 3 },
            msg: MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: crate::link::autopilot::ARDUCOPTER_MODE_GUIDED,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
        }
    }

    fn proposal(frame: u64) -> Proposal {
        Proposal {
            frame,
            // Floats that a lax decimal parser gets wrong in the last bit.
            t_s: frame as f64 * 0.1 + 1e-13,
            cmd_body_mps: [0.1 / 3.0, -0.0, 1.879987784186844],
            leader_body_m: Some([1.8799877841868442, 0.0, 0.2602017697216822]),
            track: TrackInput::Tracking,
        }
    }

    #[test]
    fn every_input_reads_back_as_written() {
        let inputs = [
            guided_heartbeat(),
            LinkInput::Propose(proposal(4)),
            LinkInput::Propose(Proposal { leader_body_m: None, track: TrackInput::Lost, ..proposal(5) }),
            LinkInput::Stalled,
            LinkInput::Say { severity: MavSeverity::MAV_SEVERITY_WARNING, text: "a \"quoted\"\ttext\\".into() },
            LinkInput::PortLost { why: "EIO".into() },
            LinkInput::PortBack,
            LinkInput::Stop,
            LinkInput::Tick { port_down: true },
            LinkInput::SendFailed,
        ];
        let mut line = String::new();
        for (k, input) in inputs.iter().enumerate() {
            write_input_line(&mut line, k as u64, 1000 + k as u64, input);
            assert!(line.ends_with("}\n") && line.matches('\n').count() == 1, "{line}");
            let (n, t_ns, back) = parse_input_line(&line).unwrap();
            assert_eq!((n, t_ns, &back), (k as u64, 1000 + k as u64, input), "{line}");
        }
        assert!(parse_input_line(r#"{"n":0,"t_ns":1,"in":"teleport"}"#).unwrap_err().contains("teleport"));
        assert!(parse_input_line(r#"{"n":0,"t_ns":1,"in":"msg","frame":"fd09"}"#).is_err());
    }

    fn replay(journal: &str) -> Result<(LinkReplay<Vec<u8>>, Vec<String>), ReplayError> {
        let (params, opts) = crate::link::supervisor::tests::test_link(false);
        let mut r = LinkReplay::new(&params, opts, journal, vec![])?;
        r.propose(proposal(1))?;
        r.propose(proposal(2))?;
        r.finish()?;
        let text = String::from_utf8(r.out.clone()).unwrap();
        Ok((r, text.lines().map(str::to_string).collect()))
    }

    fn journal(inputs: &[(u64, LinkInput)]) -> String {
        let mut text = String::new();
        let mut line = String::new();
        for (n, (t_ns, i)) in inputs.iter().enumerate() {
            write_input_line(&mut line, n as u64, *t_ns, i);
            text.push_str(&line);
        }
        text
    }

    #[test]
    fn a_journal_replays_to_the_messages_it_decided_and_a_failed_send_is_not_written() {
        let ms = 1_000_000;
        let mut inputs = vec![
            (0, LinkInput::Tick { port_down: false }),
            (ms, guided_heartbeat()),
            (40 * ms, LinkInput::Propose(proposal(1))),
            (80 * ms, LinkInput::Propose(proposal(2))),
        ];
        let (r, lines) = replay(&journal(&inputs)).unwrap();
        assert_eq!(r.sent as usize, lines.len());
        assert!(lines[0].contains("\"msg\":\"HEARTBEAT\"") && lines[0].starts_with("{\"t_s\":0,"), "{lines:?}");
        let setpoints: Vec<&String> = lines.iter().filter(|l| l.contains("SET_POSITION_TARGET_LOCAL_NED")).collect();
        // Zero at the first turn (no autopilot yet), then one per proposal.
        assert_eq!(setpoints.len(), 3, "{lines:?}");
        assert!(setpoints[0].contains("\"sysid\":1") && setpoints[0].contains("\"vx\":0,"), "{}", setpoints[0]);
        // Following: the autopilot armed in GUIDED, the leader tracked; sent with its system id.
        assert!(
            setpoints[2].contains("\"sysid\":7") && setpoints[2].contains("\"vx\":0.033333335,"),
            "{}",
            setpoints[2]
        );

        // The same with the second setpoint failing to go out: not written.
        inputs.push((80 * ms, LinkInput::SendFailed));
        let (_, failed) = replay(&journal(&inputs)).unwrap();
        assert_eq!(failed.len(), lines.len() - 1);
        assert_eq!(failed[..], lines[..lines.len() - 1]);
    }

    #[test]
    fn a_frame_the_recorder_dropped_is_named() {
        let text = journal(&[(0, LinkInput::Propose(proposal(0))), (40, LinkInput::Propose(proposal(1)))]);
        let (params, opts) = crate::link::supervisor::tests::test_link(false);
        let mut r = LinkReplay::new(&params, opts, &text, vec![]).unwrap();
        // frames.y4m lacks frame 0: the replay's first frame is 1.
        match r.propose(proposal(1)) {
            Err(e @ ReplayError::FrameOrder { flown: 0, replayed: 1 }) => {
                assert!(e.to_string().contains("recorder dropped it"), "{e}")
            }
            other => panic!("{:?}", other.err()),
        }
    }

    #[test]
    fn a_gap_or_another_core_is_an_error() {
        let mut text = journal(&[(0, LinkInput::Tick { port_down: false }), (5, LinkInput::Stalled)]);
        text = text.replace("\"n\":1,", "\"n\":2,");
        assert!(matches!(replay(&text), Err(ReplayError::Gap { from: 1, to: 2 })));
        let other = Proposal { cmd_body_mps: [0.2, 0.0, 0.0], ..proposal(1) };
        let text = journal(&[(0, LinkInput::Propose(other))]);
        assert!(matches!(replay(&text), Err(ReplayError::Diverged { frame: 1, .. })));
    }
}
