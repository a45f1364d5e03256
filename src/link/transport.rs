//! The byte transports under the link.
//!
//! - Serial and TCP: the `mavlink` crate's connection (a byte stream; its frame decoder
//!   resynchronises after garbage). Serial ports get a 100 ms read timeout instead of the
//!   crate's 1 ms, which would make the reader thread spin.
//! - UDP (`udpin:`, `udpout:`, `udpbcast:`): datagram-aware, here. The crate reads UDP as one
//!   byte stream, so a datagram of garbage that looks like the start of a long frame makes
//!   the decoder wait for up to 280 bytes of the next datagrams, which at 1 Hz of HEARTBEAT
//!   alone hides the autopilot for many seconds. Here each datagram is decoded on its own
//!   (a MAVLink frame never spans datagrams): garbage costs only its own datagram. Sending
//!   and signing use the crate's encoder (`write_versioned_msg_signed`), receiving its decoder
//!   and signature check (`MavlinkReader::read_*_signed`).
//!
//! Addresses follow `mavlink::connect`: `udpin:ADDR:PORT` listens and answers whoever sent
//! last; `udpout:ADDR:PORT` sends there from an ephemeral port and accepts replies from any
//! address; `udpbcast:ADDR:PORT` is `udpout` with broadcast allowed.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavConnection, MavHeader, MavlinkReader, MavlinkVersion, SigningConfig, SigningData};
use std::io;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;
use std::time::Duration;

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

/// Serial/TCP through the crate, or UDP here.
pub enum Transport {
    /// The crate's connection.
    Stream(Box<Conn>),
    /// Datagram-aware UDP.
    Udp(Box<UdpTransport>),
}

fn resolve(addr: &str) -> io::Result<SocketAddr> {
    addr.to_socket_addrs()?
        .next()
        .ok_or_else(|| io::Error::new(io::ErrorKind::AddrNotAvailable, format!("cannot resolve {addr}")))
}

impl Transport {
    /// Opens `address` (any `mavlink::connect` address), with optional signing.
    pub fn open(address: &str, signing: Option<Signing>) -> io::Result<Transport> {
        let (proto, rest) = address
            .split_once(':')
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "an address is PROTOCOL:..., e.g. serial:/dev/ttyACM0:921600"))?;
        match proto {
            "udpin" | "udpout" | "udpbcast" => {
                let target = resolve(rest)?;
                let (sock, dest, learn) = if proto == "udpin" {
                    (UdpSocket::bind(target)?, None, true)
                } else {
                    let any: SocketAddr = if target.is_ipv6() { "[::]:0".parse().unwrap() } else { "0.0.0.0:0".parse().unwrap() };
                    (UdpSocket::bind(any)?, Some(target), false)
                };
                if proto == "udpbcast" {
                    sock.set_broadcast(true)?;
                }
                let data = |sign_outgoing| {
                    signing.as_ref().map(|s| SigningData::from_config(SigningConfig::new(s.key, s.link_id, sign_outgoing, false)))
                };
                Ok(Transport::Udp(Box::new(UdpTransport {
                    sock,
                    dest: Mutex::new(dest),
                    learn_dest: learn,
                    seq: AtomicU8::new(0),
                    sign: data(true),
                    verify: data(false),
                })))
            }
            "serial" | "tcpin" | "tcpout" | "file" => {
                let mut conn = if proto == "serial" {
                    use mavlink::Connectable;
                    let (port, baud) = rest.rsplit_once(':').ok_or_else(|| {
                        io::Error::new(io::ErrorKind::InvalidInput, "a serial address is serial:PORT:BAUD")
                    })?;
                    let baud: u32 = baud
                        .parse()
                        .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, format!("bad baud rate {baud:?}")))?;
                    mavlink::SerialConfig::new(port.to_string(), baud)
                        .timeout(Duration::from_millis(100))
                        .connect::<MavMessage>()?
                } else {
                    mavlink::connect::<MavMessage>(address)?
                };
                conn.set_protocol_version(MavlinkVersion::V2);
                match signing {
                    Some(s) => conn.setup_signing(Some(SigningConfig::new(s.key, s.link_id, true, false))),
                    None => conn.set_allow_recv_any_version(true),
                }
                Ok(Transport::Stream(Box::new(conn)))
            }
            other => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("unknown protocol {other:?}: use serial:, udpin:, udpout:, udpbcast:, tcpin: or tcpout:"),
            )),
        }
    }

    /// Sends one message (MAVLink 2, signed when signing is on).
    pub fn send(&self, header: &MavHeader, msg: &MavMessage) -> Result<(), String> {
        match self {
            Transport::Stream(c) => c.send(header, msg).map(|_| ()).map_err(|e| e.to_string()),
            Transport::Udp(u) => {
                let Some(dest) = *u.dest.lock().unwrap_or_else(|e| e.into_inner()) else {
                    // udpin before the first datagram: nobody to talk to yet.
                    return Ok(());
                };
                let header = MavHeader { sequence: u.seq.fetch_add(1, Ordering::Relaxed), ..*header };
                let mut buf = Vec::with_capacity(300);
                mavlink::write_versioned_msg_signed(&mut buf, MavlinkVersion::V2, header, msg, u.sign.as_ref())
                    .map_err(|e| e.to_string())?;
                u.sock.send_to(&buf, dest).map(|_| ()).map_err(|e| e.to_string())
            }
        }
    }

    /// Blocks for the next message(s) and hands each to `f`. Returns an error for a transport
    /// failure (the caller backs off and calls again).
    pub fn recv(&self, f: &mut dyn FnMut(MavHeader, MavMessage)) -> Result<(), String> {
        match self {
            Transport::Stream(c) => {
                let (h, m) = c.recv().map_err(|e| e.to_string())?;
                f(h, m);
                Ok(())
            }
            Transport::Udp(u) => {
                let mut buf = [0u8; 65536];
                let (n, from) = match u.sock.recv_from(&mut buf) {
                    Ok(x) => x,
                    // ICMP port unreachable from an earlier send: not an error of this read.
                    Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => return Ok(()),
                    Err(e) => return Err(e.to_string()),
                };
                let mut reader = MavlinkReader::new(&buf[..n]);
                let mut any = false;
                loop {
                    let r = match &u.verify {
                        Some(v) => reader.read_message_signed::<MavMessage>(MavlinkVersion::V2, Some(v)),
                        None => reader.read_any_message_signed::<MavMessage>(None),
                    };
                    match r {
                        Ok((h, m)) => {
                            any = true;
                            f(h, m);
                        }
                        // End of this datagram (or an unparsable rest of it).
                        Err(_) => break,
                    }
                }
                if any && u.learn_dest {
                    *u.dest.lock().unwrap_or_else(|e| e.into_inner()) = Some(from);
                }
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;

    fn pair(signing: Option<Signing>) -> (Transport, UdpSocket) {
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        let t = Transport::open(&format!("udpout:{}", peer.local_addr().unwrap()), signing).unwrap();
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
        mavlink::write_versioned_msg(&mut hb, MavlinkVersion::V2, MavHeader { system_id: 7, component_id: 1, sequence: 0 }, &messages::heartbeat()).unwrap();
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
        mavlink::write_versioned_msg(&mut hb, MavlinkVersion::V2, MavHeader { system_id: 7, component_id: 1, sequence: 0 }, &messages::heartbeat()).unwrap();
        peer.send_to(&hb, from).unwrap();
        let mut got = 0;
        t.recv(&mut |_, _| got += 1).unwrap();
        assert_eq!(got, 0, "unsigned input refused");
    }

    #[test]
    fn bad_addresses_are_clear_errors() {
        assert!(Transport::open("ttyACM0", None).err().unwrap().to_string().contains("PROTOCOL"));
        assert!(Transport::open("serial:/dev/ttyACM0", None).err().unwrap().to_string().contains("serial:PORT:BAUD"));
        assert!(Transport::open("carrier-pigeon:1", None).err().unwrap().to_string().contains("unknown protocol"));
    }
}
