//! Measurement: heatmap -> blob (centroid, area), after the paper's eqs. 6-9.
//!
//! With H the network output and P = min(H, 1):
//! - threshold (eq. 6): a pixel belongs to the target when P >= h_m (default 0.85);
//! - blob selection (`measure.blob`, [`BlobMode`]): which of those pixels make the blob.
//!   `"all"` is the paper: every pixel above threshold. `"track"` (the default) keeps the
//!   8-connected component the tracker's prediction expects, the largest one when there is no
//!   track ([`BlobFinder::measure_preferring`]); `"largest"` (a departure from the paper, as
//!   `"track"` is) keeps only the largest 8-connected component of the thresholded pixels
//!   (ties: the larger mass sum(P)); the centroid, area and mass below are then sums over that
//!   component alone, so clutter pixels elsewhere in the image neither drag the centroid towards
//!   them nor inflate the area (hence shorten the range from area). With the first, w = 0.1
//!   Siamese model, which fired on clutter, the median centroid error on the replay clip was
//!   5.2 px with `"largest"` against 8.0 px with `"all"`; the shipped w = 0.5 model rarely
//!   fires away from the leader, and all three modes give 3.4 px on the current clip;
//! - joining pieces (`measure.join_gap_px`, `measure.track_join_gap_px`): the threshold often
//!   cuts a leader into pieces, and the chosen one then reads too small, hence too far. The
//!   first makes groups of pixels a few pixels apart everywhere; the second, in `"track"` mode
//!   only, joins groups near the chosen blob while the joined blob covers at most
//!   [`TRACK_JOIN_MAX_FRAC`] of the pixels the leader should cover at the track's predicted
//!   position, so clutter beside a small, far leader is not joined to it;
//! - centroid (eq. 7): the first moment of the thresholded heatmap,
//!   c = sum(P_ij * (i + 0.5, j + 0.5)) / sum(P_ij) over the blob's pixels, in pixel
//!   coordinates with pixel (i, j) covering [i, i+1) x [j, j+1) (the contract's geometry).
//!   The paper divides the sum by the pixel count N instead of the mass sum(P_ij): that is not a
//!   centroid (it shrinks towards the image origin as the blob gets smaller or dimmer). We
//!   normalise by the total mass, so c is a weighted mean of the blob's pixel centres;
//! - area (eqs. 8-9): A_t = (number of pixels in the blob) / N.
//!
//! Two gates make "no detection" an ordinary value: more than `max_area_frac` of the image
//! above threshold (something covers the lens; this counts every pixel above threshold in
//! either mode, since a lens covered by fragments is still covered), or fewer than
//! `min_area_px` pixels in the blob (a few stray pixels are noise, not a leader). A heatmap
//! holding NaN or Inf is refused outright.
//!
//! The flight core measures through a [`BlobFinder`], whose label and stack buffers are sized
//! once for the model input: no heap allocation per frame. The free function [`measure`] is a
//! convenience that allocates a finder per call in `"largest"` mode.
//!
//! Each measurement through a finder also describes the chosen blob by richer features,
//! [`BlobFeatures`] (soft mass, hysteresis area, bounding box, second moments, distance to the
//! image border), for fitting a range model on them (issue 13). They are reported in the
//! telemetry only: nothing downstream reads them, and the blob, centroid and area are the same
//! with or without them.

/// `[measure]`, validated (owned here; `crate::config` loads it).
#[derive(Debug, Clone)]
pub struct MeasureConfig {
    pub threshold: f32,
    pub min_area_px: usize,
    pub max_area_frac: f64,
    /// `measure.blob`.
    pub blob: BlobMode,
    /// `measure.hysteresis_threshold`: h_low of the blob features' hysteresis blob, in
    /// (0, threshold].
    pub hysteresis_threshold: f32,
    /// `measure.join_gap_px`: thresholded pixels up to this many pixels apart are one group
    /// (0: 8-connected).
    pub join_gap_px: usize,
    /// `measure.track_join_gap_px`: in `"track"` mode, while the tracker predicts where the
    /// leader is, groups up to this many pixels from the chosen one join it as long as the
    /// joined blob stays within [`TRACK_JOIN_MAX_FRAC`] of the leader's expected pixels (0: off).
    pub track_join_gap_px: usize,
    /// `measure.reacquire_after_s` and `measure.reacquire_area_ratio`: when the track's blob
    /// should give way to a larger rival ([`Reacquire`]).
    pub reacquire: ReacquireConfig,
}

/// When a held track lets go of its blob for a larger one (`measure.reacquire_*`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReacquireConfig {
    /// How much more time (s) the frames that disagree with the track must have had than those
    /// that agree with it before the track is dropped ([`Reacquire`]); 0: never (the track keeps
    /// its blob as long as it is inside the gate).
    pub after_s: f64,
    /// How much larger than the track's blob (pixels over pixels) a rival must be for its
    /// frame to disagree with the track, >= 1.
    pub area_ratio: f64,
}

impl ReacquireConfig {
    /// Never let go: what `"track"` mode did before re-acquisition existed.
    pub const OFF: Self = Self { after_s: 0.0, area_ratio: 1.0 };
}

/// What one frame says about whether the track holds the leader (see [`Reacquire`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackEvidence {
    /// The filter took the track's blob and no rival was `area_ratio` times larger.
    Agrees,
    /// A rival was `area_ratio` times the track's blob, or the blob measured (the largest, none
    /// being inside the gate) was gated.
    Disagrees,
    /// Nothing to say: no blob, or one refused for another reason (too small, out of range).
    Silent,
}

impl TrackEvidence {
    /// The evidence of a frame whose blob had `blob_px` pixels, its largest rival `rival_px`
    /// ([`BlobFinder::larger_rival_px`]), after the filter `accepted` its fix (in full or for its
    /// bearing) or `gated` it.
    pub fn of_frame(blob_px: usize, rival_px: Option<usize>, accepted: bool, gated: bool, area_ratio: f64) -> Self {
        let outgrown = rival_px.is_some_and(|r| r as f64 >= area_ratio * blob_px as f64);
        if outgrown || gated {
            TrackEvidence::Disagrees
        } else if accepted {
            TrackEvidence::Agrees
        } else {
            TrackEvidence::Silent
        }
    }
}

/// Breaks a false lock of `"track"` mode. Track mode keeps the blob nearest the track's
/// prediction, so that a larger piece of clutter elsewhere cannot take the measurement from a
/// held leader. The same rule holds a track that restarted on clutter, or followed a clutter
/// blob the leader passed by: the leader, outside the gate, is then measured only when the
/// clutter blob vanishes for a frame, and gated, and the track's own restart
/// (`track.reinit_after_s`) needs a run of gated frames that the clutter's accepted frames keep
/// breaking. (On the labelled webcam frames, where this was first seen, most such locks came
/// from the tracker's restart rule, since fixed; in the simulator the rule still shortens the
/// false locks after the leader leaves the view: `benches/reacquire/README.md`.) The rule
/// weighs the frames: each one that disagrees with the track ([`TrackEvidence`]) adds its
/// time, each one that agrees takes its time off (down to 0); at `after_s` the track is
/// dropped, and the next frame, with no track, measures the largest blob and starts a new track
/// that confirms as any does (the drone holds still meanwhile).
#[derive(Debug, Clone, Default)]
pub struct Reacquire {
    /// Disagreeing time less agreeing time since the last restart, s, >= 0.
    score_s: f64,
    /// Time of the last frame fed, s.
    last_t_s: Option<f64>,
}

impl Reacquire {
    /// The longest a frame may weigh, s: a gap in the frames (a stalled source) is not evidence.
    pub const MAX_FRAME_S: f64 = 0.2;

    /// Feeds one frame at `t_s` (s) of a held track. True when the track should be dropped now
    /// (the score then starts again from 0).
    pub fn observe(&mut self, t_s: f64, evidence: TrackEvidence, cfg: &ReacquireConfig) -> bool {
        let dt = self.last_t_s.map_or(0.0, |t0| (t_s - t0).clamp(0.0, Self::MAX_FRAME_S));
        self.last_t_s = Some(t_s);
        match evidence {
            TrackEvidence::Disagrees => self.score_s += dt,
            TrackEvidence::Agrees => self.score_s = (self.score_s - dt).max(0.0),
            TrackEvidence::Silent => {}
        }
        if cfg.after_s > 0.0 && self.score_s >= cfg.after_s {
            self.score_s = 0.0;
            return true;
        }
        false
    }

    /// Forgets the evidence (a new track, a source restart).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

/// How large, against the pixels the leader is expected to cover at the track's predicted
/// position, a blob may grow by `measure.track_join_gap_px`: pieces of the leader the
/// threshold cut apart join, clutter that would swell it past its expected size does not.
pub const TRACK_JOIN_MAX_FRAC: f64 = 1.5;

/// Which thresholded pixels make the blob: config key `measure.blob`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BlobMode {
    /// `"all"`: every pixel above threshold, the paper's eqs. 6-9.
    All,
    /// `"largest"`: only the largest 8-connected component of the pixels above
    /// threshold; of components with as many pixels, the one with the larger mass sum(P) (and
    /// of exact ties the first in row-major order). Departs from the paper: with every pixel
    /// above threshold, clutter elsewhere in the image drags the centroid and inflates the area
    /// (median centroid error 8.0 px against 5.2 px with this mode on the replay clip, with
    /// the first, w = 0.1 model; see the module notes).
    Largest,
    /// `"track"` (default): while the tracker holds a track, the component whose position is most
    /// consistent with the track's prediction (the smallest Mahalanobis distance inside the
    /// tracker's gate, among components of at least `min_area_px` pixels); the largest
    /// component when there is no track or no component inside the gate. This is
    /// nearest-neighbour data association: once the leader is held, a larger piece of clutter
    /// elsewhere in the image no longer takes the measurement away from it. In the closed-loop
    /// CI scenario with the shipped model it lowered the mean track error from 41 to 38 cm
    /// and the false locks from 45 % to 34 % of frames, against `"largest"`.
    #[default]
    Track,
}

impl BlobMode {
    /// The values `measure.blob` accepts, in the file's spelling.
    pub const NAMES: [&'static str; 3] = ["all", "largest", "track"];

    pub fn as_str(self) -> &'static str {
        match self {
            BlobMode::All => "all",
            BlobMode::Largest => "largest",
            BlobMode::Track => "track",
        }
    }

    /// Parses the file's spelling (`"all"`, `"largest"`); None for anything else.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "all" => Some(BlobMode::All),
            "largest" => Some(BlobMode::Largest),
            "track" => Some(BlobMode::Track),
            _ => None,
        }
    }
}

/// The blob found in one heatmap.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Blob {
    /// Pixels in the blob (with P >= h_m; in `"largest"` mode, those of the chosen component).
    pub pixels: usize,
    /// A_t: pixels / (w * h).
    pub area_frac: f64,
    /// Mass-weighted centroid, pixel coordinates (x right, y down); None when the blob is empty.
    pub centroid_px: Option<[f64; 2]>,
    /// Sum of P over the blob's pixels.
    pub mass: f64,
}

/// Features of the chosen blob (the component [`BlobFinder`] picked in its configured mode; in
/// `"all"` mode, every pixel above threshold), from P = min(H, 1) of the heatmap, in pixels of
/// the model input with pixel (i, j) centred at (i + 0.5, j + 0.5), x right, y down. Computed for
/// every measured heatmap with a non-empty blob, whether or not it passed the gates.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BlobFeatures {
    /// Pixels of the blob, those with P >= h_m (`measure.threshold`): [`Blob::pixels`], px.
    pub area_px: usize,
    /// Soft area: the sum of P over the blob's neighbourhood, the blob's bounding box grown by
    /// [`BlobFeatures::SOFT_MARGIN_PX`] on every side and clipped to the image, every pixel
    /// with P > 0 counted (other blobs inside it too), px (pixel-equivalents, each pixel at most
    /// 1). It degrades gracefully when the threshold keeps only part of the leader.
    pub soft_mass: f64,
    /// Pixels of the hysteresis blob: the blob's pixels grown 8-connected through pixels with
    /// P >= h_low (`measure.hysteresis_threshold`), px; at least `area_px`.
    pub hysteresis_px: usize,
    /// Width of the blob's bounding box (columns from the first to the last one it covers), px.
    pub bbox_w_px: usize,
    /// Height of the blob's bounding box, px.
    pub bbox_h_px: usize,
    /// Standard deviation along the major axis: the square root of the larger eigenvalue of the
    /// P-weighted covariance of the blob's pixel centres (about its centroid), px. A filled
    /// w-pixel-wide, narrower rectangle gives sqrt((w^2 - 1) / 12).
    pub major_std_px: f64,
    /// Standard deviation along the minor axis (the smaller eigenvalue's root), px; 0 for a
    /// one-pixel-wide line.
    pub minor_std_px: f64,
    /// Angle of the major axis, rad, in (-pi/2, pi/2], from the image x axis (right) towards
    /// the y axis (down): clockwise as seen on screen. 0 when the covariance is isotropic.
    pub major_angle_rad: f64,
    /// Distance from the bounding box to the nearest image border, px: the fewest columns or
    /// rows between the box and an edge, 0 when the box touches one (the blob may be cut off).
    pub border_px: usize,
}

impl BlobFeatures {
    /// Margin by which the bounding box is grown for [`BlobFeatures::soft_mass`], px.
    pub const SOFT_MARGIN_PX: usize = 2;
}

/// The outcome of measuring one heatmap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Measurement {
    /// A detection that passed the area gates.
    Detected(Blob),
    /// A blob of fewer pixels than `min_area_px` (or nothing at all above threshold).
    TooSmall(Blob),
    /// More than `max_area_frac` of the image above threshold (every pixel above threshold
    /// counts, whatever the mode); the blob is the one selected all the same.
    TooLarge(Blob),
    /// The heatmap holds NaN or Inf (first bad index given); nothing may be concluded from it.
    NonFinite { index: usize },
}

/// Measures a `w x h` heatmap. In `"largest"` mode this allocates a [`BlobFinder`] per call;
/// per-frame code keeps one and calls [`BlobFinder::measure`].
pub fn measure(heatmap: &[f32], w: usize, h: usize, cfg: &MeasureConfig) -> Measurement {
    debug_assert_eq!(heatmap.len(), w * h);
    match cfg.blob {
        BlobMode::All => {
            if let Some(index) = first_non_finite(heatmap) {
                return Measurement::NonFinite { index };
            }
            let b = blob(heatmap, w, h, cfg.threshold);
            gate(b, b.pixels, w * h, cfg)
        }
        // Without a track to consult, "track" selects what "largest" does.
        BlobMode::Largest | BlobMode::Track => BlobFinder::new(w, h).measure(heatmap, cfg),
    }
}

fn first_non_finite(heatmap: &[f32]) -> Option<usize> {
    // Blocks of 16 with no early exit inside, which the compiler vectorises; the scan by
    // element only runs in a block that has a bad value (never, in flight).
    const BLOCK: usize = 16;
    let bad = |v: &f32| !v.is_finite();
    heatmap.chunks(BLOCK).enumerate().find_map(|(b, block)| {
        block.iter().fold(false, |any, v| any | bad(v)).then(|| b * BLOCK + block.iter().position(bad).unwrap_or(0))
    })
}

/// The gates, on the selected blob and on the count of every pixel above threshold.
fn gate(blob: Blob, above_px: usize, n: usize, cfg: &MeasureConfig) -> Measurement {
    if above_px as f64 / n as f64 > cfg.max_area_frac {
        Measurement::TooLarge(blob)
    } else if blob.pixels < cfg.min_area_px {
        Measurement::TooSmall(blob)
    } else {
        Measurement::Detected(blob)
    }
}

/// Threshold, mass-normalised centroid and area of a finite heatmap over every pixel above
/// threshold (`"all"`, eqs. 6-9; no gates).
pub fn blob(heatmap: &[f32], w: usize, h: usize, threshold: f32) -> Blob {
    accumulate(heatmap, w, h, threshold, |_| true)
}

/// Moments over the pixels above threshold that `keep` (given the row-major index) accepts,
/// summed in row-major order.
#[inline]
fn accumulate(heatmap: &[f32], w: usize, h: usize, threshold: f32, keep: impl FnMut(usize) -> bool) -> Blob {
    accumulate_box(heatmap, w, h, [0, 0, w - 1, h - 1], threshold, keep)
}

/// [`accumulate`] over the box [x0, y0, x1, y1] (inclusive) of a `w x h` heatmap: the same
/// sums as over the whole image when no kept pixel lies outside it.
#[inline]
fn accumulate_box(
    heatmap: &[f32],
    w: usize,
    h: usize,
    [x0, y0, x1, y1]: [usize; 4],
    threshold: f32,
    mut keep: impl FnMut(usize) -> bool,
) -> Blob {
    let (mut n, mut m, mut sx, mut sy) = (0usize, 0.0f64, 0.0f64, 0.0f64);
    for j in y0..=y1 {
        for (i, &v) in (x0..).zip(&heatmap[j * w + x0..=j * w + x1]) {
            let p = v.min(1.0);
            if p >= threshold && keep(j * w + i) {
                let p = p as f64;
                n += 1;
                m += p;
                sx += p * (i as f64 + 0.5);
                sy += p * (j as f64 + 0.5);
            }
        }
    }
    let centroid_px = if n > 0 && m > 0.0 { Some([sx / m, sy / m]) } else { None };
    Blob { pixels: n, area_frac: n as f64 / (w * h) as f64, centroid_px, mass: m }
}

/// One 8-connected component of the thresholded pixels, as found by the flood fill.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Component {
    /// 1-based id (the label its pixels carry).
    pub id: u32,
    /// Pixels in the component.
    pub pixels: usize,
    /// Sum of P over the component.
    pub mass: f64,
    /// Mass-weighted centroid, pixel coordinates (x right, y down), summed in flood-fill order
    /// (the chosen component's moments are summed again in row-major order).
    pub centroid_px: [f64; 2],
    /// Bounding box, [first column, first row, last column, last row] (inclusive), pixels.
    pub bbox_px: [usize; 4],
}

/// Finds the largest 8-connected component of the thresholded pixels of a `w x h` heatmap,
/// with buffers allocated once in [`BlobFinder::new`]: measuring allocates nothing.
#[derive(Debug, Clone)]
pub struct BlobFinder {
    w: usize,
    h: usize,
    /// Per pixel: 0 when below threshold, else the 1-based id of its component (last call).
    labels: Vec<u32>,
    /// Flood-fill stack of row-major indices; every pixel is pushed at most once per call, so
    /// it never grows past its initial capacity of w * h.
    stack: Vec<u32>,
    /// Id of the chosen component in the last call, 0 when there was none.
    chosen: u32,
    /// Pixels above threshold in the last call, all components together.
    above_px: usize,
    /// Components found in the last call.
    components: u32,
    /// Every component of the last call, in label order. Capacity: the most components a
    /// `w x h` image can hold (isolated pixels two apart), so it never reallocates.
    found: Vec<Component>,
    /// Per pixel: whether the hysteresis growth of the last measurement reached it (the seeds
    /// included). The growth runs on `stack`, empty by then.
    grown: Vec<bool>,
    /// Features of the blob of the last [`BlobFinder::measure_preferring`]; None when it was
    /// empty or the heatmap was refused.
    features: Option<BlobFeatures>,
}

impl BlobFinder {
    /// Buffers for `w x h` heatmaps (the model input size).
    pub fn new(w: usize, h: usize) -> Self {
        assert!(w > 0 && h > 0, "BlobFinder needs a non-empty image, got {w}x{h}");
        let n = w.checked_mul(h).filter(|&n| n <= u32::MAX as usize).expect("image too large for u32 labels");
        let most = w.div_ceil(2) * h.div_ceil(2);
        Self {
            w,
            h,
            labels: vec![0; n],
            stack: Vec::with_capacity(n),
            chosen: 0,
            above_px: 0,
            components: 0,
            found: Vec::with_capacity(most),
            grown: vec![false; n],
            features: None,
        }
    }

    /// The heatmap size this finder takes, (w, h).
    pub fn size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    /// Measures a heatmap of this finder's size with `cfg` (either mode): the same result as
    /// [`measure`], without allocating.
    ///
    /// Panics when `heatmap.len()` is not w * h.
    pub fn measure(&mut self, heatmap: &[f32], cfg: &MeasureConfig) -> Measurement {
        self.measure_preferring(heatmap, cfg, None, |_| None)
    }

    /// Measures like [`BlobFinder::measure`]; in `"track"` mode, `cost` scores each component
    /// of at least `min_area_px` pixels (None: not acceptable, e.g. outside the track's gate)
    /// and the acceptable one of least cost is the blob, the largest when none is acceptable.
    /// Then, with `cfg.track_join_gap_px` > 0 and `expected_px` (the pixels the leader should
    /// cover where the track predicts it), the groups near the blob join it while it stays at
    /// most [`TRACK_JOIN_MAX_FRAC`] times that. `"all"` and `"largest"` ignore `cost` and
    /// `expected_px`.
    ///
    /// Also computes the features of the chosen blob ([`BlobFinder::features`]).
    pub fn measure_preferring(
        &mut self,
        heatmap: &[f32],
        cfg: &MeasureConfig,
        expected_px: Option<f64>,
        mut cost: impl FnMut(&Component) -> Option<f64>,
    ) -> Measurement {
        assert_eq!(
            heatmap.len(),
            self.w * self.h,
            "heatmap size does not match the BlobFinder's {}x{}",
            self.w,
            self.h
        );
        self.features = None;
        if let Some(index) = first_non_finite(heatmap) {
            return Measurement::NonFinite { index };
        }
        let (b, above_px) = match cfg.blob {
            BlobMode::All => {
                let b = blob(heatmap, self.w, self.h, cfg.threshold);
                (b, b.pixels)
            }
            BlobMode::Largest => (self.largest_joined(heatmap, cfg.threshold, cfg.join_gap_px), self.above_px),
            BlobMode::Track => {
                let largest = self.largest_joined(heatmap, cfg.threshold, cfg.join_gap_px);
                let mut best: Option<(f64, u32)> = None;
                for c in self.found.iter().filter(|c| c.pixels >= cfg.min_area_px) {
                    if let Some(v) = cost(c).filter(|v| !v.is_nan()) {
                        if best.is_none_or(|(b, _)| v < b) {
                            best = Some((v, c.id));
                        }
                    }
                }
                // The blob's moments are summed once, after any join: `largest` holds them
                // only while the largest component stays the blob as it is.
                let mut changed = false;
                if let Some((_, id)) = best.filter(|&(_, id)| id != self.chosen) {
                    self.chosen = id;
                    changed = true;
                }
                let max_px = expected_px.filter(|n| n.is_finite() && *n > 0.0).map(|n| n * TRACK_JOIN_MAX_FRAC);
                if let Some(max_px) = max_px.filter(|_| cfg.track_join_gap_px > 0) {
                    changed |= self.join_near_chosen(cfg.track_join_gap_px, max_px);
                }
                let b = if changed { self.select(heatmap, cfg.threshold, self.chosen) } else { largest };
                (b, self.above_px)
            }
        };
        self.features = self.blob_features(heatmap, cfg, &b);
        gate(b, above_px, self.w * self.h, cfg)
    }

    /// Features of the blob of the last [`BlobFinder::measure`] or
    /// [`BlobFinder::measure_preferring`] (whatever the gates said); None when the blob was
    /// empty or the heatmap held NaN/Inf.
    pub fn features(&self) -> Option<BlobFeatures> {
        self.features
    }

    /// The features of blob `b`, just selected from `heatmap` in mode `cfg.blob`: its pixels are
    /// those of the chosen component (`"largest"`, `"track"`) or every pixel above threshold
    /// (`"all"`). Three passes, nothing allocated: the blob's pixels (bounding box, central
    /// second moments about `b`'s centroid, hysteresis seeds), the hysteresis growth on the
    /// flood-fill stack, and the soft mass over the grown bounding box.
    fn blob_features(&mut self, heatmap: &[f32], cfg: &MeasureConfig, b: &Blob) -> Option<BlobFeatures> {
        // A centroid exists only for a blob of positive pixels and mass.
        let [cx, cy] = b.centroid_px?;
        let (w, h) = (self.w, self.h);
        let (threshold, low) = (cfg.threshold, cfg.hysteresis_threshold);
        let all = cfg.blob == BlobMode::All;
        let chosen = self.chosen;
        // Where to look for the blob's pixels: the chosen component's box (ids are 1-based
        // indices into `found`), or the whole image in "all" mode.
        let [bx0, by0, bx1, by1] =
            if all { [0, 0, w - 1, h - 1] } else { self.found.get(self.component_index(chosen)?)?.bbox_px };
        let p_at = |k: usize| heatmap[k].min(1.0);

        self.grown.fill(false);
        self.stack.clear();
        let (mut x0, mut x1, mut y0, mut y1) = (usize::MAX, 0usize, usize::MAX, 0usize);
        let (mut sxx, mut syy, mut sxy) = (0.0f64, 0.0f64, 0.0f64);
        for j in by0..=by1 {
            let (a, z) = (j * w + bx0, j * w + bx1 + 1);
            for (i, (&v, &l)) in (bx0..).zip(heatmap[a..z].iter().zip(&self.labels[a..z])) {
                let p = v.min(1.0);
                // The same pixels `accumulate` summed for `b`.
                if if all { p < threshold } else { l != chosen } {
                    continue;
                }
                let k = j * w + i;
                (x0, x1, y0, y1) = (x0.min(i), x1.max(i), y0.min(j), y1.max(j));
                let p = p as f64;
                let (dx, dy) = (i as f64 + 0.5 - cx, j as f64 + 0.5 - cy);
                sxx += p * dx * dx;
                syy += p * dy * dy;
                sxy += p * dx * dy;
                self.grown[k] = true;
                debug_assert!(self.stack.len() < self.stack.capacity());
                self.stack.push(k as u32);
            }
        }
        if x0 == usize::MAX {
            return None;
        }

        // Hysteresis: grow the seeds 8-connected through P >= h_low; each pixel is pushed once.
        let mut hysteresis_px = 0usize;
        while let Some(q) = self.stack.pop() {
            let q = q as usize;
            hysteresis_px += 1;
            let (i, j) = (q % w, q / w);
            for jj in j.saturating_sub(1)..=(j + 1).min(h - 1) {
                for ii in i.saturating_sub(1)..=(i + 1).min(w - 1) {
                    let r = jj * w + ii;
                    if !self.grown[r] && p_at(r) >= low {
                        self.grown[r] = true;
                        debug_assert!(self.stack.len() < self.stack.capacity());
                        self.stack.push(r as u32);
                    }
                }
            }
        }

        // Soft mass over the bounding box grown by the margin, clipped to the image.
        let m = BlobFeatures::SOFT_MARGIN_PX;
        let (i0, i1, j0, j1) = (x0.saturating_sub(m), (x1 + m).min(w - 1), y0.saturating_sub(m), (y1 + m).min(h - 1));
        let mut soft_mass = 0.0f64;
        for j in j0..=j1 {
            for &v in &heatmap[j * w + i0..=j * w + i1] {
                let p = v.min(1.0);
                if p > 0.0 {
                    soft_mass += p as f64;
                }
            }
        }

        // Eigen-decomposition of the 2x2 covariance [[a, c], [c, d]].
        let (a, d, c) = (sxx / b.mass, syy / b.mass, sxy / b.mass);
        let (mean, half) = (0.5 * (a + d), (0.5 * (a - d)).hypot(c));
        Some(BlobFeatures {
            area_px: b.pixels,
            soft_mass,
            hysteresis_px,
            bbox_w_px: x1 - x0 + 1,
            bbox_h_px: y1 - y0 + 1,
            major_std_px: (mean + half).max(0.0).sqrt(),
            minor_std_px: (mean - half).max(0.0).sqrt(),
            major_angle_rad: 0.5 * (2.0 * c).atan2(a - d),
            border_px: x0.min(y0).min(w - 1 - x1).min(h - 1 - y1),
        })
    }

    /// The largest 8-connected component of the pixels with P >= `threshold` of a finite
    /// heatmap (ties: the larger mass, then the first in row-major order), as a blob: its
    /// pixel count, area fraction, centroid and mass (no gates). Empty when nothing is above
    /// threshold.
    ///
    /// Panics when `heatmap.len()` is not w * h.
    pub fn largest(&mut self, heatmap: &[f32], threshold: f32) -> Blob {
        self.largest_joined(heatmap, threshold, 0)
    }

    /// [`BlobFinder::largest`] with groups instead of 8-connected components: pixels up to
    /// `gap` pixels apart (Chebyshev distance `gap + 1`) join one group (`measure.join_gap_px`).
    pub fn largest_joined(&mut self, heatmap: &[f32], threshold: f32, gap: usize) -> Blob {
        let (w, h) = (self.w, self.h);
        let reach = gap + 1;
        assert_eq!(heatmap.len(), w * h, "heatmap size does not match the BlobFinder's {w}x{h}");
        let above = |k: usize| heatmap[k].min(1.0) >= threshold;
        self.labels.fill(0);
        self.stack.clear();
        self.found.clear();
        let (mut id, mut total) = (0u32, 0usize);
        let (mut best, mut best_n, mut best_m) = (0u32, 0usize, 0.0f64);
        // Most blocks of a heatmap hold nothing above threshold: one vector test skips each.
        const BLOCK: usize = 16;
        let blocks = (0..w * h).step_by(BLOCK).filter(|&b| {
            heatmap[b..(b + BLOCK).min(w * h)].iter().fold(false, |any, &v| any | (v.min(1.0) >= threshold))
        });
        for k in blocks.flat_map(|b| b..(b + BLOCK).min(w * h)) {
            if self.labels[k] != 0 || !above(k) {
                continue;
            }
            id += 1;
            self.labels[k] = id;
            self.stack.push(k as u32);
            let (mut n, mut m, mut sx, mut sy) = (0usize, 0.0f64, 0.0f64, 0.0f64);
            let mut bbox = [usize::MAX, usize::MAX, 0, 0];
            while let Some(q) = self.stack.pop() {
                let q = q as usize;
                let p = heatmap[q].min(1.0) as f64;
                let (i, j) = (q % w, q / w);
                bbox = [bbox[0].min(i), bbox[1].min(j), bbox[2].max(i), bbox[3].max(j)];
                n += 1;
                m += p;
                sx += p * (i as f64 + 0.5);
                sy += p * (j as f64 + 0.5);
                // The (2 reach + 1)^2 neighbourhood (3x3: 8-connected), clipped at the borders
                // (no wrap from one row's end to the next row's start).
                for jj in j.saturating_sub(reach)..=(j + reach).min(h - 1) {
                    for ii in i.saturating_sub(reach)..=(i + reach).min(w - 1) {
                        let r = jj * w + ii;
                        if self.labels[r] == 0 && above(r) {
                            self.labels[r] = id;
                            debug_assert!(self.stack.len() < self.stack.capacity());
                            self.stack.push(r as u32);
                        }
                    }
                }
            }
            total += n;
            debug_assert!(self.found.len() < self.found.capacity());
            self.found.push(Component { id, pixels: n, mass: m, centroid_px: [sx / m, sy / m], bbox_px: bbox });
            if n > best_n || (n == best_n && m > best_m) {
                (best, best_n, best_m) = (id, n, m);
            }
        }
        self.chosen = best;
        self.above_px = total;
        self.components = id;
        if best == 0 {
            return Blob { pixels: 0, area_frac: 0.0, centroid_px: None, mass: 0.0 };
        }
        self.select(heatmap, threshold, best)
    }

    /// Joins into the chosen component every other one with a pixel within `gap` pixels of it
    /// (Chebyshev distance `gap + 1`), in label order and again until none joins, skipping
    /// those that would take it past `max_px` pixels; their pixels take the chosen label and
    /// its entry in `found` the joined pixels, mass and box (the joined are left with 0 pixels).
    /// Whether any joined. Nothing allocated.
    fn join_near_chosen(&mut self, gap: usize, max_px: f64) -> bool {
        let chosen = self.chosen;
        let Some(ci) = self.component_index(chosen) else {
            return false;
        };
        let (w, h, reach) = (self.w, self.h, gap + 1);
        let mut any = false;
        loop {
            let mut joined = false;
            for k in 0..self.found.len() {
                let (c, into) = (self.found[k], self.found[ci]);
                if c.id == chosen || c.pixels == 0 || (into.pixels + c.pixels) as f64 > max_px {
                    continue;
                }
                let (a, b) = (c.bbox_px, into.bbox_px);
                let apart = |lo0: usize, hi0: usize, lo1: usize, hi1: usize| {
                    lo0.saturating_sub(hi1).max(lo1.saturating_sub(hi0))
                };
                if apart(a[0], a[2], b[0], b[2]) > reach || apart(a[1], a[3], b[1], b[3]) > reach {
                    continue;
                }
                let labels = &self.labels;
                let near = (a[1]..=a[3]).any(|j| {
                    (a[0]..=a[2]).any(|i| {
                        labels[j * w + i] == c.id
                            && (j.saturating_sub(reach)..=(j + reach).min(h - 1)).any(|jj| {
                                (i.saturating_sub(reach)..=(i + reach).min(w - 1))
                                    .any(|ii| labels[jj * w + ii] == chosen)
                            })
                    })
                });
                if !near {
                    continue;
                }
                for j in a[1]..=a[3] {
                    for l in &mut self.labels[j * w + a[0]..=j * w + a[2]] {
                        if *l == c.id {
                            *l = chosen;
                        }
                    }
                }
                let m = into.mass + c.mass;
                self.found[ci] = Component {
                    id: chosen,
                    pixels: into.pixels + c.pixels,
                    mass: m,
                    centroid_px: [
                        (into.centroid_px[0] * into.mass + c.centroid_px[0] * c.mass) / m,
                        (into.centroid_px[1] * into.mass + c.centroid_px[1] * c.mass) / m,
                    ],
                    bbox_px: [a[0].min(b[0]), a[1].min(b[1]), a[2].max(b[2]), a[3].max(b[3])],
                };
                self.found[k].pixels = 0;
                joined = true;
            }
            if !joined {
                return any;
            }
            any = true;
        }
    }

    /// Makes component `id` of the last labelling the chosen one and returns its blob, with
    /// the moments summed again in row-major order (so that a heatmap with one component
    /// gives exactly what "all" gives).
    fn select(&mut self, heatmap: &[f32], threshold: f32, id: u32) -> Blob {
        self.chosen = id;
        let labels = &self.labels;
        let (w, h) = (self.w, self.h);
        // Only the component's box holds its pixels; summed in the same row-major order.
        let bbox = self.component_index(id).map_or([0, 0, w - 1, h - 1], |i| self.found[i].bbox_px);
        accumulate_box(heatmap, w, h, bbox, threshold, |k| labels[k] == id)
    }

    /// Where component `id` of the last labelling is in `found` (ids are 1-based indices into
    /// it), if it is there.
    fn component_index(&self, id: u32) -> Option<usize> {
        (id as usize).checked_sub(1).filter(|&i| self.found.get(i).is_some_and(|c| c.id == id))
    }

    /// Every component of the last labelling, in label (row-major first pixel) order.
    #[cfg(test)]
    fn components_found(&self) -> &[Component] {
        &self.found
    }

    /// Pixels of the largest component of the last measurement other than the chosen one, when
    /// it is larger than the chosen one (after any join): a rival that `"track"` mode passed
    /// over for the track's prediction. None in `"all"` and `"largest"` modes and whenever the
    /// chosen component is the largest.
    pub fn larger_rival_px(&self) -> Option<usize> {
        let chosen = self.component_index(self.chosen).map_or(0, |i| self.found[i].pixels);
        self.found.iter().filter(|c| c.id != self.chosen).map(|c| c.pixels).max().filter(|&n| n > chosen)
    }

    /// Whether pixel `k` (row-major) belongs to the component chosen by the last
    /// [`BlobFinder::largest`] (or `"largest"` measurement).
    pub fn in_chosen(&self, k: usize) -> bool {
        self.chosen != 0 && self.labels[k] == self.chosen
    }

    /// Pixels above threshold in the last [`BlobFinder::largest`], all components together.
    pub fn above_threshold_px(&self) -> usize {
        self.above_px
    }

    /// 8-connected components above threshold in the last [`BlobFinder::largest`].
    pub fn components(&self) -> u32 {
        self.components
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cfg() -> MeasureConfig {
        MeasureConfig {
            threshold: 0.85,
            min_area_px: 3,
            max_area_frac: 0.5,
            blob: BlobMode::All,
            hysteresis_threshold: 0.5,
            join_gap_px: 0,
            track_join_gap_px: 0,
            reacquire: ReacquireConfig::OFF,
        }
    }

    fn cfg_largest() -> MeasureConfig {
        MeasureConfig { blob: BlobMode::Largest, ..cfg() }
    }

    /// Sets the pixels (i, j) of `px` to `v`.
    fn paint(hm: &mut [f32], w: usize, px: &[(usize, usize)], v: f32) {
        for &(i, j) in px {
            hm[j * w + i] = v;
        }
    }

    fn rect(i0: usize, i1: usize, j0: usize, j1: usize) -> Vec<(usize, usize)> {
        (j0..j1).flat_map(|j| (i0..i1).map(move |i| (i, j))).collect()
    }

    #[test]
    fn blob_mode_names_round_trip_and_track_is_the_default() {
        for name in BlobMode::NAMES {
            assert_eq!(BlobMode::from_name(name).unwrap().as_str(), name);
        }
        assert_eq!(BlobMode::from_name("Largest"), None);
        assert_eq!(BlobMode::default(), BlobMode::Track);
    }

    #[test]
    fn centroid_of_a_uniform_block_is_its_centre() {
        let (w, h) = (10, 8);
        let mut hm = vec![0.0f32; w * h];
        for j in 2..4 {
            for i in 5..8 {
                hm[j * w + i] = 1.0;
            }
        }
        for c in [cfg(), cfg_largest()] {
            let Measurement::Detected(b) = measure(&hm, w, h, &c) else { panic!() };
            assert_eq!(b.pixels, 6);
            assert_eq!(b.area_frac, 6.0 / 80.0);
            assert_eq!(b.centroid_px, Some([6.5, 3.0]));
        }
    }

    #[test]
    fn centroid_is_mass_weighted_and_clipped_at_one() {
        // Two pixels above threshold: P=1 (H=7 clipped) at x=0 and P=0.9 at x=2.
        let hm = [7.0f32, 0.5, 0.9];
        let b = blob(&hm, 3, 1, 0.85);
        let want = (1.0 * 0.5 + 0.9f32 as f64 * 2.5) / (1.0 + 0.9f32 as f64);
        assert!((b.centroid_px.unwrap()[0] - want).abs() < 1e-12);
        assert_eq!(b.pixels, 2);
        // Not connected: "largest" keeps one pixel, the heavier (clipped) one.
        let b = BlobFinder::new(3, 1).largest(&hm, 0.85);
        assert_eq!((b.pixels, b.mass, b.centroid_px), (1, 1.0, Some([0.5, 0.5])));
    }

    #[test]
    fn gates() {
        for c in [cfg(), cfg_largest()] {
            let mut hm = vec![0.0f32; 100];
            hm[0] = 1.0;
            hm[1] = 1.0;
            assert!(matches!(measure(&hm, 10, 10, &c), Measurement::TooSmall(b) if b.pixels == 2));
            let hm = vec![0.9f32; 100];
            assert!(matches!(measure(&hm, 10, 10, &c), Measurement::TooLarge(_)));
            let hm = vec![0.0f32; 100];
            assert!(
                matches!(measure(&hm, 10, 10, &c), Measurement::TooSmall(b) if b.centroid_px.is_none() && b.mass == 0.0)
            );
        }
    }

    #[test]
    fn in_largest_mode_the_too_large_gate_counts_every_pixel_above_threshold() {
        // Rows 0, 2, 4, 6, 8 lit (50 px) are not 8-connected to one another; one pixel in row 1
        // joins rows 0 and 2. The largest component is 21 px (21 %), but 51 % of the image is
        // above threshold: the lens is covered, whichever blob is chosen.
        let (w, h) = (10, 10);
        let mut hm = vec![0.0f32; w * h];
        for j in (0..h).step_by(2) {
            paint(&mut hm, w, &rect(0, w, j, j + 1), 1.0);
        }
        hm[w + 3] = 1.0;
        let mut f = BlobFinder::new(w, h);
        let m = f.measure(&hm, &cfg_largest());
        assert!(matches!(m, Measurement::TooLarge(b) if b.pixels == 21), "{m:?}");
        assert_eq!(f.above_threshold_px(), 51);
        assert_eq!(f.components(), 4);
    }

    #[test]
    fn two_blobs_the_larger_wins_and_the_centroid_is_its_own() {
        let (w, h) = (20, 12);
        let mut hm = vec![0.1f32; w * h];
        // Small bright clutter top left (2x2 = 4 px, P = 1), larger dimmer leader bottom right
        // (4x3 = 12 px at P = 0.9, mass 10.8 against 4).
        paint(&mut hm, w, &rect(1, 3, 1, 3), 1.0);
        paint(&mut hm, w, &rect(14, 18, 7, 10), 0.9);
        let Measurement::Detected(b) = measure(&hm, w, h, &cfg_largest()) else { panic!() };
        assert_eq!(b.pixels, 12);
        assert_eq!(b.area_frac, 12.0 / 240.0);
        let [x, y] = b.centroid_px.unwrap();
        assert!((x - 16.0).abs() < 1e-12 && (y - 8.5).abs() < 1e-12, "({x}, {y})");
        assert!((b.mass - 12.0 * 0.9f32 as f64).abs() < 1e-9);
        // Whereas "all" is dragged towards the clutter and counts it.
        let Measurement::Detected(a) = measure(&hm, w, h, &cfg()) else { panic!() };
        assert_eq!(a.pixels, 16);
        assert!(a.centroid_px.unwrap()[0] < 13.0, "{a:?}");
        // The finder marks the chosen pixels.
        let mut f = BlobFinder::new(w, h);
        f.largest(&hm, 0.85);
        assert!(f.in_chosen(8 * w + 15) && !f.in_chosen(w + 1) && !f.in_chosen(0));
    }

    #[test]
    fn the_larger_wins_even_when_the_smaller_is_heavier_and_first() {
        let (w, h) = (12, 4);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(0, 2, 0, 2), 1.0); // 4 px, mass 4
        paint(&mut hm, w, &rect(6, 11, 0, 1), 0.86); // 5 px, mass 4.3
        paint(&mut hm, w, &rect(6, 7, 3, 4), 0.86);
        let b = BlobFinder::new(w, h).largest(&hm, 0.85);
        assert_eq!(b.pixels, 5);
        assert_eq!(b.centroid_px, Some([8.5, 0.5]));
    }

    #[test]
    fn ties_in_pixel_count_go_to_the_larger_mass() {
        let (w, h) = (12, 6);
        for heavy_first in [false, true] {
            let mut hm = vec![0.0f32; w * h];
            let (a, b) = (rect(1, 4, 1, 3), rect(7, 10, 2, 4)); // 6 px each
            let (heavy, light) = if heavy_first { (&a, &b) } else { (&b, &a) };
            paint(&mut hm, w, light, 0.9);
            paint(&mut hm, w, heavy, 0.95);
            let want = if heavy_first { [2.5, 2.0] } else { [8.5, 3.0] };
            let Measurement::Detected(got) = measure(&hm, w, h, &cfg_largest()) else { panic!() };
            assert_eq!(got.pixels, 6);
            let c = got.centroid_px.unwrap();
            assert!(
                (c[0] - want[0]).abs() < 1e-12 && (c[1] - want[1]).abs() < 1e-12,
                "heavy first {heavy_first}: {c:?}"
            );
            assert!((got.mass - 6.0 * 0.95f32 as f64).abs() < 1e-9);
        }
        // Exact ties (count and mass): the first in row-major order, deterministically.
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(7, 10, 0, 2), 1.0);
        paint(&mut hm, w, &rect(1, 4, 3, 5), 1.0);
        let b = BlobFinder::new(w, h).largest(&hm, 0.85);
        assert_eq!(b.centroid_px, Some([8.5, 1.0]));
    }

    #[test]
    fn a_join_gap_bridges_one_pixel_gaps_and_no_more() {
        // A 3x3 body and two 2x2 propellers, one pixel of background between each and the body;
        // a speck two pixels of background away from a propeller.
        let (w, h) = (16, 8);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(5, 8, 2, 5), 1.0);
        paint(&mut hm, w, &rect(2, 4, 2, 4), 1.0);
        paint(&mut hm, w, &rect(9, 11, 3, 5), 1.0);
        paint(&mut hm, w, &[(13, 3)], 1.0);
        let mut f = BlobFinder::new(w, h);
        assert_eq!(f.largest(&hm, 0.85).pixels, 9, "8-connected: the body alone");
        assert_eq!(f.components(), 4);
        let b = f.largest_joined(&hm, 0.85, 1);
        assert_eq!((b.pixels, f.components()), (17, 2), "one-pixel gaps bridged, the speck two pixels off stays apart");
        assert_eq!(f.largest_joined(&hm, 0.85, 2).pixels, 18, "a two-pixel gap bridged too");
        // The measurement follows the config.
        let c = MeasureConfig { join_gap_px: 1, ..cfg_largest() };
        assert!(matches!(f.measure(&hm, &c), Measurement::Detected(b) if b.pixels == 17));
    }

    #[test]
    fn diagonal_neighbours_join_a_component() {
        let (w, h) = (10, 10);
        let mut hm = vec![0.0f32; w * h];
        // A diagonal of 4 pixels (4-connected: four singletons) and a 3-pixel bar.
        paint(&mut hm, w, &[(1, 1), (2, 2), (3, 3), (4, 4)], 0.9);
        paint(&mut hm, w, &rect(6, 9, 8, 9), 1.0);
        let mut f = BlobFinder::new(w, h);
        let b = f.largest(&hm, 0.85);
        assert_eq!(b.pixels, 4, "{b:?}");
        assert_eq!(b.centroid_px, Some([3.0, 3.0]));
        assert_eq!(f.components(), 2);
        // The anti-diagonal too.
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &[(5, 1), (4, 2), (3, 3), (2, 4)], 0.9);
        paint(&mut hm, w, &rect(6, 9, 8, 9), 1.0);
        assert_eq!(f.largest(&hm, 0.85).pixels, 4);
    }

    #[test]
    fn components_do_not_wrap_around_the_image_edges() {
        let (w, h) = (6, 4);
        let mut hm = vec![0.0f32; w * h];
        // Last pixel of row 0 and first pixels of row 1 are adjacent in memory, not in the image.
        paint(&mut hm, w, &[(5, 0), (5, 1)], 1.0);
        paint(&mut hm, w, &[(0, 1), (0, 2), (1, 2)], 0.9);
        let mut f = BlobFinder::new(w, h);
        let b = f.largest(&hm, 0.85);
        assert_eq!(b.pixels, 3, "{b:?}");
        assert_eq!(f.components(), 2);
        // Bottom-right corner next to nothing below: no out-of-bounds.
        let hm = vec![1.0f32; w * h];
        assert_eq!(f.largest(&hm, 0.85).pixels, w * h);
        assert_eq!(f.components(), 1);
    }

    #[test]
    fn one_component_gives_exactly_what_all_gives() {
        let (w, h) = (16, 12);
        let hm: Vec<f32> = (0..w * h)
            .map(|k| {
                let (i, j) = ((k % w) as f32, (k / w) as f32);
                let d = ((i - 7.3).powi(2) + (j - 5.1).powi(2)).sqrt();
                1.3 - 0.1 * d + 0.01 * (k % 7) as f32
            })
            .collect();
        let mut f = BlobFinder::new(w, h);
        let l = f.largest(&hm, 0.85);
        assert_eq!(f.components(), 1);
        assert_eq!(l, blob(&hm, w, h, 0.85));
    }

    #[test]
    fn nan_and_inf_are_refused() {
        let mut f = BlobFinder::new(10, 10);
        for c in [cfg(), cfg_largest()] {
            let mut hm = vec![1.0f32; 100];
            hm[42] = f32::NAN;
            assert_eq!(measure(&hm, 10, 10, &c), Measurement::NonFinite { index: 42 });
            assert_eq!(f.measure(&hm, &c), Measurement::NonFinite { index: 42 });
            hm[42] = 1.0;
            hm[7] = f32::INFINITY;
            assert_eq!(measure(&hm, 10, 10, &c), Measurement::NonFinite { index: 7 });
            assert_eq!(f.measure(&hm, &c), Measurement::NonFinite { index: 7 });
        }
    }

    #[test]
    #[should_panic(expected = "heatmap size")]
    fn a_heatmap_of_another_size_is_a_bug() {
        BlobFinder::new(10, 10).measure(&[0.0; 99], &cfg_largest());
    }

    #[test]
    fn a_finder_reused_across_frames_forgets_the_last_one() {
        let (w, h) = (10, 10);
        let mut f = BlobFinder::new(w, h);
        let mut big = vec![0.0f32; w * h];
        paint(&mut big, w, &rect(0, 5, 0, 5), 1.0);
        assert_eq!(f.largest(&big, 0.85).pixels, 25);
        let mut small = vec![0.0f32; w * h];
        paint(&mut small, w, &rect(7, 9, 7, 9), 1.0);
        let b = f.largest(&small, 0.85);
        assert_eq!((b.pixels, b.centroid_px), (4, Some([8.0, 8.0])));
        assert!(!f.in_chosen(0));
        assert_eq!(f.largest(&vec![0.0; w * h], 0.85), Blob::default());
        assert!(!f.in_chosen(7 * w + 7));
    }

    #[test]
    fn the_larger_rival_is_the_component_track_mode_passed_over() {
        let (w, h) = (20, 10);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(0, 6, 0, 6), 1.0); // 36 px
        paint(&mut hm, w, &rect(14, 18, 4, 8), 1.0); // 16 px
        paint(&mut hm, w, &rect(8, 11, 8, 10), 1.0); // 6 px
        let c = MeasureConfig { blob: BlobMode::Track, ..cfg() };
        let mut f = BlobFinder::new(w, h);
        // The track prefers the 16-pixel component: the 36-pixel one is its larger rival.
        f.measure_preferring(&hm, &c, None, |k| Some(if k.pixels == 16 { 0.0 } else { 1.0 }));
        assert_eq!(f.larger_rival_px(), Some(36));
        // It prefers the 6-pixel one: the largest other one is still the rival.
        f.measure_preferring(&hm, &c, None, |k| Some(if k.pixels == 6 { 0.0 } else { 1.0 }));
        assert_eq!(f.larger_rival_px(), Some(36));
        // It prefers the largest, or nothing is in its gate: no larger rival.
        f.measure_preferring(&hm, &c, None, |k| Some(if k.pixels == 36 { 0.0 } else { 1.0 }));
        assert_eq!(f.larger_rival_px(), None);
        f.measure_preferring(&hm, &c, None, |_| None);
        assert_eq!(f.larger_rival_px(), None);
        // "largest" never has one; nor has an empty heatmap.
        f.measure(&hm, &cfg_largest());
        assert_eq!(f.larger_rival_px(), None);
        f.measure_preferring(&vec![0.0; w * h], &c, None, |_| Some(0.0));
        assert_eq!(f.larger_rival_px(), None);
    }

    #[test]
    fn track_evidence_of_a_frame() {
        use TrackEvidence::*;
        // (blob px, rival px, accepted, gated) at ratio 1.5.
        let of = |b, r, a, g| TrackEvidence::of_frame(b, r, a, g, 1.5);
        assert_eq!(of(100, None, true, false), Agrees);
        assert_eq!(of(100, Some(149), true, false), Agrees, "a rival under 1.5 times the blob");
        assert_eq!(of(100, Some(150), true, false), Disagrees, "a rival 1.5 times the blob");
        assert_eq!(of(100, Some(150), false, false), Disagrees, "whether the fix was taken or not");
        assert_eq!(of(100, None, false, true), Disagrees, "the blob measured was gated");
        assert_eq!(of(0, None, false, false), Silent, "no blob");
        assert_eq!(of(100, None, false, false), Silent, "refused for another reason");
        // At ratio 1 any larger rival disagrees.
        assert_eq!(TrackEvidence::of_frame(100, Some(101), true, false, 1.0), Disagrees);
    }

    #[test]
    fn reacquire_weighs_disagreeing_against_agreeing_time() {
        use TrackEvidence::*;
        let cfg = ReacquireConfig { after_s: 0.5, area_ratio: 1.5 };
        let dt = 1.0 / 32.0; // exact in binary: the sums below are exact
        let mut r = Reacquire::default();
        let mut t = 0.0;
        let mut feed = |r: &mut Reacquire, e, n: usize| {
            (0..n)
                .map(|_| {
                    t += dt;
                    r.observe(t, e, &cfg)
                })
                .position(|fired| fired)
        };
        // The first frame only sets the clock; 14 more disagreeing frames are 14/32 s < 0.5 s.
        assert_eq!(feed(&mut r, Disagrees, 15), None);
        // 10 agreeing frames take 10/32 s off; silent frames change nothing.
        assert_eq!(feed(&mut r, Agrees, 10), None);
        assert_eq!(feed(&mut r, Silent, 50), None);
        // 4/32 s left: 12 more disagreeing frames reach 0.5 s (16/32), on the 12th.
        assert_eq!(feed(&mut r, Disagrees, 20), Some(11));
        // Then it starts again from 0: agreeing frames cannot store credit below it.
        assert_eq!(feed(&mut r, Agrees, 100), None);
        assert_eq!(feed(&mut r, Disagrees, 20), Some(15));
        // A gap in the frames weighs MAX_FRAME_S at most.
        let mut r = Reacquire::default();
        assert!(!r.observe(0.0, Disagrees, &cfg) && !r.observe(10.0, Disagrees, &cfg));
        assert!(!r.observe(10.0 + 0.25, Disagrees, &cfg), "0.2 + 0.25 s < 0.5 s");
        assert!(r.observe(10.0 + 0.5, Disagrees, &cfg), "0.2 + 0.25 + 0.25 s");
        // after_s = 0: never.
        let mut r = Reacquire::default();
        assert!((0..1000).all(|k| !r.observe(k as f64 * dt, Disagrees, &ReacquireConfig::OFF)));
        // reset forgets the score and the clock.
        let mut r = Reacquire::default();
        for k in 0..16 {
            r.observe(k as f64 * dt, Disagrees, &cfg);
        }
        r.reset();
        assert!(!r.observe(16.0 * dt, Disagrees, &cfg) && !r.observe(17.0 * dt, Disagrees, &cfg));
    }

    #[test]
    fn track_mode_takes_the_component_of_least_cost_and_the_largest_otherwise() {
        let (w, h) = (20, 10);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(0, 6, 0, 6), 1.0); // 36 px, centroid (3, 3)
        paint(&mut hm, w, &rect(14, 18, 4, 8), 1.0); // 16 px, centroid (16, 6)
        paint(&mut hm, w, &rect(10, 11, 9, 10), 1.0); // 1 px: under min_area_px, never offered
        let c = MeasureConfig { blob: BlobMode::Track, ..cfg() };
        let mut f = BlobFinder::new(w, h);
        let mut offered = vec![];
        // Cost: distance of the centroid to (16, 6): the small component wins.
        let m = f.measure_preferring(&hm, &c, None, |k| {
            offered.push(k.pixels);
            Some((k.centroid_px[0] - 16.0).hypot(k.centroid_px[1] - 6.0))
        });
        assert_eq!(offered, vec![36, 16]);
        let Measurement::Detected(b) = m else { panic!("{m:?}") };
        assert_eq!((b.pixels, b.centroid_px), (16, Some([16.0, 6.0])));
        assert!(f.in_chosen(4 * w + 14) && !f.in_chosen(0));
        // The flood-fill centroids agree with the row-major ones.
        let comps = f.components_found();
        assert_eq!(comps.len(), 3);
        assert_eq!(comps[0].centroid_px, [3.0, 3.0]);
        // Nothing acceptable (all outside the gate): the largest, as in "largest" mode.
        let m = f.measure_preferring(&hm, &c, None, |_| None);
        assert_eq!(m, f.measure(&hm, &cfg_largest()));
        let Measurement::Detected(b) = m else { panic!("{m:?}") };
        assert_eq!(b.pixels, 36);
        // NaN costs are not acceptable either.
        let Measurement::Detected(b) =
            f.measure_preferring(&hm, &c, None, |k| Some(if k.pixels == 16 { f64::NAN } else { 5.0 }))
        else {
            panic!()
        };
        assert_eq!(b.pixels, 36);
        // "largest" ignores the cost.
        let Measurement::Detected(b) = f.measure_preferring(&hm, &cfg_largest(), None, |k| Some(-(k.pixels as f64)))
        else {
            panic!()
        };
        assert_eq!(b.pixels, 36);
        // The gates still apply to the chosen component as before.
        let tight = MeasureConfig { max_area_frac: 0.2, ..c.clone() };
        assert!(
            matches!(f.measure_preferring(&hm, &tight, None, |k| Some(k.pixels as f64)), Measurement::TooLarge(b) if b.pixels == 16)
        );
    }

    #[test]
    fn track_join_takes_the_leaders_pieces_and_not_the_clutter_beside_them() {
        let (w, h) = (40, 20);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(10, 15, 5, 10), 1.0); // body: 25 px, chosen by the cost
        paint(&mut hm, w, &rect(6, 9, 6, 9), 1.0); // a propeller a 1 px gap left of it: 9 px
        paint(&mut hm, w, &rect(16, 19, 6, 9), 1.0); // one a 1 px gap right of it: 9 px
        paint(&mut hm, w, &rect(20, 30, 4, 12), 1.0); // clutter a 1 px gap right of that: 80 px
        paint(&mut hm, w, &rect(0, 2, 17, 19), 1.0); // far away: 4 px
        let near_body = |k: &Component| Some((k.centroid_px[0] - 12.5).hypot(k.centroid_px[1] - 7.5));
        let c = MeasureConfig { blob: BlobMode::Track, track_join_gap_px: 1, ..cfg() };
        let mut f = BlobFinder::new(w, h);
        // The leader should cover about its three pieces (43 px): they join, the clutter
        // would take the blob past 1.5 times that and does not.
        let Measurement::Detected(b) = f.measure_preferring(&hm, &c, Some(40.0), near_body) else { panic!() };
        assert_eq!(b.pixels, 43);
        let [cx, _] = b.centroid_px.unwrap();
        assert!((cx - (12.5 * 25.0 + 7.5 * 9.0 + 17.5 * 9.0) / 43.0).abs() < 1e-9, "{cx}");
        assert!(f.in_chosen(7 * w + 7) && f.in_chosen(7 * w + 17) && !f.in_chosen(7 * w + 28) && !f.in_chosen(17 * w));
        assert_eq!(f.features().unwrap().bbox_w_px, 13, "the joined box: columns 6-18");
        // A larger expected leader lets the clutter in too (chained through the right propeller).
        let Measurement::Detected(b) = f.measure_preferring(&hm, &c, Some(100.0), near_body) else { panic!() };
        assert_eq!(b.pixels, 123);
        // Off with a gap of 0, without a prediction or with a non-finite one.
        let c2 = MeasureConfig { track_join_gap_px: 0, ..c.clone() };
        for (cfg, expected) in [(&c2, Some(40.0)), (&c, None), (&c, Some(f64::NAN))] {
            let Measurement::Detected(b) = f.measure_preferring(&hm, cfg, expected, near_body) else { panic!() };
            assert_eq!(b.pixels, 25, "{expected:?}");
        }
        // "largest" ignores it.
        let l = MeasureConfig { blob: BlobMode::Largest, ..c.clone() };
        let Measurement::Detected(b) = f.measure_preferring(&hm, &l, Some(1e3), near_body) else { panic!() };
        assert_eq!(b.pixels, 80);
    }

    /// Measures `hm` with a finder in `c`'s mode and returns the blob and its features.
    fn features_of(hm: &[f32], w: usize, h: usize, c: &MeasureConfig) -> (Blob, BlobFeatures) {
        let mut f = BlobFinder::new(w, h);
        let b = match f.measure(hm, c) {
            Measurement::Detected(b) | Measurement::TooSmall(b) | Measurement::TooLarge(b) => b,
            m => panic!("{m:?}"),
        };
        (b, f.features().expect("a blob has features"))
    }

    fn close(a: f64, b: f64, what: &str) {
        assert!((a - b).abs() < 1e-9, "{what}: {a} != {b}");
    }

    /// Angles of an axis are equal modulo pi.
    fn same_axis(a: f64, b: f64) {
        let d = (a - b).rem_euclid(std::f64::consts::PI);
        assert!(d < 1e-9 || std::f64::consts::PI - d < 1e-9, "axis {a} != {b}");
    }

    #[test]
    fn features_of_a_filled_rectangle() {
        // 7 x 4 px at P = 1 (H = 1.7 clipped), columns 10..17, rows 5..9 of a 30 x 20 image.
        let (w, h) = (30, 20);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(10, 17, 5, 9), 1.7);
        for mode in [BlobMode::All, BlobMode::Largest, BlobMode::Track] {
            let (b, f) = features_of(&hm, w, h, &MeasureConfig { blob: mode, ..cfg() });
            assert_eq!((f.area_px, b.pixels), (28, 28), "{mode:?}");
            assert_eq!((f.bbox_w_px, f.bbox_h_px), (7, 4), "{mode:?}");
            // Discrete uniform variances (n^2 - 1) / 12: 4 along x, 1.25 along y.
            close(f.major_std_px, 2.0, "major");
            close(f.minor_std_px, 1.25f64.sqrt(), "minor");
            same_axis(f.major_angle_rad, 0.0);
            // Nothing around it: the soft mass is its mass, the hysteresis blob itself.
            close(f.soft_mass, 28.0, "soft mass");
            assert_eq!(f.hysteresis_px, 28);
            // Left 10, top 5, right 30 - 17 = 13, bottom 20 - 9 = 11.
            assert_eq!(f.border_px, 5);
        }
        // Upright (4 wide, 7 tall): the major axis is vertical.
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(3, 7, 6, 13), 0.9);
        let (_, f) = features_of(&hm, w, h, &cfg_largest());
        assert_eq!((f.bbox_w_px, f.bbox_h_px, f.border_px), (4, 7, 3));
        close(f.major_std_px, 2.0, "major");
        close(f.minor_std_px, 1.25f64.sqrt(), "minor");
        same_axis(f.major_angle_rad, std::f64::consts::FRAC_PI_2);
        assert!(f.major_angle_rad.abs() <= std::f64::consts::FRAC_PI_2 + 1e-12);
        close(f.soft_mass, 28.0 * 0.9f32 as f64, "soft mass");
        // A one-pixel-wide line has no minor spread.
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(2, 12, 9, 10), 1.0);
        let (_, f) = features_of(&hm, w, h, &cfg_largest());
        assert_eq!((f.bbox_w_px, f.bbox_h_px), (10, 1));
        close(f.major_std_px, (99.0f64 / 12.0).sqrt(), "major");
        close(f.minor_std_px, 0.0, "minor");
    }

    #[test]
    fn hysteresis_and_soft_mass_of_a_rectangle_with_a_soft_halo() {
        // Core 6 x 4 at 0.95 (one pixel at H = 3, P = 1) in columns 10..16, rows 8..12; a
        // one-pixel ring at 0.6 around it (8 x 6 - 24 = 24 px); beyond the ring, within the
        // 2-px margin of the core's box: a 0.6 pixel touching a ring corner diagonally (grown),
        // a 0.4 pixel (not grown, but soft mass) and a negative one (neither). Outside the
        // margin: a 0.6 pixel touching nothing and a 0.8 patch.
        let (w, h) = (40, 30);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(9, 17, 7, 13), 0.6);
        paint(&mut hm, w, &rect(10, 16, 8, 12), 0.95);
        hm[9 * w + 12] = 3.0;
        hm[6 * w + 8] = 0.6; // diagonal to the ring corner (9, 7)
        hm[9 * w + 18] = 0.3; // one column beyond the margin
        hm[13 * w + 16] = 0.4; // below the ring, column 16, row 13
        hm[10 * w + 8] = -0.5; // left of the ring
        hm[20 * w + 30] = 0.6; // far away
        paint(&mut hm, w, &rect(30, 33, 2, 4), 0.8);
        let core_mass = 23.0 * 0.95f32 as f64 + 1.0;
        for mode in [BlobMode::All, BlobMode::Largest, BlobMode::Track] {
            let c = MeasureConfig { blob: mode, ..cfg() };
            let (b, f) = features_of(&hm, w, h, &c);
            assert_eq!((b.pixels, f.area_px), (24, 24), "{mode:?}");
            close(b.mass, core_mass, "mass");
            assert_eq!((f.bbox_w_px, f.bbox_h_px), (6, 4), "the box is the core's, not the halo's");
            // Grown through P >= 0.5: core, ring and the diagonal pixel.
            assert_eq!(f.hysteresis_px, 24 + 24 + 1, "{mode:?}");
            // Box 10..=15 x 8..=11 grown by 2: 8..=17 x 6..=13 holds the core, the ring, the
            // diagonal pixel and the 0.4 one; the negative one is not counted, nor the 0.3
            // pixel in column 18.
            close(f.soft_mass, core_mass + 25.0 * 0.6f32 as f64 + 0.4f32 as f64, "soft mass");
            // Low threshold at the threshold: the hysteresis blob is the blob.
            let (_, f) = features_of(&hm, w, h, &MeasureConfig { hysteresis_threshold: 0.85, ..c.clone() });
            assert_eq!(f.hysteresis_px, 24);
            // Below the 0.4 pixel: it joins, and through it nothing else.
            let (_, f) = features_of(&hm, w, h, &MeasureConfig { hysteresis_threshold: 0.3, ..c });
            assert_eq!(f.hysteresis_px, 24 + 24 + 1 + 1);
        }
    }

    #[test]
    fn hysteresis_grows_from_the_chosen_component_and_may_join_another() {
        // Leader 5 x 5 at 0.9, clutter 3 x 3 at 0.9 joined to it by a 0.6 bridge; a third blob
        // 2 x 2 at 0.9 touching nothing at or above 0.5.
        let (w, h) = (30, 12);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(2, 7, 2, 7), 0.9);
        paint(&mut hm, w, &rect(7, 10, 4, 5), 0.6); // 3 px bridge
        paint(&mut hm, w, &rect(10, 13, 3, 6), 0.9);
        paint(&mut hm, w, &rect(25, 27, 8, 10), 0.9);
        let (_, f) = features_of(&hm, w, h, &cfg_largest());
        assert_eq!((f.area_px, f.bbox_w_px, f.bbox_h_px), (25, 5, 5));
        assert_eq!(f.hysteresis_px, 25 + 3 + 9, "seeded at the leader only, grown into the clutter");
        // "all": every pixel above threshold seeds it, the far blob included.
        let (_, f) = features_of(&hm, w, h, &cfg());
        assert_eq!((f.area_px, f.hysteresis_px), (25 + 9 + 4, 25 + 3 + 9 + 4));
        // Columns 2..=26, rows 2..=9; the far blob touches row 9 of 12: two rows from the bottom.
        assert_eq!((f.bbox_w_px, f.bbox_h_px, f.border_px), (25, 8, 2));
    }

    #[test]
    fn features_in_all_mode_cover_every_pixel_above_threshold() {
        // Two 4 x 4 squares at P = 1, columns 0..4 and 12..16, rows 3..7 of 20 x 10.
        let (w, h) = (20, 10);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(0, 4, 3, 7), 1.0);
        paint(&mut hm, w, &rect(12, 16, 3, 7), 1.0);
        let (b, f) = features_of(&hm, w, h, &cfg());
        assert_eq!((b.pixels, f.area_px, f.hysteresis_px), (32, 32, 32));
        assert_eq!((f.bbox_w_px, f.bbox_h_px, f.border_px), (16, 4, 0));
        // x: the centres 0.5..3.5 and 12.5..15.5 about 8: variance 1.25 + 36 = 37.25; y: 1.25.
        close(f.major_std_px, 37.25f64.sqrt(), "major");
        close(f.minor_std_px, 1.25f64.sqrt(), "minor");
        same_axis(f.major_angle_rad, 0.0);
        close(f.soft_mass, 32.0, "soft mass");
        // "largest": one square (ties go to the first in row-major order).
        let (b, f) = features_of(&hm, w, h, &cfg_largest());
        assert_eq!((b.pixels, f.bbox_w_px, f.bbox_h_px, f.border_px), (16, 4, 4, 0));
        close(f.major_std_px, 1.25f64.sqrt(), "major");
        close(f.minor_std_px, 1.25f64.sqrt(), "minor");
        same_axis(f.major_angle_rad, 0.0);
    }

    #[test]
    fn features_in_track_mode_are_the_chosen_components() {
        let (w, h) = (20, 10);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(0, 6, 0, 6), 1.0); // 36 px
        paint(&mut hm, w, &rect(14, 18, 4, 7), 1.0); // 12 px, 4 x 3
        let c = MeasureConfig { blob: BlobMode::Track, ..cfg() };
        let mut f = BlobFinder::new(w, h);
        let Measurement::Detected(b) = f.measure_preferring(&hm, &c, None, |k| Some(k.centroid_px[0])) else {
            panic!()
        };
        assert_eq!(b.pixels, 36, "the cost prefers the left one");
        assert_eq!(f.features().unwrap().bbox_w_px, 6);
        let Measurement::Detected(b) = f.measure_preferring(&hm, &c, None, |k| Some(-k.centroid_px[0])) else {
            panic!()
        };
        assert_eq!(b.pixels, 12);
        let g = f.features().unwrap();
        assert_eq!((g.area_px, g.bbox_w_px, g.bbox_h_px, g.hysteresis_px), (12, 4, 3, 12));
        // Right 20 - 18 = 2, bottom 10 - 7 = 3, top 4.
        assert_eq!(g.border_px, 2);
    }

    #[test]
    fn border_distance_is_zero_when_the_box_touches_an_edge() {
        let (w, h) = (16, 12);
        for (r, want) in [
            (rect(0, 3, 4, 7), 0),   // left edge
            (rect(13, 16, 4, 7), 0), // right edge
            (rect(5, 9, 0, 2), 0),   // top edge
            (rect(5, 9, 10, 12), 0), // bottom edge
            (rect(1, 4, 4, 7), 1),
            (rect(5, 9, 3, 8), 3),
            (rect(0, 16, 0, 12), 0), // the whole image
        ] {
            let mut hm = vec![0.0f32; w * h];
            paint(&mut hm, w, &r, 0.9);
            let c = MeasureConfig { max_area_frac: 1.0, ..cfg_largest() };
            let (_, f) = features_of(&hm, w, h, &c);
            assert_eq!(f.border_px, want, "{:?}..{:?}", r[0], r[r.len() - 1]);
            // The soft mass margin is clipped at the edges: the blob's own mass.
            close(f.soft_mass, r.len() as f64 * 0.9f32 as f64, "soft mass");
        }
    }

    #[test]
    fn the_major_axis_of_an_l_shape_is_its_diagonal() {
        // Arms of 8 px from a corner: right and down (corner top left) runs along the
        // anti-diagonal, pointing up-right: -pi/4 (y down); right and up (corner bottom left)
        // along the diagonal, +pi/4.
        let (w, h) = (20, 20);
        let l1: Vec<(usize, usize)> = (0..8).map(|t| (4 + t, 4)).chain((1..8).map(|t| (4, 4 + t))).collect();
        let l2: Vec<(usize, usize)> = (0..8).map(|t| (4 + t, 11)).chain((0..7).map(|t| (4, 4 + t))).collect();
        for (l, want) in [(&l1, -std::f64::consts::FRAC_PI_4), (&l2, std::f64::consts::FRAC_PI_4)] {
            let mut hm = vec![0.0f32; w * h];
            paint(&mut hm, w, l, 1.0);
            let (b, f) = features_of(&hm, w, h, &cfg_largest());
            assert_eq!((b.pixels, f.bbox_w_px, f.bbox_h_px), (15, 8, 8));
            close(f.major_angle_rad, want, "angle");
            // Reference: the covariance of the 15 centres, eigenvalues from the characteristic
            // polynomial.
            let n = l.len() as f64;
            let mx = l.iter().map(|p| p.0 as f64 + 0.5).sum::<f64>() / n;
            let my = l.iter().map(|p| p.1 as f64 + 0.5).sum::<f64>() / n;
            let a = l.iter().map(|p| (p.0 as f64 + 0.5 - mx).powi(2)).sum::<f64>() / n;
            let d = l.iter().map(|p| (p.1 as f64 + 0.5 - my).powi(2)).sum::<f64>() / n;
            let c = l.iter().map(|p| (p.0 as f64 + 0.5 - mx) * (p.1 as f64 + 0.5 - my)).sum::<f64>() / n;
            let (tr, det) = (a + d, a * d - c * c);
            let disc = (tr * tr - 4.0 * det).sqrt();
            close(f.major_std_px, ((tr + disc) / 2.0).sqrt(), "major");
            close(f.minor_std_px, ((tr - disc) / 2.0).sqrt(), "minor");
            assert!(f.major_std_px > 1.5 * f.minor_std_px, "{f:?}");
        }
    }

    #[test]
    fn no_blob_no_features_and_the_last_frame_is_forgotten() {
        let (w, h) = (10, 10);
        let mut f = BlobFinder::new(w, h);
        let mut hm = vec![0.0f32; w * h];
        paint(&mut hm, w, &rect(2, 5, 2, 5), 1.0);
        for c in [cfg(), cfg_largest()] {
            assert!(matches!(f.measure(&hm, &c), Measurement::Detected(_)));
            assert_eq!(f.features().unwrap().area_px, 9);
            // Empty: None.
            assert!(matches!(f.measure(&vec![0.0; w * h], &c), Measurement::TooSmall(_)));
            assert_eq!(f.features(), None);
            // Too small but not empty: features all the same.
            let mut two = vec![0.0f32; w * h];
            paint(&mut two, w, &[(7, 7), (8, 7)], 0.9);
            assert!(matches!(f.measure(&two, &c), Measurement::TooSmall(b) if b.pixels == 2));
            assert_eq!(f.features().map(|g| (g.area_px, g.bbox_w_px, g.bbox_h_px)), Some((2, 2, 1)));
            // Refused: None.
            let mut bad = hm.clone();
            bad[0] = f32::NAN;
            assert!(matches!(f.measure(&bad, &c), Measurement::NonFinite { index: 0 }));
            assert_eq!(f.features(), None);
        }
    }

    /// Reference labelling, independent of the finder's flood fill: min-label propagation over
    /// the 8-neighbourhood until nothing changes. usize::MAX marks pixels below threshold.
    fn reference_labels(p: &[bool], w: usize, h: usize) -> Vec<usize> {
        let mut l: Vec<usize> = (0..w * h).map(|k| if p[k] { k } else { usize::MAX }).collect();
        loop {
            let mut changed = false;
            for k in 0..w * h {
                if !p[k] {
                    continue;
                }
                let (i, j) = ((k % w) as i64, (k / w) as i64);
                for (di, dj) in [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
                    let (a, b) = (i + di, j + dj);
                    if a < 0 || b < 0 || a >= w as i64 || b >= h as i64 {
                        continue;
                    }
                    let r = b as usize * w + a as usize;
                    if p[r] && l[r] < l[k] {
                        l[k] = l[r];
                        changed = true;
                    }
                }
            }
            if !changed {
                return l;
            }
        }
    }

    proptest! {
        /// A convex blob (axis-aligned ellipse with arbitrary intensities above threshold) over
        /// sub-threshold noise: the centroid falls inside a pixel of the thresholded region.
        #[test]
        fn centroid_lies_inside_a_convex_thresholded_region(
            cx in 3.0f64..45.0, cy in 3.0f64..33.0, rx in 1.0f64..8.0, ry in 1.0f64..8.0,
            seed in any::<u64>(),
        ) {
            let (w, h) = (48usize, 36usize);
            let mut s = seed;
            let mut rnd = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); (s >> 33) as f32 / (1u64 << 31) as f32 };
            let mut hm = vec![0.0f32; w * h];
            for j in 0..h { for i in 0..w {
                let (dx, dy) = ((i as f64 + 0.5 - cx) / rx, (j as f64 + 0.5 - cy) / ry);
                hm[j * w + i] = if dx * dx + dy * dy <= 1.0 { 0.85 + 0.3 * rnd() } else { 0.84 * rnd() };
            }}
            let b = blob(&hm, w, h, 0.85);
            prop_assume!(b.pixels > 0);
            let [x, y] = b.centroid_px.unwrap();
            let (i, j) = (x.floor() as usize, y.floor() as usize);
            prop_assert!(hm[j * w + i].min(1.0) >= 0.85, "centroid ({x}, {y}) not on a thresholded pixel");
            // One convex component: "largest" is the same blob.
            prop_assert_eq!(BlobFinder::new(w, h).largest(&hm, 0.85), b);
        }

        /// Any heatmap: the centroid lies within the bounding box of the thresholded pixels.
        #[test]
        fn centroid_lies_within_the_thresholded_bounding_box(hm in proptest::collection::vec(0.0f32..1.5, 12 * 9)) {
            let (w, h) = (12usize, 9usize);
            let b = blob(&hm, w, h, 0.85);
            let above: Vec<(usize, usize)> = (0..w * h).filter(|&k| hm[k].min(1.0) >= 0.85).map(|k| (k % w, k / w)).collect();
            prop_assert_eq!(b.pixels, above.len());
            if let Some([x, y]) = b.centroid_px {
                let (x0, x1) = (above.iter().map(|p| p.0).min().unwrap(), above.iter().map(|p| p.0).max().unwrap());
                let (y0, y1) = (above.iter().map(|p| p.1).min().unwrap(), above.iter().map(|p| p.1).max().unwrap());
                prop_assert!(x >= x0 as f64 + 0.5 - 1e-9 && x <= x1 as f64 + 0.5 + 1e-9);
                prop_assert!(y >= y0 as f64 + 0.5 - 1e-9 && y <= y1 as f64 + 0.5 + 1e-9);
            } else {
                prop_assert!(above.is_empty());
            }
        }

        /// Any heatmap, any mode: the features agree with a brute-force computation from the
        /// chosen pixels (bounding box, border distance, soft mass, moments) and an independent
        /// hysteresis labelling (propagation to a fixed point); measuring them changes no blob.
        #[test]
        fn features_match_a_brute_force_reference(
            hm in proptest::collection::vec(prop_oneof![4 => -0.2f32..0.5, 3 => 0.5f32..0.85, 2 => 0.85f32..1.5], 13 * 9),
            mode in prop_oneof![Just(BlobMode::All), Just(BlobMode::Largest), Just(BlobMode::Track)],
            low in prop_oneof![Just(0.5f32), Just(0.85f32), 0.05f32..0.85],
        ) {
            let (w, h) = (13usize, 9usize);
            let c = MeasureConfig { blob: mode, hysteresis_threshold: low, min_area_px: 1, max_area_frac: 1.0, ..cfg() };
            let mut f = BlobFinder::new(w, h);
            let m = f.measure(&hm, &c);
            let Measurement::Detected(b) = m else {
                prop_assert_eq!(m, Measurement::TooSmall(Blob::default()));
                prop_assert_eq!(f.features(), None);
                return Ok(());
            };
            // The blob is what the finder gave before features existed.
            let want = match mode { BlobMode::All => blob(&hm, w, h, 0.85), _ => BlobFinder::new(w, h).largest(&hm, 0.85) };
            prop_assert_eq!(b, want);
            let g = f.features().unwrap();
            let p = |k: usize| hm[k].min(1.0);
            let member: Vec<bool> = (0..w * h).map(|k| if mode == BlobMode::All { p(k) >= 0.85 } else { f.in_chosen(k) }).collect();
            let px: Vec<usize> = (0..w * h).filter(|&k| member[k]).collect();
            prop_assert_eq!(g.area_px, px.len());
            let (x0, x1) = (px.iter().map(|k| k % w).min().unwrap(), px.iter().map(|k| k % w).max().unwrap());
            let (y0, y1) = (px.iter().map(|k| k / w).min().unwrap(), px.iter().map(|k| k / w).max().unwrap());
            prop_assert_eq!((g.bbox_w_px, g.bbox_h_px), (x1 - x0 + 1, y1 - y0 + 1));
            prop_assert_eq!(g.border_px, *[x0, y0, w - 1 - x1, h - 1 - y1].iter().min().unwrap());
            let soft: f64 = (0..w * h)
                .filter(|&k| (k % w + 2 >= x0 && k % w <= x1 + 2) && (k / w + 2 >= y0 && k / w <= y1 + 2))
                .map(|k| p(k).max(0.0) as f64)
                .sum();
            prop_assert!((g.soft_mass - soft).abs() < 1e-9, "soft mass {} != {}", g.soft_mass, soft);
            prop_assert!(g.soft_mass >= b.mass - 1e-9);
            // Moments about the mass-weighted centroid.
            let mass: f64 = px.iter().map(|&k| p(k) as f64).sum();
            let mx = px.iter().map(|&k| p(k) as f64 * ((k % w) as f64 + 0.5)).sum::<f64>() / mass;
            let my = px.iter().map(|&k| p(k) as f64 * ((k / w) as f64 + 0.5)).sum::<f64>() / mass;
            let cov = |u: &dyn Fn(usize) -> f64, v: &dyn Fn(usize) -> f64| px.iter().map(|&k| p(k) as f64 * u(k) * v(k)).sum::<f64>() / mass;
            let dx = |k: usize| (k % w) as f64 + 0.5 - mx;
            let dy = |k: usize| (k / w) as f64 + 0.5 - my;
            let (a, d, cxy) = (cov(&dx, &dx), cov(&dy, &dy), cov(&dx, &dy));
            let (tr, det) = (a + d, a * d - cxy * cxy);
            let disc = (tr * tr - 4.0 * det).max(0.0).sqrt();
            let (l1, l2) = ((tr + disc) / 2.0, ((tr - disc) / 2.0).max(0.0));
            prop_assert!((g.major_std_px.powi(2) - l1).abs() < 1e-7, "major {} vs {}", g.major_std_px.powi(2), l1);
            prop_assert!((g.minor_std_px.powi(2) - l2).abs() < 1e-7, "minor {} vs {}", g.minor_std_px.powi(2), l2);
            prop_assert!(g.major_std_px >= g.minor_std_px && g.minor_std_px >= 0.0);
            prop_assert!(g.major_angle_rad.abs() <= std::f64::consts::FRAC_PI_2 + 1e-12);
            if l1 - l2 > 1e-6 {
                // The major axis direction is an eigenvector of the larger eigenvalue.
                let (ux, uy) = (g.major_angle_rad.cos(), g.major_angle_rad.sin());
                let (rx, ry) = (a * ux + cxy * uy - l1 * ux, cxy * ux + d * uy - l1 * uy);
                prop_assert!(rx.hypot(ry) < 1e-6 * (1.0 + l1), "not an eigenvector: {:?}", g);
            }
            // Hysteresis: from the blob's pixels, propagate through P >= low to a fixed point.
            let mut grown = member.clone();
            loop {
                let mut changed = false;
                for k in 0..w * h {
                    if grown[k] || p(k) < low {
                        continue;
                    }
                    let (i, j) = ((k % w) as i64, (k / w) as i64);
                    let touches = (-1..=1).any(|dj| (-1..=1).any(|di| {
                        let (a, b) = (i + di, j + dj);
                        a >= 0 && b >= 0 && a < w as i64 && b < h as i64 && grown[b as usize * w + a as usize]
                    }));
                    if touches {
                        grown[k] = true;
                        changed = true;
                    }
                }
                if !changed {
                    break;
                }
            }
            prop_assert_eq!(g.hysteresis_px, grown.iter().filter(|&&x| x).count());
            if low == 0.85 {
                prop_assert_eq!(g.hysteresis_px, g.area_px);
            }
        }

        /// Sparse clutter of any shape: the chosen pixels are exactly one 8-connected component
        /// (by an independent labelling), one with the most pixels and, among those, the most
        /// mass; the centroid lies within its bounding box; pixels, area (= count / N) and mass
        /// are its own.
        #[test]
        fn largest_is_a_largest_component_and_the_centroid_lies_within_its_bounding_box(
            hm in proptest::collection::vec(prop_oneof![3 => 0.0f32..0.85, 2 => 0.85f32..1.5], 14 * 10),
        ) {
            let (w, h) = (14usize, 10usize);
            let p: Vec<bool> = hm.iter().map(|v| v.min(1.0) >= 0.85).collect();
            let mut f = BlobFinder::new(w, h);
            let b = f.largest(&hm, 0.85);
            let lab = reference_labels(&p, w, h);
            // Pixel count and mass of every reference component.
            let mut comps = std::collections::BTreeMap::<usize, (usize, f64)>::new();
            for k in (0..w * h).filter(|&k| p[k]) {
                let e = comps.entry(lab[k]).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += hm[k].min(1.0) as f64;
            }
            prop_assert_eq!(f.components() as usize, comps.len());
            prop_assert_eq!(f.above_threshold_px(), p.iter().filter(|&&x| x).count());
            let chosen: Vec<usize> = (0..w * h).filter(|&k| f.in_chosen(k)).collect();
            if comps.is_empty() {
                prop_assert!(chosen.is_empty());
                prop_assert_eq!(b, Blob::default());
                return Ok(());
            }
            let id = lab[chosen[0]];
            let (n, m) = comps[&id];
            prop_assert!(chosen.iter().all(|&k| lab[k] == id), "the chosen pixels span several components");
            prop_assert_eq!(chosen.len(), n, "the chosen pixels are not a whole component");
            let n_max = comps.values().map(|c| c.0).max().unwrap();
            let m_max = comps.values().filter(|c| c.0 == n_max).map(|c| c.1).fold(0.0, f64::max);
            prop_assert_eq!(n, n_max);
            prop_assert!(m >= m_max - 1e-9, "mass {} < {} of another component of {} px", m, m_max, n);
            prop_assert_eq!(b.pixels, n);
            prop_assert_eq!(b.area_frac, n as f64 / (w * h) as f64);
            prop_assert!((b.mass - m).abs() < 1e-9);
            let [x, y] = b.centroid_px.unwrap();
            let (xs, ys) = (chosen.iter().map(|k| k % w), chosen.iter().map(|k| k / w));
            let (x0, x1) = (xs.clone().min().unwrap(), xs.max().unwrap());
            let (y0, y1) = (ys.clone().min().unwrap(), ys.max().unwrap());
            prop_assert!(x >= x0 as f64 + 0.5 - 1e-9 && x <= x1 as f64 + 0.5 + 1e-9, "x {} outside [{}, {}]", x, x0, x1);
            prop_assert!(y >= y0 as f64 + 0.5 - 1e-9 && y <= y1 as f64 + 0.5 + 1e-9, "y {} outside [{}, {}]", y, y0, y1);
            // Measuring with the gates agrees with the blob.
            let meas = f.measure(&hm, &MeasureConfig { min_area_px: 1, max_area_frac: 1.0, ..cfg_largest() });
            prop_assert_eq!(meas, Measurement::Detected(b));
        }
    }
}
