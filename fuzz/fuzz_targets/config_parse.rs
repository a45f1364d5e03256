//! Config parsing (`config/follower.toml`): any text through both layers, then every live
//! section validated as `follower fly` does at start. A config must be refused with a message,
//! or accepted with values that nothing downstream panics on: here, every timing the flight
//! derives from it (for any frame rate the source may report) is a representable `Duration`,
//! as the link's sender thread needs.
#![no_main]

use follower::config::Config;
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::time::Duration;

fn duration(what: &str, s: f64) {
    assert!(Duration::try_from_secs_f64(s).is_ok(), "{what} = {s} s is not a duration");
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    // A root that does not exist: relative paths (model, signing key) resolve into nothing.
    let root = Path::new("/nonexistent-fuzz-root");
    let Ok(cfg) = Config::from_toml_str(text, &root.join("config/follower.toml")) else { return };
    assert!(cfg.inference.input_width >= 8 && cfg.inference.input_height >= 8);
    assert!(cfg.control.max_speed_mps.is_finite() && cfg.control.max_speed_mps > 0.0);
    let raw = &cfg.raw;
    let source = raw.source.validate();
    // An absolute signing key path would be read: keep the fuzzer off the file system.
    let link = if raw.link.signing_key_file.trim().is_empty() { raw.link.validate(root).ok() } else { None };
    let failsafe = raw.failsafe.validate();
    let _ = raw.recorder.validate(root);
    if let Some(l) = &link {
        duration("link keepalive period", l.keepalive_period_s);
        assert!(l.keepalive_period_s <= 0.1 + 1e-12, "keepalive below 10 Hz");
    }
    if let Ok(f) = failsafe {
        let fps_list: Vec<f64> = match &source {
            Ok(s) => vec![s.capture.fps as f64, 1.0, 240.0],
            Err(_) => vec![1.0, 30.0, 240.0],
        };
        for fps in fps_list {
            let s = f.settings(fps);
            duration("failsafe frame timeout", s.frame_timeout_s);
            duration("failsafe autopilot timeout", s.autopilot_timeout_s);
            duration("failsafe lost-leader timeout", s.lost_leader_timeout_s);
        }
    }
});
