//! One run loop for `follower fly` and `follower replay` (issue 14.4).
//!
//! Each turn: a frame from the source, held until its time (paced), the core's step (timed here, around
//! the core, which reads no clock), and the step's record to the sinks. A flight and a replay
//! differ only at the edges ([`Edges`]):
//! - a flight (`crate::fly`) paces a file's frames, de-rotates by the link's fresh ATTITUDE,
//!   proposes every step to the live link and records it, survives a lost camera, and stops on a
//!   signal;
//! - a replay (`crate::replay`) keeps the attitude recorded with each frame, writes telemetry
//!   and an overlay, re-runs the link from a flight's journal, and stops at the first frame it
//!   cannot read.
//!
//! So the same loop, the same core and the same link supervisor run in the air and on the
//! ground, and a replay of a recorded flight gives its telemetry and its setpoints back, byte
//! for byte (`tests/fly_peer.rs`).

use crate::frame::FrameRef;
use crate::pipeline::Pipeline;
use crate::source::{FrameSource, SourceError};
use crate::timing::{StageClock, StageStat, StageStats};

/// What the loop does around the core. Only [`Edges::stepped`] has no default.
pub trait Edges {
    /// The top of every turn, before the source is read; `true` ends the run (a signal).
    fn turn(&mut self) -> bool {
        false
    }

    /// A frame was read (before it is paced and stepped).
    fn arrived(&mut self, _frame: &FrameRef<'_>) {}

    /// Holds the frame stamped `t_s` (s) until it is due (`--pace realtime`); by default it is
    /// due at once.
    fn pace(&mut self, _t_s: f64) {}

    /// The follower's [roll, pitch] (rad) to de-rotate `frame` by. By default the frame's own
    /// (what a recording stored with it).
    fn attitude(&mut self, frame: &FrameRef<'_>) -> Option<[f64; 2]> {
        frame.attitude_rad()
    }

    /// The step of `frame` is done: `pipeline.record()` is its record. An error ends the run.
    fn stepped(&mut self, pipeline: &Pipeline, frame: &FrameRef<'_>) -> anyhow::Result<()>;

    /// The source could not give a frame after `frames` frames. `None`: handled, go on (a
    /// dropped corrupt frame, a camera that will be reopened); `Some(error)`: the run ends with
    /// it. By default every source error ends the run.
    fn source_error(&mut self, e: SourceError, frames: u64) -> Option<anyhow::Error> {
        Some(anyhow::anyhow!("the video ended early after {frames} frames: {e}"))
    }

    /// The run is over (for any reason): flush what was written.
    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Ended {
    /// The source ended cleanly.
    #[default]
    EndOfInput,
    /// [`Edges::turn`] said stop.
    Stopped,
    /// An error (the source's, or a sink's): see [`RunOutcome::error`].
    Error,
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    /// Frames through the core.
    pub frames: u64,
    /// Frames with an accepted detection.
    pub detections: u64,
    /// Frames the core refused (a NaN heatmap, ...).
    pub refused: u64,
    /// Frames whose command was non-zero.
    pub commands: u64,
    /// Median and p99 of each stage, microseconds, in `StageTimes::NAMES` order.
    pub stages: [StageStat; 7],
    /// Why it ended.
    pub ended: Ended,
}

impl RunSummary {
    /// Detections per frame through the core.
    pub fn detection_rate(&self) -> f64 {
        if self.frames == 0 {
            0.0
        } else {
            self.detections as f64 / self.frames as f64
        }
    }
}

impl std::fmt::Display for RunSummary {
    /// As `follower replay` prints it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "frames:           {}", self.frames)?;
        writeln!(f, "detection rate:   {:.1} % ({} frames)", 100.0 * self.detection_rate(), self.detections)?;
        writeln!(f, "refused frames:   {}", self.refused)?;
        writeln!(f, "commands issued:  {} frames with a non-zero velocity", self.commands)?;
        write!(f, "{}", crate::timing::StageTable(&self.stages))
    }
}

/// The summary always, and the error that ended the run, if any.
pub struct RunOutcome {
    pub summary: RunSummary,
    pub error: Option<anyhow::Error>,
}

/// Runs `src` through `pipeline` until the source ends, the edges stop it or an error does; the
/// edges are finished (flushed) in every case.
pub fn run(pipeline: &mut Pipeline, src: &mut dyn FrameSource, edges: &mut dyn Edges) -> RunOutcome {
    let mut s = RunSummary::default();
    let mut clock = StageClock::default();
    let mut times = StageStats::default();
    let mut error = None;
    loop {
        if edges.turn() {
            s.ended = Ended::Stopped;
            break;
        }
        let frame = match src.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => match edges.source_error(e, s.frames) {
                None => continue,
                Some(e) => {
                    error = Some(e);
                    break;
                }
            },
        };
        edges.arrived(&frame);
        edges.pace(frame.t_s());
        let frame = frame.with_attitude(edges.attitude(&frame));
        let rec = pipeline.step_marked(frame, &mut clock);
        times.add(&clock.times());
        s.frames += 1;
        s.detections += rec.detected as u64;
        s.refused += rec.refusal.is_some() as u64;
        s.commands += rec.commanding() as u64;
        if let Err(e) = edges.stepped(pipeline, &frame) {
            error = Some(e);
            break;
        }
    }
    if let Err(e) = edges.finish() {
        error.get_or_insert(e);
    }
    if error.is_some() {
        s.ended = Ended::Error;
    }
    s.stages = times.stats();
    RunOutcome { summary: s, error }
}

#[cfg(test)]
mod tests {
    use super::*;
    // The core around an identity "model" (the inference edge; ONNX Runtime is tested on its own).
    use crate::pipeline::tests::pipeline;
    use crate::source::Y4mSource;

    /// A mono 96x72 Y4M stream of `n` frames at 24 fps, a bright disc (the leader) on the odd
    /// ones; cut `cut` bytes short.
    fn clip(n: usize, cut: usize) -> Vec<u8> {
        let (w, h) = (96usize, 72usize);
        let mut out = b"YUV4MPEG2 W96 H72 F24:1 Ip A1:1 Cmono\n".to_vec();
        for k in 0..n {
            out.extend_from_slice(b"FRAME\n");
            out.extend((0..w * h).map(|i| {
                let (x, y) = ((i % w) as f64 - 48.0, (i / w) as f64 - 36.0);
                if k % 2 == 1 && x * x + y * y < 30.0 {
                    240
                } else {
                    30
                }
            }));
        }
        out.truncate(out.len() - cut);
        out
    }

    /// Records what the loop asked of it.
    #[derive(Default)]
    struct Log {
        calls: Vec<String>,
        stop_after: Option<usize>,
        fail_at: Option<u64>,
        attitudes: Vec<Option<[f64; 2]>>,
    }

    impl Edges for Log {
        fn turn(&mut self) -> bool {
            self.calls.push("turn".into());
            self.stop_after.is_some_and(|n| self.calls.iter().filter(|c| c.starts_with("stepped")).count() >= n)
        }
        fn arrived(&mut self, frame: &FrameRef<'_>) {
            self.calls.push(format!("arrived {}", frame.index()));
        }
        fn pace(&mut self, t_s: f64) {
            self.calls.push(format!("pace {t_s:.4}"));
        }
        fn attitude(&mut self, frame: &FrameRef<'_>) -> Option<[f64; 2]> {
            Some([0.01 * frame.index() as f64, -0.02])
        }
        fn stepped(&mut self, pipeline: &Pipeline, frame: &FrameRef<'_>) -> anyhow::Result<()> {
            let rec = pipeline.record();
            assert_eq!(rec.frame, frame.index(), "the record is the frame's");
            self.attitudes.push(frame.attitude_rad());
            self.calls.push(format!("stepped {} {}", frame.index(), rec.detected));
            if self.fail_at == Some(frame.index()) {
                anyhow::bail!("the disk is full");
            }
            Ok(())
        }
        fn finish(&mut self) -> anyhow::Result<()> {
            self.calls.push("finish".into());
            Ok(())
        }
    }

    #[test]
    fn every_frame_is_paced_given_its_attitude_stepped_and_the_edges_finished() {
        let mut src = Y4mSource::new(std::io::Cursor::new(clip(4, 0)), "clip".into()).unwrap();
        let mut log = Log::default();
        let out = run(&mut pipeline(), &mut src, &mut log);
        assert!(out.error.is_none());
        let s = out.summary;
        assert_eq!((s.frames, s.ended), (4, Ended::EndOfInput));
        assert_eq!(s.detections, 2, "the leader is on frames 1 and 3");
        assert!(s.stages.iter().all(|st| st.median_us >= 0.0) && s.stages[6].median_us > 0.0, "{:?}", s.stages);
        assert_eq!(
            log.calls[..5],
            ["turn", "arrived 0", "pace 0.0000", "stepped 0 false", "turn"].map(String::from),
            "{:?}",
            log.calls
        );
        assert_eq!(log.calls.last().map(String::as_str), Some("finish"));
        assert!(log.calls.contains(&"pace 0.1250".to_string()), "frame 3 at 3/24 s: {:?}", log.calls);
        assert_eq!(log.attitudes[3], Some([0.03, -0.02]), "the edges' attitude reaches the core");
    }

    #[test]
    fn the_edges_stop_the_run_before_the_next_frame_is_read() {
        let mut src = Y4mSource::new(std::io::Cursor::new(clip(6, 0)), "clip".into()).unwrap();
        let mut log = Log { stop_after: Some(2), ..Default::default() };
        let out = run(&mut pipeline(), &mut src, &mut log);
        assert!(out.error.is_none());
        assert_eq!((out.summary.frames, out.summary.ended), (2, Ended::Stopped));
        assert_eq!(log.calls.iter().rev().take(2).collect::<Vec<_>>(), ["finish", "turn"]);
    }

    #[test]
    fn a_truncated_source_and_a_failing_sink_end_the_run_with_their_error_and_still_finish() {
        let mut src = Y4mSource::new(std::io::Cursor::new(clip(5, 100)), "clip".into()).unwrap();
        let mut log = Log::default();
        let out = run(&mut pipeline(), &mut src, &mut log);
        let e = out.error.expect("a truncated video is an error").to_string();
        assert!(e.contains("ended early after 4 frames") && e.contains("truncated"), "{e}");
        assert_eq!((out.summary.frames, out.summary.ended), (4, Ended::Error));
        assert_eq!(log.calls.last().map(String::as_str), Some("finish"));

        let mut src = Y4mSource::new(std::io::Cursor::new(clip(5, 0)), "clip".into()).unwrap();
        let mut log = Log { fail_at: Some(1), ..Default::default() };
        let out = run(&mut pipeline(), &mut src, &mut log);
        assert_eq!(out.error.map(|e| e.to_string()).as_deref(), Some("the disk is full"));
        assert_eq!((out.summary.frames, out.summary.ended), (2, Ended::Error));
        assert_eq!(log.calls.last().map(String::as_str), Some("finish"));
    }
}
