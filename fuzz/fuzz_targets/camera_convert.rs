//! The camera conversions (`MJPG`, `YUYV`, `GREY` to luma) on any buffer, for any negotiated
//! size and stride: an error or exactly width x height bytes of luma, never a panic or a read
//! past the buffer. The converter is reused for two buffers, as the capture loop does.
#![no_main]

use follower::camera::convert::{LumaConverter, PixelFormat};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 5 {
        return;
    }
    let format = PixelFormat::PREFERENCE[(data[0] % 3) as usize];
    // Sizes as a driver might answer: 1..=256 each (the JPEG decoder is capped at them).
    let width = 1 + data[1] as usize;
    let height = 1 + data[2] as usize;
    // 0 = tightly packed; otherwise the row plus or minus up to 127 bytes (less than a row is
    // what a confused driver might say: the converter must cope).
    let row = width * format.bytes_per_pixel().max(1);
    let stride = match data[3] {
        0 => 0,
        s => (row + s as usize).saturating_sub(128).max(1),
    };
    let split = data[4] as usize;
    let body = &data[5..];
    let (a, b) = body.split_at(split.min(body.len()));
    let mut conv = LumaConverter::new();
    let mut out = Vec::new();
    for src in [body, a, b] {
        if conv.convert(format, src, width, height, stride, &mut out).is_ok() {
            assert_eq!(out.len(), width * height);
        }
    }
});
