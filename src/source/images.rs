//! A folder of PNG/JPEG frames, sorted by file name, at a given frame rate. Each image is
//! decoded with the `image` crate and converted to 8-bit luma. An undecodable image ends the
//! replay with its name (the recording is damaged), like a truncated video.

use std::path::{Path, PathBuf};

use super::{FrameSource, SourceError};
use crate::frame::FrameRef;

pub struct ImageDirSource {
    files: Vec<PathBuf>,
    next: usize,
    fps: f64,
    luma: Vec<u8>,
    name: String,
}

impl ImageDirSource {
    /// Lists `*.png`, `*.jpg`, `*.jpeg` (any case) in `dir`, sorted by name.
    pub fn open(dir: &Path, fps: f64) -> Result<Self, SourceError> {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(SourceError::Format(format!("--fps must be a positive number, got {fps}")));
        }
        let entries = std::fs::read_dir(dir).map_err(|e| SourceError::Open { path: dir.to_path_buf(), source: e })?;
        let mut files: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.is_file()
                    && p.extension()
                        .map(|e| e.to_string_lossy().to_ascii_lowercase())
                        .is_some_and(|e| e == "png" || e == "jpg" || e == "jpeg")
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(SourceError::Format(format!("{} holds no PNG or JPEG frames", dir.display())));
        }
        Ok(Self { files, next: 0, fps, luma: Vec::new(), name: dir.display().to_string() })
    }
}

impl FrameSource for ImageDirSource {
    fn next_frame(&mut self) -> Result<Option<FrameRef<'_>>, SourceError> {
        let Some(path) = self.files.get(self.next) else { return Ok(None) };
        let index = self.next as u64;
        let corrupt = |detail: String| SourceError::Corrupt { frame: index, detail, recoverable: false };
        let img = image::ImageReader::open(path)
            .map_err(|e| SourceError::Io { frame: index, source: e })?
            .with_guessed_format()
            .map_err(|e| SourceError::Io { frame: index, source: e })?
            .decode()
            .map_err(|e| corrupt(format!("{}: {e}", path.display())))?
            .into_luma8();
        let (w, h) = (img.width() as usize, img.height() as usize);
        self.luma = img.into_raw();
        self.next += 1;
        let f = FrameRef::new(&self.luma, w, h, index as f64 / self.fps, index).map_err(|e| corrupt(e.to_string()))?;
        Ok(Some(f))
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        Some(self.fps)
    }

    fn len_hint(&self) -> Option<u64> {
        Some(self.files.len() as u64)
    }

    fn describe(&self) -> String {
        format!("{} frames from {} at {} fps", self.files.len(), self.name, self.fps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_sorted_png_and_jpeg_and_reports_a_broken_one() {
        let d = tempfile::tempdir().unwrap();
        let img = image::GrayImage::from_fn(8, 6, |x, y| image::Luma([(x * 10 + y) as u8]));
        img.save(d.path().join("b.png")).unwrap();
        image::GrayImage::from_pixel(8, 6, image::Luma([200])).save(d.path().join("a.jpg")).unwrap();
        std::fs::write(d.path().join("c.png"), b"not a png").unwrap();
        std::fs::write(d.path().join("notes.txt"), b"ignored").unwrap();
        let mut s = ImageDirSource::open(d.path(), 10.0).unwrap();
        assert_eq!(s.len_hint(), Some(3));
        let f = s.next_frame().unwrap().unwrap();
        assert_eq!((f.index(), f.t_s(), f.width(), f.height()), (0, 0.0, 8, 6));
        assert!((f.pixel(0, 0) as i32 - 200).abs() <= 2);
        let f = s.next_frame().unwrap().unwrap();
        assert_eq!((f.index(), f.t_s(), f.packed().unwrap()[9]), (1, 0.1, 11));
        let e = s.next_frame().unwrap_err();
        assert!(e.to_string().contains("c.png"), "{e}");
    }

    #[test]
    fn empty_folder_and_bad_fps_are_errors() {
        let d = tempfile::tempdir().unwrap();
        assert!(ImageDirSource::open(d.path(), 10.0).is_err());
        assert!(ImageDirSource::open(d.path(), 0.0).is_err());
    }
}
