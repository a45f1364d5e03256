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

use crate::config::MeasureConfig;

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
    heatmap.iter().position(|v| !v.is_finite())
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
fn accumulate(heatmap: &[f32], w: usize, h: usize, threshold: f32, mut keep: impl FnMut(usize) -> bool) -> Blob {
    let (mut n, mut m, mut sx, mut sy) = (0usize, 0.0f64, 0.0f64, 0.0f64);
    for (j, row) in heatmap.chunks_exact(w).enumerate().take(h) {
        for (i, &v) in row.iter().enumerate() {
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
}

impl BlobFinder {
    /// Buffers for `w x h` heatmaps (the model input size).
    pub fn new(w: usize, h: usize) -> Self {
        assert!(w > 0 && h > 0, "BlobFinder needs a non-empty image, got {w}x{h}");
        let n = w.checked_mul(h).filter(|&n| n <= u32::MAX as usize).expect("image too large for u32 labels");
        let most = w.div_ceil(2) * h.div_ceil(2);
        Self { w, h, labels: vec![0; n], stack: Vec::with_capacity(n), chosen: 0, above_px: 0, components: 0, found: Vec::with_capacity(most) }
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
        self.measure_preferring(heatmap, cfg, |_| None)
    }

    /// Measures like [`BlobFinder::measure`]; in `"track"` mode, `cost` scores each component
    /// of at least `min_area_px` pixels (None: not acceptable, e.g. outside the track's gate)
    /// and the acceptable one of least cost is the blob, the largest when none is acceptable.
    /// `"all"` and `"largest"` ignore `cost`.
    pub fn measure_preferring(&mut self, heatmap: &[f32], cfg: &MeasureConfig, mut cost: impl FnMut(&Component) -> Option<f64>) -> Measurement {
        assert_eq!(heatmap.len(), self.w * self.h, "heatmap size does not match the BlobFinder's {}x{}", self.w, self.h);
        if let Some(index) = first_non_finite(heatmap) {
            return Measurement::NonFinite { index };
        }
        let (b, above_px) = match cfg.blob {
            BlobMode::All => {
                let b = blob(heatmap, self.w, self.h, cfg.threshold);
                (b, b.pixels)
            }
            BlobMode::Largest => (self.largest(heatmap, cfg.threshold), self.above_px),
            BlobMode::Track => {
                let largest = self.largest(heatmap, cfg.threshold);
                let mut best: Option<(f64, u32)> = None;
                for c in self.found.iter().filter(|c| c.pixels >= cfg.min_area_px) {
                    if let Some(v) = cost(c).filter(|v| !v.is_nan()) {
                        if best.is_none_or(|(b, _)| v < b) {
                            best = Some((v, c.id));
                        }
                    }
                }
                match best {
                    Some((_, id)) if id != self.chosen => (self.select(heatmap, cfg.threshold, id), self.above_px),
                    _ => (largest, self.above_px),
                }
            }
        };
        gate(b, above_px, self.w * self.h, cfg)
    }

    /// The largest 8-connected component of the pixels with P >= `threshold` of a finite
    /// heatmap (ties: the larger mass, then the first in row-major order), as a blob: its
    /// pixel count, area fraction, centroid and mass (no gates). Empty when nothing is above
    /// threshold.
    ///
    /// Panics when `heatmap.len()` is not w * h.
    pub fn largest(&mut self, heatmap: &[f32], threshold: f32) -> Blob {
        let (w, h) = (self.w, self.h);
        assert_eq!(heatmap.len(), w * h, "heatmap size does not match the BlobFinder's {w}x{h}");
        let above = |k: usize| heatmap[k].min(1.0) >= threshold;
        self.labels.fill(0);
        self.stack.clear();
        self.found.clear();
        let (mut id, mut total) = (0u32, 0usize);
        let (mut best, mut best_n, mut best_m) = (0u32, 0usize, 0.0f64);
        for k in 0..w * h {
            if self.labels[k] != 0 || !above(k) {
                continue;
            }
            id += 1;
            self.labels[k] = id;
            self.stack.push(k as u32);
            let (mut n, mut m, mut sx, mut sy) = (0usize, 0.0f64, 0.0f64, 0.0f64);
            while let Some(q) = self.stack.pop() {
                let q = q as usize;
                let p = heatmap[q].min(1.0) as f64;
                let (i, j) = (q % w, q / w);
                n += 1;
                m += p;
                sx += p * (i as f64 + 0.5);
                sy += p * (j as f64 + 0.5);
                // The 3x3 neighbourhood, clipped at the borders (no wrap from one row's end
                // to the next row's start).
                for jj in j.saturating_sub(1)..=(j + 1).min(h - 1) {
                    for ii in i.saturating_sub(1)..=(i + 1).min(w - 1) {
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
            self.found.push(Component { id, pixels: n, mass: m, centroid_px: [sx / m, sy / m] });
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

    /// Makes component `id` of the last labelling the chosen one and returns its blob, with
    /// the moments summed again in row-major order (so that a heatmap with one component
    /// gives exactly what "all" gives).
    fn select(&mut self, heatmap: &[f32], threshold: f32, id: u32) -> Blob {
        self.chosen = id;
        let labels = &self.labels;
        accumulate(heatmap, self.w, self.h, threshold, |k| labels[k] == id)
    }

    /// Every component of the last labelling, in label (row-major first pixel) order.
    #[cfg(test)]
    fn components_found(&self) -> &[Component] {
        &self.found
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
        MeasureConfig { threshold: 0.85, min_area_px: 3, max_area_frac: 0.5, blob: BlobMode::All }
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
            assert!(matches!(measure(&hm, 10, 10, &c), Measurement::TooSmall(b) if b.centroid_px.is_none() && b.mass == 0.0));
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
            assert!((c[0] - want[0]).abs() < 1e-12 && (c[1] - want[1]).abs() < 1e-12, "heavy first {heavy_first}: {c:?}");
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
        let m = f.measure_preferring(&hm, &c, |k| {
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
        let m = f.measure_preferring(&hm, &c, |_| None);
        assert_eq!(m, f.measure(&hm, &cfg_largest()));
        let Measurement::Detected(b) = m else { panic!("{m:?}") };
        assert_eq!(b.pixels, 36);
        // NaN costs are not acceptable either.
        let Measurement::Detected(b) = f.measure_preferring(&hm, &c, |k| Some(if k.pixels == 16 { f64::NAN } else { 5.0 })) else { panic!() };
        assert_eq!(b.pixels, 36);
        // "largest" ignores the cost.
        let Measurement::Detected(b) = f.measure_preferring(&hm, &cfg_largest(), |k| Some(-(k.pixels as f64))) else { panic!() };
        assert_eq!(b.pixels, 36);
        // The gates still apply to the chosen component as before.
        let tight = MeasureConfig { max_area_frac: 0.2, ..c.clone() };
        assert!(matches!(f.measure_preferring(&hm, &tight, |k| Some(k.pixels as f64)), Measurement::TooLarge(b) if b.pixels == 16));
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
