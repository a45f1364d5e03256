//! Y4M (YUV4MPEG2) source, through the `y4m` crate: mono or 4:2:0 (any 8-bit colour space),
//! the luma plane is taken.
//!
//! Timestamps: frame index / frame rate from the header, unless the frame header carries the
//! flight recorder's parameters (`crate::recorder`): `FRAME Xt=<s> Xi=<index>` gives the
//! frame's own timestamp and index (a camera flight's frames are not evenly spaced, and the
//! recorder may have dropped some), and `Xr=<rad> Xp=<rad>` the follower's roll and pitch,
//! which the frame carries to the core ([`FrameRef::with_attitude`]). So a replay of a recorded
//! flight sees what the flight saw. A malformed value, or a timestamp that goes backwards, is
//! a corrupt file (not recoverable). Other frame parameters are ignored. (The crate copies a
//! frame's parameters into a small buffer of its own: the one allocation per frame here, and
//! only for frames that have parameters.)
//!
//! The crate reports both a clean end and a truncated frame as `EOF`; a byte counter under it
//! tells them apart (no byte of the next frame read = clean end).

use std::io::Read;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use super::{FrameSource, SourceError};
use crate::frame::FrameRef;

/// The largest width or height read, pixels: far above any camera (`source.width` and
/// `height` stop at 8192), and small enough that no frame size can overflow. The `y4m` crate
/// multiplies width by height unchecked, so the header is checked here first (issue 7: a
/// header claiming W600000000006 made it panic).
pub const MAX_DIMENSION: u64 = 16384;

/// The longest stream header the `y4m` crate reads.
const MAX_HEADER: usize = 1024;

/// Counts the bytes the decoder pulls; serves the header read ahead of it first.
struct Counting<R> {
    prefix: Vec<u8>,
    pos: usize,
    inner: R,
    count: Arc<AtomicU64>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = if self.pos < self.prefix.len() {
            let n = buf.len().min(self.prefix.len() - self.pos);
            buf[..n].copy_from_slice(&self.prefix[self.pos..self.pos + n]);
            self.pos += n;
            n
        } else {
            self.inner.read(buf)?
        };
        self.count.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}

/// Reads the stream header line (up to and including its newline, at most [`MAX_HEADER`]
/// bytes) and refuses a width or height above [`MAX_DIMENSION`]. Returns the bytes read, for
/// the decoder to read again; anything else wrong with them is the decoder's to report.
fn read_header<R: Read>(reader: &mut R, name: &str) -> Result<Vec<u8>, SourceError> {
    let mut line = Vec::with_capacity(64);
    let mut byte = [0u8; 1];
    while line.len() < MAX_HEADER {
        match reader.read(&mut byte) {
            Ok(0) => break,
            Ok(_) => {
                line.push(byte[0]);
                if byte[0] == b'\n' {
                    break;
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(SourceError::Format(format!("{name}: cannot read the Y4M header ({e})"))),
        }
    }
    for tok in line.split(|&b| b == b' ' || b == b'\n') {
        let (Some(&key @ (b'W' | b'H')), Some(digits)) = (tok.first(), tok.get(1..)) else { continue };
        let Some(v) = std::str::from_utf8(digits).ok().and_then(|d| d.parse::<u64>().ok()) else { continue };
        if v > MAX_DIMENSION {
            let what = if key == b'W' { "width" } else { "height" };
            return Err(SourceError::Format(format!(
                "{name}: a frame {what} of {v} pixels in the Y4M header; at most {MAX_DIMENSION} is read"
            )));
        }
    }
    Ok(line)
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
    /// Frames read so far.
    index: u64,
    /// The previous frame's timestamp (they must not go backwards).
    last_t: f64,
    name: String,
    done: bool,
}

/// What a frame header may say (the flight recorder's `X` parameters).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct FrameParams {
    t_s: Option<f64>,
    index: Option<u64>,
    attitude_rad: Option<[f64; 2]>,
}

/// Parses the parameters after `FRAME` (space-separated; unknown ones are ignored).
fn frame_params(raw: Option<&[u8]>) -> Result<FrameParams, String> {
    let mut p = FrameParams::default();
    let Some(raw) = raw else { return Ok(p) };
    let text = std::str::from_utf8(raw).map_err(|_| "frame parameters are not UTF-8".to_string())?;
    let finite = |k: &str, v: &str| match v.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        _ => Err(format!("frame parameter {k}={v} is not a finite number")),
    };
    let (mut roll, mut pitch) = (None, None);
    for tok in text.split(' ').filter(|t| !t.is_empty()) {
        if let Some(v) = tok.strip_prefix("Xt=") {
            p.t_s = Some(finite("Xt", v)?);
        } else if let Some(v) = tok.strip_prefix("Xi=") {
            p.index = Some(v.parse().map_err(|_| format!("frame parameter Xi={v} is not a frame index"))?);
        } else if let Some(v) = tok.strip_prefix("Xr=") {
            roll = Some(finite("Xr", v)?);
        } else if let Some(v) = tok.strip_prefix("Xp=") {
            pitch = Some(finite("Xp", v)?);
        }
    }
    p.attitude_rad = match (roll, pitch) {
        (Some(r), Some(q)) => Some([r, q]),
        (None, None) => None,
        _ => return Err("frame parameters Xr (roll) and Xp (pitch) come together".into()),
    };
    Ok(p)
}

impl<R: Read> Y4mSource<R> {
    /// Reads the header. `name` is used in messages.
    pub fn new(mut reader: R, name: String) -> Result<Self, SourceError> {
        let count = Arc::new(AtomicU64::new(0));
        let prefix = read_header(&mut reader, &name)?;
        let decoder = y4m::Decoder::new(Counting { prefix, pos: 0, inner: reader, count: count.clone() }).map_err(
            |e| match e {
                y4m::Error::EOF => SourceError::Format(format!("{name}: empty or truncated Y4M header")),
                other => SourceError::Format(format!("{name}: not a readable Y4M stream ({other})")),
            },
        )?;
        let cs = decoder.get_colorspace();
        if cs.get_bit_depth() != 8 {
            return Err(SourceError::Format(format!(
                "{name}: {cs:?} has {} bits per sample; only 8-bit Y4M is read (convert with ffmpeg -pix_fmt gray)",
                cs.get_bit_depth()
            )));
        }
        let rate = decoder.get_framerate();
        if rate.num == 0 || rate.den == 0 {
            return Err(SourceError::Format(format!(
                "{name}: frame rate {}:{} in the header is not usable",
                rate.num, rate.den
            )));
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
        Ok(Self {
            decoder,
            count,
            luma: vec![0; width * height],
            width,
            height,
            frame_bytes,
            fps,
            index: 0,
            last_t: f64::NEG_INFINITY,
            name,
            done: false,
        })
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
        let params = match self.decoder.read_frame() {
            Ok(frame) => {
                self.luma.copy_from_slice(frame.get_y_plane());
                frame_params(frame.get_raw_params())
            }
            Err(e) => {
                self.done = true;
                let got = self.count.load(Ordering::Relaxed) - before;
                return match e {
                    y4m::Error::EOF if got == 0 => Ok(None),
                    y4m::Error::EOF => Err(SourceError::Truncated { frame: self.index, got, need: self.frame_bytes }),
                    y4m::Error::IoError(io) => Err(SourceError::Io { frame: self.index, source: io }),
                    other => Err(SourceError::Corrupt {
                        frame: self.index,
                        detail: format!("{other} in {}", self.name),
                        recoverable: false,
                    }),
                };
            }
        };
        let corrupt = |frame, detail: String| SourceError::Corrupt { frame, detail, recoverable: false };
        let p = params.map_err(|e| {
            self.done = true;
            corrupt(self.index, format!("{e} in {}", self.name))
        })?;
        let index = p.index.unwrap_or(self.index);
        let t = p.t_s.unwrap_or(index as f64 / self.fps);
        if t < self.last_t {
            self.done = true;
            return Err(corrupt(
                self.index,
                format!("its timestamp {t} s is before the previous frame's {} s in {}", self.last_t, self.name),
            ));
        }
        self.last_t = t;
        let f = FrameRef::new(&self.luma, self.width, self.height, t, index)
            .map_err(|e| corrupt(self.index, e.to_string()))?
            .with_attitude(p.attitude_rad);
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
                Ok(Some(f)) => out.push((f.index(), f.t_s(), f.pixel(0, 0))),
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

    /// A mono clip whose frame headers carry `params[k]` (after `FRAME `).
    fn clip_with_params(w: usize, h: usize, params: &[&str]) -> Vec<u8> {
        let mut v = format!("YUV4MPEG2 W{w} H{h} F20:1 Ip A1:1 Cmono\n").into_bytes();
        for (k, p) in params.iter().enumerate() {
            v.extend_from_slice(if p.is_empty() { "FRAME\n".to_string() } else { format!("FRAME {p}\n") }.as_bytes());
            v.extend(std::iter::repeat_n(k as u8, w * h));
        }
        v
    }

    #[test]
    fn recorder_timestamps_indices_and_attitude_are_used_when_present() {
        // Irregular stamps (a camera's), a gap in the indices (a dropped step), an attitude on
        // one frame, an unknown parameter, and a frame without parameters (index / rate).
        let bytes = clip_with_params(
            4,
            2,
            &["Xt=0.0123 Xi=3", "Xt=0.0871 Xi=4 Ip", "", "Xt=0.2 Xi=7 Xr=0.05 Xp=-0.125", "Xi=20"],
        );
        let mut s = Y4mSource::new(std::io::Cursor::new(bytes), "test".into()).unwrap();
        let mut got = vec![];
        while let Some(f) = s.next_frame().unwrap() {
            got.push((f.index(), f.t_s(), f.attitude_rad(), f.pixel(0, 0)));
        }
        assert_eq!(
            got,
            vec![
                (3, 0.0123, None, 0),
                (4, 0.0871, None, 1),
                (2, 2.0 / 20.0, None, 2),
                (7, 0.2, Some([0.05, -0.125]), 3),
                (20, 1.0, None, 4),
            ]
        );
    }

    #[test]
    fn bad_recorder_parameters_are_corrupt_files() {
        for (params, what) in [
            (["Xt=0.1", "Xt=0.05"], "before the previous frame"),
            (["Xt=0.1", "Xt=nan"], "not a finite number"),
            (["Xt=0.1", "Xt=abc"], "not a finite number"),
            (["Xi=1", "Xi=-2"], "not a frame index"),
            (["Xt=0.1", "Xt=0.2 Xr=0.1"], "come together"),
        ] {
            let (frames, err) = read_all(clip_with_params(4, 2, &params));
            assert_eq!(frames.len(), 1, "{params:?}");
            match err {
                Some(e @ SourceError::Corrupt { frame: 1, .. }) => {
                    assert!(!e.is_recoverable());
                    assert!(e.to_string().contains(what), "{params:?}: {e}");
                }
                other => panic!("{params:?}: {other:?}"),
            }
        }
    }

    /// Issue 7 (fuzzing, `y4m_source`): the crash input, a header whose width and height
    /// overflow their product in the `y4m` crate; and the largest sizes still accepted.
    #[test]
    fn issue7_a_huge_frame_size_in_the_header_is_a_format_error_not_a_panic() {
        let crash = b"YUV4MPEG2 W000000000000000600000000006 H5000000000000005\n F\x8b\x00\x00 F\x8b\x00\x00\n\x80\x80\x80\x80\x80\x80\x80\x80";
        match Y4mSource::new(std::io::Cursor::new(crash.to_vec()), "fuzz".into()) {
            Err(SourceError::Format(m)) => assert!(m.contains("width") && m.contains("16384"), "{m}"),
            other => panic!("{:?}", other.map(|s| s.size())),
        }
        for h in ["H16385", "H99999999999999999999999"] {
            let text = format!("YUV4MPEG2 W8 {h} F24:1 Cmono\n");
            assert!(
                matches!(
                    Y4mSource::new(std::io::Cursor::new(text.into_bytes()), "x".into()),
                    Err(SourceError::Format(_))
                ),
                "{h}"
            );
        }
        // At the limit the header is taken (and the frame read as usual).
        let s =
            Y4mSource::new(std::io::Cursor::new(b"YUV4MPEG2 W16384 H1 F24:1 Cmono\n".to_vec()), "x".into()).unwrap();
        assert_eq!(s.size(), (16384, 1));
        // The header read ahead is read again by the decoder: frames and byte counts unchanged.
        let (frames, err) = read_all(clip("mono", 6, 4, 2));
        assert!(err.is_none());
        assert_eq!(frames.len(), 2);
    }

    #[test]
    fn garbage_is_a_format_error() {
        assert!(matches!(
            Y4mSource::new(std::io::Cursor::new(b"hello world\n".to_vec()), "x".into()),
            Err(SourceError::Format(_))
        ));
        assert!(matches!(Y4mSource::new(std::io::Cursor::new(Vec::new()), "x".into()), Err(SourceError::Format(_))));
        let mut bytes = clip("mono", 6, 4, 1);
        bytes.extend_from_slice(b"FRAMX\n");
        bytes.extend_from_slice(&[0; 24]);
        let (frames, err) = read_all(bytes);
        assert_eq!(frames.len(), 1);
        assert!(matches!(err, Some(SourceError::Corrupt { .. })), "{err:?}");
    }
}
