//! Camera pixel formats to 8-bit luma, the flight core's frame format.
//!
//! - `GREY`: luma already; rows may be padded (`stride` = bytes per line >= width).
//! - `YUYV` (4:2:2, Y0 U Y1 V): the Y bytes, every other byte; rows may be padded.
//! - `MJPG`: each buffer is one JPEG, decoded by `zune-jpeg` straight to luma (for YCbCr
//!   JPEGs that is the Y plane, without a colour conversion). Webcam MJPEG often leaves out the
//!   Huffman tables (the AVI1 convention); the decoder supplies the standard ones. A buffer
//!   that does not decode, has no end-of-image marker (truncated in transfer), or has another
//!   size than the one negotiated is reported as [`ConvertError::Corrupt`]: the caller drops
//!   that frame and counts it.
//!
//! Sizes come from the driver's answer to the format request, and the byte count from the
//! buffer's `bytesused`, never the buffer length (which is the allocation, often larger).

use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

use crate::frame::FrameRef;

/// The capture formats this binary asks for, in order of preference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 8-bit greyscale (`GREY`).
    Grey,
    /// Packed 4:2:2 (`YUYV`).
    Yuyv,
    /// Motion JPEG (`MJPG`).
    Mjpeg,
}

impl PixelFormat {
    /// The preference order of the issue: GREY, YUYV, MJPG.
    pub const PREFERENCE: [PixelFormat; 3] = [PixelFormat::Grey, PixelFormat::Yuyv, PixelFormat::Mjpeg];

    /// The V4L2 four-character code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Grey => *b"GREY",
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Mjpeg => *b"MJPG",
        }
    }

    /// The format for a four-character code, if it is one of ours.
    pub fn from_fourcc(code: [u8; 4]) -> Option<PixelFormat> {
        PixelFormat::PREFERENCE.into_iter().find(|f| f.fourcc() == code)
    }

    /// Bytes per pixel in a row (MJPEG: not applicable, 0).
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Grey => 1,
            PixelFormat::Yuyv => 2,
            PixelFormat::Mjpeg => 0,
        }
    }
}

/// Why a buffer could not be turned into a frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    /// The buffer is shorter than the format needs.
    #[error("buffer holds {got} bytes, {need} needed for {width}x{height}")]
    Short {
        /// Bytes needed.
        need: usize,
        /// Bytes present (`bytesused`).
        got: usize,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
    },
    /// A corrupt or truncated JPEG.
    #[error("corrupt JPEG: {0}")]
    Corrupt(String),
    /// A buffer that converted but does not make a frame (an empty size, a non-finite
    /// timestamp).
    #[error("not a frame: {0}")]
    Frame(String),
}

fn row_layout(width: usize, height: usize, stride: usize, bpp: usize, len: usize) -> Result<usize, ConvertError> {
    let row = width * bpp;
    let stride = if stride == 0 { row } else { stride.max(row) };
    // The last row needs no padding after it.
    let need = stride * height.saturating_sub(1) + row;
    if len < need {
        return Err(ConvertError::Short { need, got: len, width, height });
    }
    Ok(stride)
}

/// `GREY` to luma. `out` is resized to `width * height`.
pub fn grey_to_luma(
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    out: &mut Vec<u8>,
) -> Result<(), ConvertError> {
    view(PixelFormat::Grey, src, width, height, stride, 0.0, 0)?.copy_luma_into(out);
    Ok(())
}

/// `YUYV` to luma (the Y bytes). `out` is resized to `width * height`.
pub fn yuyv_to_luma(
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    out: &mut Vec<u8>,
) -> Result<(), ConvertError> {
    view(PixelFormat::Yuyv, src, width, height, stride, 0.0, 0)?.copy_luma_into(out);
    Ok(())
}

/// A GREY or YUYV buffer as a frame viewed in place: the driver's stride (0: packed) checked
/// against the buffer's `bytesused` bytes.
fn view(
    format: PixelFormat,
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    t_s: f64,
    index: u64,
) -> Result<FrameRef<'_>, ConvertError> {
    let step = format.bytes_per_pixel();
    let stride = row_layout(width, height, stride, step, src.len())?;
    FrameRef::strided(src, width, height, stride, step, t_s, index).map_err(|e| ConvertError::Frame(e.to_string()))
}

/// The standard Huffman tables (JPEG spec Annex K.3, the four tables in one DHT segment).
/// UVC cameras leave them out of each MJPEG frame ("the exact table necessary is given in
/// the OpenDML spec"); [`LumaConverter`] inserts them when a frame has none.
const STANDARD_DHT: [u8; 420] = [
    0xFF, 0xC4, 0x01, 0xA2, 0x00, 0x00, 0x01, 0x05, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00,
    0x00, 0x00, 0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B, 0x10, 0x00, 0x02, 0x01, 0x03,
    0x03, 0x02, 0x04, 0x03, 0x05, 0x05, 0x04, 0x04, 0x00, 0x00, 0x01, 0x7D, 0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05,
    0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07, 0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42,
    0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0, 0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25,
    0x26, 0x27, 0x28, 0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6A, 0x73, 0x74,
    0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96,
    0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7,
    0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8,
    0xD9, 0xDA, 0xE1, 0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7,
    0xF8, 0xF9, 0xFA, 0x01, 0x00, 0x03, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x00, 0x00, 0x00, 0x00,
    0x00, 0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B, 0x11, 0x00, 0x02, 0x01, 0x02, 0x04,
    0x04, 0x03, 0x04, 0x07, 0x05, 0x04, 0x04, 0x00, 0x01, 0x02, 0x77, 0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21,
    0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71, 0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1,
    0x09, 0x23, 0x33, 0x52, 0xF0, 0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19,
    0x1A, 0x26, 0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6A, 0x73, 0x74,
    0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95,
    0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6,
    0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7,
    0xD8, 0xD9, 0xDA, 0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];

/// Whether the JPEG has a DHT segment before its first scan.
fn has_dht(src: &[u8]) -> bool {
    let mut i = 2;
    while i + 4 <= src.len() {
        if src[i] != 0xFF {
            return false;
        }
        let marker = src[i + 1];
        if marker == 0xFF {
            i += 1; // fill byte
            continue;
        }
        if marker == 0xC4 {
            return true;
        }
        if marker == 0xDA || marker == 0xD9 {
            return false;
        }
        let len = u16::from_be_bytes([src[i + 2], src[i + 3]]) as usize;
        i += 2 + len;
    }
    false
}

/// Whether the JPEG ends with an end-of-image marker (`FF D9`), allowing zero padding after
/// it (some cameras pad `bytesused` to a multiple of a block).
fn has_eoi(src: &[u8]) -> bool {
    let mut end = src.len();
    while end > 0 && src[end - 1] == 0 {
        end -= 1;
    }
    end >= 2 && src[end - 2] == 0xFF && src[end - 1] == 0xD9
}

/// `MJPG` to luma. `width`/`height` are the negotiated size: a JPEG of another size is
/// refused. `out` is resized to `width * height`; `scratch` holds a copy of the frame with the
/// standard Huffman tables inserted when it has none (reused from frame to frame).
pub fn mjpeg_to_luma(
    src: &[u8],
    width: usize,
    height: usize,
    out: &mut Vec<u8>,
    scratch: &mut Vec<u8>,
) -> Result<(), ConvertError> {
    if src.len() < 4 || src[0] != 0xFF || src[1] != 0xD8 {
        return Err(ConvertError::Corrupt("no start-of-image marker".into()));
    }
    if !has_eoi(src) {
        return Err(ConvertError::Corrupt("no end-of-image marker (truncated)".into()));
    }
    let src = if has_dht(src) {
        src
    } else {
        scratch.clear();
        scratch.extend_from_slice(&src[..2]);
        scratch.extend_from_slice(&STANDARD_DHT);
        scratch.extend_from_slice(&src[2..]);
        &scratch[..]
    };
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::Luma)
        .set_max_width(width.max(1))
        .set_max_height(height.max(1));
    let mut dec = JpegDecoder::new_with_options(ZCursor::new(src), options);
    dec.decode_headers().map_err(|e| ConvertError::Corrupt(format!("{e:?}")))?;
    let (w, h) = dec.dimensions().ok_or_else(|| ConvertError::Corrupt("no frame header".into()))?;
    if (w, h) != (width, height) {
        return Err(ConvertError::Corrupt(format!("JPEG is {w}x{h}, {width}x{height} negotiated")));
    }
    let size = dec.output_buffer_size().ok_or_else(|| ConvertError::Corrupt("unknown output size".into()))?;
    if size != width * height {
        return Err(ConvertError::Corrupt(format!("decoder gives {size} bytes for {width}x{height} luma")));
    }
    out.resize(size, 0);
    dec.decode_into(out).map_err(|e| ConvertError::Corrupt(format!("{e:?}")))?;
    Ok(())
}

/// Converts any of the three formats, keeping its buffers from frame to frame.
#[derive(Debug, Default)]
pub struct LumaConverter {
    scratch: Vec<u8>,
    /// Decoded MJPEG luma, for [`LumaConverter::frame`].
    luma: Vec<u8>,
}

impl LumaConverter {
    /// A converter.
    pub fn new() -> Self {
        Self::default()
    }

    /// `src` (the `bytesused` bytes of one buffer) in `format` to luma in `out`.
    pub fn convert(
        &mut self,
        format: PixelFormat,
        src: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        out: &mut Vec<u8>,
    ) -> Result<(), ConvertError> {
        match format {
            PixelFormat::Grey => grey_to_luma(src, width, height, stride, out),
            PixelFormat::Yuyv => yuyv_to_luma(src, width, height, stride, out),
            PixelFormat::Mjpeg => mjpeg_to_luma(src, width, height, out, &mut self.scratch),
        }
    }

    /// `src` (the `bytesused` bytes of one buffer) as a frame. GREY and YUYV are viewed in
    /// place ([`FrameRef::strided`]): the resize to the model input reads the driver's buffer
    /// once, where a conversion to packed luma first took 86 us per 640x480 YUYV frame
    /// (`benches/bench/bench.json` at 3cd60d7). MJPEG is decoded into the converter's buffer.
    #[allow(clippy::too_many_arguments)]
    pub fn frame<'a>(
        &'a mut self,
        format: PixelFormat,
        src: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
        t_s: f64,
        index: u64,
    ) -> Result<FrameRef<'a>, ConvertError> {
        match format {
            PixelFormat::Grey | PixelFormat::Yuyv => view(format, src, width, height, stride, t_s, index),
            PixelFormat::Mjpeg => {
                mjpeg_to_luma(src, width, height, &mut self.luma, &mut self.scratch)?;
                FrameRef::new(&self.luma, width, height, t_s, index).map_err(|e| ConvertError::Frame(e.to_string()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_with_and_without_row_padding() {
        let src: Vec<u8> = (0..12).collect();
        let mut out = Vec::new();
        grey_to_luma(&src, 4, 3, 0, &mut out).unwrap();
        assert_eq!(out, src);
        // Stride 5: one padding byte per row (the last row needs none).
        let padded = [0, 1, 2, 3, 99, 4, 5, 6, 7, 99, 8, 9, 10, 11];
        grey_to_luma(&padded, 4, 3, 5, &mut out).unwrap();
        assert_eq!(out, src);
        assert!(matches!(grey_to_luma(&padded[..13], 4, 3, 5, &mut out), Err(ConvertError::Short { .. })));
    }

    #[test]
    fn yuyv_takes_the_y_bytes() {
        // 2x2: Y0 U Y1 V per pair.
        let src = [10, 128, 20, 128, 30, 0, 40, 255];
        let mut out = Vec::new();
        yuyv_to_luma(&src, 2, 2, 0, &mut out).unwrap();
        assert_eq!(out, [10, 20, 30, 40]);
        assert!(yuyv_to_luma(&src[..7], 2, 2, 0, &mut out).is_err());
    }

    #[test]
    fn yuyv_rows_of_whole_blocks_and_a_remainder_with_row_padding() {
        // 100 pixels a row: three 32-pixel blocks and 4 left over; rows padded to 208 bytes.
        let (w, h, stride) = (100usize, 3usize, 208usize);
        let src: Vec<u8> = (0..stride * h).map(|i| (i * 37 % 253) as u8).collect();
        let mut out = Vec::new();
        yuyv_to_luma(&src, w, h, stride, &mut out).unwrap();
        let want: Vec<u8> =
            (0..h).flat_map(|y| (0..w).map(move |x| (y, x))).map(|(y, x)| src[y * stride + 2 * x]).collect();
        assert_eq!(out, want);
    }

    #[test]
    fn frames_view_grey_and_yuyv_in_place_and_decode_mjpeg() {
        let (w, h, stride) = (100usize, 3usize, 208usize);
        let src: Vec<u8> = (0..stride * h).map(|i| (i * 37 % 253) as u8).collect();
        let mut packed = Vec::new();
        yuyv_to_luma(&src, w, h, stride, &mut packed).unwrap();
        let mut c = LumaConverter::new();
        let f = c.frame(PixelFormat::Yuyv, &src, w, h, stride, 1.5, 7).unwrap();
        assert_eq!((f.width(), f.height(), f.t_s(), f.index()), (w, h, 1.5, 7));
        assert_eq!(f.packed_into(&mut Vec::new()), &packed[..]);
        let grey: Vec<u8> = (0..12).collect();
        let f = c.frame(PixelFormat::Grey, &grey, 4, 3, 0, 0.0, 0).unwrap();
        assert_eq!(f.packed(), Some(&grey[..]));
        assert!(matches!(
            c.frame(PixelFormat::Yuyv, &src[..100], w, h, stride, 0.0, 0),
            Err(ConvertError::Short { .. })
        ));
        assert!(matches!(c.frame(PixelFormat::Grey, &grey, 4, 3, 0, f64::NAN, 0), Err(ConvertError::Frame(_))));
        assert!(matches!(
            c.frame(PixelFormat::Mjpeg, b"\xFF\xD8junk\xFF\xD9", 4, 3, 0, 0.0, 0),
            Err(ConvertError::Corrupt(_))
        ));
    }

    #[test]
    fn jpeg_garbage_is_corrupt_not_a_panic() {
        let mut out = Vec::new();
        for bad in [
            &b""[..],
            b"\xFF\xD8",
            b"\xFF\xD8garbage\xFF\xD9",
            b"not a jpeg at all",
            b"\xFF\xD8\xFF\xDB\x00\x43\xFF\xD9",
        ] {
            assert!(
                matches!(mjpeg_to_luma(bad, 8, 8, &mut out, &mut Vec::new()), Err(ConvertError::Corrupt(_))),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn eoi_detection_allows_zero_padding() {
        assert!(has_eoi(b"\xFF\xD8....\xFF\xD9"));
        assert!(has_eoi(b"\xFF\xD8....\xFF\xD9\x00\x00\x00"));
        assert!(!has_eoi(b"\xFF\xD8....\xFF"));
    }

    #[test]
    fn the_standard_tables_parse_as_four_tables() {
        assert_eq!(&STANDARD_DHT[..4], &[0xFF, 0xC4, 0x01, 0xA2]);
        let mut k = 4;
        let mut classes = Vec::new();
        while k < STANDARD_DHT.len() {
            let n: usize = STANDARD_DHT[k + 1..k + 17].iter().map(|&b| b as usize).sum();
            classes.push((STANDARD_DHT[k], n));
            k += 17 + n;
        }
        assert_eq!(k, STANDARD_DHT.len());
        assert_eq!(classes, [(0x00, 12), (0x10, 162), (0x01, 12), (0x11, 162)]);
        assert!(has_dht(&[&[0xFF, 0xD8][..], &STANDARD_DHT[..]].concat()));
        assert!(!has_dht(&[0xFF, 0xD8, 0xFF, 0xDA, 0, 2]));
    }

    #[test]
    fn fourcc_round_trip() {
        for f in PixelFormat::PREFERENCE {
            assert_eq!(PixelFormat::from_fourcc(f.fourcc()), Some(f));
        }
        assert_eq!(PixelFormat::from_fourcc(*b"NV12"), None);
    }
}
