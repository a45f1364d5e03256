//! The MAVLink receive path: bytes from the autopilot, as UDP datagrams or as a serial byte
//! stream, with or without signing, through the link's decoder and its state tracking
//! (`follower::link::fuzzing::ReceiveHarness`). Never a panic, and the view of the autopilot
//! stays consistent: in particular the failsafe never lets a velocity through unless a fresh
//! HEARTBEAT said armed and in the control mode.
#![no_main]

use follower::link::fuzzing::ReceiveHarness;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.is_empty() {
        return;
    }
    // First byte: bit 0 serial stream vs datagrams, bit 1 signing, bit 2 a fixed autopilot id.
    let mode = data[0];
    let key = (mode & 2 != 0).then_some([0x5A; 32]);
    let wanted = (mode & 4 != 0).then_some(7);
    let mut h = ReceiveHarness::new(wanted, key);
    let body = &data[1..];
    if mode & 1 != 0 {
        // Serial: the bytes arrive in two reads, split where the second byte says.
        let k = body.first().map_or(0, |&b| b as usize).min(body.len());
        h.stream(&body[..k]);
        h.check().unwrap();
        h.stream(&body[k..]);
    } else {
        // UDP: datagrams separated by the (unlikely) marker "\n--\n".
        let mut rest = body;
        loop {
            match rest.windows(4).position(|w| w == b"\n--\n") {
                Some(k) => {
                    h.datagram(&rest[..k]);
                    h.check().unwrap();
                    rest = &rest[k + 4..];
                }
                None => {
                    h.datagram(rest);
                    break;
                }
            }
        }
    }
    h.check().unwrap();
});
