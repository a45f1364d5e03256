//! Camera conversions on committed fixtures (tests/fixtures/camera/, written by its
//! make_fixtures.py): GREY with padded rows, YUYV, and MJPEG (colour 4:2:2, without Huffman
//! tables, truncated, with a broken header). No camera exists on the build machines; the V4L2
//! capture code is compiled, and the conversions it calls are tested here.

use follower::camera::convert::{ConvertError, LumaConverter, PixelFormat};
use std::path::PathBuf;

const W: usize = 64;
const H: usize = 48;

fn fixture(name: &str) -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/camera").join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// A binary PGM (P5, 8-bit, header without comments).
fn pgm(name: &str) -> Vec<u8> {
    let b = fixture(name);
    let header = format!("P5\n{W} {H}\n255\n");
    assert!(b.starts_with(header.as_bytes()), "{name}: unexpected PGM header");
    b[header.len()..].to_vec()
}

#[test]
fn grey_with_padded_rows_gives_the_exact_luma() {
    let src = fixture("grey_64x48_stride72.raw");
    let mut out = Vec::new();
    LumaConverter::new().convert(PixelFormat::Grey, &src, W, H, 72, &mut out).unwrap();
    assert_eq!(out, pgm("luma_64x48.pgm"));
}

#[test]
fn yuyv_gives_the_exact_luma() {
    let src = fixture("yuyv_64x48.raw");
    let mut out = Vec::new();
    LumaConverter::new().convert(PixelFormat::Yuyv, &src, W, H, 2 * W, &mut out).unwrap();
    assert_eq!(out, pgm("luma_64x48.pgm"));
    // bytesused short of a frame: refused, not read past.
    let e = LumaConverter::new().convert(PixelFormat::Yuyv, &src[..src.len() - 1], W, H, 2 * W, &mut out).unwrap_err();
    assert!(matches!(e, ConvertError::Short { .. }), "{e}");
}

fn max_diff(a: &[u8], b: &[u8]) -> u8 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap()
}

#[test]
fn mjpeg_decodes_to_the_luma_libjpeg_gives() {
    let expected = pgm("mjpeg_64x48.expected.pgm");
    let mut out = Vec::new();
    LumaConverter::new().convert(PixelFormat::Mjpeg, &fixture("mjpeg_64x48.jpg"), W, H, 0, &mut out).unwrap();
    // Two IDCT implementations: equal within a couple of grey levels.
    let d = max_diff(&out, &expected);
    assert!(d <= 3, "max difference {d} to libjpeg");
    // And close to the card's true luma (JPEG is lossy).
    let truth = pgm("luma_64x48.pgm");
    let mean: f64 = out.iter().zip(&truth).map(|(a, b)| a.abs_diff(*b) as f64).sum::<f64>() / truth.len() as f64;
    assert!(mean < 6.0, "mean error {mean} to the test card");
}

#[test]
fn webcam_mjpeg_without_huffman_tables_decodes_the_same() {
    let mut with = Vec::new();
    let mut without = Vec::new();
    LumaConverter::new().convert(PixelFormat::Mjpeg, &fixture("mjpeg_64x48.jpg"), W, H, 0, &mut with).unwrap();
    LumaConverter::new().convert(PixelFormat::Mjpeg, &fixture("mjpeg_64x48_nodht.jpg"), W, H, 0, &mut without).unwrap();
    assert_eq!(with, without);
}

#[test]
fn corrupt_jpegs_are_refused_so_the_frame_is_dropped() {
    let mut out = Vec::new();
    for name in ["mjpeg_64x48_truncated.jpg", "mjpeg_64x48_badheader.jpg"] {
        let e = LumaConverter::new().convert(PixelFormat::Mjpeg, &fixture(name), W, H, 0, &mut out).unwrap_err();
        assert!(matches!(e, ConvertError::Corrupt(_)), "{name}: {e}");
    }
    // A JPEG of another size than negotiated is refused too.
    let e = LumaConverter::new()
        .convert(PixelFormat::Mjpeg, &fixture("mjpeg_64x48.jpg"), 640, 480, 0, &mut out)
        .unwrap_err();
    assert!(matches!(e, ConvertError::Corrupt(_)), "{e}");
    // Random bytes, many seeds: never a panic.
    let good = fixture("mjpeg_64x48.jpg");
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    for _ in 0..300 {
        let mut b = good.clone();
        for _ in 0..8 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let i = (x as usize) % b.len();
            b[i] = (x >> 32) as u8;
        }
        let _ = LumaConverter::new().convert(PixelFormat::Mjpeg, &b, W, H, 0, &mut out);
    }
}
