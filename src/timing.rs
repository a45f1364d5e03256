//! Stage timings of the flight core, measured at the edge that calls it.
//!
//! The core ([`crate::pipeline::Pipeline`]) reads no clock: it tells a [`StageMarks`] where each
//! stage ends, and [`StageClock`] reads the monotonic clock there. [`StageStats`] keeps the
//! median and 99th percentile of every stage over a run in a fixed-size histogram, so the flight
//! loop that feeds it allocates nothing, and `fly` and `replay` summarise their timings the same
//! way.

use std::time::Instant;

use crate::pipeline::{Stage, StageMarks, StageTimes};

/// A [`StageMarks`] on the monotonic clock: after a step, [`StageClock::times`] holds how long
/// each of its stages took.
#[derive(Debug, Clone, Copy)]
pub struct StageClock {
    start: Instant,
    last: Instant,
    times: StageTimes,
}

impl Default for StageClock {
    fn default() -> Self {
        let now = Instant::now();
        StageClock { start: now, last: now, times: StageTimes::default() }
    }
}

fn micros(d: std::time::Duration) -> f64 {
    // Rounded to 0.1 us: the figure is for profiling.
    (d.as_secs_f64() * 1e7).round() / 10.0
}

impl StageClock {
    /// The stage times of the last step, microseconds.
    pub fn times(&self) -> StageTimes {
        self.times
    }
}

impl StageMarks for StageClock {
    fn begin(&mut self) {
        self.start = Instant::now();
        self.last = self.start;
        self.times = StageTimes::default();
    }

    fn end(&mut self, stage: Stage) {
        let now = Instant::now();
        let d = micros(now - self.last);
        self.last = now;
        let t = &mut self.times;
        match stage {
            Stage::Resize => t.resize = d,
            Stage::Segment => t.segment = d,
            Stage::Measure => t.measure = d,
            Stage::Localise => t.localise = d,
            Stage::Track => t.track = d,
            Stage::Control => {
                t.control = d;
                t.total = micros(now - self.start);
            }
        }
    }
}

/// Median and 99th percentile of one stage, microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageStat {
    pub median_us: f64,
    pub p99_us: f64,
}

/// The stage timings of a run for people: `{}` writes a table (a line per stage, median and p99
/// in microseconds), `{:#}` the same on one line (`resize 42/108, ... (median/p99 us)`), for a
/// log or an event. The replay and the flight summaries both print it.
pub struct StageTable<'a>(pub &'a [StageStat; 7]);

impl std::fmt::Display for StageTable<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if !f.alternate() {
            writeln!(f, "stage time (us):  median / p99")?;
        }
        for (k, (name, s)) in StageTimes::NAMES.iter().zip(self.0).enumerate() {
            if f.alternate() {
                write!(f, "{}{name} {:.0}/{:.0}", if k == 0 { "" } else { ", " }, s.median_us, s.p99_us)?;
            } else {
                writeln!(f, "  {name:<9} {:>9.1} / {:>9.1}", s.median_us, s.p99_us)?;
            }
        }
        if f.alternate() {
            write!(f, " (median/p99 us)")?;
        }
        Ok(())
    }
}

/// Histogram bins per factor of ten: a percentile is read to within 10^(1/2/BINS_PER_DECADE)
/// (about 1.2 %) of the true value.
const BINS_PER_DECADE: usize = 100;
/// The histogram spans 0.1 us (bin 0 holds everything below) to 10 s (the last bin holds
/// everything above).
const LOWEST_US: f64 = 0.1;
const DECADES: usize = 8;
const BINS: usize = BINS_PER_DECADE * DECADES + 1;

/// Per-stage timing statistics over a run, in a histogram sized at start-up: adding a step
/// allocates nothing.
#[derive(Debug, Clone)]
pub struct StageStats {
    /// Per stage in [`StageTimes::NAMES`] order, counts per logarithmic bin.
    bins: Vec<[u32; BINS]>,
    steps: u64,
}

impl Default for StageStats {
    fn default() -> Self {
        StageStats { bins: vec![[0; BINS]; StageTimes::NAMES.len()], steps: 0 }
    }
}

fn bin_of(us: f64) -> usize {
    // NaN and anything at or below the lowest edge go to bin 0.
    if us.is_nan() || us <= LOWEST_US {
        return 0;
    }
    let k = ((us / LOWEST_US).log10() * BINS_PER_DECADE as f64).floor() + 1.0;
    k.min((BINS - 1) as f64) as usize
}

/// The value a bin stands for: the geometric middle of its span (its lower edge for bin 0).
fn value_of(bin: usize) -> f64 {
    if bin == 0 {
        return 0.0;
    }
    LOWEST_US * 10f64.powf((bin as f64 - 0.5) / BINS_PER_DECADE as f64)
}

impl StageStats {
    /// Counts one step's stage times.
    pub fn add(&mut self, times: &StageTimes) {
        for (bins, v) in self.bins.iter_mut().zip(times.values()) {
            let b = &mut bins[bin_of(v)];
            *b = b.saturating_add(1);
        }
        self.steps += 1;
    }

    /// Steps counted.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Median and p99 per stage, in [`StageTimes::NAMES`] order (zero before the first step).
    pub fn stats(&self) -> [StageStat; 7] {
        let mut out = [StageStat::default(); 7];
        for (o, bins) in out.iter_mut().zip(&self.bins) {
            *o = StageStat { median_us: percentile(bins, 0.5), p99_us: percentile(bins, 0.99) };
        }
        out
    }
}

/// The value below which a share `q` of the counts lie (nearest rank, as bins).
fn percentile(bins: &[u32; BINS], q: f64) -> f64 {
    let n: u64 = bins.iter().map(|&c| c as u64).sum();
    if n == 0 {
        return 0.0;
    }
    let rank = ((q * n as f64).ceil() as u64).clamp(1, n);
    let mut seen = 0u64;
    for (k, &c) in bins.iter().enumerate() {
        seen += c as u64;
        if seen >= rank {
            return value_of(k);
        }
    }
    value_of(BINS - 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn times(v: f64) -> StageTimes {
        StageTimes { resize: v, segment: v, measure: v, localise: v, track: v, control: v, total: v }
    }

    #[test]
    fn percentiles_are_within_the_bin_resolution() {
        let mut s = StageStats::default();
        // 1..=1000 us: median 500, p99 990.
        for k in 1..=1000 {
            s.add(&times(k as f64));
        }
        assert_eq!(s.steps(), 1000);
        let st = s.stats()[6];
        assert!((st.median_us / 500.0 - 1.0).abs() < 0.025, "{st:?}");
        assert!((st.p99_us / 990.0 - 1.0).abs() < 0.025, "{st:?}");
    }

    #[test]
    fn out_of_range_times_land_in_the_end_bins_and_nothing_panics() {
        let mut s = StageStats::default();
        for v in [f64::NAN, -1.0, 0.0, 1e12, f64::INFINITY] {
            s.add(&times(v));
        }
        let st = s.stats()[0];
        assert_eq!(st.median_us, 0.0);
        assert!(st.p99_us > 9e6, "{st:?}");
        assert_eq!(StageStats::default().stats()[3], StageStat::default());
    }

    #[test]
    fn the_clock_measures_each_stage_and_the_total() {
        let mut c = StageClock::default();
        c.begin();
        std::thread::sleep(std::time::Duration::from_millis(2));
        c.end(Stage::Resize);
        for s in [Stage::Segment, Stage::Measure, Stage::Localise, Stage::Track, Stage::Control] {
            c.end(s);
        }
        let t = c.times();
        assert!(t.resize >= 2000.0, "{t:?}");
        assert!(t.total >= t.resize && t.total < t.resize + 1000.0, "{t:?}");
    }
}
