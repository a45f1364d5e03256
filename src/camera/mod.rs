//! Live frame sources for `follower fly`: a V4L2 camera through the `v4l` crate, or a Y4M
//! stream (a file, or stdin for the simulator and the tests), both behind the core's
//! [`FrameSource`] trait, and the `[source]` config section.
//!
//! The camera ([`V4lCamera`]):
//! - negotiates a format in the order GREY, YUYV, MJPG at the configured size and rate, and
//!   then uses whatever the driver answered (format, size, stride, rate);
//! - reads each buffer's `bytesused` bytes, not the buffer length, and stamps the frame with
//!   the buffer's V4L2 timestamp (the driver's monotonic clock), kept non-decreasing;
//! - turns the buffer into a frame ([`convert`]): GREY and YUYV are viewed in place (no copy),
//!   MJPEG is decoded to luma; a corrupt JPEG is dropped, counted, and reported as a
//!   recoverable [`SourceError::Corrupt`];
//! - when the device disappears (ENODEV, EIO, a wedged stream), it closes it, reports
//!   [`SourceError::Disconnected`] (recoverable), and reopens it with exponential back-off on
//!   later calls; each call returns within about 100 ms while the device is away, so the fly
//!   loop stays responsive, and the link keeps streaming meanwhile.
//!
//! No camera exists on the build machines: the conversions are tested on committed fixtures
//! (`tests/fixtures/camera/`), and the capture code is compiled in CI.

pub mod convert;

use crate::frame::FrameRef;
use crate::source::{FrameSource, SourceError};
use crate::validate::{int_in_range, positive_at_most, Invalid};
use convert::{ConvertError, LumaConverter, PixelFormat};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use v4l::buffer::Type as BufType;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::prelude::{Device, MmapStream};
use v4l::video::Capture;
use v4l::{Format, FourCC};

/// `[source]` in the config file, as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// Where frames come from: `v4l:/dev/video0` (default), `y4m:PATH`, or `y4m:-` (Y4M on
    /// stdin). `--source` overrides it.
    pub uri: String,
    /// Requested capture width (pixels, default 640). The driver may pick another size; the
    /// core resizes any size to the model input.
    pub width: u32,
    /// Requested capture height (pixels, default 480).
    pub height: u32,
    /// Requested frame rate (frames/s, default 30).
    pub fps: u32,
    /// Capture buffers (default 4).
    pub buffers: u32,
    /// A dequeue that waits longer than this means a wedged device: it is closed and reopened
    /// (s, default 1.0).
    pub read_timeout_s: f64,
    /// First delay before reopening a lost device (s, default 0.25); doubles after each failed
    /// try, up to `reopen_max_s`.
    pub reopen_min_s: f64,
    /// Longest delay between reopen tries (s, default 4.0).
    pub reopen_max_s: f64,
}

impl Default for SourceConfig {
    fn default() -> Self {
        SourceConfig {
            uri: "v4l:/dev/video0".into(),
            width: 640,
            height: 480,
            fps: 30,
            buffers: 4,
            read_timeout_s: 1.0,
            reopen_min_s: 0.25,
            reopen_max_s: 4.0,
        }
    }
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SourceSpec {
    /// A V4L2 device.
    V4l(PathBuf),
    /// A Y4M file.
    Y4mFile(PathBuf),
    /// Y4M on stdin.
    Y4mStdin,
}

impl std::fmt::Display for SourceSpec {
    /// As written in the config and on the command line: `v4l:/dev/video0`, `y4m:PATH`, `y4m:-`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SourceSpec::V4l(p) => write!(f, "v4l:{}", p.display()),
            SourceSpec::Y4mFile(p) => write!(f, "y4m:{}", p.display()),
            SourceSpec::Y4mStdin => f.write_str("y4m:-"),
        }
    }
}

impl SourceSpec {
    /// Parses `v4l:DEVICE`, `y4m:PATH` or `y4m:-`.
    pub fn parse(s: &str) -> Result<SourceSpec, String> {
        if let Some(dev) = s.strip_prefix("v4l:") {
            if dev.is_empty() {
                return Err(format!("source {s:?}: give the device, e.g. v4l:/dev/video0"));
            }
            Ok(SourceSpec::V4l(PathBuf::from(dev)))
        } else if let Some(p) = s.strip_prefix("y4m:") {
            match p {
                "" => Err(format!("source {s:?}: give a file, or - for stdin")),
                "-" => Ok(SourceSpec::Y4mStdin),
                p => Ok(SourceSpec::Y4mFile(PathBuf::from(p))),
            }
        } else {
            Err(format!("source {s:?} is not v4l:DEVICE, y4m:PATH or y4m:-"))
        }
    }
}

/// The validated `[source]` section.
#[derive(Debug, Clone)]
pub struct SourceParams {
    /// The source (`--source` may replace it).
    pub spec: SourceSpec,
    /// The capture request.
    pub capture: CaptureRequest,
}

/// What to ask a V4L2 device for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureRequest {
    /// Width (pixels).
    pub width: u32,
    /// Height (pixels).
    pub height: u32,
    /// Frames per second.
    pub fps: u32,
    /// Buffer count.
    pub buffers: u32,
    /// See [`SourceConfig::read_timeout_s`].
    pub read_timeout: Duration,
    /// See [`SourceConfig::reopen_min_s`].
    pub reopen_min: Duration,
    /// See [`SourceConfig::reopen_max_s`].
    pub reopen_max: Duration,
}

impl SourceConfig {
    /// Checks every field; the error names the key.
    pub fn validate(&self) -> Result<SourceParams, Invalid> {
        let spec = SourceSpec::parse(self.uri.trim()).map_err(|e| Invalid::new("source.uri", e))?;
        let dim = |k: &str, v: u32| int_in_range(&format!("source.{k}"), v, 8, 8192);
        // At most an hour: `Duration::from_secs_f64` panics on a huge value (issue 7:
        // `read_timeout_s = 1e300` panicked at start), and no camera wait is that long.
        let secs =
            |k: &str, v: f64| positive_at_most(&format!("source.{k}"), v, 3600.0, "s").map(Duration::from_secs_f64);
        int_in_range("source.fps", self.fps, 1, 240)?;
        int_in_range("source.buffers", self.buffers, 2, 32)?;
        let reopen_min = secs("reopen_min_s", self.reopen_min_s)?;
        let reopen_max = secs("reopen_max_s", self.reopen_max_s)?;
        if reopen_min > reopen_max {
            return Err(Invalid::new(
                "source.reopen_min_s",
                format!("must not exceed source.reopen_max_s ({} > {})", self.reopen_min_s, self.reopen_max_s),
            ));
        }
        Ok(SourceParams {
            spec,
            capture: CaptureRequest {
                width: dim("width", self.width)?,
                height: dim("height", self.height)?,
                fps: self.fps,
                buffers: self.buffers,
                read_timeout: secs("read_timeout_s", self.read_timeout_s)?,
                reopen_min,
                reopen_max,
            },
        })
    }
}

/// Opens a live source. `interrupt`: a flag (set by the SIGINT/SIGTERM handler) that ends a
/// camera read with `Ok(None)`, a clean end, when a signal interrupts it.
pub fn open_source(
    spec: &SourceSpec,
    capture: &CaptureRequest,
    interrupt: Option<Arc<AtomicBool>>,
) -> Result<Box<dyn FrameSource>, SourceError> {
    match spec {
        SourceSpec::V4l(dev) => {
            let mut cam = V4lCamera::open(dev, *capture)?;
            cam.interrupt = interrupt;
            Ok(Box::new(cam))
        }
        SourceSpec::Y4mStdin => crate::source::open_recording(Path::new("-"), None),
        SourceSpec::Y4mFile(p) => crate::source::open_recording(p, None),
    }
}

/// What the driver agreed to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Negotiated {
    /// Pixel format.
    pub format: PixelFormat,
    /// Width (pixels).
    pub width: usize,
    /// Height (pixels).
    pub height: usize,
    /// Bytes per line (0 for MJPEG).
    pub stride: usize,
    /// Frames per second, if the driver reports it.
    pub fps: Option<f64>,
}

struct Open {
    stream: MmapStream<'static>,
    neg: Negotiated,
    /// The stream has delivered a buffer (and so is streaming).
    started: bool,
}

/// `POLLIN` (Linux).
const POLLIN: i16 = 0x001;

/// Counters of a camera.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraStats {
    /// Frames delivered.
    pub frames: u64,
    /// Frames dropped because they did not convert (corrupt JPEG, short buffer, error flag).
    pub dropped_corrupt: u64,
    /// Times the device was lost.
    pub disconnects: u64,
    /// Times it was (re)opened.
    pub opens: u64,
}

/// A V4L2 camera.
pub struct V4lCamera {
    path: PathBuf,
    req: CaptureRequest,
    open: Option<Open>,
    last_neg: Option<Negotiated>,
    next_try: Instant,
    backoff: Duration,
    converter: LumaConverter,
    /// A capture error closes the stream at the next call (see `next_frame`).
    close_pending: bool,
    index: u64,
    last_t: f64,
    t0: Instant,
    stats: CameraStats,
    interrupt: Option<Arc<AtomicBool>>,
}

fn is_gone(e: &std::io::Error) -> bool {
    // ENODEV (unplugged), ENXIO, EIO (USB error), ESHUTDOWN, EBADF.
    matches!(e.raw_os_error(), Some(19 | 6 | 5 | 108 | 9)) || e.kind() == std::io::ErrorKind::TimedOut
}

fn open_device(path: &Path, req: &CaptureRequest) -> std::io::Result<Open> {
    let dev = Device::with_path(path)?;
    // Ask for GREY, then YUYV, then MJPG: those the driver lists first (all three in that
    // order if it lists nothing). The driver may answer with another format than asked:
    // the first answer this binary can read is used, whatever was asked.
    let offered: Vec<[u8; 4]> =
        dev.enum_formats().map(|v| v.iter().map(|d| d.fourcc.repr).collect()).unwrap_or_default();
    let mut order: Vec<PixelFormat> =
        PixelFormat::PREFERENCE.into_iter().filter(|f| offered.contains(&f.fourcc())).collect();
    if order.is_empty() {
        order = PixelFormat::PREFERENCE.to_vec();
    }
    let mut answers = Vec::new();
    let mut chosen = None;
    for wanted in order {
        let got = dev.set_format(&Format::new(req.width, req.height, FourCC::new(&wanted.fourcc())))?;
        match PixelFormat::from_fourcc(got.fourcc.repr) {
            Some(f) => {
                chosen = Some((f, got));
                break;
            }
            None => answers.push(String::from_utf8_lossy(&got.fourcc.repr).into_owned()),
        }
    }
    let (format, got) = chosen.ok_or_else(|| {
        let names: Vec<String> = offered.iter().map(|c| String::from_utf8_lossy(c).into_owned()).collect();
        std::io::Error::other(format!(
            "the camera gives none of GREY, YUYV, MJPG (it lists {}; asked, it answered {})",
            if names.is_empty() { "nothing".to_string() } else { names.join(", ") },
            answers.join(", ")
        ))
    })?;
    let fps = match dev.set_params(&v4l::video::capture::Parameters::with_fps(req.fps)) {
        Ok(p) if p.interval.numerator > 0 => Some(p.interval.denominator as f64 / p.interval.numerator as f64),
        _ => None,
    };
    let mut stream = MmapStream::with_buffers(&dev, BufType::VideoCapture, req.buffers)?;
    stream.set_timeout(req.read_timeout);
    let neg = Negotiated {
        format,
        width: got.width as usize,
        height: got.height as usize,
        stride: if format == PixelFormat::Mjpeg { 0 } else { got.stride as usize },
        fps,
    };
    Ok(Open { stream, neg, started: false })
}

/// Stops and frees a stream without letting the `v4l` crate's `Drop` panic on an unexpected
/// error from a dying device.
fn close_stream(mut open: Open) {
    match open.stream.stop() {
        Ok(()) => {}
        Err(e) if e.raw_os_error() == Some(19) => {}
        Err(e) => tracing::warn!(error = %e, "VIDIOC_STREAMOFF failed"),
    }
    if std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || drop(open))).is_err() {
        tracing::warn!("releasing the capture buffers failed; continuing");
    }
}

impl V4lCamera {
    /// Opens the device and negotiates the format. Fails if the device cannot be opened now
    /// (a device that disappears later is reopened by [`FrameSource::next_frame`]).
    pub fn open(path: &Path, req: CaptureRequest) -> Result<V4lCamera, SourceError> {
        let open = open_device(path, &req).map_err(|e| SourceError::Open { path: path.to_path_buf(), source: e })?;
        tracing::info!(
            device = %path.display(),
            format = ?open.neg.format,
            width = open.neg.width,
            height = open.neg.height,
            fps = ?open.neg.fps,
            "camera open"
        );
        Ok(V4lCamera {
            path: path.to_path_buf(),
            req,
            last_neg: Some(open.neg),
            open: Some(open),
            next_try: Instant::now(),
            backoff: req.reopen_min,
            converter: LumaConverter::new(),
            close_pending: false,
            index: 0,
            last_t: f64::NEG_INFINITY,
            t0: Instant::now(),
            stats: CameraStats { opens: 1, ..Default::default() },
            interrupt: None,
        })
    }

    /// What the driver agreed to (the last time it was open).
    pub fn negotiated(&self) -> Option<Negotiated> {
        self.last_neg
    }

    /// Counters.
    pub fn stats(&self) -> CameraStats {
        self.stats
    }

    fn lose(&mut self, why: String) -> SourceError {
        if let Some(o) = self.open.take() {
            close_stream(o);
        }
        lost(&mut self.stats, &mut self.backoff, &mut self.next_try, &self.req, &self.path, why)
    }
}

/// What [`V4lCamera::lose`] does besides closing the stream: count, back off, log, say why.
fn lost(
    stats: &mut CameraStats,
    backoff: &mut Duration,
    next_try: &mut Instant,
    req: &CaptureRequest,
    path: &Path,
    why: String,
) -> SourceError {
    stats.disconnects += 1;
    *backoff = req.reopen_min;
    *next_try = Instant::now() + *backoff;
    tracing::warn!(device = %path.display(), "camera lost: {why}");
    SourceError::Disconnected(format!("{}: {why}", path.display()))
}

impl Drop for V4lCamera {
    fn drop(&mut self) {
        if let Some(o) = self.open.take() {
            close_stream(o);
        }
    }
}

impl FrameSource for V4lCamera {
    fn next_frame(&mut self) -> Result<Option<FrameRef<'_>>, SourceError> {
        if std::mem::take(&mut self.close_pending) {
            if let Some(o) = self.open.take() {
                close_stream(o);
            }
        }
        if self.open.is_none() {
            let now = Instant::now();
            if now < self.next_try {
                std::thread::sleep((self.next_try - now).min(Duration::from_millis(100)));
                return Err(SourceError::Disconnected(format!("{}: waiting to reopen", self.path.display())));
            }
            match open_device(&self.path, &self.req) {
                Ok(o) => {
                    tracing::info!(device = %self.path.display(), format = ?o.neg.format, width = o.neg.width, height = o.neg.height, "camera reopened");
                    self.last_neg = Some(o.neg);
                    self.open = Some(o);
                    self.stats.opens += 1;
                    self.backoff = self.req.reopen_min;
                }
                Err(e) => {
                    self.backoff = (self.backoff * 2).min(self.req.reopen_max);
                    self.next_try = Instant::now() + self.backoff;
                    return Err(SourceError::Disconnected(format!(
                        "{}: reopen failed ({e}); next try in {:.2} s",
                        self.path.display(),
                        self.backoff.as_secs_f64()
                    )));
                }
            }
        }
        let interrupted = || self.interrupt.as_ref().is_some_and(|f| f.load(Ordering::SeqCst));
        // Once streaming, wait for a filled buffer here, in slices, so that a signal (EINTR)
        // or the stop flag leaves the stream's queue state untouched (the `v4l` crate's
        // `next` re-queues the previous buffer first and cannot be retried after EINTR).
        if self.open.as_ref().is_some_and(|o| o.started) {
            let deadline = Instant::now() + self.req.read_timeout;
            loop {
                if interrupted() {
                    return Ok(None);
                }
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    let t = self.req.read_timeout.as_secs_f64();
                    return Err(self.lose(format!("no frame for {t:.1} s")));
                }
                let handle = self.open.as_ref().expect("open").stream.handle();
                match handle.poll(POLLIN, left.min(Duration::from_millis(100)).as_millis().max(1) as i32) {
                    Ok(0) => continue,
                    Ok(_) => break,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                    Err(e) => return Err(self.lose(format!("poll: {e}"))),
                }
            }
        }
        let open = self.open.as_mut().expect("opened above");
        let neg = open.neg;
        let result = CaptureStream::next(&mut open.stream).map(|(buf, meta)| (buf, *meta));
        if result.is_ok() {
            open.started = true;
        }
        let (buf, meta) = match result {
            Ok(x) => x,
            // Any capture error (ENODEV when unplugged, EIO, a timeout, EINTR at the very
            // first frame) leaves the stream in an unknown state: close and reopen. The close
            // waits for the next call: a frame returned from this one borrows the stream, so
            // the borrow checker keeps it open on every path out of here.
            Err(e) => {
                let why = if is_gone(&e) { e.to_string() } else { format!("capture error: {e}") };
                self.close_pending = true;
                return Err(lost(&mut self.stats, &mut self.backoff, &mut self.next_try, &self.req, &self.path, why));
            }
        };
        let used = (meta.bytesused as usize).min(buf.len());
        let bad_flag = meta.flags.contains(v4l::buffer::Flags::ERROR);
        let frame_no = self.index;
        self.index += 1;
        // The V4L2 timestamp (seconds); drivers without one get the time since open.
        let ts = meta.timestamp;
        let mut t = ts.sec as f64 + ts.usec as f64 * 1e-6;
        if t <= 0.0 {
            t = self.t0.elapsed().as_secs_f64();
        }
        if t < self.last_t {
            t = self.last_t;
        }
        // GREY and YUYV frames are views of the driver's buffer, which stays dequeued until
        // the next call (the `v4l` stream re-queues it then).
        let converted = if bad_flag {
            Err(ConvertError::Corrupt("driver flagged the buffer as erroneous".into()))
        } else {
            self.converter.frame(neg.format, &buf[..used], neg.width, neg.height, neg.stride, t, frame_no)
        };
        match converted {
            Ok(f) => {
                self.last_t = t;
                self.stats.frames += 1;
                Ok(Some(f))
            }
            Err(e) => {
                self.stats.dropped_corrupt += 1;
                Err(SourceError::Corrupt { frame: frame_no, detail: e.to_string(), recoverable: true })
            }
        }
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        self.last_neg.and_then(|n| n.fps).or(Some(self.req.fps as f64))
    }

    fn describe(&self) -> String {
        match self.last_neg {
            Some(n) => format!(
                "V4L2 {} ({:?} {}x{} at {} fps)",
                self.path.display(),
                n.format,
                n.width,
                n.height,
                n.fps.map_or("?".to_string(), |f| format!("{f:.1}"))
            ),
            None => format!("V4L2 {}", self.path.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_specs() {
        assert_eq!(SourceSpec::parse("v4l:/dev/video0").unwrap(), SourceSpec::V4l("/dev/video0".into()));
        assert_eq!(SourceSpec::parse("y4m:-").unwrap(), SourceSpec::Y4mStdin);
        assert_eq!(SourceSpec::parse("y4m:a.y4m").unwrap(), SourceSpec::Y4mFile("a.y4m".into()));
        assert!(SourceSpec::parse("/dev/video0").is_err());
        assert!(SourceSpec::parse("v4l:").is_err());
    }

    #[test]
    fn config_defaults_and_errors_name_the_key() {
        let c: SourceConfig = toml::from_str("").unwrap();
        let p = c.validate().unwrap();
        assert_eq!(p.spec, SourceSpec::V4l("/dev/video0".into()));
        assert_eq!((p.capture.width, p.capture.height, p.capture.fps), (640, 480, 30));
        for (k, v) in [
            ("width", "0"),
            ("fps", "0"),
            ("buffers", "1"),
            ("read_timeout_s", "nan"),
            ("uri", "\"webcam\""),
            ("reopen_min_s", "10.0"),
        ] {
            let c: SourceConfig = toml::from_str(&format!("{k} = {v}")).unwrap();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(&format!("source.{k}")), "{k}: {e}");
        }
        assert!(toml::from_str::<SourceConfig>("device = 1").is_err());
    }

    /// Issue 7 (hardening): `read_timeout_s = 1e300` was finite and positive, and
    /// `Duration::from_secs_f64` panicked on it when `follower fly` started.
    #[test]
    fn issue7_a_huge_timeout_is_an_error_not_a_panic() {
        for k in ["read_timeout_s", "reopen_min_s", "reopen_max_s"] {
            let text =
                if k == "reopen_max_s" { format!("{k} = 1e300") } else { format!("{k} = 1e300\nreopen_max_s = 1e300") };
            let c: SourceConfig = toml::from_str(&text).unwrap();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("source.") && e.contains("at most 3600"), "{k}: {e}");
        }
        let c: SourceConfig = toml::from_str("read_timeout_s = 3600.0\nreopen_max_s = 3600.0").unwrap();
        assert_eq!(c.validate().unwrap().capture.read_timeout, Duration::from_secs(3600));
    }

    #[test]
    fn a_lost_device_is_retried_with_back_off_and_each_call_returns_promptly() {
        let mut req = SourceConfig::default().validate().unwrap().capture;
        req.reopen_min = Duration::from_millis(40);
        req.reopen_max = Duration::from_millis(160);
        // A camera that was open and is now gone (unplugged).
        let mut cam = V4lCamera {
            path: "/dev/nonexistent-video9".into(),
            req,
            open: None,
            last_neg: None,
            next_try: Instant::now(),
            backoff: req.reopen_min,
            converter: LumaConverter::new(),
            close_pending: false,
            index: 0,
            last_t: f64::NEG_INFINITY,
            t0: Instant::now(),
            stats: CameraStats::default(),
            interrupt: None,
        };
        let t0 = Instant::now();
        let mut tries = Vec::new();
        while t0.elapsed() < Duration::from_millis(900) {
            let t = Instant::now();
            let e = cam.next_frame().expect_err("no device, no frame");
            assert!(e.is_recoverable(), "{e}");
            assert!(t.elapsed() < Duration::from_millis(150), "a call took {:?}", t.elapsed());
            if e.to_string().contains("reopen failed") {
                tries.push(t0.elapsed());
            }
        }
        // 40, 80, 160, 160, ... ms between tries: 4 to 8 tries in 0.9 s, not hundreds.
        assert!((4..=9).contains(&tries.len()), "{tries:?}");
        assert_eq!(cam.backoff, req.reopen_max);
    }

    #[test]
    fn a_missing_device_is_a_clear_open_error() {
        let req = SourceConfig::default().validate().unwrap().capture;
        let e = V4lCamera::open(Path::new("/dev/nonexistent-video9"), req).err().unwrap();
        assert!(e.to_string().contains("/dev/nonexistent-video9"), "{e}");
    }
}
