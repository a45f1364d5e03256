//! `follower fly` under systemd's notify protocol: a fake `$NOTIFY_SOCKET` (a datagram socket
//! here) and `$WATCHDOG_USEC`, Y4M frames on stdin, a UDP link to nobody. The binary must say
//! `READY=1` once it is up, `WATCHDOG=1` at least every half of the watchdog timeout while its
//! frame loop turns, stop pinging when the loop is stuck (here: blocked reading a stalled
//! stdin, which a healthy loop never is for long), and say `STOPPING=1` on the way out.

mod common;

use std::io::Write;
use std::os::unix::net::UnixDatagram;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn fly_notifies_ready_pings_the_watchdog_while_the_loop_turns_and_says_stopping() {
    let d = tempfile::tempdir().unwrap();
    let model = common::write(d.path(), "identity.onnx", &common::onnx::elementwise("Identity", 96, 72));
    let config = common::write(
        d.path(),
        "follower.toml",
        format!(
            "[inference]\nmodel = {:?}\n\n[recorder]\ndir = {:?}\n",
            model.display().to_string(),
            d.path().join("flights").display().to_string()
        )
        .as_bytes(),
    );
    let sock_path = d.path().join("notify");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    let nobody = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();

    let mut child = Command::new(env!("CARGO_BIN_EXE_follower"))
        .args(["fly", "--config", config.to_str().unwrap(), "--source", "y4m:-", "--link"])
        .arg(format!("udpout:{}", nobody.local_addr().unwrap()))
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "400000")
        .env_remove("WATCHDOG_PID")
        .env("RUST_LOG", "info")
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let t0 = Instant::now();
    let feeder = std::thread::spawn(move || {
        // 1.2 s of frames at 20 fps, then 1.5 s of silence with stdin open, then the end.
        stdin.write_all(b"YUV4MPEG2 W96 H72 F20:1 Ip A1:1 Cmono\n").unwrap();
        let frame = vec![60u8; 96 * 72];
        for _ in 0..24 {
            stdin.write_all(b"FRAME\n").unwrap();
            stdin.write_all(&frame).unwrap();
            stdin.flush().unwrap();
            std::thread::sleep(Duration::from_millis(50));
        }
        let stalled = t0.elapsed();
        std::thread::sleep(Duration::from_millis(1500));
        let resumed = t0.elapsed();
        drop(stdin);
        (stalled, resumed)
    });

    let mut got: Vec<(Duration, String)> = Vec::new();
    let mut buf = [0u8; 512];
    let status = loop {
        if let Ok(n) = sock.recv(&mut buf) {
            got.push((t0.elapsed(), String::from_utf8_lossy(&buf[..n]).into_owned()));
        }
        if let Some(s) = child.try_wait().unwrap() {
            // Whatever is still queued.
            while let Ok(n) = sock.recv(&mut buf) {
                got.push((t0.elapsed(), String::from_utf8_lossy(&buf[..n]).into_owned()));
            }
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "fly did not end: {got:?}");
    };
    let (stalled, resumed) = feeder.join().unwrap();
    let mut log = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut log).unwrap();
    assert!(status.success(), "{status}\n{log}");
    let kinds: Vec<&str> = got.iter().map(|(_, m)| m.as_str()).collect();
    println!("{got:?}");

    assert_eq!(kinds.first(), Some(&"READY=1"), "{kinds:?}");
    assert!(kinds.iter().any(|k| k.starts_with("STATUS=flying")), "{kinds:?}");
    assert_eq!(kinds.last(), Some(&"STOPPING=1"), "{kinds:?}");
    let ready = got[0].0;
    let pings: Vec<Duration> = got.iter().filter(|(_, m)| m == "WATCHDOG=1").map(|(t, _)| *t).collect();
    assert!(pings.iter().all(|t| *t >= ready), "a ping before READY=1: {got:?}");

    // While frames flow (from READY to the stall), a ping at least every 200 ms (half of
    // 400 ms), with some slack for a loaded machine.
    let flowing: Vec<Duration> = pings.iter().copied().filter(|t| *t <= stalled).collect();
    assert!(flowing.len() >= 3, "pings while the loop turns: {flowing:?} (ready at {ready:?}, stall at {stalled:?})");
    for w in flowing.windows(2) {
        assert!(w[1] - w[0] <= Duration::from_millis(320), "a gap of {:?} between pings: {flowing:?}", w[1] - w[0]);
    }
    // Stuck in the read: the pings stop (after the 0.5 s a Y4M turn may take, plus one
    // interval), so that systemd would restart a loop that stays stuck.
    let late: Vec<Duration> =
        pings.iter().copied().filter(|t| *t > stalled + Duration::from_millis(900) && *t < resumed).collect();
    assert!(
        late.is_empty(),
        "pings while the loop was stuck: {late:?} (stalled at {stalled:?}, resumed at {resumed:?})"
    );
}
