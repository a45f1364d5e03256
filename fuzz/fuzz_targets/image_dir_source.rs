//! The image-folder source (`follower replay FOLDER --fps N`): the input is split into up to
//! three files (PNG or JPEG by name) in a fresh folder, read in name order. It must return
//! frames or an error naming the file, never panic; frames are width x height luma.
#![no_main]

use follower::source::{FrameSource, ImageDirSource};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.is_empty() {
        return;
    }
    // First byte: how many files (1..=3) and their kinds; the rest split at 0xFF 0x00 0xFF
    // 0x00 separators (or all in one file).
    let n = 1 + (data[0] % 3) as usize;
    let kinds = data[0] / 3;
    let body = &data[1..];
    let sep: &[u8] = &[0xFF, 0x00, 0xFF, 0x00];
    let mut parts: Vec<&[u8]> = Vec::new();
    let mut rest = body;
    while parts.len() + 1 < n {
        match rest.windows(sep.len()).position(|w| w == sep) {
            Some(k) => {
                parts.push(&rest[..k]);
                rest = &rest[k + sep.len()..];
            }
            None => break,
        }
    }
    parts.push(rest);
    let dir = tempfile::tempdir_in(std::env::var_os("FUZZ_TMP").unwrap_or_else(|| "/dev/shm".into()))
        .or_else(|_| tempfile::tempdir())
        .unwrap();
    for (i, p) in parts.iter().enumerate() {
        let ext = if (kinds >> i) & 1 == 0 { "png" } else { "jpg" };
        std::fs::write(dir.path().join(format!("{i:03}.{ext}")), p).unwrap();
    }
    let Ok(mut src) = ImageDirSource::open(dir.path(), 10.0) else { return };
    for _ in 0..4 {
        match src.next_frame() {
            Ok(Some(f)) => assert_eq!(f.packed().map(<[u8]>::len), Some(f.width() * f.height())),
            Ok(None) => break,
            Err(e) => {
                assert!(e.to_string().contains(".png") || e.to_string().contains(".jpg"), "{e}");
                break;
            }
        }
    }
});
