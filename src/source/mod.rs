//! Frame sources: where frames come from.
//!
//! [`FrameSource`] is the seam between the core and the outside: recorded video here (a Y4M
//! file or stream, a folder of images), a V4L2 camera in `crate::camera`. A source owns its
//! frame buffer and lends it out, so reading a frame allocates nothing in steady state.
//!
//! Contract of [`FrameSource::next_frame`]:
//! - `Ok(Some(frame))`: the next frame; its timestamp is the source's (V4L2 time, or for a
//!   recording the flight recorder's `Xt` stamp if the frame has one, else index / frame rate),
//!   in seconds, non-decreasing.
//! - `Ok(None)`: the source ended cleanly (end of file at a frame boundary).
//! - `Err(e)`: the frame could not be read. [`SourceError::is_recoverable`] says whether the
//!   caller may call again (a corrupt frame was dropped, a device may come back) or must stop
//!   (truncated file, bad header, I/O error on a file).

pub mod images;
pub mod y4m;

use std::path::{Path, PathBuf};

use crate::frame::FrameRef;

pub use self::images::ImageDirSource;
pub use self::y4m::Y4mSource;

/// Why a source could not deliver a frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("cannot open {path}: {source}")]
    Open { path: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Format(String),
    #[error("the video is truncated: frame {frame} is incomplete ({got} of {need} bytes); {frame} complete frames were read")]
    Truncated { frame: u64, got: u64, need: u64 },
    #[error("frame {frame} is corrupt: {detail}")]
    Corrupt { frame: u64, detail: String, recoverable: bool },
    #[error("read error at frame {frame}: {source}")]
    Io { frame: u64, source: std::io::Error },
    #[error("the device is gone: {0}")]
    Disconnected(String),
}

impl SourceError {
    /// Whether calling `next_frame` again may give more frames.
    pub fn is_recoverable(&self) -> bool {
        match self {
            SourceError::Corrupt { recoverable, .. } => *recoverable,
            SourceError::Disconnected(_) => true,
            _ => false,
        }
    }
}

/// A source of 8-bit luma frames.
pub trait FrameSource {
    /// The next frame, `None` at a clean end. See the module docs.
    fn next_frame(&mut self) -> Result<Option<FrameRef<'_>>, SourceError>;
    /// Nominal frame rate, frames per second, if known.
    fn frame_rate_hz(&self) -> Option<f64> {
        None
    }
    /// Number of frames, if known in advance (for progress bars).
    fn len_hint(&self) -> Option<u64> {
        None
    }
    /// A short description for logs.
    fn describe(&self) -> String;
}

/// Opens a recorded video for replay: `-` is Y4M on stdin, a folder is a sequence of PNG/JPEG
/// frames (sorted by name, `fps` frames per second), anything else a Y4M file.
pub fn open_recording(video: &Path, fps: Option<f64>) -> Result<Box<dyn FrameSource>, SourceError> {
    if video.as_os_str() == "-" {
        let src = Y4mSource::new(std::io::BufReader::with_capacity(1 << 16, std::io::stdin()), "stdin".into())?;
        return Ok(Box::new(src));
    }
    if video.is_dir() {
        let fps = fps.ok_or_else(|| {
            SourceError::Format(format!("{} is a folder of frames: give its frame rate with --fps", video.display()))
        })?;
        return Ok(Box::new(ImageDirSource::open(video, fps)?));
    }
    let ext = video.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    if !ext.is_empty() && ext != "y4m" {
        return Err(SourceError::Format(format!(
            "{} is not a Y4M file; convert it first, e.g. `ffmpeg -i {} -pix_fmt gray -f yuv4mpegpipe out.y4m`",
            video.display(),
            video.display()
        )));
    }
    if let Some(f) = fps {
        tracing::warn!(fps = f, "--fps is ignored for Y4M: the frame rate comes from its header");
    }
    let file = std::fs::File::open(video).map_err(|e| SourceError::Open { path: video.to_path_buf(), source: e })?;
    Ok(Box::new(Y4mSource::new(std::io::BufReader::with_capacity(1 << 16, file), video.display().to_string())?))
}
