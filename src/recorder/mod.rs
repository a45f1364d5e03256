//! The flight recorder: every flight becomes a folder that `follower replay` can re-run.
//!
//! A flight folder (`<recorder.dir>/flight-YYYYMMDD-HHMMSS[-N]/`, UTC) holds:
//! - `frames.y4m`: the frames, `C mono`, at the source's nominal rate, one Y4M frame per step;
//!   each frame header carries its source timestamp and index as `FRAME Xt=<s> Xi=<index>`,
//!   and, when the core de-rotated that frame's fix, the follower's roll and pitch as
//!   `Xr=<rad> Xp=<rad>` (all in Rust's shortest round-trip formatting, so the Y4M source reads
//!   back the exact values and `follower replay` re-runs the flight exactly).
//!   By default (`frames = "model_input"`) these are the model-input frames (the core's
//!   resized input, luma rounded back to 8 bits); `frames = "camera"` records the full
//!   camera frames instead (larger, and bit-exact for a replay even when the core resizes).
//! - `telemetry.jsonl`: the core's per-frame record in the replay schema (`crate::telemetry`),
//!   one line per frame in `frames.y4m`, in the same order;
//! - `events.jsonl`: link and flight events (`{"t_s", "frame", "event", "text"}`);
//! - `link_inputs.jsonl` and `setpoints.jsonl`: the link's journal, what its supervisor was told
//!   and every message it sent (`crate::link::journal`), so that `follower replay FLIGHT_DIR`
//!   re-runs the link's decisions too;
//! - `flight.json`: what flew (source, link, config file, model, versions) and, at the end,
//!   the counters (frames, drops, why recording stopped);
//! - `config.toml`: a copy of the config file used, if any.
//!
//! Design:
//! - It never blocks the control loop: the loop hands each step to a bounded queue with
//!   `try_send`; a full queue drops that step's recording (frame and telemetry together, so
//!   the two files stay aligned), never the flight, and counts the drop. A writer thread does
//!   all file I/O. Frame and telemetry buffers come back from the writer through a small
//!   pool, and the writer formats each `FRAME` line into a reused string, so steady state
//!   allocates nothing on either side (`tests/alloc_flight.rs`).
//! - It caps its space: `max_total_mb` over the whole `dir`, this flight included (space used
//!   by earlier flights is counted at start). Before each write it checks the budget, and at
//!   the cap it stops recording cleanly (the flight goes on).
//! - A full disk (or any write error) stops recording cleanly too: the file is cut back to its
//!   last whole line or frame, so every file stays readable.
//! - Power loss: each file receives only whole lines (and whole frames) per write, flushed
//!   every `flush_interval_s` and synced to the device (`fdatasync`), so after a power cut the
//!   logs hold every line up to the last sync; at worst the very last line is partial, which a
//!   JSON-lines reader skips.

mod settings;
mod writer;

pub use settings::{FramesKind, RecorderConfig, RecorderParams};
use writer::{Files, LineFile, WriterState};

use crate::link::LinkEvent;
use crate::pipeline::StepRecord;
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// What flew, for `flight.json`.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FlightMeta {
    /// The source (`v4l:/dev/video0`, `y4m:-`, ...).
    pub source: String,
    /// The link address.
    pub link: String,
    /// The config file, if any.
    pub config_file: Option<String>,
    /// The model file.
    pub model: String,
    /// `--engage` given.
    pub engage: bool,
    /// Nominal frame rate of the source.
    pub fps: f64,
    /// This binary's version.
    pub follower_version: String,
}

/// Counters, also written to `flight.json` at the end.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecorderStats {
    /// Steps written (frame + telemetry line).
    pub steps_written: u64,
    /// Steps dropped because the queue was full.
    pub steps_dropped_queue_full: u64,
    /// Events written.
    pub events_written: u64,
    /// Events dropped because the queue was full.
    pub events_dropped_queue_full: u64,
    /// Lines of the link's journal written (`link_inputs.jsonl` and `setpoints.jsonl`).
    pub link_lines_written: u64,
    /// Lines of the link's journal dropped because the queue was full (a replay of the link
    /// then stops at the gap).
    pub link_lines_dropped_queue_full: u64,
    /// Items discarded after recording stopped.
    pub discarded_after_stop: u64,
    /// Bytes written by this flight.
    pub bytes_written: u64,
    /// Why recording stopped before the flight ended, if it did.
    pub stopped: Option<String>,
}

enum Item {
    Step {
        frame: Vec<u8>,
        width: usize,
        height: usize,
        t_s: f64,
        index: u64,
        attitude: Option<[f64; 2]>,
        telemetry: Vec<u8>,
    },
    Event(Vec<u8>),
    /// An input of the link's supervisor (`link_inputs.jsonl`).
    LinkInput {
        n: u64,
        t_ns: u64,
        input: crate::link::journal::LinkInput,
    },
    /// A message the link sent (`setpoints.jsonl`).
    Sent {
        t_ns: u64,
        system_id: u32,
        msg: mavlink::dialects::common::MavMessage,
    },
    Stop,
}

#[derive(Default)]
struct Shared {
    steps_dropped: AtomicU64,
    events_dropped: AtomicU64,
    link_dropped: AtomicU64,
    /// Steps in the queue (at most `queue_steps`: the queue also carries the link's lines).
    steps_queued: std::sync::atomic::AtomicUsize,
    stopped: AtomicBool,
    /// Spent (frame, telemetry line) buffers back from the writer, reused by the next steps:
    /// steady state allocates neither.
    pool: Mutex<Vec<StepBufs>>,
}

/// One step's frame bytes and telemetry line, recycled through [`Shared::pool`].
#[derive(Default)]
struct StepBufs {
    frame: Vec<u8>,
    telemetry: Vec<u8>,
}

/// How many spent step buffers the pool keeps.
const POOL_MAX: usize = 8;

impl Shared {
    fn recycle(&self, bufs: StepBufs) {
        let mut p = crate::civil::lock(&self.pool);
        if p.len() < POOL_MAX {
            p.push(bufs);
        }
    }
}

/// Room in the queue for the link's journal and events beyond `queue_steps` steps: a few
/// seconds of its inputs (about 150 a second with ATTITUDE at 50 Hz).
const LINK_QUEUE: usize = 1024;

/// The link's journal into the flight folder (`link_inputs.jsonl`, `setpoints.jsonl`; see
/// `crate::link::journal`). Never blocks: a full queue drops the line and counts it.
pub struct LinkJournal {
    tx: SyncSender<Item>,
    shared: Arc<Shared>,
}

impl LinkJournal {
    fn push(&self, item: Item) {
        if self.shared.stopped.load(Ordering::Relaxed) {
            return;
        }
        if self.tx.try_send(item).is_err() {
            self.shared.link_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

impl crate::link::journal::LinkTap for LinkJournal {
    fn input(&self, n: u64, t_ns: u64, input: crate::link::journal::LinkInput) {
        self.push(Item::LinkInput { n, t_ns, input });
    }
    fn sent(&self, t_ns: u64, system_id: u32, msg: &mavlink::dialects::common::MavMessage) {
        self.push(Item::Sent { t_ns, system_id, msg: msg.clone() });
    }
}

/// The running recorder.
pub struct Recorder {
    tx: SyncSender<Item>,
    shared: Arc<Shared>,
    /// `queue_steps`.
    step_cap: usize,
    writer: Option<JoinHandle<RecorderStats>>,
    folder: PathBuf,
    frames: FramesKind,
    t0: Instant,
}

/// A cheap handle that only records events (for the link's event sink).
#[derive(Clone)]
pub struct EventRecorder {
    tx: SyncSender<Item>,
    shared: Arc<Shared>,
}

impl EventRecorder {
    /// Queues a link event (dropped and counted if the queue is full).
    pub fn link_event(&self, e: &LinkEvent) {
        let line = serde_json::json!({"t_s": e.t_s, "frame": e.frame, "event": e.kind, "text": e.text});
        let mut b = line.to_string().into_bytes();
        b.push(b'\n');
        if self.shared.stopped.load(Ordering::Relaxed) {
            return;
        }
        if self.tx.try_send(Item::Event(b)).is_err() {
            self.shared.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Total size of the files under `dir` (bytes; 0 if it does not exist).
pub fn dir_size(dir: &Path) -> u64 {
    let mut total = 0;
    let Ok(rd) = std::fs::read_dir(dir) else { return 0 };
    for e in rd.flatten() {
        match e.metadata() {
            Ok(m) if m.is_dir() => total += dir_size(&e.path()),
            Ok(m) => total += m.len(),
            Err(_) => {}
        }
    }
    total
}

/// A new, empty flight folder under `dir`.
fn new_flight_folder(dir: &Path) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let base = format!("flight-{}", crate::civil::Utc::from_unix(now as i64).compact());
    for n in 0..1000 {
        let name = if n == 0 { base.clone() } else { format!("{base}-{n}") };
        let p = dir.join(name);
        match std::fs::create_dir(&p) {
            Ok(()) => return Ok(p),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    Err(std::io::Error::other("too many flight folders with the same time stamp"))
}

impl Recorder {
    /// Creates the flight folder, writes `flight.json` (and `config.toml`), and starts the
    /// writer thread. `Ok(None)` when recording is off or the space cap is already reached
    /// (with a warning).
    pub fn start(
        params: &RecorderParams,
        meta: &FlightMeta,
        config_text: Option<&str>,
    ) -> std::io::Result<Option<Recorder>> {
        if !params.enabled {
            return Ok(None);
        }
        let used = dir_size(&params.dir);
        // Room for the folder's small files and the final lines.
        const RESERVE: u64 = 64 * 1024;
        if used + RESERVE >= params.max_total_bytes {
            tracing::warn!(
                dir = %params.dir.display(),
                used_mb = used as f64 / 1048576.0,
                cap_mb = params.max_total_bytes as f64 / 1048576.0,
                "flight recorder off: its folder is at recorder.max_total_mb; delete old flights"
            );
            return Ok(None);
        }
        let folder = new_flight_folder(&params.dir)?;
        let meta_json = serde_json::json!({ "flight": meta, "started_unix_s": unix_now(), "frames": format!("{:?}", params.frames) });
        std::fs::write(
            folder.join("flight.json"),
            serde_json::to_string_pretty(&meta_json).unwrap_or_default() + "\n",
        )?;
        if let Some(text) = config_text {
            std::fs::write(folder.join("config.toml"), text)?;
        }
        let open = |name: &str| OpenOptions::new().create_new(true).append(true).open(folder.join(name));
        let files = Files {
            y4m: LineFile::new(open("frames.y4m")?),
            telemetry: LineFile::new(open("telemetry.jsonl")?),
            events: LineFile::new(open("events.jsonl")?),
            link_inputs: Some(LineFile::new(open("link_inputs.jsonl")?)),
            setpoints: Some(LineFile::new(open("setpoints.jsonl")?)),
            y4m_header: None,
        };
        let (tx, rx) = sync_channel(params.queue_steps + LINK_QUEUE);
        let shared = Arc::new(Shared::default());
        let budget = params.max_total_bytes.saturating_sub(used + dir_size(&folder) + RESERVE);
        let w = WriterState {
            rx,
            files,
            shared: shared.clone(),
            budget,
            fps: meta.fps,
            flush_interval: params.flush_interval,
            folder: folder.clone(),
            meta: meta_json,
            stats: RecorderStats::default(),
            frame_line: String::with_capacity(96),
            link_line: String::with_capacity(1024),
        };
        let writer = std::thread::Builder::new().name("flight-recorder".into()).spawn(move || w.run())?;
        tracing::info!(folder = %folder.display(), "flight recorder on");
        Ok(Some(Recorder {
            tx,
            shared,
            step_cap: params.queue_steps,
            writer: Some(writer),
            folder,
            frames: params.frames,
            // A line is up to about 900 bytes with the blob features: room to spare, so it never grows.
            t0: Instant::now(),
        }))
    }

    /// The flight folder.
    pub fn folder(&self) -> &Path {
        &self.folder
    }

    /// Which frames this recorder wants: the fly loop passes the model input or the camera
    /// frame to [`Recorder::step`] accordingly.
    pub fn frames_kind(&self) -> FramesKind {
        self.frames
    }

    /// Records one step: the frame (8-bit luma, `width * height`) and the core's record.
    /// Never blocks; returns false if the step was dropped.
    pub fn step(&mut self, luma: &[u8], width: usize, height: usize, record: &StepRecord) -> bool {
        self.step_with(width, height, record, |buf| buf.extend_from_slice(luma))
    }

    /// Records one step whose frame is the model input (`[0, 1]` floats, rounded to 8 bits).
    pub fn step_model_input(&mut self, input: &[f32], width: usize, height: usize, record: &StepRecord) -> bool {
        self.step_with(width, height, record, |buf| buf.extend(input.iter().map(|&v| crate::frame::unit_to_luma8(v))))
    }

    fn step_with(&mut self, width: usize, height: usize, record: &StepRecord, fill: impl FnOnce(&mut Vec<u8>)) -> bool {
        if self.shared.stopped.load(Ordering::Relaxed) {
            return false;
        }
        if self.shared.steps_queued.load(Ordering::Relaxed) >= self.step_cap {
            self.shared.steps_dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        let StepBufs { mut frame, mut telemetry } = crate::civil::lock(&self.shared.pool).pop().unwrap_or_default();
        frame.clear();
        fill(&mut frame);
        telemetry.clear();
        if crate::telemetry::write_record(&mut telemetry, record).is_err() {
            self.shared.recycle(StepBufs { frame, telemetry });
            return false;
        }
        let item = Item::Step {
            frame,
            width,
            height,
            t_s: record.t_s,
            index: record.frame,
            attitude: record.attitude_rad,
            telemetry,
        };
        match self.tx.try_send(item) {
            Ok(()) => {
                self.shared.steps_queued.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Full(Item::Step { frame, telemetry, .. }))
            | Err(TrySendError::Disconnected(Item::Step { frame, telemetry, .. })) => {
                self.shared.steps_dropped.fetch_add(1, Ordering::Relaxed);
                self.shared.recycle(StepBufs { frame, telemetry });
                false
            }
            Err(_) => false,
        }
    }

    /// The link's journal into this flight's folder (`Link::attach_journal`).
    pub fn link_journal(&self) -> Arc<LinkJournal> {
        Arc::new(LinkJournal { tx: self.tx.clone(), shared: self.shared.clone() })
    }

    /// A handle for events (e.g. the link's).
    pub fn events(&self) -> EventRecorder {
        EventRecorder { tx: self.tx.clone(), shared: self.shared.clone() }
    }

    /// Records a flight event from the fly loop.
    pub fn event(&self, kind: &'static str, frame: Option<u64>, text: impl Into<String>) {
        self.events().link_event(&LinkEvent { t_s: self.t0.elapsed().as_secs_f64(), frame, kind, text: text.into() });
    }

    /// Whether recording has stopped (space cap, disk full, write error).
    pub fn stopped(&self) -> bool {
        self.shared.stopped.load(Ordering::Relaxed)
    }

    /// Stops the writer after it has written what is queued, flushes and syncs everything,
    /// and returns the counters. Waits at most `timeout` (the writer keeps going in the
    /// background if the disk is that slow).
    pub fn finish(mut self, timeout: Duration) -> RecorderStats {
        self.finish_inner(timeout)
    }

    fn finish_inner(&mut self, timeout: Duration) -> RecorderStats {
        // The queue may be full: keep trying until the stop marker is in.
        let deadline = Instant::now() + timeout;
        loop {
            match self.tx.try_send(Item::Stop) {
                Ok(()) | Err(TrySendError::Disconnected(_)) => break,
                Err(TrySendError::Full(_)) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
                Err(TrySendError::Full(_)) => break,
            }
        }
        let Some(h) = self.writer.take() else { return RecorderStats::default() };
        while !h.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        if h.is_finished() {
            h.join().unwrap_or_default()
        } else {
            tracing::warn!("flight recorder still writing after {:.1} s; leaving it", timeout.as_secs_f64());
            RecorderStats::default()
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.writer.is_some() {
            self.finish_inner(Duration::from_secs(5));
        }
    }
}

fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(dir: &Path, cap_mb: f64, queue: usize) -> RecorderParams {
        RecorderConfig {
            dir: dir.display().to_string(),
            max_total_mb: cap_mb,
            queue_steps: queue,
            ..Default::default()
        }
        .validate(Path::new("/"))
        .unwrap()
    }

    fn record(k: u64) -> StepRecord {
        StepRecord { t_s: k as f64 / 20.0, frame: k, ..Default::default() }
    }

    fn meta() -> FlightMeta {
        FlightMeta { fps: 20.0, ..Default::default() }
    }

    #[test]
    fn a_full_queue_drops_recording_never_blocks_and_counts() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Recorder::start(&params(dir.path(), 100.0, 4), &meta(), None).unwrap().unwrap();
        // Stand in for a stalled disk: a recorder whose writer never reads its queue.
        let (tx, rx) = sync_channel(4);
        let real_tx = std::mem::replace(&mut r.tx, tx);
        let luma = vec![7u8; 96 * 72];
        let t0 = Instant::now();
        let queued: usize = (0..1000).map(|k| r.step(&luma, 96, 72, &record(k)) as usize).sum();
        let per_step = t0.elapsed() / 1000;
        assert_eq!(queued, 4);
        assert_eq!(r.shared.steps_dropped.load(Ordering::Relaxed), 996);
        assert!(per_step < Duration::from_millis(1), "a step took {per_step:?}");
        drop(rx);
        r.tx = real_tx;
        let stats = r.finish(Duration::from_secs(5));
        assert_eq!(stats.steps_dropped_queue_full, 996);
    }

    #[test]
    fn frames_and_telemetry_stay_aligned_and_readable() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Recorder::start(&params(dir.path(), 100.0, 64), &meta(), Some("# config\n")).unwrap().unwrap();
        let folder = r.folder().to_path_buf();
        let input = vec![0.5f32; 96 * 72];
        for k in 0..50 {
            assert!(r.step_model_input(&input, 96, 72, &record(k)));
            if k % 10 == 0 {
                r.event("test", Some(k), "an \"event\" with quotes");
            }
        }
        let stats = r.finish(Duration::from_secs(5));
        assert_eq!((stats.steps_written, stats.events_written), (50, 5));
        let y4m = std::fs::read(folder.join("frames.y4m")).unwrap();
        assert!(y4m.starts_with(b"YUV4MPEG2 W96 H72 F20:1 Ip A1:1 Cmono\nFRAME Xt=0 Xi=0\n"));
        // 128 = round(0.5 * 255).
        let mut d = y4m::Decoder::new(&y4m[..]).unwrap();
        let mut n = 0;
        while let Ok(f) = d.read_frame() {
            assert!(f.get_y_plane().iter().all(|&v| v == 128));
            n += 1;
        }
        assert_eq!(n, 50);
        let tel = std::fs::read_to_string(folder.join("telemetry.jsonl")).unwrap();
        assert_eq!(tel.lines().count(), 50);
        for (k, l) in tel.lines().enumerate() {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            assert_eq!(v["frame"], k as u64);
        }
        for l in std::fs::read_to_string(folder.join("events.jsonl")).unwrap().lines() {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            assert_eq!(v["event"], "test");
        }
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(folder.join("flight.json")).unwrap()).unwrap();
        assert_eq!(meta["recorder"]["steps_written"], 50);
        assert_eq!(std::fs::read_to_string(folder.join("config.toml")).unwrap(), "# config\n");
    }

    #[test]
    fn the_space_cap_stops_recording_cleanly_and_counts_earlier_flights() {
        let dir = tempfile::tempdir().unwrap();
        // An earlier flight of 0.3 MiB; a cap of 0.5 MiB leaves ~0.14 MiB (after the 64 KiB
        // reserve) for this one: about 20 steps of 7 KiB.
        std::fs::create_dir(dir.path().join("flight-old")).unwrap();
        std::fs::write(dir.path().join("flight-old/frames.y4m"), vec![0u8; 300 * 1024]).unwrap();
        let mut r = Recorder::start(&params(dir.path(), 0.5, 1000), &meta(), None).unwrap().unwrap();
        let folder = r.folder().to_path_buf();
        let luma = vec![1u8; 96 * 72];
        for k in 0..200 {
            r.step(&luma, 96, 72, &record(k));
            std::thread::sleep(Duration::from_micros(200));
        }
        let stats = r.finish(Duration::from_secs(5));
        assert!(stats.stopped.as_deref().unwrap_or("").contains("space cap"), "{stats:?}");
        assert!(stats.steps_written > 5 && stats.steps_written < 40, "{stats:?}");
        assert!(dir_size(dir.path()) <= (0.5 * 1048576.0) as u64, "{} bytes", dir_size(dir.path()));
        // What was written is whole: frames and telemetry lines match.
        let tel = std::fs::read_to_string(folder.join("telemetry.jsonl")).unwrap();
        assert_eq!(tel.lines().count() as u64, stats.steps_written);
        let y4m = std::fs::read(folder.join("frames.y4m")).unwrap();
        let header = y4m.iter().position(|&b| b == b'\n').unwrap() + 1;
        let frames = y4m[header..].windows(5).filter(|w| w == b"FRAME").count() as u64;
        assert_eq!(frames, stats.steps_written);
        // A full folder: the next flight does not record at all.
        std::fs::write(dir.path().join("flight-old/big"), vec![0u8; 400 * 1024]).unwrap();
        assert!(Recorder::start(&params(dir.path(), 0.5, 10), &meta(), None).unwrap().is_none());
    }
}
