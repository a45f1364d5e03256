//! A minimal `sd_notify`: the service manager protocol of `Type=notify` units, with no
//! dependency on libsystemd.
//!
//! systemd passes `$NOTIFY_SOCKET` (a filesystem path, or an abstract socket name written with a
//! leading `@`) and, when the unit has `WatchdogSec=`, `$WATCHDOG_USEC` (and `$WATCHDOG_PID`,
//! the process the watchdog is meant for). A notification is one datagram of `KEY=VALUE` lines
//! sent to that socket. Outside systemd (a terminal, the tests, the simulator) the variables are
//! absent and every call here is a no-op that returns `Ok(false)`.
//!
//! The flight binary uses it so that a hung loop is restarted:
//! - [`ready`] once the model is loaded and the source and link are open (`READY=1`);
//! - [`Watchdog::tick`] from every turn of the frame loop: it sends `WATCHDOG=1` at most every
//!   [`watchdog_interval`] (half of `WatchdogSec=`, as sd_watchdog_enabled(3) advises), so a
//!   loop that stops turning for longer than `WatchdogSec=` is killed with SIGABRT and restarted;
//! - [`stopping`] when it begins to shut down, [`status`] for the line `systemctl status` shows.
//!
//! Errors sending are returned, never panicked on; the caller logs them once and flies on.

use std::io;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// Where notifications go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NotifyAddr {
    /// A socket file (`/run/systemd/notify`).
    Path(PathBuf),
    /// A Linux abstract socket (`@name` in `$NOTIFY_SOCKET`, stored without the `@`).
    Abstract(Vec<u8>),
}

impl NotifyAddr {
    /// Parses a `$NOTIFY_SOCKET` value; `None` for an empty or unusable value.
    pub fn parse(value: &str) -> Option<NotifyAddr> {
        if let Some(name) = value.strip_prefix('@') {
            return (!name.is_empty()).then(|| NotifyAddr::Abstract(name.as_bytes().to_vec()));
        }
        // systemd only ever passes absolute paths (or, in newer versions, vsock: addresses,
        // which a flight computer does not use).
        value.starts_with('/').then(|| NotifyAddr::Path(PathBuf::from(value)))
    }
}

/// A notifier bound to one `$NOTIFY_SOCKET`.
#[derive(Debug)]
pub struct Notifier {
    addr: NotifyAddr,
    sock: UnixDatagram,
    watchdog: Option<Duration>,
}

impl Notifier {
    /// A notifier for `addr`; `watchdog` is the unit's `WatchdogSec=` if it has one.
    pub fn new(addr: NotifyAddr, watchdog: Option<Duration>) -> io::Result<Notifier> {
        Ok(Notifier { addr, sock: UnixDatagram::unbound()?, watchdog })
    }

    /// From the values of `$NOTIFY_SOCKET`, `$WATCHDOG_USEC` and `$WATCHDOG_PID` (`None` =
    /// unset), for process `pid`. `None` when there is no usable socket.
    pub fn from_vars(
        notify_socket: Option<&str>,
        watchdog_usec: Option<&str>,
        watchdog_pid: Option<&str>,
        pid: u32,
    ) -> Option<Notifier> {
        let addr = NotifyAddr::parse(notify_socket?.trim())?;
        let watchdog = watchdog_timeout_from(watchdog_usec, watchdog_pid, pid);
        match Notifier::new(addr, watchdog) {
            Ok(n) => Some(n),
            Err(e) => {
                tracing::warn!(error = %e, "sd_notify: cannot create a socket; no notifications");
                None
            }
        }
    }

    /// From this process's environment.
    pub fn from_env() -> Option<Notifier> {
        let var = |k: &str| std::env::var(k).ok();
        Notifier::from_vars(
            var("NOTIFY_SOCKET").as_deref(),
            var("WATCHDOG_USEC").as_deref(),
            var("WATCHDOG_PID").as_deref(),
            std::process::id(),
        )
    }

    /// Sends one notification (`KEY=VALUE` lines).
    pub fn notify(&self, state: &str) -> io::Result<()> {
        let sent = match &self.addr {
            NotifyAddr::Path(p) => self.sock.send_to(state.as_bytes(), p)?,
            NotifyAddr::Abstract(name) => {
                use std::os::linux::net::SocketAddrExt;
                let a = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
                self.sock.send_to_addr(state.as_bytes(), &a)?
            }
        };
        if sent != state.len() {
            return Err(io::Error::new(io::ErrorKind::WriteZero, "short notification datagram"));
        }
        Ok(())
    }

    /// The unit's watchdog timeout (`WatchdogSec=`), if it has one for this process.
    pub fn watchdog_timeout(&self) -> Option<Duration> {
        self.watchdog
    }
}

/// `$WATCHDOG_USEC` as a duration, if set, positive, and (when `$WATCHDOG_PID` is set) meant
/// for `pid`.
pub fn watchdog_timeout_from(watchdog_usec: Option<&str>, watchdog_pid: Option<&str>, pid: u32) -> Option<Duration> {
    if let Some(p) = watchdog_pid.map(str::trim).filter(|p| !p.is_empty()) {
        if p.parse::<u32>().ok() != Some(pid) {
            return None;
        }
    }
    let us: u64 = watchdog_usec?.trim().parse().ok()?;
    (us > 0).then(|| Duration::from_micros(us))
}

static GLOBAL: OnceLock<Option<Notifier>> = OnceLock::new();

/// The process's notifier, from the environment at the first call.
pub fn global() -> Option<&'static Notifier> {
    GLOBAL.get_or_init(Notifier::from_env).as_ref()
}

fn send(state: &str) -> io::Result<bool> {
    match global() {
        Some(n) => n.notify(state).map(|()| true),
        None => Ok(false),
    }
}

/// `READY=1`: start-up is done (the unit leaves "activating"). `Ok(false)` outside systemd.
pub fn ready() -> io::Result<bool> {
    send("READY=1")
}

/// `WATCHDOG=1`: the loop is alive. Prefer [`Watchdog::tick`], which rate-limits it.
pub fn watchdog() -> io::Result<bool> {
    send("WATCHDOG=1")
}

/// `STOPPING=1`: shutting down (zero velocity going out, recorder flushing).
pub fn stopping() -> io::Result<bool> {
    send("STOPPING=1")
}

/// `STATUS=...`: the one-line status `systemctl status follower` shows. Newlines are replaced
/// by spaces (a newline would start another assignment).
pub fn status(text: &str) -> io::Result<bool> {
    send(&format!("STATUS={}", text.replace(['\n', '\r'], " ")))
}

/// The unit's `WatchdogSec=` for this process, if any.
pub fn watchdog_timeout() -> Option<Duration> {
    global().and_then(Notifier::watchdog_timeout)
}

/// How often to send `WATCHDOG=1`: half of `WatchdogSec=`; `None` without a watchdog.
pub fn watchdog_interval() -> Option<Duration> {
    watchdog_timeout().map(|t| t / 2)
}

/// Rate-limited watchdog pings for a loop: call [`Watchdog::tick`] every turn; it sends
/// `WATCHDOG=1` when half the timeout has passed since the last ping, and costs a clock read
/// otherwise. Without a watchdog it does nothing.
#[derive(Debug)]
pub struct Watchdog {
    notifier: Option<&'static Notifier>,
    every: Option<Duration>,
    last: Option<Instant>,
    failed: bool,
}

impl Watchdog {
    /// From the process's environment.
    pub fn from_env() -> Watchdog {
        let notifier = global();
        Watchdog::with(notifier, notifier.and_then(Notifier::watchdog_timeout))
    }

    /// With a given notifier and timeout (for tests).
    pub fn with(notifier: Option<&'static Notifier>, timeout: Option<Duration>) -> Watchdog {
        Watchdog { notifier, every: timeout.map(|t| t / 2), last: None, failed: false }
    }

    /// True when the unit has a watchdog.
    pub fn enabled(&self) -> bool {
        self.notifier.is_some() && self.every.is_some()
    }

    /// Sends `WATCHDOG=1` if it is due; returns whether it sent. A send error is logged once.
    pub fn tick(&mut self) -> bool {
        let (Some(n), Some(every)) = (self.notifier, self.every) else { return false };
        let now = Instant::now();
        if self.last.is_some_and(|t| now.duration_since(t) < every) {
            return false;
        }
        self.last = Some(now);
        match n.notify("WATCHDOG=1") {
            Ok(()) => true,
            Err(e) => {
                if !self.failed {
                    tracing::warn!(error = %e, "sd_notify: WATCHDOG=1 failed; systemd may restart the service");
                    self.failed = true;
                }
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recv(l: &UnixDatagram) -> String {
        let mut buf = [0u8; 512];
        l.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let n = l.recv(&mut buf).expect("a notification arrives");
        String::from_utf8(buf[..n].to_vec()).unwrap()
    }

    #[test]
    fn parses_paths_and_abstract_names() {
        assert_eq!(NotifyAddr::parse("/run/systemd/notify"), Some(NotifyAddr::Path("/run/systemd/notify".into())));
        assert_eq!(
            NotifyAddr::parse("@/org/freedesktop/systemd1/notify/123"),
            Some(NotifyAddr::Abstract(b"/org/freedesktop/systemd1/notify/123".to_vec()))
        );
        assert_eq!(NotifyAddr::parse(""), None);
        assert_eq!(NotifyAddr::parse("@"), None);
        assert_eq!(NotifyAddr::parse("relative/sock"), None);
    }

    #[test]
    fn absent_variables_mean_no_notifier() {
        assert!(Notifier::from_vars(None, Some("5000000"), None, 1).is_none());
        assert!(Notifier::from_vars(Some(""), None, None, 1).is_none());
    }

    #[test]
    fn watchdog_usec_and_pid() {
        assert_eq!(watchdog_timeout_from(Some("5000000"), None, 42), Some(Duration::from_secs(5)));
        assert_eq!(watchdog_timeout_from(Some("5000000"), Some("42"), 42), Some(Duration::from_secs(5)));
        assert_eq!(watchdog_timeout_from(Some("5000000"), Some("43"), 42), None, "meant for another process");
        assert_eq!(watchdog_timeout_from(Some("0"), None, 42), None);
        assert_eq!(watchdog_timeout_from(Some("five"), None, 42), None);
        assert_eq!(watchdog_timeout_from(None, None, 42), None);
    }

    #[test]
    fn sends_to_a_socket_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let listener = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::from_vars(Some(path.to_str().unwrap()), Some("4000000"), None, std::process::id()).unwrap();
        assert_eq!(n.watchdog_timeout(), Some(Duration::from_secs(4)));
        n.notify("READY=1").unwrap();
        assert_eq!(recv(&listener), "READY=1");
        n.notify("STATUS=flying").unwrap();
        assert_eq!(recv(&listener), "STATUS=flying");
    }

    #[test]
    fn sends_to_an_abstract_socket() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("follower-sdnotify-test-{}", std::process::id());
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let listener = UnixDatagram::bind_addr(&addr).unwrap();
        let n = Notifier::from_vars(Some(&format!("@{name}")), None, None, 1).unwrap();
        assert_eq!(n.watchdog_timeout(), None);
        n.notify("STOPPING=1").unwrap();
        assert_eq!(recv(&listener), "STOPPING=1");
    }

    #[test]
    fn a_missing_socket_is_an_error_not_a_panic() {
        let n = Notifier::from_vars(Some("/nonexistent/follower/notify"), None, None, 1).unwrap();
        assert!(n.notify("READY=1").is_err());
    }

    #[test]
    fn watchdog_ticks_at_half_the_timeout() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let listener = UnixDatagram::bind(&path).unwrap();
        let n: &'static Notifier =
            Box::leak(Box::new(Notifier::from_vars(Some(path.to_str().unwrap()), None, None, 1).unwrap()));
        let mut w = Watchdog::with(Some(n), Some(Duration::from_millis(200)));
        assert!(w.enabled());
        assert!(w.tick(), "the first tick pings");
        assert_eq!(recv(&listener), "WATCHDOG=1");
        assert!(!w.tick(), "not again within 100 ms");
        std::thread::sleep(Duration::from_millis(120));
        assert!(w.tick(), "due again after half the timeout");
        assert_eq!(recv(&listener), "WATCHDOG=1");
        // No other datagram was sent.
        listener.set_nonblocking(true).unwrap();
        let mut buf = [0u8; 64];
        assert!(listener.recv(&mut buf).is_err());
    }

    #[test]
    fn without_a_watchdog_ticks_do_nothing() {
        let mut w = Watchdog::with(None, Some(Duration::from_secs(1)));
        assert!(!w.enabled());
        assert!(!w.tick());
    }
}
