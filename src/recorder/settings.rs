//! `[recorder]`: the section of the config file (as written, [`RecorderConfig`]) and its
//! validation into [`RecorderParams`].

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::validate::{int_in_range, not_empty, positive, positive_at_most, Invalid};

/// Which frames go to `frames.y4m`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FramesKind {
    /// The core's model input (small: 96 x 72 by default).
    ModelInput,
    /// The camera frames as captured (luma).
    Camera,
}

/// `[recorder]` in the config file, as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderConfig {
    /// Record flights (default true).
    pub enabled: bool,
    /// Folder of flight folders; relative paths resolve against the repository root (the
    /// config folder's parent) (default "flights").
    pub dir: String,
    /// `"model_input"` (default) or `"camera"`: which frames to record.
    pub frames: FramesKind,
    /// Space cap for the whole `dir`, earlier flights included (MiB, default 2048).
    pub max_total_mb: f64,
    /// Steps the queue holds before it drops recording (default 120: 4 s at 30 fps).
    pub queue_steps: usize,
    /// Flush and sync the files this often (s, default 1.0).
    pub flush_interval_s: f64,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        RecorderConfig {
            enabled: true,
            dir: "flights".into(),
            frames: FramesKind::ModelInput,
            max_total_mb: 2048.0,
            queue_steps: 120,
            flush_interval_s: 1.0,
        }
    }
}

/// The validated `[recorder]` section.
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderParams {
    /// Recording on.
    pub enabled: bool,
    /// Resolved folder of flight folders.
    pub dir: PathBuf,
    /// Which frames.
    pub frames: FramesKind,
    /// Space cap (bytes).
    pub max_total_bytes: u64,
    /// Queue length (steps).
    pub queue_steps: usize,
    /// Flush period.
    pub flush_interval: Duration,
}

impl RecorderConfig {
    /// Checks every field; relative paths resolve against `root`. The error names the key.
    pub fn validate(&self, root: &Path) -> Result<RecorderParams, Invalid> {
        not_empty("recorder.dir", &self.dir)?;
        positive("recorder.max_total_mb", self.max_total_mb)?;
        int_in_range("recorder.queue_steps", self.queue_steps, 1, 100_000)?;
        positive_at_most("recorder.flush_interval_s", self.flush_interval_s, 60.0, "s")?;
        let d = Path::new(self.dir.trim());
        Ok(RecorderParams {
            enabled: self.enabled,
            dir: if d.is_absolute() { d.to_path_buf() } else { root.join(d) },
            frames: self.frames,
            max_total_bytes: (self.max_total_mb * 1024.0 * 1024.0) as u64,
            queue_steps: self.queue_steps,
            flush_interval: Duration::from_secs_f64(self.flush_interval_s),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_and_errors_name_the_key() {
        let c: RecorderConfig = toml::from_str("").unwrap();
        let p = c.validate(Path::new("/repo")).unwrap();
        assert!(p.enabled);
        assert_eq!(p.dir, Path::new("/repo/flights"));
        assert_eq!(p.frames, FramesKind::ModelInput);
        for (k, v) in [("max_total_mb", "-1"), ("queue_steps", "0"), ("flush_interval_s", "nan"), ("dir", "\"\"")] {
            let c: RecorderConfig = toml::from_str(&format!("{k} = {v}")).unwrap();
            let e = c.validate(Path::new("/repo")).unwrap_err().to_string();
            assert!(e.contains(&format!("recorder.{k}")), "{k}: {e}");
        }
        assert!(toml::from_str::<RecorderConfig>("frames = \"raw\"").is_err());
        assert!(toml::from_str::<RecorderConfig>("size = 1").is_err());
    }
}
