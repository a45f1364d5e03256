//! Y4M (YUV4MPEG2) source, through the `y4m` crate: mono or 4:2:0 (any 8-bit colour space),
//! the luma plane is taken. Timestamps are frame index / frame rate from the header.
//!
//! The crate reports both a clean end and a truncated frame as `EOF`; a byte counter under it
//! tells them apart (no byte of the next frame read = clean end).

use std::io::Read;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use super::{FrameSource, SourceError};
use crate::frame::FrameRef;

/// Counts the bytes the decoder pulls.
struct Counting<R> {
    inner: R,
    count: Arc<AtomicU64>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.count.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}

/// A Y4M stream.
pub struct Y4mSource<R: Read> {
    decoder: y4m::Decoder<Counting<R>>,
    count: Arc<AtomicU64>,
    luma: Vec<u8>,
    width: usize,
    height: usize,
    frame_bytes: u64,
    fps: f64,
    index: u64,
    name: String,
    done: bool,
}

impl<R: Read> Y4mSource<R> {
    /// Reads the header. `name` is used in messages.
    pub fn new(reader: R, name: String) -> Result<Self, SourceError> {
        let count = Arc::new(AtomicU64::new(0));
        let decoder = y4m::Decoder::new(Counting { inner: reader, count: count.clone() }).map_err(|e| match e {
            y4m::Error::EOF => SourceError::Format(format!("{name}: empty or truncated Y4M header")),
            other => SourceError::Format(format!("{name}: not a readable Y4M stream ({other})")),
        })?;
        let cs = decoder.get_colorspace();
        if cs.get_bit_depth() != 8 {
            return Err(SourceError::Format(format!(
                "{name}: {cs:?} has {} bits per sample; only 8-bit Y4M is read (convert with ffmpeg -pix_fmt gray)",
                cs.get_bit_depth()
            )));
        }
        let rate = decoder.get_framerate();
        if rate.num == 0 || rate.den == 0 {
            return Err(SourceError::Format(format!("{name}: frame rate {}:{} in the header is not usable", rate.num, rate.den)));
        }
        let (width, height) = (decoder.get_width(), decoder.get_height());
        let fps = rate.num as f64 / rate.den as f64;
        // The frame size the crate reads: header "FRAME\n" + planes.
        let chroma = match cs {
            y4m::Colorspace::Cmono => 0,
            y4m::Colorspace::C422 => 2 * width.div_ceil(2) * height,
            y4m::Colorspace::C444 => 2 * width * height,
            _ => 2 * width.div_ceil(2) * height.div_ceil(2),
        };
        let frame_bytes = (6 + width * height + chroma) as u64;
        Ok(Self { decoder, count, luma: vec![0; width * height], width, height, frame_bytes, fps, index: 0, name, done: false })
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
}

impl<R: Read> FrameSource for Y4mSource<R> {
    fn next_frame(&mut self) -> Result<Option<FrameRef<'_>>, SourceError> {
        if self.done {
            return Ok(None);
        }
        let before = self.count.load(Ordering::Relaxed);
        match self.decoder.read_frame() {
            Ok(frame) => {
                self.luma.copy_from_slice(frame.get_y_plane());
            }
            Err(e) => {
                self.done = true;
                let got = self.count.load(Ordering::Relaxed) - before;
                return match e {
                    y4m::Error::EOF if got == 0 => Ok(None),
                    y4m::Error::EOF => Err(SourceError::Truncated { frame: self.index, got, need: self.frame_bytes }),
                    y4m::Error::IoError(io) => Err(SourceError::Io { frame: self.index, source: io }),
                    other => {
                        Err(SourceError::Corrupt { frame: self.index, detail: format!("{other} in {}", self.name), recoverable: false })
                    }
                };
            }
        }
        let t = self.index as f64 / self.fps;
        let f = FrameRef::new(&self.luma, self.width, self.height, t, self.index).map_err(|e| SourceError::Corrupt {
            frame: self.index,
            detail: e.to_string(),
            recoverable: false,
        })?;
        self.index += 1;
        Ok(Some(f))
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        Some(self.fps)
    }

    fn describe(&self) -> String {
        format!("Y4M {} ({}x{}, {} fps)", self.name, self.width, self.height, self.fps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clip(colour: &str, w: usize, h: usize, frames: usize) -> Vec<u8> {
        let mut v = format!("YUV4MPEG2 W{w} H{h} F24:1 Ip A1:1 C{colour}\n").into_bytes();
        let chroma = if colour == "mono" { 0 } else { 2 * w.div_ceil(2) * h.div_ceil(2) };
        for k in 0..frames {
            v.extend_from_slice(b"FRAME\n");
            v.extend((0..w * h).map(|i| ((i + k) % 251) as u8));
            v.extend(std::iter::repeat_n(128u8, chroma));
        }
        v
    }

    fn read_all(bytes: Vec<u8>) -> (Vec<(u64, f64, u8)>, Option<SourceError>) {
        let mut s = Y4mSource::new(std::io::Cursor::new(bytes), "test".into()).unwrap();
        let mut out = vec![];
        loop {
            match s.next_frame() {
                Ok(Some(f)) => out.push((f.index(), f.t_s(), f.luma()[0])),
                Ok(None) => return (out, None),
                Err(e) => return (out, Some(e)),
            }
        }
    }

    #[test]
    fn reads_mono_and_420_luma_with_timestamps() {
        for cs in ["mono", "420jpeg", "420"] {
            let (frames, err) = read_all(clip(cs, 6, 4, 3));
            assert!(err.is_none(), "{cs}: {err:?}");
            assert_eq!(frames, vec![(0, 0.0, 0), (1, 1.0 / 24.0, 1), (2, 2.0 / 24.0, 2)], "{cs}");
        }
    }

    #[test]
    fn truncation_is_reported_not_mistaken_for_the_end() {
        let mut bytes = clip("mono", 6, 4, 3);
        bytes.truncate(bytes.len() - 5);
        let (frames, err) = read_all(bytes);
        assert_eq!(frames.len(), 2);
        let e = err.unwrap();
        assert!(matches!(e, SourceError::Truncated { frame: 2, got: 25, need: 30 }), "{e:?}");
        assert!(!e.is_recoverable());
        // A cut inside the FRAME marker, too.
        let mut bytes = clip("mono", 6, 4, 2);
        bytes.extend_from_slice(b"FRA");
        let (frames, err) = read_all(bytes);
        assert_eq!(frames.len(), 2);
        assert!(matches!(err, Some(SourceError::Truncated { frame: 2, .. })));
    }

    #[test]
    fn garbage_is_a_format_error() {
        assert!(matches!(Y4mSource::new(std::io::Cursor::new(b"hello world\n".to_vec()), "x".into()), Err(SourceError::Format(_))));
        assert!(matches!(Y4mSource::new(std::io::Cursor::new(Vec::new()), "x".into()), Err(SourceError::Format(_))));
        let mut bytes = clip("mono", 6, 4, 1);
        bytes.extend_from_slice(b"FRAMX\n");
        bytes.extend_from_slice(&[0; 24]);
        let (frames, err) = read_all(bytes);
        assert_eq!(frames.len(), 1);
        assert!(matches!(err, Some(SourceError::Corrupt { .. })), "{err:?}");
    }
}
