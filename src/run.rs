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
