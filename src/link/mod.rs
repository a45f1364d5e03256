//! The MAVLink link to the autopilot: one transport (serial, UDP or TCP, any
//! `mavlink::connect` address; see [`transport`]), a reader thread and a sender thread.
//!
//! Design:
//! - The **reader thread** blocks on the transport and keeps [`AutopilotView`] current: the
//!   autopilot's system id (locked on to the first autopilot HEARTBEAT, or the configured one),
//!   its kind (PX4 / ArduPilot Copter), armed, mode, the age of its newest HEARTBEAT, its
//!   ATTITUDE and COMMAND_ACKs. Receive loops swallow errors, so a lost autopilot is detected
//!   by heartbeat age (`failsafe.autopilot_timeout_s`, about 5 missed), not by an error.
//! - **Setpoints**: [`Link::propose`] hands the core's command for a frame to the [`Failsafe`]
//!   and sends the result at once, on the frame loop's thread, stamped with the frame's time
//!   (`time_boot_ms`): one setpoint per frame, with the least latency. The **sender thread**
//!   owns everything else that goes out: HEARTBEAT at 1 Hz; zero velocity on its own at
//!   `keepalive_rate_hz` (>= 10 Hz) when frames stop, and at once when the frame that allowed
//!   a non-zero command becomes older than 2 frame periods, so the stream and the zero hold
//!   even while the frame loop is stuck in a camera read; STATUSTEXT on every change (leader
//!   acquired or lost, camera stalled, autopilot found or lost, mode left, ...); the `--engage`
//!   mode request (only until the mode is first confirmed, or the pilot picks another mode
//!   meanwhile: once the pilot leaves the mode it is never requested again; the setpoints stay
//!   zero while the mode is not selected and follow again when the pilot selects it again);
//!   the ATTITUDE request when de-rotation is on.
//! - **Stopping** ([`Link::shutdown`], [`LinkStopper::stop`]): zero velocity for
//!   [`SHUTDOWN_ZERO_S`] (three 10 ms apart, then at the keepalive rate), the last STATUSTEXT,
//!   then the transport drained ([`transport::Transport::finish`], at most
//!   [`SHUTDOWN_DRAIN_MAX`]): a link that closed right after one burst of zeros lost them over
//!   TCP, and ArduPilot flew the last command until its own guided timeout (issue 14).
//! - The last check on every velocity ([`messages::check_velocity`]): finite and no faster than
//!   the configured maximum, or zero goes out instead, with the reason logged and sent.
//! - A serial port that vanishes (unplugged, ENXIO/EIO/ENODEV, its path gone) is reopened by
//!   the reader thread with back-off ([`transport::SerialTransport`]). While it is gone nothing
//!   can be sent: the sender's setpoints, HEARTBEATs and STATUSTEXTs wait (the texts stay
//!   queued), the autopilot counts as lost, and the `--engage` stream timer restarts. The loss
//!   and the return are logged, recorded as events and sent as STATUSTEXT; on reopen the
//!   HEARTBEAT and the setpoint stream resume at once, zero until a new HEARTBEAT from the
//!   autopilot says again whether it is armed and in the control mode (one from before the
//!   loss does not count: the pilot may have changed the mode meanwhile).
//! - Signing (MAVLink 2): with a key file, everything sent is signed and unsigned or badly
//!   signed input is dropped.
//! - Events (found, lost, mode changes, failsafe reasons, commands, STATUSTEXTs) go to an
//!   [`EventSink`]; the flight recorder writes them as JSON lines.
//! - Every decision above is the pure [`Supervisor`]'s (`supervisor`): the threads feed it
//!   under one lock (the desk) and carry out its actions. With [`Link::open_journaled`] each of
//!   its inputs, and every message sent, goes to the flight recorder (`journal`), so a replay
//!   re-runs the link's decisions exactly.

pub mod autopilot;
#[doc(hidden)]
pub mod fuzzing;
pub mod journal;
pub mod messages;
pub mod supervisor;
pub mod transport;

use crate::failsafe::{FailsafeSettings, ModeInput, TrackInput};
use crate::validate::{int_in_range, not_empty, positive, Invalid};
use autopilot::AutopilotKind;
use journal::LinkInput;
use mavlink::dialects::common::{MavMessage, MavSeverity};
use mavlink::MavHeader;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use supervisor::{Action, Level, Next, Sent, Supervisor};

pub use supervisor::SHUTDOWN_ZERO_S;
/// The longest the stopping link waits for the transport to drain (TCP: the peer's
/// acknowledgement of the last bytes) before it gives up and closes anyway.
pub const SHUTDOWN_DRAIN_MAX: Duration = Duration::from_millis(500);

/// `[link]` in the config file, as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Any `mavlink::connect` address: `serial:/dev/ttyACM0:921600` (default),
    /// `udpout:127.0.0.1:14540`, `udpin:0.0.0.0:14550`, `tcpout:127.0.0.1:5760`. `--link`
    /// overrides it.
    pub address: String,
    /// The system id this binary uses until the autopilot's first HEARTBEAT gives its own
    /// (default 1). After that the binary sends with the autopilot's system id.
    pub system_id: u8,
    /// Only accept the autopilot with this system id (1..=255); 0 (default) locks on to the
    /// first autopilot HEARTBEAT.
    pub autopilot_system_id: u8,
    /// The least rate of the setpoint stream when frames stop: the sender repeats (zero)
    /// setpoints at this rate (Hz, default 20, at least 10).
    pub keepalive_rate_hz: f64,
    /// Also command a yaw rate that turns the follower toward the leader (mask 1479 instead
    /// of 3527; default false).
    pub yaw_rate_control: bool,
    /// Yaw rate per radian of bearing to the leader (1/s, default 1.0).
    pub yaw_rate_gain_per_s: f64,
    /// Saturation of that yaw rate (deg/s, default 20).
    pub max_yaw_rate_dps: f64,
    /// `--engage`: stream setpoints this long before requesting the mode (s, default 1.5; PX4
    /// accepts OFFBOARD only after about 1 s of stream).
    pub engage_stream_s: f64,
    /// `--engage`: seconds between mode requests until the HEARTBEAT confirms it (default 1.0).
    pub engage_retry_s: f64,
    /// `--engage`: give up after this many unconfirmed requests (default 5).
    pub engage_max_attempts: u32,
    /// MAVLink 2 signing key file: 32 raw bytes or 64 hexadecimal digits. Empty (default): no
    /// signing. Relative paths resolve against the repository root (the config folder's
    /// parent). With a key, output is signed and unsigned or badly signed input is refused.
    pub signing_key_file: String,
    /// The signing link id (default 0).
    pub signing_link_id: u8,
    /// Ask for ATTITUDE and de-rotate the camera measurement by the follower's roll and pitch
    /// before the filter (default false).
    pub attitude_derotation: bool,
    /// ATTITUDE rate to request (Hz, default 50).
    pub attitude_rate_hz: f64,
    /// An ATTITUDE older than this is not used (s, default 0.2).
    pub attitude_max_age_s: f64,
    /// Most STATUSTEXTs per second to the ground station (default 5; extra ones are dropped
    /// and counted).
    pub statustext_max_per_s: f64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            address: "serial:/dev/ttyACM0:921600".into(),
            system_id: 1,
            autopilot_system_id: 0,
            keepalive_rate_hz: 20.0,
            yaw_rate_control: false,
            yaw_rate_gain_per_s: 1.0,
            max_yaw_rate_dps: 20.0,
            engage_stream_s: 1.5,
            engage_retry_s: 1.0,
            engage_max_attempts: 5,
            signing_key_file: String::new(),
            signing_link_id: 0,
            attitude_derotation: false,
            attitude_rate_hz: 50.0,
            attitude_max_age_s: 0.2,
            statustext_max_per_s: 5.0,
        }
    }
}

/// A MAVLink 2 signing key.
#[derive(Clone)]
pub struct SigningKey {
    /// The secret.
    pub key: [u8; 32],
    /// The file it came from.
    pub path: PathBuf,
}

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SigningKey({})", self.path.display())
    }
}

/// The validated `[link]` section.
#[derive(Debug, Clone)]
pub struct LinkParams {
    /// The address (`--link` may replace it).
    pub address: String,
    /// See [`LinkConfig::system_id`].
    pub system_id: u8,
    /// `Some(id)` to accept only that autopilot.
    pub autopilot_system_id: Option<u8>,
    /// The keepalive period (s).
    pub keepalive_period_s: f64,
    /// Yaw-rate control on.
    pub yaw_rate_control: bool,
    /// Yaw-rate gain (1/s).
    pub yaw_rate_gain_per_s: f64,
    /// Yaw-rate limit (rad/s).
    pub max_yaw_rate_rps: f64,
    /// See [`LinkConfig::engage_stream_s`].
    pub engage_stream_s: f64,
    /// See [`LinkConfig::engage_retry_s`].
    pub engage_retry_s: f64,
    /// See [`LinkConfig::engage_max_attempts`].
    pub engage_max_attempts: u32,
    /// The signing key, when signing is on.
    pub signing: Option<SigningKey>,
    /// The signing link id.
    pub signing_link_id: u8,
    /// Attitude de-rotation on.
    pub attitude_derotation: bool,
    /// See [`LinkConfig::attitude_rate_hz`].
    pub attitude_rate_hz: f64,
    /// See [`LinkConfig::attitude_max_age_s`].
    pub attitude_max_age_s: f64,
    /// See [`LinkConfig::statustext_max_per_s`].
    pub statustext_max_per_s: f64,
}

fn pos(key: &str, v: f64) -> Result<f64, Invalid> {
    positive(&format!("link.{key}"), v)
}

/// Reads a signing key file: 32 raw bytes, or 64 hexadecimal digits (surrounding white space
/// ignored).
pub fn load_signing_key(path: &Path) -> Result<[u8; 32], String> {
    // At most a little more than the longest key: a path to a device or a huge file (a wrong
    // `signing_key_file = "/dev/zero"`) must not hang the start or fill the memory.
    let mut bytes = Vec::with_capacity(128);
    std::fs::File::open(path)
        .and_then(|f| std::io::Read::read_to_end(&mut std::io::Read::take(f, 4096), &mut bytes))
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    if bytes.len() == 32 {
        let mut k = [0u8; 32];
        k.copy_from_slice(&bytes);
        return Ok(k);
    }
    let text = std::str::from_utf8(&bytes).map(str::trim).unwrap_or("");
    if text.len() == 64 && text.bytes().all(|b| b.is_ascii_hexdigit()) {
        let mut k = [0u8; 32];
        for (i, k) in k.iter_mut().enumerate() {
            *k = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).map_err(|e| e.to_string())?;
        }
        return Ok(k);
    }
    Err(format!(
        "{} is not a signing key: want 32 raw bytes or 64 hexadecimal digits, found {} bytes{}",
        path.display(),
        bytes.len(),
        if bytes.len() >= 4096 { " or more" } else { "" }
    ))
}

impl LinkConfig {
    /// Checks every field, loads the signing key; relative paths resolve against `root`. The
    /// error names the key.
    pub fn validate(&self, root: &Path) -> Result<LinkParams, Invalid> {
        let address = not_empty("link.address", &self.address)?;
        int_in_range("link.system_id", self.system_id, 1, 255)?;
        let keepalive = pos("keepalive_rate_hz", self.keepalive_rate_hz)?;
        if keepalive < 10.0 {
            return Err(Invalid::new(
                "link.keepalive_rate_hz",
                format!("must be at least 10 (the setpoint stream never drops below 10 Hz), got {keepalive}"),
            ));
        }
        let signing = if self.signing_key_file.trim().is_empty() {
            None
        } else {
            let p = Path::new(self.signing_key_file.trim());
            let path = if p.is_absolute() { p.to_path_buf() } else { root.join(p) };
            let key = load_signing_key(&path).map_err(|e| Invalid::new("link.signing_key_file", e))?;
            Some(SigningKey { key, path })
        };
        int_in_range("link.engage_max_attempts", self.engage_max_attempts, 1, u32::MAX)?;
        Ok(LinkParams {
            address: address.to_string(),
            system_id: self.system_id,
            autopilot_system_id: (self.autopilot_system_id != 0).then_some(self.autopilot_system_id),
            keepalive_period_s: 1.0 / keepalive,
            yaw_rate_control: self.yaw_rate_control,
            yaw_rate_gain_per_s: pos("yaw_rate_gain_per_s", self.yaw_rate_gain_per_s)?,
            max_yaw_rate_rps: pos("max_yaw_rate_dps", self.max_yaw_rate_dps)?.to_radians(),
            engage_stream_s: pos("engage_stream_s", self.engage_stream_s)?,
            engage_retry_s: pos("engage_retry_s", self.engage_retry_s)?,
            engage_max_attempts: self.engage_max_attempts,
            signing,
            signing_link_id: self.signing_link_id,
            attitude_derotation: self.attitude_derotation,
            attitude_rate_hz: pos("attitude_rate_hz", self.attitude_rate_hz)?,
            attitude_max_age_s: pos("attitude_max_age_s", self.attitude_max_age_s)?,
            statustext_max_per_s: pos("statustext_max_per_s", self.statustext_max_per_s)?,
        })
    }
}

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

/// Counters, for the summary at the end and for tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Setpoints sent.
    pub setpoints: u64,
    /// Of those, non-zero.
    pub setpoints_nonzero: u64,
    /// Setpoints sent by the keepalive (no new frame).
    pub keepalives: u64,
    /// HEARTBEATs sent.
    pub heartbeats_sent: u64,
    /// STATUSTEXTs sent.
    pub statustexts: u64,
    /// STATUSTEXTs dropped by the rate limit.
    pub statustexts_dropped: u64,
    /// Messages received (any sender, after signature checks).
    pub received: u64,
    /// Send errors.
    pub send_errors: u64,
    /// Receive errors returned by the connection.
    pub recv_errors: u64,
    /// Times the serial port was lost (and then reopened with back-off).
    pub port_losses: u64,
}

#[derive(Default)]
struct Counters {
    setpoints: AtomicU64,
    setpoints_nonzero: AtomicU64,
    keepalives: AtomicU64,
    heartbeats_sent: AtomicU64,
    statustexts: AtomicU64,
    statustexts_dropped: AtomicU64,
    received: AtomicU64,
    send_errors: AtomicU64,
    recv_errors: AtomicU64,
    port_losses: AtomicU64,
}

impl Counters {
    fn snapshot(&self) -> LinkStats {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LinkStats {
            setpoints: l(&self.setpoints),
            setpoints_nonzero: l(&self.setpoints_nonzero),
            keepalives: l(&self.keepalives),
            heartbeats_sent: l(&self.heartbeats_sent),
            statustexts: l(&self.statustexts),
            statustexts_dropped: l(&self.statustexts_dropped),
            received: l(&self.received),
            send_errors: l(&self.send_errors),
            recv_errors: l(&self.recv_errors),
            port_losses: l(&self.port_losses),
        }
    }
}

fn bump(a: &AtomicU64) {
    a.fetch_add(1, Ordering::Relaxed);
}

/// What the reader knows of the autopilot: the input the [`Supervisor`] decides from.
#[derive(Debug, Clone, Copy)]
pub struct ApState {
    system_id: Option<u8>,
    component_id: u8,
    kind: AutopilotKind,
    armed: bool,
    mode: ModeInput,
    custom_mode: u32,
    last_heartbeat: Option<Instant>,
    heartbeats: u64,
    attitude: Option<(Attitude, Instant)>,
    last_ack: Option<(u32, u32, u64)>,
    /// The serial port was lost and no HEARTBEAT has arrived since: the autopilot counts as
    /// lost whatever the age of the one before.
    port_lost: bool,
}

impl ApState {
    /// Before the first HEARTBEAT: nothing known about the autopilot.
    fn unknown() -> Self {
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
    fn usable_heartbeat_age_s(&self, v: &AutopilotView) -> Option<f64> {
        if self.port_lost {
            v.heartbeat_age_s.map(|_| f64::INFINITY)
        } else {
            v.heartbeat_age_s
        }
    }
}

/// The supervisor and the buffer its actions go through (kept, so that a frame's setpoint
/// allocates nothing).
struct Desk {
    sup: Supervisor,
    actions: Vec<Action>,
}

struct Shared {
    tr: transport::Transport,
    ap: Mutex<ApState>,
    /// The link's decisions ([`Supervisor`]): the frame loop's proposals, the sender's turns
    /// and the reader's port events all go through it, one at a time.
    desk: Mutex<Desk>,
    wake: Condvar,
    stop: AtomicBool,
    /// Set by the sender once its last zero setpoints have gone out.
    stopped: AtomicBool,
    counters: Counters,
    t0: Instant,
    params: LinkParams,
    events: EventSink,
    /// The journal (`journal`), when the flight is recorded.
    journal: Option<journal::DeferredTap>,
}

use crate::civil::lock;

/// Options that come from the command line and the rest of the config.
#[derive(Debug, Clone, Copy)]
pub struct LinkOptions {
    /// `--engage`: request the control mode (once).
    pub engage: bool,
    /// The failsafe's settings.
    pub failsafe: FailsafeSettings,
    /// The controller's speed limit (m/s): anything faster is refused.
    pub max_speed_mps: f64,
}

/// Errors opening the link.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The address does not parse or the transport does not open.
    #[error("cannot open MAVLink link {address}: {error}{hint}")]
    Open {
        /// The address.
        address: String,
        /// Why.
        error: std::io::Error,
        /// A hint.
        hint: &'static str,
    },
    /// A thread could not start.
    #[error("cannot start the link thread: {0}")]
    Thread(std::io::Error),
}

/// The running link. Dropping it stops the sender (after sending zero).
pub struct Link {
    shared: Arc<Shared>,
    sender: Option<JoinHandle<()>>,
}

impl Link {
    /// Opens the connection and starts the reader and sender threads.
    pub fn open(params: &LinkParams, opts: LinkOptions, events: Option<EventSink>) -> Result<Link, LinkError> {
        Self::open_inner(params, opts, events, false)
    }

    /// [`Link::open`], keeping a journal of the supervisor's inputs and of what is sent
    /// (`journal`), held until [`Link::attach_journal`] (or dropped at [`Link::close_journal`]).
    pub fn open_journaled(
        params: &LinkParams,
        opts: LinkOptions,
        events: Option<EventSink>,
    ) -> Result<Link, LinkError> {
        Self::open_inner(params, opts, events, true)
    }

    /// The journal goes to `tap` from now on, starting with what was held since the link opened.
    pub fn attach_journal(&self, tap: Arc<dyn journal::LinkTap>) {
        if let Some(j) = &self.shared.journal {
            j.attach(tap);
        }
    }

    /// No journal after all (recording is off): drop what was held.
    pub fn close_journal(&self) {
        if let Some(j) = &self.shared.journal {
            j.close();
        }
    }

    fn open_inner(
        params: &LinkParams,
        opts: LinkOptions,
        events: Option<EventSink>,
        journaled: bool,
    ) -> Result<Link, LinkError> {
        let address = params.address.clone();
        let signing =
            params.signing.as_ref().map(|k| transport::Signing { key: k.key, link_id: params.signing_link_id });
        let tr = transport::Transport::open(&address, signing).map_err(|error| LinkError::Open {
            hint: if address.starts_with("serial:") {
                " (is the autopilot plugged in, and the port and baud rate right? \
                 `--link udpout:127.0.0.1:14540` talks to a simulator)"
            } else {
                ""
            },
            address: address.clone(),
            error,
        })?;
        let t0 = Instant::now();
        let shared = Arc::new(Shared {
            tr,
            ap: Mutex::new(ApState::unknown()),
            desk: Mutex::new(Desk { sup: Supervisor::new(params, opts, t0), actions: Vec::with_capacity(32) }),
            wake: Condvar::new(),
            stop: AtomicBool::new(false),
            stopped: AtomicBool::new(false),
            counters: Counters::default(),
            t0,
            params: params.clone(),
            events: events.unwrap_or_else(|| Arc::new(|_| {})),
            journal: journaled.then(journal::DeferredTap::default),
        });
        let r = shared.clone();
        std::thread::Builder::new()
            .name("mavlink-reader".into())
            .spawn(move || reader_thread(r))
            .map_err(LinkError::Thread)?;
        let s = shared.clone();
        let sender = std::thread::Builder::new()
            .name("mavlink-sender".into())
            .spawn(move || sender_thread(s))
            .map_err(LinkError::Thread)?;
        tracing::info!(address = %address, signing = params.signing.is_some(), engage = opts.engage, "MAVLink link open");
        Ok(Link { shared, sender: Some(sender) })
    }

    /// The core's proposal for a new frame: the failsafe decides, and the setpoint (stamped
    /// with the frame's time) goes out at once, on the caller's thread.
    pub fn propose(&self, p: Proposal) {
        let sh = &self.shared;
        let mut g = lock(&sh.desk);
        let ap = *lock(&sh.ap);
        let now = Instant::now();
        sh.journal(now, || LinkInput::Propose(p));
        let Desk { sup, actions } = &mut *g;
        sup.propose(now, &ap, p, actions);
        sh.execute(sup, &ap, now, actions);
        drop(g);
        sh.wake.notify_one();
    }

    /// Tells the link that frames stopped (camera lost, input ended): zero goes out now, not
    /// a frame timeout later.
    pub fn frames_stalled(&self) {
        let sh = &self.shared;
        let mut g = lock(&sh.desk);
        let ap = *lock(&sh.ap);
        let now = Instant::now();
        sh.journal(now, || LinkInput::Stalled);
        let Desk { sup, actions } = &mut *g;
        sup.frames_stalled(now, &ap, actions);
        sh.execute(sup, &ap, now, actions);
        drop(g);
        sh.wake.notify_one();
    }

    /// Queues a STATUSTEXT for the ground station.
    pub fn status_text(&self, severity: MavSeverity, text: impl Into<String>) {
        self.shared.say(severity, text.into());
    }

    /// The autopilot as seen now.
    pub fn autopilot(&self) -> AutopilotView {
        view(&self.shared, Instant::now())
    }

    /// The newest ATTITUDE if it is fresh enough to use (no older than
    /// `link.attitude_max_age_s`); `None` otherwise.
    pub fn attitude(&self) -> Option<Attitude> {
        let v = self.autopilot();
        v.attitude.and_then(|(a, age)| (age <= self.shared.params.attitude_max_age_s).then_some(a))
    }

    /// Counters.
    pub fn stats(&self) -> LinkStats {
        self.shared.counters.snapshot()
    }

    /// Sends zero velocity for [`SHUTDOWN_ZERO_S`], a last STATUSTEXT, drains the transport
    /// and stops the sender. The reader thread stays blocked on the connection until the
    /// process exits (errors it meets from then on, such as the peer closing, are not counted).
    pub fn shutdown(&mut self) {
        self.stopper().stop(STOP_WAIT);
        if let Some(h) = self.sender.take() {
            let _ = h.join();
        }
    }

    /// A handle that can only stop the link, for a signal watchdog thread.
    pub fn stopper(&self) -> LinkStopper {
        LinkStopper { shared: self.shared.clone() }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// How long [`Link::shutdown`] waits for the sender's last zeros and the drain: well above
/// [`SHUTDOWN_ZERO_S`] + [`SHUTDOWN_DRAIN_MAX`].
pub const STOP_WAIT: Duration = Duration::from_secs(2);

/// Stops a link from another thread (see [`Link::stopper`]).
#[derive(Clone)]
pub struct LinkStopper {
    shared: Arc<Shared>,
}

impl LinkStopper {
    /// Asks the sender to send zero and stop, and waits up to `timeout` for the final zero
    /// setpoints to have gone out.
    pub fn stop(&self, timeout: Duration) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.wake.notify_all();
        let t = Instant::now();
        while t.elapsed() < timeout && !self.shared.stopped.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl Shared {
    fn header(&self, ap: &ApState) -> MavHeader {
        MavHeader {
            system_id: u32::from(ap.system_id.unwrap_or(self.params.system_id)),
            component_id: messages::COMPONENT_ID,
            sequence: 0,
        }
    }

    /// Journals an input (built only when the flight is journaled). Called with the desk held,
    /// so that the journal's order is the order of effect.
    fn journal(&self, now: Instant, input: impl FnOnce() -> LinkInput) {
        if let Some(j) = &self.journal {
            j.input(journal::ns_since(self.t0, now), input());
        }
    }

    fn send(&self, ap: &ApState, msg: &MavMessage, now: Instant) -> bool {
        let header = self.header(ap);
        let sent = self.send_header(&header, msg);
        if let Some(j) = &self.journal {
            if sent {
                j.sent(journal::ns_since(self.t0, now), header.system_id, msg);
            } else {
                j.input(journal::ns_since(self.t0, now), LinkInput::SendFailed);
            }
        }
        sent
    }

    fn send_header(&self, header: &MavHeader, msg: &MavMessage) -> bool {
        match self.tr.send(header, msg) {
            Ok(()) => true,
            // Reported once by the reader (`port_lost`), not once per message.
            Err(transport::SendError::PortDown) => false,
            Err(e) => {
                let n = self.counters.send_errors.fetch_add(1, Ordering::Relaxed);
                if n < 3 || n % 100 == 0 {
                    tracing::warn!(error = %e, count = n + 1, "MAVLink send failed");
                }
                false
            }
        }
    }

    fn event(&self, t_s: f64, frame: Option<u64>, kind: &'static str, text: String) {
        tracing::debug!(kind, text = %text, "link event");
        (self.events)(LinkEvent { t_s, frame, kind, text });
    }

    /// Carries out the supervisor's actions, in order, and tells it whether each setpoint went
    /// out. Only here do the threads touch the transport for what the supervisor decided.
    fn execute(&self, sup: &mut Supervisor, ap: &ApState, now: Instant, actions: &mut Vec<Action>) {
        for a in actions.drain(..) {
            match a {
                Action::Send { msg, what } => {
                    let sent = self.send(ap, &msg, now);
                    match what {
                        Sent::Setpoint { nonzero, keepalive } => {
                            if sent {
                                bump(&self.counters.setpoints);
                                if nonzero {
                                    bump(&self.counters.setpoints_nonzero);
                                }
                                if keepalive {
                                    bump(&self.counters.keepalives);
                                }
                            }
                            sup.setpoint_sent(now, sent);
                        }
                        Sent::Heartbeat if sent => bump(&self.counters.heartbeats_sent),
                        Sent::StatusText if sent => bump(&self.counters.statustexts),
                        _ => {}
                    }
                }
                Action::Event { t_s, frame, kind, text } => self.event(t_s, frame, kind, text),
                Action::Log { level, frame, text } => match level {
                    Level::Info => tracing::info!(frame, "{text}"),
                    Level::Warn => tracing::warn!(frame, "{text}"),
                    Level::Error => tracing::error!(frame, "{text}"),
                },
                Action::TextDropped => bump(&self.counters.statustexts_dropped),
            }
        }
    }

    /// Queues a STATUSTEXT (sent by the sender at the rate limit).
    fn say(&self, severity: MavSeverity, text: String) {
        let mut g = lock(&self.desk);
        let ap = *lock(&self.ap);
        let now = Instant::now();
        self.journal(now, || LinkInput::Say { severity, text: text.clone() });
        let Desk { sup, actions } = &mut *g;
        sup.say(severity, text, actions);
        self.execute(sup, &ap, now, actions);
        drop(g);
        self.wake.notify_one();
    }
}

fn view_of(ap: &ApState, now: Instant) -> AutopilotView {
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

fn view(shared: &Shared, now: Instant) -> AutopilotView {
    view_of(&lock(&shared.ap), now)
}

/// Runs `body` until it returns. A panic inside it is logged and `body` starts again after
/// `pause`: a bug met while handling one message must not end a link thread (a sender that
/// died would leave the autopilot without setpoints until its own failsafe). Returns how
/// many times it restarted.
fn supervised(thread: &str, pause: Duration, mut body: impl FnMut()) -> u32 {
    let mut restarts = 0;
    loop {
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(&mut body)) {
            Ok(()) => return restarts,
            Err(_) => {
                restarts += 1;
                tracing::error!(thread, restarts, "panicked; restarting it");
                std::thread::sleep(pause);
            }
        }
    }
}

fn reader_thread(shared: Arc<Shared>) {
    // A panic while decoding hostile input must not end the reader: log and go on.
    supervised("mavlink-reader", Duration::from_millis(50), || reader_loop(&shared));
}

fn sender_thread(sh: Arc<Shared>) {
    // Restarted from a clean state (a heartbeat first, then the setpoint due): the stream of
    // zero or live setpoints goes on. It returns only once it has stopped the link.
    supervised("mavlink-sender", Duration::from_millis(10), || sender_loop(sh.clone()));
}

fn reader_loop(shared: &Shared) {
    let mut last_error_log: Option<Instant> = None;
    loop {
        match shared.tr.recv(&mut |header, msg| {
            bump(&shared.counters.received);
            handle_message(shared, header, &msg);
        }) {
            Ok(None) => {}
            Ok(Some(transport::PortChange::Lost(why))) => port_lost(shared, why),
            Ok(Some(transport::PortChange::Back)) => port_back(shared),
            // Once stopping, the peer may close its end after ours: not an error of the flight.
            Err(_) if shared.stop.load(Ordering::SeqCst) => std::thread::sleep(Duration::from_millis(100)),
            Err(e) => {
                bump(&shared.counters.recv_errors);
                if last_error_log.is_none_or(|t| t.elapsed() > Duration::from_secs(10)) {
                    tracing::warn!(error = %e, "MAVLink receive error");
                    last_error_log = Some(Instant::now());
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

/// The serial port went away: the autopilot counts as lost until a HEARTBEAT arrives through
/// the reopened port; the texts wait in the queue until then.
fn port_lost(shared: &Shared, why: String) {
    bump(&shared.counters.port_losses);
    let mut g = lock(&shared.desk);
    let ap = {
        let mut ap = lock(&shared.ap);
        ap.port_lost = true;
        *ap
    };
    let now = Instant::now();
    shared.journal(now, || LinkInput::PortLost { why: why.clone() });
    let Desk { sup, actions } = &mut *g;
    sup.port_lost(now, &why, actions);
    shared.execute(sup, &ap, now, actions);
}

/// The serial port is open again: HEARTBEAT and setpoints resume at once (zero until the
/// autopilot's next HEARTBEAT).
fn port_back(shared: &Shared) {
    let mut g = lock(&shared.desk);
    let ap = *lock(&shared.ap);
    let now = Instant::now();
    shared.journal(now, || LinkInput::PortBack);
    let Desk { sup, actions } = &mut *g;
    sup.port_back(now, &shared.params.address, actions);
    shared.execute(sup, &ap, now, actions);
    drop(g);
    shared.wake.notify_all();
}

fn handle_message(shared: &Shared, header: MavHeader, msg: &MavMessage) {
    if shared.journal.is_some() && journal::journals(msg) {
        // Under the desk, like every other input, so the journal has it in its place.
        let _desk = lock(&shared.desk);
        let now = Instant::now();
        apply_message(&mut lock(&shared.ap), shared.params.autopilot_system_id, header, msg, now);
        shared.journal(now, || LinkInput::Message { header, msg: msg.clone() });
    } else {
        apply_message(&mut lock(&shared.ap), shared.params.autopilot_system_id, header, msg, Instant::now());
    }
}

/// What one message from the autopilot changes in the link's view of it (`wanted_sysid`:
/// `link.autopilot_system_id`). Pure apart from `now`; the fuzzing harness calls it too.
fn apply_message(ap: &mut ApState, wanted_sysid: Option<u8>, header: MavHeader, msg: &MavMessage, now: Instant) {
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

/// The sender thread: the supervisor's turns ([`Supervisor::tick`]) when they are due, or
/// sooner on a proposal, a text, a port event or a stop; at the stop, the tail of zeros, the
/// transport drained, then the mark that [`LinkStopper::stop`] waits for.
fn sender_loop(sh: Arc<Shared>) {
    loop {
        let mut g = lock(&sh.desk);
        let ap = *lock(&sh.ap);
        let now = Instant::now();
        let Desk { sup, actions } = &mut *g;
        if sh.stop.load(Ordering::SeqCst) && !sup.stopping() {
            // From now on only zero goes out (`propose` and `frames_stalled` do nothing).
            sh.journal(now, || LinkInput::Stop);
            sup.stop();
        }
        let port_down = sh.tr.is_down();
        sh.journal(now, || LinkInput::Tick { port_down });
        let next = sup.tick(now, &ap, port_down, actions);
        sh.execute(sup, &ap, now, actions);
        let frame = sup.frame();
        match next {
            Next::Done(done) => {
                drop(g);
                if let Err(why) = sh.tr.finish(SHUTDOWN_DRAIN_MAX) {
                    tracing::warn!("MAVLink link not drained at the end: {why}");
                }
                sh.event(
                    sh.t0.elapsed().as_secs_f64(),
                    frame,
                    "shutdown",
                    format!(
                        "zero velocity sent for {} ms ({} setpoints), link stopped",
                        done.held.as_millis(),
                        done.setpoints
                    ),
                );
                sh.stopped.store(true, Ordering::SeqCst);
                return;
            }
            Next::At(deadline) => {
                let wait = deadline.saturating_duration_since(Instant::now());
                if wait.is_zero() {
                    continue;
                }
                if sup.stopping() {
                    // The tail's own schedule: proposals no longer wake it.
                    drop(g);
                    std::thread::sleep(wait);
                } else if !sh.stop.load(Ordering::SeqCst) {
                    let _ = sh.wake.wait_timeout(g, wait);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panicking_link_thread_body_is_restarted_until_it_returns() {
        let mut runs = 0;
        let restarts = supervised("test", Duration::ZERO, || {
            runs += 1;
            if runs <= 2 {
                panic!("deliberate panic {runs} (this test checks the restart)");
            }
        });
        assert_eq!((restarts, runs), (2, 3));
        assert_eq!(supervised("test", Duration::ZERO, || {}), 0);
    }

    // -- A fake autopilot over UDP or TCP, for the link-level tests below. ------------------

    use crate::failsafe::LostLeaderAction;
    use mavlink::dialects::common::{MavAutopilot, MavCmd, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};
    use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};

    const PX4_POSCTL: u32 = 3 << 16;
    const PX4_OFFBOARD: u32 = autopilot::PX4_MAIN_MODE_OFFBOARD << 16;
    const AP_LOITER: u32 = 5;
    const AP_ALT_HOLD: u32 = 2;
    const AP_GUIDED: u32 = autopilot::ARDUCOPTER_MODE_GUIDED;

    enum FakeTx {
        Udp(UdpSocket, Arc<Mutex<Option<SocketAddr>>>),
        Tcp(TcpStream),
    }

    /// Plays the autopilot: HEARTBEAT every 200 ms (armed, `mode`) and at once on a mode
    /// change; obeys `DO_SET_MODE` when `accept`; a reader thread logs every message with its
    /// arrival time, and for TCP when the stream ended.
    struct FakeAp {
        tx: FakeTx,
        px4: bool,
        mode: u32,
        accept: bool,
        last_hb: Option<Instant>,
        seen: usize,
        rx: Arc<Mutex<Vec<(Instant, MavMessage)>>>,
        closed: Arc<Mutex<Option<Instant>>>,
        stop: Arc<AtomicBool>,
        seq: u8,
    }

    impl FakeAp {
        fn new(tx: FakeTx, px4: bool, mode: u32) -> FakeAp {
            let rx = Arc::new(Mutex::new(Vec::new()));
            let closed = Arc::new(Mutex::new(None));
            let stop = Arc::new(AtomicBool::new(false));
            let (log, end, halt) = (rx.clone(), closed.clone(), stop.clone());
            match &tx {
                FakeTx::Udp(sock, peer) => {
                    let (sock, peer) = (sock.try_clone().unwrap(), peer.clone());
                    sock.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
                    std::thread::spawn(move || {
                        let mut buf = [0u8; 2048];
                        while !halt.load(Ordering::SeqCst) {
                            let Ok((n, from)) = sock.recv_from(&mut buf) else { continue };
                            *lock(&peer) = Some(from);
                            let t = Instant::now();
                            transport::decode_datagram(&buf[..n], None, &mut |_, m| lock(&log).push((t, m)));
                        }
                    });
                }
                FakeTx::Tcp(stream) => {
                    let mut r = mavlink::MavlinkReader::new(stream.try_clone().unwrap());
                    std::thread::spawn(move || loop {
                        match r.read_any_message::<MavMessage>() {
                            Ok((_, m)) => lock(&log).push((Instant::now(), m)),
                            Err(mavlink::error::MessageReadError::Parse(_)) => {}
                            Err(_) => {
                                *lock(&end) = Some(Instant::now());
                                return;
                            }
                        }
                    });
                }
            }
            FakeAp { tx, px4, mode, accept: true, last_hb: None, seen: 0, rx, closed, stop, seq: 0 }
        }

        fn udp(px4: bool, mode: u32) -> (FakeAp, String) {
            let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
            let address = format!("udpout:{}", sock.local_addr().unwrap());
            (FakeAp::new(FakeTx::Udp(sock, Arc::new(Mutex::new(None))), px4, mode), address)
        }

        fn send(&mut self, m: &MavMessage) {
            let mut b = Vec::new();
            let h = MavHeader { system_id: 7, component_id: 1, sequence: self.seq };
            self.seq = self.seq.wrapping_add(1);
            mavlink::write_versioned_msg(&mut b, mavlink::MavlinkVersion::V2, h, m).unwrap();
            match &mut self.tx {
                FakeTx::Udp(sock, peer) => {
                    if let Some(p) = *lock(peer) {
                        let _ = sock.send_to(&b, p);
                    }
                }
                FakeTx::Tcp(stream) => {
                    let _ = std::io::Write::write_all(stream, &b);
                }
            }
        }

        fn heartbeat(&mut self) {
            let autopilot =
                if self.px4 { MavAutopilot::MAV_AUTOPILOT_PX4 } else { MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA };
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: self.mode,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            self.send(&hb);
            self.last_hb = Some(Instant::now());
        }

        /// The pilot (or an accepted request) changes the mode: it shows at once.
        fn set_mode(&mut self, mode: u32) {
            self.mode = mode;
            self.heartbeat();
        }

        /// HEARTBEAT when due; obeys new mode requests.
        fn pump(&mut self) {
            if self.last_hb.is_none_or(|t| t.elapsed() >= Duration::from_millis(200)) {
                self.heartbeat();
            }
            let new: Vec<MavMessage> = lock(&self.rx)[self.seen..].iter().map(|(_, m)| m.clone()).collect();
            self.seen += new.len();
            for m in new {
                if let MavMessage::COMMAND_LONG(c) = m {
                    if c.command == MavCmd::MAV_CMD_DO_SET_MODE && self.accept {
                        let want =
                            if self.px4 { (c.param2 as u32) << 16 | (c.param3 as u32) << 24 } else { c.param2 as u32 };
                        self.set_mode(want);
                    }
                }
            }
        }

        /// Setpoints received since `t0`: arrival time and velocity.
        fn setpoints(&self, t0: Instant) -> Vec<(Instant, [f32; 3])> {
            lock(&self.rx)
                .iter()
                .filter_map(|(t, m)| match m {
                    MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) if *t >= t0 => Some((*t, [s.vx, s.vy, s.vz])),
                    _ => None,
                })
                .collect()
        }

        /// `DO_SET_MODE` requests received.
        fn mode_requests(&self) -> usize {
            lock(&self.rx)
                .iter()
                .filter(|(_, m)| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE))
                .count()
        }
    }

    impl Drop for FakeAp {
        fn drop(&mut self) {
            self.stop.store(true, Ordering::SeqCst);
        }
    }

    fn test_link(address: &str, engage: bool) -> Link {
        let cfg = LinkConfig {
            address: address.into(),
            engage_stream_s: 0.3,
            engage_retry_s: 0.2,
            engage_max_attempts: 5,
            ..LinkConfig::default()
        };
        let params = cfg.validate(Path::new("/")).unwrap();
        let failsafe = FailsafeSettings {
            // Well above the 20 ms frame period: a loaded CI machine can pause the test's
            // frame loop for 100 ms, and a stale zero there is correct but not under test.
            frame_timeout_s: 0.5,
            autopilot_timeout_s: 5.0,
            lost_leader_timeout_s: 3.0,
            lost_leader_action: LostLeaderAction::Hover,
        };
        Link::open(&params, LinkOptions { engage, failsafe, max_speed_mps: 0.2 }, None).unwrap()
    }

    /// Frames at 50 Hz, each proposing 0.1 m/s forward with the leader tracked, for `dur`,
    /// while the fake autopilot runs; returns the next frame index.
    fn fly_for(link: &Link, ap: &mut FakeAp, mut frame: u64, dur: Duration) -> u64 {
        let t0 = Instant::now();
        while t0.elapsed() < dur {
            link.propose(Proposal {
                frame,
                t_s: frame as f64 * 0.02,
                cmd_body_mps: [0.1, 0.0, 0.0],
                leader_body_m: Some([3.0, 0.0, 0.0]),
                track: TrackInput::Tracking,
            });
            frame += 1;
            ap.pump();
            std::thread::sleep(Duration::from_millis(20));
        }
        frame
    }

    fn nonzero(sps: &[(Instant, [f32; 3])]) -> usize {
        sps.iter().filter(|(_, v)| *v != [0.0; 3]).count()
    }

    /// Streams frames from frame 0 until the fake autopilot has seen a mode request (at most
    /// 5 s); returns the next frame index.
    fn fly_until_mode_requested(link: &Link, ap: &mut FakeAp) -> u64 {
        let (mut k, t0) = (0, Instant::now());
        while ap.mode_requests() == 0 {
            assert!(t0.elapsed() < Duration::from_secs(5), "no mode request");
            k = fly_for(link, ap, k, Duration::from_millis(50));
        }
        k
    }

    /// Issue 14.8.4: with `--engage` the mode is requested until it is confirmed; once the pilot
    /// leaves it, it is never requested again, and the setpoints stay zero; when the pilot
    /// selects it again, the non-zero commands resume (still without a request).
    fn engage_then_pilot_leaves_and_comes_back(px4: bool) {
        let (pilot, control) = if px4 { (PX4_POSCTL, PX4_OFFBOARD) } else { (AP_LOITER, AP_GUIDED) };
        let (mut ap, address) = FakeAp::udp(px4, pilot);
        let link = test_link(&address, true);
        let mut k = fly_until_mode_requested(&link, &mut ap);
        k = fly_for(&link, &mut ap, k, Duration::from_millis(600));
        assert_eq!(ap.mode, control, "the request was obeyed");
        let engaged = ap.setpoints(Instant::now() - Duration::from_millis(300));
        assert!(!engaged.is_empty() && nonzero(&engaged) == engaged.len(), "following once engaged: {engaged:?}");
        assert_eq!(ap.mode_requests(), 1);

        // The pilot leaves: zero, and no request however long it stays away (many retry periods).
        ap.set_mode(pilot);
        let left = Instant::now();
        k = fly_for(&link, &mut ap, k, Duration::from_millis(1500));
        let away = ap.setpoints(left + Duration::from_millis(100));
        assert!(
            away.len() > 30 && nonzero(&away) == 0,
            "{} non-zero of {} after the pilot left",
            nonzero(&away),
            away.len()
        );
        assert_eq!(ap.mode_requests(), 1, "a mode request after the pilot left the mode");
        assert_eq!(ap.mode, pilot, "the pilot's mode stands");

        // The pilot selects the mode again: the commands resume, still without a request.
        ap.set_mode(control);
        let back = Instant::now();
        fly_for(&link, &mut ap, k, Duration::from_millis(800));
        let again = ap.setpoints(back + Duration::from_millis(100));
        assert!(
            again.len() > 15 && nonzero(&again) == again.len(),
            "{} non-zero of {} after the pilot came back",
            nonzero(&again),
            again.len()
        );
        assert_eq!(ap.mode_requests(), 1);
        let s = link.stats();
        assert_eq!(s.recv_errors, 0, "{s:?}");
    }

    #[test]
    fn engage_px4_never_requests_offboard_again_after_the_pilot_leaves_and_follows_when_the_pilot_selects_it() {
        engage_then_pilot_leaves_and_comes_back(true);
    }

    #[test]
    fn engage_ardupilot_never_requests_guided_again_after_the_pilot_leaves_and_follows_when_the_pilot_selects_it() {
        engage_then_pilot_leaves_and_comes_back(false);
    }

    /// Issue 14.8.4: a pilot who picks another mode while the requests are still unanswered
    /// cancels them for good; selecting GUIDED later is followed, leaving it again is not
    /// answered with a request.
    #[test]
    fn engage_cancelled_by_the_pilot_is_never_retried_and_the_pilot_can_still_select_the_mode() {
        let (mut ap, address) = FakeAp::udp(false, AP_LOITER);
        ap.accept = false;
        let link = test_link(&address, true);
        let t0 = Instant::now();
        let mut k = fly_until_mode_requested(&link, &mut ap);
        ap.set_mode(AP_ALT_HOLD);
        k = fly_for(&link, &mut ap, k, Duration::from_millis(200));
        let cancelled = ap.mode_requests();
        assert!(cancelled <= 2, "{cancelled} requests");
        k = fly_for(&link, &mut ap, k, Duration::from_millis(1500));
        assert_eq!(ap.mode_requests(), cancelled, "requests after the pilot changed mode");
        assert_eq!(nonzero(&ap.setpoints(t0)), 0, "never in control so far");

        ap.set_mode(AP_GUIDED);
        let back = Instant::now();
        k = fly_for(&link, &mut ap, k, Duration::from_millis(600));
        let again = ap.setpoints(back + Duration::from_millis(100));
        assert!(again.len() > 10 && nonzero(&again) == again.len(), "{} non-zero of {}", nonzero(&again), again.len());
        ap.set_mode(AP_LOITER);
        fly_for(&link, &mut ap, k, Duration::from_millis(1000));
        assert_eq!(ap.mode_requests(), cancelled);
    }

    /// Checks the end of a flight from the autopilot's side: after the last non-zero setpoint
    /// only zero, for at least `SHUTDOWN_ZERO_S` less a margin, and `shutdown` waited for it.
    fn assert_zero_tail(ap: &FakeAp, t_stop: Instant, shutdown_took: Duration) -> (Instant, Instant) {
        let sps = ap.setpoints(t_stop - Duration::from_secs(1));
        assert!(nonzero(&sps) > 10, "following before the stop: {sps:?}");
        let first_zero = sps.iter().position(|(t, v)| *t >= t_stop && *v == [0.0; 3]).expect("a zero after the stop");
        let tail = &sps[first_zero..];
        assert_eq!(nonzero(tail), 0, "non-zero after the first zero of the stop: {tail:?}");
        let span = tail.last().unwrap().0 - tail[0].0;
        assert!(span >= SHUTDOWN_ZERO_S - Duration::from_millis(50), "zeros for {span:?}: {tail:?}");
        assert!(tail.len() >= 5, "{} zeros", tail.len());
        assert!(shutdown_took >= SHUTDOWN_ZERO_S, "shutdown took {shutdown_took:?}");
        assert!(shutdown_took < STOP_WAIT, "shutdown took {shutdown_took:?}");
        (tail[0].0, tail.last().unwrap().0)
    }

    /// Issue 14.8.2: stopping streams zero for SHUTDOWN_ZERO_S, nothing non-zero after it.
    #[test]
    fn shutdown_streams_zero_for_the_tail_over_udp() {
        let (mut ap, address) = FakeAp::udp(true, PX4_OFFBOARD);
        let mut link = test_link(&address, false);
        fly_for(&link, &mut ap, 0, Duration::from_millis(800));
        let t_stop = Instant::now();
        link.shutdown();
        let took = t_stop.elapsed();
        std::thread::sleep(Duration::from_millis(50));
        assert_zero_tail(&ap, t_stop, took);
    }

    /// Issue 14.8.2 and 14.8.3 over TCP: no receive errors while the autopilot is silent
    /// (reads time out every 100 ms), and at the stop the zeros stream for SHUTDOWN_ZERO_S and
    /// all arrive before the end of the stream (the sending half is closed after the drain).
    #[test]
    fn tcp_read_timeouts_are_not_errors_and_shutdown_drains_the_zero_tail_before_closing() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = format!("tcpout:{}", listener.local_addr().unwrap());
        let opener = std::thread::spawn(move || test_link(&address, false));
        let (stream, _) = listener.accept().unwrap();
        let mut link = opener.join().unwrap();
        let mut ap = FakeAp::new(FakeTx::Tcp(stream), true, PX4_OFFBOARD);
        ap.heartbeat();
        // Silence (no HEARTBEAT) for 0.6 s: six read timeouts, no receive error.
        std::thread::sleep(Duration::from_millis(600));
        assert_eq!(link.stats().recv_errors, 0, "{:?}", link.stats());
        assert!(link.stats().received >= 1);
        fly_for(&link, &mut ap, 0, Duration::from_millis(800));
        let t_stop = Instant::now();
        link.shutdown();
        let took = t_stop.elapsed();
        let t = Instant::now();
        while lock(&ap.closed).is_none() {
            assert!(t.elapsed() < Duration::from_secs(2), "the stream did not end");
            std::thread::sleep(Duration::from_millis(5));
        }
        let (_, last) = assert_zero_tail(&ap, t_stop, took);
        assert!(lock(&ap.closed).unwrap() >= last);
        assert_eq!(link.stats().recv_errors, 0, "{:?}", link.stats());
    }

    #[test]
    fn config_defaults_validate() {
        let c: LinkConfig = toml::from_str("").unwrap();
        let p = c.validate(Path::new("/")).unwrap();
        assert_eq!(p.address, "serial:/dev/ttyACM0:921600");
        assert!((p.keepalive_period_s - 0.05).abs() < 1e-12);
        assert!(p.signing.is_none());
        assert!(toml::from_str::<LinkConfig>("nope = 1").is_err());
    }

    #[test]
    fn config_errors_name_the_key() {
        for (k, v) in [
            ("keepalive_rate_hz", "5.0"),
            ("keepalive_rate_hz", "nan"),
            ("system_id", "0"),
            ("yaw_rate_gain_per_s", "-1.0"),
            ("engage_max_attempts", "0"),
            ("signing_key_file", "\"/nonexistent/key\""),
        ] {
            let c: LinkConfig = toml::from_str(&format!("{k} = {v}")).unwrap();
            let e = c.validate(Path::new("/")).unwrap_err().to_string();
            assert!(e.contains(&format!("link.{k}")), "{k}: {e}");
        }
    }

    #[test]
    fn signing_keys_raw_or_hex() {
        let dir = tempfile::tempdir().unwrap();
        let raw = dir.path().join("raw.key");
        std::fs::write(&raw, [7u8; 32]).unwrap();
        assert_eq!(load_signing_key(&raw).unwrap(), [7u8; 32]);
        let hex = dir.path().join("hex.key");
        std::fs::write(&hex, format!("{}\n", "0a".repeat(32))).unwrap();
        assert_eq!(load_signing_key(&hex).unwrap(), [10u8; 32]);
        let bad = dir.path().join("bad.key");
        std::fs::write(&bad, "short").unwrap();
        assert!(load_signing_key(&bad).is_err());
        let c = LinkConfig { signing_key_file: "hex.key".into(), ..Default::default() };
        assert_eq!(c.validate(dir.path()).unwrap().signing.unwrap().key, [10u8; 32]);
    }

    /// Issue 7 (hardening): a key file that never ends (a device) or is huge is refused at once.
    #[test]
    fn issue7_an_endless_or_huge_key_file_is_refused_without_reading_it_all() {
        let e = load_signing_key(Path::new("/dev/zero")).unwrap_err();
        assert!(e.contains("not a signing key") && e.contains("4096 bytes"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.key");
        std::fs::write(&big, vec![b'a'; 1 << 20]).unwrap();
        assert!(load_signing_key(&big).unwrap_err().contains("4096 bytes"));
    }
}
