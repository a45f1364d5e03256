//! The flight recorder's writer thread: whole lines and frames into the flight folder's files,
//! its space budget, periodic flush and sync, and a clean stop on a full disk.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{unix_now, Item, RecorderStats, Shared, StepBufs};

/// A file that receives whole units (lines, frames) only: it buffers them, writes the buffer
/// with one call, and on a write error cuts the file back to the last whole unit.
pub(super) struct LineFile {
    pub(super) file: File,
    pub(super) buf: Vec<u8>,
    pub(super) good_len: u64,
}

impl LineFile {
    pub(super) fn new(file: File) -> Self {
        LineFile { file, buf: Vec::with_capacity(1 << 16), good_len: 0 }
    }
    pub(super) fn pending(&self) -> usize {
        self.buf.len()
    }
    pub(super) fn flush(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        match self.file.write_all(&self.buf) {
            Ok(()) => {
                self.good_len += self.buf.len() as u64;
                self.buf.clear();
                Ok(())
            }
            Err(e) => {
                // Cut back to the last whole unit (truncating frees space, so this works on a
                // full disk too).
                let _ = self.file.set_len(self.good_len);
                let _ = self.file.seek(SeekFrom::End(0));
                self.buf.clear();
                Err(e)
            }
        }
    }
    /// Forgets what is buffered (its units will not be written).
    pub(super) fn discard(&mut self) {
        self.buf.clear();
    }
    /// Cuts the file back to `len` bytes (a length it had after an earlier flush).
    pub(super) fn cut_to(&mut self, len: u64) {
        let _ = self.file.set_len(len);
        let _ = self.file.seek(SeekFrom::End(0));
        self.good_len = len;
    }
}

pub(super) struct Files {
    pub(super) y4m: LineFile,
    pub(super) telemetry: LineFile,
    pub(super) events: LineFile,
    /// The link's journal (none in some unit tests).
    pub(super) link_inputs: Option<LineFile>,
    pub(super) setpoints: Option<LineFile>,
    pub(super) y4m_header: Option<(usize, usize)>,
}

pub(super) struct WriterState {
    pub(super) rx: Receiver<Item>,
    pub(super) files: Files,
    pub(super) shared: Arc<Shared>,
    pub(super) budget: u64,
    pub(super) fps: f64,
    pub(super) flush_interval: Duration,
    pub(super) folder: PathBuf,
    pub(super) meta: serde_json::Value,
    pub(super) stats: RecorderStats,
    /// The Y4M `FRAME` line being written (reused).
    pub(super) frame_line: String,
    /// The link journal's line being written (reused).
    pub(super) link_line: String,
}

/// Replaces `path` with `data` through a temporary file and a rename, so that a write that
/// fails (a full disk) leaves the old file whole instead of an empty or cut one. Best effort:
/// on failure the old file stays and the temporary one is removed.
pub(super) fn write_replacing(path: &Path, data: &[u8]) -> bool {
    let tmp = path.with_extension("json.tmp");
    let ok = std::fs::write(&tmp, data).is_ok() && std::fs::rename(&tmp, path).is_ok();
    if !ok {
        let _ = std::fs::remove_file(&tmp);
    }
    ok
}

/// The Y4M frame-rate ratio for a frame rate.
pub(super) fn fps_ratio(fps: f64) -> (u64, u64) {
    if !(fps.is_finite() && fps > 0.0) {
        return (30, 1);
    }
    let r = fps.round();
    if (fps - r).abs() < 1e-6 {
        return (r as u64, 1);
    }
    ((fps * 1000.0).round() as u64, 1000)
}

/// How often the writer looks at its queue, at most: 5 ms holds 0-1 steps at 30 fps, against
/// a queue of `queue_steps` (default 120) plus the link's 1024 lines.
const POLL_INTERVAL: Duration = Duration::from_millis(5);

impl WriterState {
    pub(super) fn run(mut self) -> RecorderStats {
        let mut last_flush = Instant::now();
        // The queue is polled, not waited on: a sender that finds the writer blocked in
        // `recv` wakes it, and that futex wake cost the fly loop ~15 us per step (14.6 us
        // median for a `try_send` to a blocked receiver against 0.2 us to a polling one, side by
        // side on this machine, in a throwaway probe not kept); the flight thread pays none
        // now, the writer wakes every POLL_INTERVAL.
        'run: loop {
            loop {
                match self.rx.try_recv() {
                    Ok(Item::Stop) => break 'run,
                    Ok(item) => self.write(item),
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => break 'run,
                }
            }
            if last_flush.elapsed() >= self.flush_interval {
                self.sync_all();
                last_flush = Instant::now();
            }
            let wait = self.flush_interval.saturating_sub(last_flush.elapsed());
            std::thread::sleep(wait.clamp(Duration::from_millis(1), POLL_INTERVAL));
        }
        self.sync_all();
        self.stats.steps_dropped_queue_full = self.shared.steps_dropped.load(Ordering::Relaxed);
        self.stats.events_dropped_queue_full = self.shared.events_dropped.load(Ordering::Relaxed);
        self.stats.link_lines_dropped_queue_full = self.shared.link_dropped.load(Ordering::Relaxed);
        // Final counters into flight.json (best effort: the disk may be full).
        let mut meta = self.meta.clone();
        meta["ended_unix_s"] = serde_json::json!(unix_now());
        meta["recorder"] = serde_json::to_value(&self.stats).unwrap_or_default();
        write_replacing(
            &self.folder.join("flight.json"),
            (serde_json::to_string_pretty(&meta).unwrap_or_default() + "\n").as_bytes(),
        );
        tracing::info!(folder = %self.folder.display(), steps = self.stats.steps_written, dropped = self.stats.steps_dropped_queue_full, "flight recorder closed");
        self.stats
    }

    pub(super) fn stop(&mut self, why: String) {
        if self.stats.stopped.is_none() {
            tracing::warn!(folder = %self.folder.display(), "flight recorder stopped: {why} (the flight goes on)");
            self.stats.stopped = Some(why);
            self.shared.stopped.store(true, Ordering::Relaxed);
        }
    }

    pub(super) fn charge(&mut self, n: usize) -> bool {
        if self.stats.stopped.is_some() {
            self.stats.discarded_after_stop += 1;
            return false;
        }
        if self.stats.bytes_written + n as u64 > self.budget {
            self.stop(format!("space cap reached ({} bytes written)", self.stats.bytes_written));
            self.stats.discarded_after_stop += 1;
            return false;
        }
        self.stats.bytes_written += n as u64;
        true
    }

    pub(super) fn write(&mut self, item: Item) {
        match item {
            Item::Step { frame, width, height, t_s, index, attitude, telemetry } => {
                self.shared.steps_queued.fetch_sub(1, Ordering::Relaxed);
                let header = match self.files.y4m_header {
                    None => {
                        let (n, d) = fps_ratio(self.fps);
                        Some(format!("YUV4MPEG2 W{width} H{height} F{n}:{d} Ip A1:1 Cmono\n"))
                    }
                    Some(wh) if wh != (width, height) => {
                        // A Y4M file has one size: a size change (camera reopened at another
                        // size) ends the frame recording.
                        self.stop(format!("frame size changed from {}x{} to {width}x{height}", wh.0, wh.1));
                        self.shared.recycle(StepBufs { frame, telemetry });
                        return;
                    }
                    Some(_) => None,
                };
                // Into a reused line: no allocation per frame.
                let fh = &mut self.frame_line;
                fh.clear();
                let _ = match attitude {
                    Some([roll, pitch]) => writeln!(fh, "FRAME Xt={t_s} Xi={index} Xr={roll} Xp={pitch}"),
                    None => writeln!(fh, "FRAME Xt={t_s} Xi={index}"),
                };
                let n = header.as_ref().map_or(0, String::len) + fh.len() + frame.len() + telemetry.len();
                if frame.len() == width * height && self.charge(n) {
                    if let Some(h) = header {
                        self.files.y4m.buf.extend_from_slice(h.as_bytes());
                        self.files.y4m_header = Some((width, height));
                    }
                    self.files.y4m.buf.extend_from_slice(self.frame_line.as_bytes());
                    self.files.y4m.buf.extend_from_slice(&frame);
                    self.files.telemetry.buf.extend_from_slice(&telemetry);
                    self.stats.steps_written += 1;
                }
                self.shared.recycle(StepBufs { frame, telemetry });
            }
            Item::Event(line) => {
                if self.charge(line.len()) {
                    self.files.events.buf.extend_from_slice(&line);
                    self.stats.events_written += 1;
                }
            }
            Item::LinkInput { n, t_ns, input } => {
                crate::link::journal::write_input_line(&mut self.link_line, n, t_ns, &input);
                self.write_link_line(true);
            }
            Item::Sent { t_ns, system_id, msg } => {
                crate::link::journal::write_sent_line(&mut self.link_line, t_ns, system_id, &msg);
                self.write_link_line(false);
            }
            Item::Stop => {}
        }
        // Write out whole units as they accumulate (one write call each buffer).
        let link_pending = self.files.link_inputs.as_ref().map_or(0, LineFile::pending)
            + self.files.setpoints.as_ref().map_or(0, LineFile::pending);
        if self.files.y4m.pending() >= 1 << 16 || self.files.telemetry.pending() >= 1 << 15 || link_pending >= 1 << 16 {
            self.flush_all();
        }
    }

    pub(super) fn write_link_line(&mut self, input: bool) {
        let present = if input { self.files.link_inputs.is_some() } else { self.files.setpoints.is_some() };
        if !present || !self.charge(self.link_line.len()) {
            return;
        }
        let file = if input { self.files.link_inputs.as_mut() } else { self.files.setpoints.as_mut() };
        if let Some(f) = file {
            f.buf.extend_from_slice(self.link_line.as_bytes());
            self.stats.link_lines_written += 1;
        }
    }

    /// Writes the buffers out. A step goes to frames.y4m and telemetry.jsonl together (their
    /// buffers always hold the same steps), so a write error on either cuts both back to the
    /// last step both hold: after a full disk the two files still line up for a replay.
    pub(super) fn flush_all(&mut self) {
        let y4m_before = self.files.y4m.good_len;
        let steps = match self.files.y4m.flush() {
            Ok(()) => match self.files.telemetry.flush() {
                Ok(()) => Ok(()),
                Err(e) => {
                    self.files.y4m.cut_to(y4m_before);
                    Err(e)
                }
            },
            Err(e) => {
                self.files.telemetry.discard();
                Err(e)
            }
        };
        let events = self.files.events.flush();
        let inputs = self.files.link_inputs.as_mut().map_or(Ok(()), LineFile::flush);
        let sent = self.files.setpoints.as_mut().map_or(Ok(()), LineFile::flush);
        if let Some(e) = [steps, events, inputs, sent].into_iter().find_map(Result::err) {
            self.stop(format!("write error: {e}"));
        }
    }

    pub(super) fn sync_all(&mut self) {
        self.flush_all();
        let r = [
            self.files.y4m.file.sync_data(),
            self.files.telemetry.file.sync_data(),
            self.files.events.file.sync_data(),
            self.files.link_inputs.as_ref().map_or(Ok(()), |f| f.file.sync_data()),
            self.files.setpoints.as_ref().map_or(Ok(()), |f| f.file.sync_data()),
        ];
        if let Some(e) = r.into_iter().find_map(Result::err) {
            self.stop(format!("write error: {e}"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs::OpenOptions;
    use std::sync::mpsc::sync_channel;

    #[test]
    fn fps_ratios() {
        assert_eq!(fps_ratio(30.0), (30, 1));
        assert_eq!(fps_ratio(29.97), (29970, 1000));
        assert_eq!(fps_ratio(f64::NAN), (30, 1));
    }

    #[test]
    fn a_full_disk_stops_recording_cleanly() {
        // /dev/full fails every write with ENOSPC, as a full SD card does.
        let Ok(full) = OpenOptions::new().append(true).open("/dev/full") else { return };
        let lf = || LineFile::new(full.try_clone().unwrap());
        let dir = tempfile::tempdir().unwrap();
        let (tx, rx) = sync_channel(16);
        let w = test_writer(rx, lf(), lf(), lf(), dir.path(), Duration::from_millis(10));
        let shared = w.shared.clone();
        let h = std::thread::spawn(move || w.run());
        for k in 0..5 {
            tx.send(step_item(k)).unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
        tx.send(Item::Stop).unwrap();
        let stats = h.join().unwrap();
        assert!(stats.stopped.as_deref().unwrap_or("").contains("write error"), "{stats:?}");
        assert!(shared.stopped.load(Ordering::Relaxed));
    }

    /// A writer whose frames or telemetry file is /dev/full (ENOSPC on every write), the other
    /// a real file: `full_y4m` says which.
    fn half_full_writer(dir: &Path, full_y4m: bool) -> Option<WriterState> {
        let full = OpenOptions::new().append(true).open("/dev/full").ok()?;
        let real = |name: &str| LineFile::new(File::create(dir.join(name)).unwrap());
        let (y4m, telemetry) = if full_y4m {
            (LineFile::new(full), real("telemetry.jsonl"))
        } else {
            (real("frames.y4m"), LineFile::new(full))
        };
        let (_tx, rx) = sync_channel(1);
        Some(test_writer(rx, y4m, telemetry, real("events.jsonl"), dir, Duration::from_secs(1)))
    }

    /// A writer on these files (no link journal), without a space cap, at 20 fps.
    fn test_writer(
        rx: Receiver<Item>,
        y4m: LineFile,
        telemetry: LineFile,
        events: LineFile,
        folder: &Path,
        flush_interval: Duration,
    ) -> WriterState {
        WriterState {
            rx,
            files: Files { y4m, telemetry, events, link_inputs: None, setpoints: None, y4m_header: None },
            shared: Arc::new(Shared::default()),
            budget: u64::MAX,
            fps: 20.0,
            flush_interval,
            folder: folder.to_path_buf(),
            meta: serde_json::json!({}),
            stats: RecorderStats::default(),
            frame_line: String::new(),
            link_line: String::new(),
        }
    }

    fn step_item(k: u64) -> Item {
        Item::Step {
            frame: vec![k as u8; 96 * 72],
            width: 96,
            height: 72,
            t_s: k as f64,
            index: k,
            attitude: None,
            telemetry: b"{}\n".to_vec(),
        }
    }

    /// Issue 7 (fault injection, disk full): frames.y4m failed to write while telemetry.jsonl
    /// still did, leaving 132 frames against 142 telemetry lines. Now a failed write of either
    /// cuts both back to the steps both hold.
    #[test]
    fn issue7_a_write_error_on_either_file_keeps_frames_and_telemetry_aligned() {
        for full_y4m in [true, false] {
            let dir = tempfile::tempdir().unwrap();
            let Some(mut w) = half_full_writer(dir.path(), full_y4m) else { return };
            for k in 0..3 {
                w.write(step_item(k));
            }
            w.flush_all();
            assert!(w.stats.stopped.as_deref().unwrap_or("").contains("write error"), "{:?}", w.stats);
            let real = if full_y4m { "telemetry.jsonl" } else { "frames.y4m" };
            assert_eq!(
                std::fs::metadata(dir.path().join(real)).unwrap().len(),
                0,
                "{real} holds steps the other file lacks"
            );
            assert!(w.files.y4m.buf.is_empty() && w.files.telemetry.buf.is_empty());
        }
    }

    #[test]
    fn issue7_flight_json_is_replaced_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("flight.json");
        assert!(write_replacing(&p, b"{\"a\": 1}\n"));
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "{\"a\": 1}\n");
        // A folder that cannot take the temporary file: the old file stays whole.
        let ro = dir.path().join("gone");
        assert!(!write_replacing(&ro.join("flight.json"), b"{}"));
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "{\"a\": 1}\n");
        assert!(!dir.path().join("flight.json.tmp").exists());
    }

    #[test]
    fn line_file_cuts_back_to_the_last_whole_unit_on_error() {
        // /dev/full fails every write with ENOSPC.
        let Ok(f) = OpenOptions::new().append(true).open("/dev/full") else { return };
        let mut lf = LineFile::new(f);
        lf.buf.extend_from_slice(b"{\"a\":1}\n");
        assert!(lf.flush().is_err());
        assert_eq!(lf.good_len, 0);
        assert!(lf.buf.is_empty());
    }
}
