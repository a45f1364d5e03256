//! The MAVLink link to the autopilot: one transport (serial, UDP, TCP, a `file:` capture or an
//! in-memory pair, all one [`transport::Transport`] trait; see [`transport`]), a reader thread
//! and a sender thread.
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
mod settings;
mod state;
pub mod supervisor;
pub mod transport;

use crate::civil::lock;
use crate::failsafe::FailsafeSettings;
use journal::LinkInput;
use mavlink::dialects::common::{MavMessage, MavSeverity};
use mavlink::MavHeader;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use supervisor::{Action, Level, Next, Sent, Supervisor};

pub use settings::{load_signing_key, LinkConfig, LinkParams, SigningKey};
pub use state::ApState;
use state::{apply_message, view_of};
pub use state::{Attitude, AutopilotView, EventSink, LinkEvent, Proposal};
pub use supervisor::SHUTDOWN_ZERO_S;
/// The longest the stopping link waits for the transport to drain (TCP: the peer's
/// acknowledgement of the last bytes) before it gives up and closes anyway.
pub const SHUTDOWN_DRAIN_MAX: Duration = Duration::from_millis(500);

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

/// The supervisor and the buffer its actions go through (kept, so that a frame's setpoint
/// allocates nothing).
struct Desk {
    sup: Supervisor,
    actions: Vec<Action>,
    /// While the sender waits on `wake`: when its wait ends. A proposal wakes it only when
    /// something falls due before that (a futex wake per frame costs the frame thread 3-6 us).
    sender_waits_until: Option<Instant>,
}

struct Shared {
    tr: Box<dyn transport::Transport>,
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
        let tr = params.open_transport().map_err(|error| LinkError::Open {
            hint: if address.starts_with("serial:") {
                " (is the autopilot plugged in, and the port and baud rate right? \
                 `--link udpout:127.0.0.1:14540` talks to a simulator)"
            } else {
                ""
            },
            address: address.clone(),
            error,
        })?;
        Self::start(tr, params, opts, events, journaled)
    }

    /// Starts the link's threads on a transport opened elsewhere: an in-memory pair
    /// ([`transport::MemoryTransport`]) in tests, or any [`transport::Transport`].
    pub fn open_on(
        tr: Box<dyn transport::Transport>,
        params: &LinkParams,
        opts: LinkOptions,
        events: Option<EventSink>,
    ) -> Result<Link, LinkError> {
        Self::start(tr, params, opts, events, false)
    }

    fn start(
        tr: Box<dyn transport::Transport>,
        params: &LinkParams,
        opts: LinkOptions,
        events: Option<EventSink>,
        journaled: bool,
    ) -> Result<Link, LinkError> {
        let address = params.address.clone();
        let t0 = Instant::now();
        let shared = Arc::new(Shared {
            tr,
            ap: Mutex::new(ApState::unknown()),
            desk: Mutex::new(Desk {
                sup: Supervisor::new(params, opts, t0),
                actions: Vec::with_capacity(32),
                sender_waits_until: None,
            }),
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
        let Desk { sup, actions, sender_waits_until } = &mut *g;
        sup.propose(now, &ap, p, actions);
        sh.execute(sup, &ap, now, actions);
        let wake = sender_waits_until.is_none_or(|until| sup.next_due(now) < until);
        drop(g);
        if wake {
            sh.wake.notify_one();
        }
    }

    /// Tells the link that frames stopped (camera lost, input ended): zero goes out now, not
    /// a frame timeout later.
    pub fn frames_stalled(&self) {
        let sh = &self.shared;
        let mut g = lock(&sh.desk);
        let ap = *lock(&sh.ap);
        let now = Instant::now();
        sh.journal(now, || LinkInput::Stalled);
        let Desk { sup, actions, .. } = &mut *g;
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
        let Desk { sup, actions, .. } = &mut *g;
        sup.say(severity, text, actions);
        self.execute(sup, &ap, now, actions);
        drop(g);
        self.wake.notify_one();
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
    let Desk { sup, actions, .. } = &mut *g;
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
    let Desk { sup, actions, .. } = &mut *g;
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

/// The sender thread: the supervisor's turns ([`Supervisor::tick`]) when they are due, or
/// sooner on a proposal, a text, a port event or a stop; at the stop, the tail of zeros, the
/// transport drained, then the mark that [`LinkStopper::stop`] waits for.
fn sender_loop(sh: Arc<Shared>) {
    loop {
        let mut g = lock(&sh.desk);
        let ap = *lock(&sh.ap);
        let now = Instant::now();
        let Desk { sup, actions, .. } = &mut *g;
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
                    g.sender_waits_until = Some(deadline);
                    let (mut g, _) = sh.wake.wait_timeout(g, wait).unwrap_or_else(|e| e.into_inner());
                    g.sender_waits_until = None;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::failsafe::TrackInput;
    use std::path::Path;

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
        /// The far end of an in-memory pair ([`transport::MemoryTransport`]).
        Memory(Arc<transport::MemoryTransport>),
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
                FakeTx::Memory(end) => {
                    let end = end.clone();
                    std::thread::spawn(move || {
                        use transport::Transport as _;
                        while !halt.load(Ordering::SeqCst) {
                            let _ = end.recv(&mut |_, m| lock(&log).push((Instant::now(), m)));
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

        /// An autopilot on the far end of an in-memory pair, and the link's end (for
        /// [`test_link_on`]).
        fn memory(px4: bool, mode: u32) -> (FakeAp, transport::MemoryTransport) {
            let (link_end, ap_end) = transport::MemoryTransport::pair();
            (FakeAp::new(FakeTx::Memory(Arc::new(ap_end)), px4, mode), link_end)
        }

        fn send(&mut self, m: &MavMessage) {
            let mut b = Vec::new();
            let h = MavHeader { system_id: 7, component_id: 1, sequence: self.seq };
            self.seq = self.seq.wrapping_add(1);
            mavlink::write_versioned_msg(&mut b, mavlink::MavlinkVersion::V2, h, m).unwrap();
            match &mut self.tx {
                FakeTx::Memory(end) => {
                    use transport::Transport as _;
                    let _ = end.send(&h, m);
                }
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
        let (params, opts) = test_params(address, engage);
        Link::open(&params, opts, None).unwrap()
    }

    /// [`test_link`] on an in-memory transport.
    fn test_link_on(tr: transport::MemoryTransport, engage: bool) -> Link {
        let (params, opts) = test_params("memory:", engage);
        Link::open_on(Box::new(tr), &params, opts, None).unwrap()
    }

    fn test_params(address: &str, engage: bool) -> (LinkParams, LinkOptions) {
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
        (params, LinkOptions { engage, failsafe, max_speed_mps: 0.2 })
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
        let (mut ap, link_end) = FakeAp::memory(px4, pilot);
        let link = test_link_on(link_end, true);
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

    /// A port unplugged mid-flight (the in-memory pair's end, as a USB cable pulled): the link
    /// counts the loss once, sends nothing while it is gone, the autopilot counts as lost and the
    /// setpoints are zero once it is back, until the autopilot's next HEARTBEAT, after which it
    /// follows again; no receive errors.
    #[test]
    fn a_port_unplugged_mid_flight_stops_everything_then_resumes_following() {
        let (mut ap, link_end) = FakeAp::memory(false, AP_GUIDED);
        let link_end = Arc::new(link_end);
        let (params, opts) = test_params("memory:", false);
        let link = Link::open_on(Box::new(link_end.clone()), &params, opts, None).unwrap();
        let mut k = fly_for(&link, &mut ap, 0, Duration::from_millis(500));
        let before = ap.setpoints(Instant::now() - Duration::from_millis(200));
        assert!(!before.is_empty() && nonzero(&before) == before.len(), "following: {before:?}");

        link_end.set_down(true);
        let unplugged = Instant::now();
        k = fly_for(&link, &mut ap, k, Duration::from_millis(600));
        let during = lock(&ap.rx).iter().filter(|(t, _)| *t > unplugged + Duration::from_millis(50)).count();
        assert_eq!(during, 0, "{during} messages went out through a port that is gone");
        assert_eq!(link.stats().port_losses, 1);

        link_end.set_down(false);
        let plugged = Instant::now();
        fly_for(&link, &mut ap, k, Duration::from_millis(800));
        let after = ap.setpoints(plugged);
        assert!(after.len() > 10, "setpoints resume: {}", after.len());
        assert_eq!(after[0].1, [0.0; 3], "zero first, until a new HEARTBEAT");
        assert!(nonzero(&after[after.len() - 5..]) == 5, "following again: {after:?}");
        assert_eq!(link.stats().recv_errors, 0, "{:?}", link.stats());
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
        let (mut ap, link_end) = FakeAp::memory(false, AP_LOITER);
        ap.accept = false;
        let link = test_link_on(link_end, true);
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
}
