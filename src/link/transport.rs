//! The byte transports under the link.
//!
//! - TCP (`tcpout:`, `tcpin:`): here ([`TcpTransport`]), a byte stream through the `mavlink`
//!   crate's frame reader (which resynchronises after garbage) and encoder, so that the end of
//!   a flight can drain the socket before it closes ([`Transport::finish`]). Reads time out
//!   every 100 ms, as the crate's TCP connection does; a timeout is not an error.
//! - Serial: here ([`SerialTransport`]), on the `serialport` crate with the crate's frame
//!   decoder and encoder, because a serial port can go away and come back: a USB cable pulled
//!   and plugged again, or the far end of a pseudo-terminal closed and reopened on the same
//!   path. (The crate's serial connection retries every read error inside `recv`, so a vanished
//!   port would spin there for ever.) A read that fails (EOF, hang-up, EIO, ENXIO, ENODEV, ...),
//!   a write that fails other than by a timeout, or the path vanishing or naming another device
//!   (checked every [`SERIAL_PATH_CHECK`]) closes the port; [`Transport::recv`] then reopens it
//!   with back-off ([`SERIAL_REOPEN_MIN`] doubling to [`SERIAL_REOPEN_MAX`], returning within
//!   100 ms each call meanwhile) and reports both changes ([`PortChange`]). While it is gone,
//!   [`Transport::send`] sends nothing and says so ([`SendError::PortDown`]). Reads time out
//!   every 100 ms, so the reader thread never spins and notices changes promptly.
//! - UDP (`udpin:`, `udpout:`, `udpbcast:`): datagram-aware, here. The crate reads UDP as one
//!   byte stream, so a datagram of garbage that looks like the start of a long frame makes
//!   the decoder wait for up to 280 bytes of the next datagrams, which at 1 Hz of HEARTBEAT
//!   alone hides the autopilot for many seconds. Here each datagram is decoded on its own
//!   (a MAVLink frame never spans datagrams): garbage costs only its own datagram. Sending
//!   and signing use the crate's encoder, receiving its raw frame types, CRC and signature
//!   check, framed per datagram on the stack ([`decode_datagram`]).
//!
//! - `file:` (reading a capture): the `mavlink` crate's connection ([`StreamTransport`]).
//! - An in-memory pair ([`MemoryTransport`]) for tests: the same encoder and datagram decoder,
//!   and a port that can be unplugged.
//!
//! All of them are one [`Transport`] trait, which is all the link and `follower check` use.
//!
//! A read that only timed out without data (`read_error`) is "nothing yet", on every
//! transport: only real failures (EOF, reset, ...) reach the reader thread as errors, which
//! it counts and logs.
//!
//! Addresses follow `mavlink::connect`: `udpin:ADDR:PORT` listens and answers whoever sent
//! last; `udpout:ADDR:PORT` sends there from an ephemeral port and accepts replies from any
//! address; `udpbcast:ADDR:PORT` is `udpout` with broadcast allowed.

use mavlink::dialects::common::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MavConnection, MavHeader, MavlinkReader, MavlinkVersion, SigningConfig, SigningData};
use std::io::{self, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::fs::MetadataExt;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// First delay before reopening a lost serial port; it doubles after each failed try.
pub const SERIAL_REOPEN_MIN: Duration = Duration::from_millis(250);
/// Longest delay between reopen tries: short, because a flight link that is back should carry
/// setpoints again at once (PX4 leaves OFFBOARD after about 1 s without them anyway).
pub const SERIAL_REOPEN_MAX: Duration = Duration::from_secs(1);
/// How often the reader checks that the port's path still names the device it opened.
pub const SERIAL_PATH_CHECK: Duration = Duration::from_millis(500);
/// The serial read (and write) timeout: the reader returns at least this often.
const SERIAL_TIMEOUT: Duration = Duration::from_millis(100);
/// The TCP read timeout (the `mavlink` crate's `tcpout` uses the same).
const TCP_READ_TIMEOUT: Duration = Duration::from_millis(100);

/// The `mavlink` crate's connection type.
type Conn = mavlink::Connection<MavMessage>;

/// Signing keys and link id.
#[derive(Clone)]
pub struct Signing {
    /// The secret.
    pub key: [u8; 32],
    /// The link id.
    pub link_id: u8,
}

/// A datagram-aware UDP transport.
pub struct UdpTransport {
    sock: UdpSocket,
    /// Where to send: fixed for `udpout`, the last sender for `udpin`.
    dest: Mutex<Option<SocketAddr>>,
    learn_dest: bool,
    seq: AtomicU8,
    sign: Option<SigningData>,
    verify: Option<SigningData>,
}

/// A MAVLink byte stream over TCP.
pub struct TcpTransport {
    /// The reading half, used by the reader thread only.
    reader: Mutex<MavlinkReader<TcpStream>>,
    /// The writing half (a clone of the same socket).
    writer: Mutex<TcpStream>,
    seq: AtomicU8,
    sign: Option<SigningData>,
    verify: Option<SigningData>,
}

/// A serial port that may vanish and come back on the same path (see the module docs).
pub struct SerialTransport {
    path: String,
    baud: u32,
    /// The reading half, used by the reader thread only; `None` while the port is gone.
    reader: Mutex<Option<MavlinkReader<serialport::TTYPort>>>,
    /// The writing half (a clone of the same descriptor); `None` while the port is gone.
    writer: Mutex<Option<serialport::TTYPort>>,
    /// Set while the port is gone (read without a lock by `send` and the sender thread).
    down: AtomicBool,
    /// Why a write found the port gone, for the reader to report.
    write_failure: Mutex<Option<String>>,
    state: Mutex<SerialState>,
    seq: AtomicU8,
    sign: Option<SigningData>,
    verify: Option<SigningData>,
}

/// The reader's bookkeeping of a serial port.
struct SerialState {
    /// The device number the path named when the port was opened.
    rdev: Option<u64>,
    last_path_check: Instant,
    next_try: Instant,
    backoff: Duration,
    /// The last reopen error, to log only changes.
    last_error: Option<String>,
}

/// A change of a serial port, reported by [`Transport::recv`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PortChange {
    /// The port went away (why); it is being reopened.
    Lost(String),
    /// The port is open again.
    Back,
}

/// Why a message was not sent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SendError {
    /// The serial port is gone (reported once, by the reader, as [`PortChange::Lost`]).
    PortDown,
    /// Any other failure.
    Failed(String),
}

impl std::fmt::Display for SendError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SendError::PortDown => f.write_str("the serial port is gone"),
            SendError::Failed(e) => f.write_str(e),
        }
    }
}

/// One MAVLink transport under the link (issue 14.3): serial, UDP, TCP, a `file:` capture, or
/// an in-memory pair for tests ([`MemoryTransport`]). The link's threads use nothing else: the
/// reader blocks in [`Transport::recv`], the sender and the frame loop call [`Transport::send`].
pub trait Transport: Send + Sync {
    /// Sends one message (MAVLink 2, signed when signing is on).
    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError>;

    /// Blocks for the next message(s) (100 ms at most on a serial port, TCP or the memory pair)
    /// and hands each to `f`. Returns a port's loss or return when one happens, `Ok(None)` after
    /// a read that only timed out (not an error), and an error for another transport failure
    /// (the caller counts it, backs off and calls again).
    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String>;

    /// Whether the port is gone now (nothing can be sent): a serial port unplugged.
    fn is_down(&self) -> bool {
        false
    }

    /// The end of a flight, after the last message: waits up to `max` for what was sent to
    /// leave this machine (TCP: acknowledged by the peer; a serial port: transmitted; UDP:
    /// handed to the network), then on TCP closes the sending half (the peer reads everything,
    /// then the end of the stream). Without it, a process that exits with unread input on a TCP
    /// socket resets the connection and the kernel drops what it had not sent yet: the last
    /// zero setpoints. `Err` says what was still queued at `max`.
    fn finish(&self, _max: Duration) -> Result<(), String> {
        Ok(())
    }
}

/// A shared transport (a test keeps a handle to unplug it while the link uses it).
impl<T: Transport + ?Sized> Transport for std::sync::Arc<T> {
    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        (**self).send(header, msg)
    }
    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        (**self).recv(f)
    }
    fn is_down(&self) -> bool {
        (**self).is_down()
    }
    fn finish(&self, max: Duration) -> Result<(), String> {
        (**self).finish(max)
    }
}

/// A `file:` capture, through the crate's connection.
pub struct StreamTransport(Conn);

use crate::civil::lock;

/// A read or write error that only means "nothing yet" on a port that is still there.
fn is_idle(e: &io::Error) -> bool {
    matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted)
}

/// What a failed read from a byte stream (TCP, `file:`) means: `None` for a read that only
/// timed out without data (the socket's 100 ms read timeout, `EAGAIN`), or was interrupted,
/// which is not an error; `Some(why)` for a real one (end of stream, reset, ...), which the
/// reader thread counts and logs.
pub(crate) fn read_error(e: &MessageReadError) -> Option<String> {
    match e {
        MessageReadError::Io(io) if is_idle(io) => None,
        other => Some(other.to_string()),
    }
}

/// How long [`Transport::finish`] sleeps between looks at the output queue.
const DRAIN_POLL: Duration = Duration::from_millis(2);

/// Bytes the kernel still holds for `fd`: for TCP, sent but not yet acknowledged by the peer
/// or not sent at all; for UDP, not yet handed to the network; for a terminal, not yet
/// transmitted. `None` when the descriptor cannot say.
fn queued_bytes(fd: RawFd) -> Option<usize> {
    let mut n: libc::c_int = 0;
    // SIOCOUTQ (sockets) is TIOCOUTQ (terminals) on Linux.
    // SAFETY: TIOCOUTQ writes one int through the pointer, which points at `n`.
    let r = unsafe { libc::ioctl(fd, libc::TIOCOUTQ, &mut n as *mut libc::c_int) };
    (r == 0 && n >= 0).then_some(n as usize)
}

/// Waits until `fd`'s output queue is empty or `deadline` passes. `Err(n)`: `n` bytes were
/// still queued at the deadline.
fn drain_fd(fd: RawFd, deadline: Instant) -> Result<(), usize> {
    loop {
        match queued_bytes(fd) {
            None | Some(0) => return Ok(()),
            Some(n) if Instant::now() >= deadline => return Err(n),
            Some(_) => std::thread::sleep(DRAIN_POLL),
        }
    }
}

/// Signing data for sending (`sign_outgoing`) or for checking input.
fn signing_data(signing: &Option<Signing>, sign_outgoing: bool) -> Option<SigningData> {
    signing.as_ref().map(|s| SigningData::from_config(SigningConfig::new(s.key, s.link_id, sign_outgoing, false)))
}

/// The longest MAVLink 2 frame: 10 header bytes, 255 payload, 2 checksum, 13 signature.
pub(crate) const MAX_FRAME: usize = 280;

/// One message as MAVLink 2 bytes in a stack buffer (no allocation per message), with the
/// transport's own sequence number, signed when `sign` is set. Returns the frame's length.
fn encode(
    header: &MavHeader,
    msg: &MavMessage,
    seq: &AtomicU8,
    sign: Option<&SigningData>,
    out: &mut [u8; MAX_FRAME],
) -> Result<usize, String> {
    let header = MavHeader { sequence: seq.fetch_add(1, Ordering::Relaxed), ..*header };
    let mut rest: &mut [u8] = out;
    mavlink::write_versioned_msg_signed(&mut rest, MavlinkVersion::V2, header, msg, sign).map_err(|e| e.to_string())?;
    Ok(MAX_FRAME - rest.len())
}

fn open_port(
    path: &str,
    baud: u32,
) -> io::Result<(MavlinkReader<serialport::TTYPort>, serialport::TTYPort, Option<u64>)> {
    use serialport::{DataBits, FlowControl, Parity, StopBits};
    let read = serialport::new(path, baud)
        .data_bits(DataBits::Eight)
        .parity(Parity::None)
        .stop_bits(StopBits::One)
        .flow_control(FlowControl::None)
        .timeout(SERIAL_TIMEOUT)
        .open_native()?;
    let write = read.try_clone_native()?;
    let rdev = std::fs::metadata(path).ok().map(|m| m.rdev());
    Ok((MavlinkReader::new(read), write, rdev))
}

impl TcpTransport {
    /// `tcpout:HOST:PORT` connects; `tcpin:ADDR:PORT` listens and waits for one connection
    /// (as the `mavlink` crate does).
    fn open(proto: &str, addr: &str, signing: Option<Signing>) -> io::Result<TcpTransport> {
        let stream = if proto == "tcpin" {
            let listener = TcpListener::bind(resolve(addr)?)?;
            listener.accept()?.0
        } else {
            TcpStream::connect(resolve(addr)?)?
        };
        stream.set_read_timeout(Some(TCP_READ_TIMEOUT))?;
        Ok(TcpTransport {
            reader: Mutex::new(MavlinkReader::new(stream.try_clone()?)),
            writer: Mutex::new(stream),
            seq: AtomicU8::new(0),
            sign: signing_data(&signing, true),
            verify: signing_data(&signing, false),
        })
    }

    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode(header, msg, &self.seq, self.sign.as_ref(), &mut buf).map_err(SendError::Failed)?;
        lock(&self.writer).write_all(&buf[..n]).map_err(|e| SendError::Failed(e.to_string()))
    }

    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        let mut rd = lock(&self.reader);
        let r = match &self.verify {
            Some(v) => rd.read_message_signed::<MavMessage>(MavlinkVersion::V2, Some(v)),
            None => rd.read_any_message_signed::<MavMessage>(None),
        };
        drop(rd);
        match r {
            Ok((h, m)) => {
                f(h, m);
                Ok(None)
            }
            Err(e) => read_error(&e).map_or(Ok(None), Err),
        }
    }

    /// Waits for the peer to acknowledge everything sent (at most until `deadline`), then
    /// closes the sending half: the peer reads all of it, then the end of the stream.
    fn finish(&self, deadline: Instant) -> Result<(), String> {
        let w = lock(&self.writer);
        let drained = drain_fd(w.as_raw_fd(), deadline);
        let _ = w.shutdown(Shutdown::Write);
        drained.map_err(|n| format!("{n} bytes not acknowledged by the peer"))
    }
}

impl SerialTransport {
    /// Opens the port now (an error if it cannot: at start-up that is the operator's to fix).
    pub fn open(path: &str, baud: u32, signing: Option<Signing>) -> io::Result<SerialTransport> {
        let (reader, writer, rdev) = open_port(path, baud)?;
        let now = Instant::now();
        Ok(SerialTransport {
            path: path.to_string(),
            baud,
            reader: Mutex::new(Some(reader)),
            writer: Mutex::new(Some(writer)),
            down: AtomicBool::new(false),
            write_failure: Mutex::new(None),
            state: Mutex::new(SerialState {
                rdev,
                last_path_check: now,
                next_try: now,
                backoff: SERIAL_REOPEN_MIN,
                last_error: None,
            }),
            seq: AtomicU8::new(0),
            sign: signing_data(&signing, true),
            verify: signing_data(&signing, false),
        })
    }

    /// Whether the port is gone now.
    pub fn is_down(&self) -> bool {
        self.down.load(Ordering::SeqCst)
    }

    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        let mut w = lock(&self.writer);
        let Some(port) = w.as_mut() else { return Err(SendError::PortDown) };
        let mut buf = [0u8; MAX_FRAME];
        let n = encode(header, msg, &self.seq, self.sign.as_ref(), &mut buf).map_err(SendError::Failed)?;
        match port.write_all(&buf[..n]) {
            Ok(()) => Ok(()),
            // A full output buffer (nobody reading): the port is still there.
            Err(e) if is_idle(&e) => Err(SendError::Failed(e.to_string())),
            Err(e) => {
                // The port is gone: close the writing half now (nothing more goes out), and
                // leave the rest, and the report, to the reader.
                *w = None;
                self.down.store(true, Ordering::SeqCst);
                lock(&self.write_failure).get_or_insert_with(|| format!("write failed: {e}"));
                Err(SendError::Failed(format!("write failed: {e}")))
            }
        }
    }

    /// Waits (at most until `deadline`) for the port to have transmitted what was written.
    fn finish(&self, deadline: Instant) -> Result<(), String> {
        match lock(&self.writer).as_ref() {
            Some(port) => drain_fd(port.as_raw_fd(), deadline).map_err(|n| format!("{n} bytes not transmitted")),
            None => Ok(()),
        }
    }

    /// Closes both halves and schedules the first reopen.
    fn lose(&self, reader: &mut Option<MavlinkReader<serialport::TTYPort>>, why: String) -> PortChange {
        *reader = None;
        *lock(&self.writer) = None;
        self.down.store(true, Ordering::SeqCst);
        lock(&self.write_failure).take();
        let mut st = lock(&self.state);
        st.backoff = SERIAL_REOPEN_MIN;
        st.next_try = Instant::now() + SERIAL_REOPEN_MIN;
        st.last_error = None;
        PortChange::Lost(format!("{}: {why}", self.path))
    }

    /// Why the path no longer names the device that was opened, if it does not.
    fn path_changed(&self) -> Option<String> {
        let mut st = lock(&self.state);
        if st.last_path_check.elapsed() < SERIAL_PATH_CHECK {
            return None;
        }
        st.last_path_check = Instant::now();
        match std::fs::metadata(&self.path) {
            Err(e) => Some(format!("the path is gone ({e})")),
            Ok(m) if st.rdev.is_some_and(|r| r != m.rdev()) => Some("the path now names another device".into()),
            Ok(_) => None,
        }
    }

    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        let mut rd = lock(&self.reader);
        if rd.is_none() {
            let now = Instant::now();
            let next_try = lock(&self.state).next_try;
            if now < next_try {
                drop(rd);
                std::thread::sleep((next_try - now).min(SERIAL_TIMEOUT));
                return Ok(None);
            }
            return match open_port(&self.path, self.baud) {
                Ok((reader, writer, rdev)) => {
                    *rd = Some(reader);
                    *lock(&self.writer) = Some(writer);
                    let mut st = lock(&self.state);
                    st.rdev = rdev;
                    st.last_path_check = Instant::now();
                    st.backoff = SERIAL_REOPEN_MIN;
                    st.last_error = None;
                    self.down.store(false, Ordering::SeqCst);
                    Ok(Some(PortChange::Back))
                }
                Err(e) => {
                    let mut st = lock(&self.state);
                    st.backoff = (st.backoff * 2).min(SERIAL_REOPEN_MAX);
                    st.next_try = Instant::now() + st.backoff;
                    let e = e.to_string();
                    if st.last_error.as_ref() != Some(&e) {
                        tracing::info!(port = %self.path, error = %e, next_try_s = st.backoff.as_secs_f64(), "serial port not back yet");
                        st.last_error = Some(e);
                    }
                    Ok(None)
                }
            };
        }
        if let Some(why) = lock(&self.write_failure).take() {
            return Ok(Some(self.lose(&mut rd, why)));
        }
        if let Some(why) = self.path_changed() {
            return Ok(Some(self.lose(&mut rd, why)));
        }
        let reader = rd.as_mut().expect("checked above");
        let r = match &self.verify {
            Some(v) => reader.read_message_signed::<MavMessage>(MavlinkVersion::V2, Some(v)),
            None => reader.read_any_message_signed::<MavMessage>(None),
        };
        match r {
            Ok((h, m)) => {
                drop(rd);
                f(h, m);
                Ok(None)
            }
            Err(MessageReadError::Io(e)) if is_idle(&e) => Ok(None),
            // EOF (a hung-up terminal reads 0 bytes), POLLHUP, EIO, ENXIO, ENODEV...: gone.
            Err(MessageReadError::Io(e)) => {
                let why = if e.kind() == io::ErrorKind::UnexpectedEof {
                    "end of file (hang-up)".to_string()
                } else {
                    format!("read failed: {e}")
                };
                Ok(Some(self.lose(&mut rd, why)))
            }
            // A frame that passed its checksum but does not decode: skip it.
            Err(MessageReadError::Parse(_)) => Ok(None),
        }
    }
}

/// Decodes one UDP datagram on its own (a MAVLink frame never spans datagrams) and hands each
/// message to `f`; with `verify`, only MAVLink 2 frames correctly signed with its key pass.
/// Returns whether any message did. Shared with the fuzzing harness (`link::fuzzing`).
///
/// It frames the datagram itself, as the crate's decoder does (find a start marker, check the
/// length, the CRC with the message's CRC_EXTRA and the signature, else retry one byte on), but
/// on the stack: the crate's `MavlinkReader` allocates a 16 KiB buffer per reader, and a reader
/// kept across datagrams would carry a partial frame into the next one. A frame that passes its
/// checksum but does not decode (an unknown message) is skipped, and the rest of the datagram
/// is still read.
pub(crate) fn decode_datagram(
    datagram: &[u8],
    verify: Option<&SigningData>,
    f: &mut dyn FnMut(MavHeader, MavMessage),
) -> bool {
    use mavlink::consts::{v1, v2, CHECKSUM_SIZE, PAYLOAD_LEN_OFFSET, STX_SIZE};
    use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, Message};
    const STX_V1: u8 = 0xFE;
    const STX_V2: u8 = 0xFD;
    let (mut at, mut any) = (0usize, false);
    while at < datagram.len() {
        let rest = &datagram[at..];
        let marker = rest[0];
        let frame_len = match marker {
            STX_V2 if rest.len() > v2::INCOMPAT_FLAGS_OFFSET => {
                let flags = rest[v2::INCOMPAT_FLAGS_OFFSET];
                if flags & !v2::SUPPORTED_IFLAGS != 0 {
                    None
                } else {
                    let header = v2::MIN_HEADER_SIZE
                        + if flags & v2::IFLAG_SYSID32 != 0 { v2::SYSID32_EXTRA_HEADER_SIZE } else { 0 };
                    let signature = if flags & v2::IFLAG_SIGNED != 0 { v2::SIGNATURE_SIZE } else { 0 };
                    Some(STX_SIZE + header + usize::from(rest[PAYLOAD_LEN_OFFSET]) + CHECKSUM_SIZE + signature)
                }
            }
            // Signed input is MAVLink 2 only.
            STX_V1 if verify.is_none() && rest.len() > PAYLOAD_LEN_OFFSET => {
                Some(STX_SIZE + v1::HEADER_SIZE + usize::from(rest[PAYLOAD_LEN_OFFSET]) + CHECKSUM_SIZE)
            }
            _ => None,
        };
        let Some(n) = frame_len.filter(|&n| n <= rest.len()) else {
            at += 1;
            continue;
        };
        let decoded = if marker == STX_V2 {
            let mut raw = MAVLinkV2MessageRaw::new();
            raw.as_mut_slice()[..n].copy_from_slice(&rest[..n]);
            if !raw.has_valid_crc::<MavMessage>() || verify.is_some_and(|v| !v.verify_signature(&raw)) {
                None
            } else {
                let h = MavHeader {
                    system_id: raw.system_id(),
                    component_id: raw.component_id(),
                    sequence: raw.sequence(),
                };
                Some(MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload()).map(|m| (h, m)))
            }
        } else {
            let mut raw = MAVLinkV1MessageRaw::new();
            raw.as_mut_slice()[..n].copy_from_slice(&rest[..n]);
            if !raw.has_valid_crc::<MavMessage>() {
                None
            } else {
                let h = MavHeader {
                    system_id: u32::from(raw.system_id()),
                    component_id: raw.component_id(),
                    sequence: raw.sequence(),
                };
                Some(MavMessage::parse(MavlinkVersion::V1, u32::from(raw.message_id()), raw.payload()).map(|m| (h, m)))
            }
        };
        match decoded {
            // Not a frame: resynchronise one byte on, as a stream decoder does.
            None => at += 1,
            Some(parsed) => {
                at += n;
                if let Ok((h, m)) = parsed {
                    any = true;
                    f(h, m);
                }
            }
        }
    }
    any
}

fn resolve(addr: &str) -> io::Result<SocketAddr> {
    addr.to_socket_addrs()?
        .next()
        .ok_or_else(|| io::Error::new(io::ErrorKind::AddrNotAvailable, format!("cannot resolve {addr}")))
}

/// Opens `address` (any `mavlink::connect` address), with optional signing.
pub fn open(address: &str, signing: Option<Signing>) -> io::Result<Box<dyn Transport>> {
    let (proto, rest) = address.split_once(':').ok_or_else(|| {
        io::Error::new(io::ErrorKind::InvalidInput, "an address is PROTOCOL:..., e.g. serial:/dev/ttyACM0:921600")
    })?;
    match proto {
        "udpin" | "udpout" | "udpbcast" => {
            let target = resolve(rest)?;
            let (sock, dest, learn) = if proto == "udpin" {
                (UdpSocket::bind(target)?, None, true)
            } else {
                let any: SocketAddr =
                    if target.is_ipv6() { "[::]:0".parse().unwrap() } else { "0.0.0.0:0".parse().unwrap() };
                (UdpSocket::bind(any)?, Some(target), false)
            };
            if proto == "udpbcast" {
                sock.set_broadcast(true)?;
            }
            Ok(Box::new(UdpTransport {
                sock,
                dest: Mutex::new(dest),
                learn_dest: learn,
                seq: AtomicU8::new(0),
                sign: signing_data(&signing, true),
                verify: signing_data(&signing, false),
            }))
        }
        "serial" => {
            let (port, baud) = rest
                .rsplit_once(':')
                .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "a serial address is serial:PORT:BAUD"))?;
            let baud: u32 = baud
                .parse()
                .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, format!("bad baud rate {baud:?}")))?;
            Ok(Box::new(SerialTransport::open(port, baud, signing)?))
        }
        "tcpin" | "tcpout" => Ok(Box::new(TcpTransport::open(proto, rest, signing)?)),
        "file" => {
            let mut conn = mavlink::connect::<MavMessage>(address)?;
            conn.set_protocol_version(MavlinkVersion::V2);
            match signing {
                Some(s) => conn.setup_signing(Some(SigningConfig::new(s.key, s.link_id, true, false))),
                None => conn.set_allow_recv_any_version(true),
            }
            Ok(Box::new(StreamTransport(conn)))
        }
        other => Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("unknown protocol {other:?}: use serial:, udpin:, udpout:, udpbcast:, tcpin: or tcpout:"),
        )),
    }
}

impl Transport for StreamTransport {
    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        self.0.send(header, msg).map(|_| ()).map_err(|e| SendError::Failed(e.to_string()))
    }
    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        match self.0.recv() {
            Ok((h, m)) => {
                f(h, m);
                Ok(None)
            }
            Err(e) => read_error(&e).map_or(Ok(None), Err),
        }
    }
}

impl Transport for TcpTransport {
    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        TcpTransport::send(self, header, msg)
    }
    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        TcpTransport::recv(self, f)
    }
    fn finish(&self, max: Duration) -> Result<(), String> {
        TcpTransport::finish(self, Instant::now() + max)
    }
}

impl Transport for SerialTransport {
    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        SerialTransport::send(self, header, msg)
    }
    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        SerialTransport::recv(self, f)
    }
    fn is_down(&self) -> bool {
        SerialTransport::is_down(self)
    }
    fn finish(&self, max: Duration) -> Result<(), String> {
        SerialTransport::finish(self, Instant::now() + max)
    }
}

impl Transport for UdpTransport {
    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        let Some(dest) = *lock(&self.dest) else {
            // udpin before the first datagram: nobody to talk to yet.
            return Ok(());
        };
        let mut buf = [0u8; MAX_FRAME];
        let n = encode(header, msg, &self.seq, self.sign.as_ref(), &mut buf).map_err(SendError::Failed)?;
        self.sock.send_to(&buf[..n], dest).map(|_| ()).map_err(|e| SendError::Failed(e.to_string()))
    }
    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        let mut buf = [0u8; 65536];
        let (n, from) = match self.sock.recv_from(&mut buf) {
            Ok(x) => x,
            // ICMP port unreachable from an earlier send: not an error of this read.
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => return Ok(None),
            // A timeout without a datagram (or an interrupted read): nothing yet.
            Err(e) if is_idle(&e) => return Ok(None),
            Err(e) => return Err(e.to_string()),
        };
        let any = decode_datagram(&buf[..n], self.verify.as_ref(), f);
        if any && self.learn_dest {
            *lock(&self.dest) = Some(from);
        }
        Ok(None)
    }
    fn finish(&self, max: Duration) -> Result<(), String> {
        drain_fd(self.sock.as_raw_fd(), Instant::now() + max).map_err(|n| format!("{n} bytes not sent"))
    }
}

/// One end of an in-memory transport pair ([`MemoryTransport::pair`]), for tests: what one end
/// sends, the other receives, as MAVLink 2 frames through the same encoder and datagram decoder
/// as UDP. [`MemoryTransport::set_down`] unplugs an end, as a serial port goes away: its sends
/// fail with [`SendError::PortDown`] and its reader sees [`PortChange::Lost`], then
/// [`PortChange::Back`] once plugged again.
pub struct MemoryTransport {
    inbox: std::sync::Arc<MemoryQueue>,
    outbox: std::sync::Arc<MemoryQueue>,
    seq: AtomicU8,
    down: AtomicBool,
    /// The state last reported by `recv` (so that each change is reported once).
    reported_down: AtomicBool,
}

#[derive(Default)]
struct MemoryQueue {
    frames: Mutex<std::collections::VecDeque<Vec<u8>>>,
    ready: std::sync::Condvar,
}

/// How long [`MemoryTransport::recv`] waits for a message, as a serial port's read timeout.
const MEMORY_READ_TIMEOUT: Duration = Duration::from_millis(100);

impl MemoryTransport {
    /// Two connected ends.
    pub fn pair() -> (MemoryTransport, MemoryTransport) {
        let (a, b) = (std::sync::Arc::new(MemoryQueue::default()), std::sync::Arc::new(MemoryQueue::default()));
        let end = |inbox, outbox| MemoryTransport {
            inbox,
            outbox,
            seq: AtomicU8::new(0),
            down: AtomicBool::new(false),
            reported_down: AtomicBool::new(false),
        };
        (end(a.clone(), b.clone()), end(b, a))
    }

    /// Unplugs (`true`) or plugs back (`false`) this end.
    pub fn set_down(&self, down: bool) {
        self.down.store(down, Ordering::SeqCst);
        self.inbox.ready.notify_all();
    }
}

impl Transport for MemoryTransport {
    fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), SendError> {
        if self.down.load(Ordering::SeqCst) {
            return Err(SendError::PortDown);
        }
        let mut buf = [0u8; MAX_FRAME];
        let n = encode(header, msg, &self.seq, None, &mut buf).map_err(SendError::Failed)?;
        lock(&self.outbox.frames).push_back(buf[..n].to_vec());
        self.outbox.ready.notify_all();
        Ok(())
    }
    fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<Option<PortChange>, String> {
        let down = self.down.load(Ordering::SeqCst);
        if down != self.reported_down.swap(down, Ordering::SeqCst) {
            return Ok(Some(if down { PortChange::Lost("unplugged".into()) } else { PortChange::Back }));
        }
        let mut q = lock(&self.inbox.frames);
        if down {
            // Nothing arrives on a port that is gone.
            q.clear();
            drop(q);
            std::thread::sleep(MEMORY_READ_TIMEOUT);
            return Ok(None);
        }
        if q.is_empty() {
            q = self
                .inbox
                .ready
                .wait_timeout(q, MEMORY_READ_TIMEOUT)
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
        let frames: Vec<Vec<u8>> = q.drain(..).collect();
        drop(q);
        for frame in frames {
            decode_datagram(&frame, None, f);
        }
        Ok(None)
    }
    fn is_down(&self) -> bool {
        self.down.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;

    fn pair(signing: Option<Signing>) -> (Box<dyn Transport>, UdpSocket) {
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        let t = open(&format!("udpout:{}", peer.local_addr().unwrap()), signing).unwrap();
        peer.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        (t, peer)
    }

    fn header() -> MavHeader {
        MavHeader { system_id: 1, component_id: 191, sequence: 0 }
    }

    #[test]
    fn udp_datagrams_of_garbage_do_not_hide_the_next_message() {
        let (t, peer) = pair(None);
        t.send(&header(), &messages::heartbeat()).unwrap();
        let mut buf = [0u8; 512];
        let (n, from) = peer.recv_from(&mut buf).unwrap();
        assert_eq!(buf[0], 0xFD);
        assert_eq!(n, 21);
        // A datagram that starts a maximum-length frame and stops, then a real heartbeat.
        peer.send_to(&[0xFD, 255, 0, 0, 0, 1, 1, 0, 0, 0], from).unwrap();
        let mut hb = Vec::new();
        mavlink::write_versioned_msg(
            &mut hb,
            MavlinkVersion::V2,
            MavHeader { system_id: 7, component_id: 1, sequence: 0 },
            &messages::heartbeat(),
        )
        .unwrap();
        peer.send_to(&hb, from).unwrap();
        let mut got = Vec::new();
        for _ in 0..2 {
            t.recv(&mut |h, m| got.push((h.system_id, m))).unwrap();
        }
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].0, 7);
        assert!(matches!(got[0].1, MavMessage::HEARTBEAT(_)));
    }

    #[test]
    fn udp_signing_signs_and_refuses_unsigned_input() {
        let s = Signing { key: [9; 32], link_id: 3 };
        let (t, peer) = pair(Some(s));
        t.send(&header(), &messages::heartbeat()).unwrap();
        let mut buf = [0u8; 512];
        let (n, from) = peer.recv_from(&mut buf).unwrap();
        assert_eq!(buf[2] & 1, 1, "IFLAG_SIGNED");
        assert_eq!(n, 21 + 13);
        let mut hb = Vec::new();
        mavlink::write_versioned_msg(
            &mut hb,
            MavlinkVersion::V2,
            MavHeader { system_id: 7, component_id: 1, sequence: 0 },
            &messages::heartbeat(),
        )
        .unwrap();
        peer.send_to(&hb, from).unwrap();
        let mut got = 0;
        t.recv(&mut |_, _| got += 1).unwrap();
        assert_eq!(got, 0, "unsigned input refused");
    }

    /// A `socat` pseudo-terminal pair in `dir`: `a.pty` and `b.pty`, or `None` without socat.
    fn socat(dir: &std::path::Path) -> Option<std::process::Child> {
        let child = std::process::Command::new("socat")
            .arg(format!("pty,raw,echo=0,link={}", dir.join("a.pty").display()))
            .arg(format!("pty,raw,echo=0,link={}", dir.join("b.pty").display()))
            .stderr(std::process::Stdio::null())
            .spawn()
            .ok()?;
        let t = Instant::now();
        while !(dir.join("a.pty").exists() && dir.join("b.pty").exists()) {
            assert!(t.elapsed() < Duration::from_secs(5), "socat made no pty pair");
            std::thread::sleep(Duration::from_millis(10));
        }
        Some(child)
    }

    /// SIGTERM (socat then removes its links, as when a USB device node goes away) and wait.
    fn terminate(mut child: std::process::Child) {
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
        let _ = child.wait();
    }

    /// Reads from the peer's end until a HEARTBEAT from `sysid` arrives, or panics.
    fn peer_reads_heartbeat(peer: &std::path::Path, sysid: u32) {
        let f = std::fs::OpenOptions::new().read(true).write(true).open(peer).unwrap();
        let mut r = MavlinkReader::new(f);
        // The pty is raw (socat's option) and the binary writes one message at a time.
        let (h, m) = r.read_any_message::<MavMessage>().unwrap();
        assert_eq!(h.system_id, sysid);
        assert!(matches!(m, MavMessage::HEARTBEAT(_)), "{m:?}");
    }

    #[test]
    fn a_serial_port_that_vanishes_is_reported_reopened_and_used_again() {
        let dir = tempfile::tempdir().unwrap();
        let Some(pair) = socat(dir.path()) else {
            eprintln!("SKIPPED serial reopen: socat is not installed");
            return;
        };
        let a = dir.path().join("a.pty");
        let t = open(&format!("serial:{}:115200", a.display()), None).unwrap();
        assert!(!t.is_down());
        t.send(&header(), &messages::heartbeat()).unwrap();
        peer_reads_heartbeat(&dir.path().join("b.pty"), 1);

        // The far end goes away: the next read reports it, sends stop at once.
        terminate(pair);
        let mut got = None;
        let t0 = Instant::now();
        while got.is_none() && t0.elapsed() < Duration::from_secs(3) {
            got = t.recv(&mut |_, _| {}).unwrap();
        }
        assert!(matches!(&got, Some(PortChange::Lost(_))), "{got:?}");
        assert!(t.is_down());
        assert_eq!(t.send(&header(), &messages::heartbeat()), Err(SendError::PortDown));
        // While the path is gone each call returns promptly (back-off, no spinning).
        let t1 = Instant::now();
        for _ in 0..5 {
            assert_eq!(t.recv(&mut |_, _| {}).unwrap(), None);
        }
        assert!(t1.elapsed() < Duration::from_secs(2), "{:?}", t1.elapsed());

        // A new pair on the same paths: reopened within the back-off, and used.
        let pair = socat(dir.path()).unwrap();
        let t2 = Instant::now();
        let mut back = false;
        while !back && t2.elapsed() < Duration::from_secs(5) {
            back = t.recv(&mut |_, _| {}).unwrap() == Some(PortChange::Back);
        }
        assert!(back, "not reopened");
        assert!(t2.elapsed() <= SERIAL_REOPEN_MAX + Duration::from_millis(500), "{:?}", t2.elapsed());
        assert!(!t.is_down());
        let h = MavHeader { system_id: 2, ..header() };
        t.send(&h, &messages::heartbeat()).unwrap();
        peer_reads_heartbeat(&dir.path().join("b.pty"), 2);
        terminate(pair);
    }

    /// Issue 14.8.3: a read that times out without data is "nothing yet", not an error; real
    /// failures still are.
    #[test]
    fn read_timeouts_are_not_errors_and_real_failures_are() {
        use mavlink::error::ParserError;
        for kind in [io::ErrorKind::WouldBlock, io::ErrorKind::TimedOut, io::ErrorKind::Interrupted] {
            assert_eq!(read_error(&MessageReadError::Io(kind.into())), None, "{kind:?}");
        }
        for kind in [
            io::ErrorKind::UnexpectedEof,
            io::ErrorKind::ConnectionReset,
            io::ErrorKind::BrokenPipe,
            io::ErrorKind::Other,
        ] {
            assert!(read_error(&MessageReadError::Io(kind.into())).is_some(), "{kind:?}");
        }
        assert!(read_error(&MessageReadError::Parse(ParserError::UnknownMessage { id: 1 })).is_some());
    }

    /// A TCP pair: the transport (`tcpout:`) and the peer's end of the connection.
    fn tcp_pair() -> (Box<dyn Transport>, std::net::TcpStream) {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let t = open(&format!("tcpout:{}", listener.local_addr().unwrap()), None).unwrap();
        let (peer, _) = listener.accept().unwrap();
        peer.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        (t, peer)
    }

    #[test]
    fn tcp_reads_that_time_out_are_not_errors_and_the_end_of_the_stream_is() {
        let (t, mut peer) = tcp_pair();
        // Nothing from the peer: each read returns after its timeout, without an error.
        let t0 = Instant::now();
        for _ in 0..3 {
            assert_eq!(t.recv(&mut |_, _| panic!("no message was sent")), Ok(None));
        }
        assert!(t0.elapsed() >= 2 * TCP_READ_TIMEOUT, "the reads did not wait: {:?}", t0.elapsed());
        // A message gets through.
        let mut hb = Vec::new();
        mavlink::write_versioned_msg(
            &mut hb,
            MavlinkVersion::V2,
            MavHeader { system_id: 7, component_id: 1, sequence: 0 },
            &messages::heartbeat(),
        )
        .unwrap();
        peer.write_all(&hb).unwrap();
        let mut got = Vec::new();
        while got.is_empty() {
            assert_eq!(t.recv(&mut |h, m| got.push((h.system_id, m))), Ok(None));
        }
        assert_eq!(got[0].0, 7);
        // The peer closes: that is an error.
        drop(peer);
        assert!(t.recv(&mut |_, _| {}).is_err());
    }

    #[test]
    fn tcp_finish_delivers_everything_sent_then_the_end_of_the_stream() {
        let (t, mut peer) = tcp_pair();
        for _ in 0..200 {
            t.send(&header(), &messages::velocity_setpoint(0, 1, 1, [0.0; 3], None)).unwrap();
        }
        t.finish(Duration::from_secs(1)).unwrap();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut peer, &mut bytes).unwrap();
        let mut r = MavlinkReader::new(&bytes[..]);
        let mut n = 0;
        while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
            assert!(matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)), "{m:?}");
            n += 1;
        }
        assert_eq!(n, 200, "every setpoint, then the end of the stream");
    }

    #[test]
    fn the_memory_pair_carries_messages_both_ways_and_an_unplugged_end_says_so() {
        let (a, b) = MemoryTransport::pair();
        a.send(&header(), &messages::heartbeat()).unwrap();
        a.send(&header(), &messages::statustext(mavlink::dialects::common::MavSeverity::MAV_SEVERITY_INFO, "hi"))
            .unwrap();
        let mut got = Vec::new();
        assert_eq!(b.recv(&mut |h, m| got.push((h, m))).unwrap(), None);
        assert_eq!(got.len(), 2);
        assert!(matches!(got[0].1, MavMessage::HEARTBEAT(_)) && got[0].0.component_id == 191);
        assert_eq!((got[0].0.sequence, got[1].0.sequence), (0, 1), "the transport numbers its frames");
        b.send(&header(), &messages::heartbeat()).unwrap();
        let mut back = 0;
        a.recv(&mut |_, _| back += 1).unwrap();
        assert_eq!(back, 1);
        // Nothing waiting: the read times out, which is not an error.
        let t = Instant::now();
        assert_eq!(a.recv(&mut |_, _| panic!("nothing was sent")).unwrap(), None);
        assert!(t.elapsed() >= MEMORY_READ_TIMEOUT / 2);

        a.set_down(true);
        assert!(a.is_down());
        assert_eq!(a.send(&header(), &messages::heartbeat()), Err(SendError::PortDown));
        assert_eq!(a.recv(&mut |_, _| {}).unwrap(), Some(PortChange::Lost("unplugged".into())));
        b.send(&header(), &messages::heartbeat()).unwrap();
        assert_eq!(a.recv(&mut |_, _| panic!("a port that is gone receives nothing")).unwrap(), None);
        a.set_down(false);
        assert_eq!(a.recv(&mut |_, _| {}).unwrap(), Some(PortChange::Back));
        assert!(a.send(&header(), &messages::heartbeat()).is_ok());
    }

    #[test]
    fn udp_finish_returns_at_once() {
        let (t, _peer) = pair(None);
        t.send(&header(), &messages::heartbeat()).unwrap();
        let t0 = Instant::now();
        t.finish(Duration::from_secs(1)).unwrap();
        assert!(t0.elapsed() < Duration::from_millis(200), "{:?}", t0.elapsed());
    }

    #[test]
    fn bad_addresses_are_clear_errors() {
        assert!(open("ttyACM0", None).err().unwrap().to_string().contains("PROTOCOL"));
        assert!(open("serial:/dev/ttyACM0", None).err().unwrap().to_string().contains("serial:PORT:BAUD"));
        assert!(open("carrier-pigeon:1", None).err().unwrap().to_string().contains("unknown protocol"));
    }
}
