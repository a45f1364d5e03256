//! `heartbeat`: an autopilot HEARTBEAT arrives, while this binary sends its own.

use super::*;

/// What the heartbeat wait saw.
#[derive(Debug, Clone, Default)]
pub(super) struct Heard {
    messages: u64,
    other_heartbeats: u64,
}

pub(super) fn check_heartbeat(params: &LinkParams, timeout: Duration) -> Line {
    let address = params.address.clone();
    let (tx, rx) = mpsc::channel::<Result<String, String>>();
    let stop = Arc::new(AtomicBool::new(false));
    let heard = Arc::new(std::sync::Mutex::new(Heard::default()));
    let t0 = Instant::now();
    {
        let (params, stop, heard) = (params.clone(), stop.clone(), heard.clone());
        let spawned = std::thread::Builder::new().name("check-heartbeat".into()).spawn(move || {
            // The link's own transport (the same as `follower fly` opens, signing included).
            let conn = match params.open_transport() {
                Ok(c) => Arc::<dyn Transport>::from(c),
                Err(e) => {
                    let _ = tx.send(Err(format!("cannot open {}: {e}", params.address)));
                    return;
                }
            };
            // Our own HEARTBEAT at 1 Hz while waiting.
            {
                let (conn, stop, sysid) = (conn.clone(), stop.clone(), params.system_id);
                let _ = std::thread::Builder::new().name("check-heartbeat-tx".into()).spawn(move || {
                    let mut seq = 0u8;
                    while !stop.load(Ordering::SeqCst) {
                        let h = mavlink::MavHeader {
                            system_id: u32::from(sysid),
                            component_id: messages::COMPONENT_ID,
                            sequence: seq,
                        };
                        seq = seq.wrapping_add(1);
                        let _ = conn.send(&h, &messages::heartbeat());
                        for _ in 0..10 {
                            if stop.load(Ordering::SeqCst) {
                                return;
                            }
                            std::thread::sleep(Duration::from_millis(100));
                        }
                    }
                });
            }
            while !stop.load(Ordering::SeqCst) {
                let mut found = None;
                let r = conn.recv(&mut |header, msg| {
                    let mut h = crate::civil::lock(&heard);
                    h.messages += 1;
                    let MavMessage::HEARTBEAT(hb) = msg else { return };
                    let sysid = header.system_id;
                    let wanted = params.autopilot_system_id.is_none_or(|w| u32::from(w) == sysid);
                    if !autopilot::is_autopilot_heartbeat(header.component_id, &hb) || !wanted {
                        h.other_heartbeats += 1;
                        return;
                    }
                    let kind = autopilot::kind_of(&hb);
                    found.get_or_insert(format!(
                        "system {sysid}: {} {:?}, mode {}, {}, status {:?}",
                        kind.name(),
                        hb.mavtype,
                        autopilot::mode_name(kind, hb.custom_mode),
                        if autopilot::is_armed(&hb) { "ARMED" } else { "disarmed" },
                        hb.system_status
                    ));
                });
                if let Some(detail) = found {
                    let _ = tx.send(Ok(detail));
                    return;
                }
                if r.is_err() {
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        });
        if let Err(e) = spawned {
            return Line::new("heartbeat", Status::Fail, format!("cannot start a thread: {e}"));
        }
    }
    let r = rx.recv_timeout(timeout);
    stop.store(true, Ordering::SeqCst);
    let heard = crate::civil::lock(&heard).clone();
    match r {
        Ok(Ok(d)) => Line::new(
            "heartbeat",
            Status::Pass,
            format!("{d} (after {:.1} s on {address})", t0.elapsed().as_secs_f64()),
        ),
        Ok(Err(e)) => Line::new("heartbeat", Status::Fail, e),
        Err(_) => {
            let seen = if heard.messages == 0 {
                "nothing received".to_string()
            } else {
                format!(
                    "{} messages received, {} heartbeats from others (ground station, companion, or another system id)",
                    heard.messages, heard.other_heartbeats
                )
            };
            let who =
                params.autopilot_system_id.map_or("an autopilot".to_string(), |s| format!("autopilot system {s}"));
            Line::new(
                "heartbeat",
                Status::Fail,
                format!("missing: no HEARTBEAT from {who} on {address} within {:.1} s ({seen})", timeout.as_secs_f64()),
            )
        }
    }
}
