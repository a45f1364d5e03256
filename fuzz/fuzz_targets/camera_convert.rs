//! The camera conversions (`MJPG`, `YUYV`, `GREY` to luma) on any buffer, for any negotiated
//! size and stride: an error or exactly width x height bytes of luma, never a panic or a read
//! past the buffer; and the frame the capture loop makes of the same buffer
//! (`LumaConverter::frame`, GREY and YUYV viewed in place) resizes to the model input with the
//! same luma. The converter is reused for two buffers, as the capture loop does.
#![no_main]

use follower::camera::convert::{LumaConverter, PixelFormat};
use follower::frame::AreaResizer;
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
    let mut view = LumaConverter::new();
    let mut scratch = Vec::new();
    let mut resizer = AreaResizer::new(8, 6);
    let mut resized = vec![0.0f32; 8 * 6];
    for src in [body, a, b] {
        let converted = conv.convert(format, src, width, height, stride, &mut out).is_ok();
        if converted {
            assert_eq!(out.len(), width * height);
        }
        match view.frame(format, src, width, height, stride, 0.0, 0) {
            Ok(f) => {
                assert!(converted, "a frame where the conversion failed");
                assert_eq!(f.packed_into(&mut scratch), &out[..], "the view's luma is the conversion's");
                resizer.resize(&f, &mut resized);
                assert!(resized.iter().all(|v| (0.0..=1.0 + 1e-5).contains(v)), "luma / 255 in [0, 1]");
            }
            Err(_) => assert!(!converted, "the conversion succeeded where the frame failed"),
        }
    }
});
