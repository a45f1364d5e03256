//! The Y4M source (`follower replay FILE.y4m`, `follower fly --source y4m:-`): any bytes as a
//! Y4M stream. It must return frames, a clean end or an error, never panic, and every frame it
//! returns must be consistent (buffer = width x height, finite non-decreasing timestamps, a
//! finite attitude if any). Frames also go through the core's resize, as in a replay.
#![no_main]

use follower::frame::AreaResizer;
use follower::source::{FrameSource, Y4mSource};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(mut src) = Y4mSource::new(std::io::Cursor::new(data), "fuzz".into()) else { return };
    let mut resizer = AreaResizer::new(16, 12);
    let mut input = vec![0.0f32; 16 * 12];
    let mut last_t = f64::NEG_INFINITY;
    for _ in 0..64 {
        match src.next_frame() {
            Ok(Some(f)) => {
                assert_eq!(f.packed().map(<[u8]>::len), Some(f.width() * f.height()));
                assert!(f.t_s().is_finite() && f.t_s() >= last_t, "t {} after {last_t}", f.t_s());
                last_t = f.t_s();
                if let Some(a) = f.attitude_rad() {
                    assert!(a.iter().all(|v| v.is_finite()));
                }
                resizer.resize(&f, &mut input);
                assert!(input.iter().all(|v| (0.0..=1.0).contains(v)));
            }
            Ok(None) => break,
            Err(e) => {
                // After an unrecoverable error the source must end, not loop.
                if !e.is_recoverable() {
                    assert!(matches!(src.next_frame(), Ok(None) | Err(_)));
                    break;
                }
            }
        }
    }
});
