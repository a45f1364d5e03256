//! Measurement: heatmap -> blob (centroid, area), the paper's eqs. 6-9.
//!
//! With H the network output and P = min(H, 1):
//! - threshold (eq. 6): a pixel belongs to the target when P >= h_m (default 0.85);
//! - centroid (eq. 7): the first moment of the thresholded heatmap,
//!   c = sum(P_ij * (i + 0.5, j + 0.5)) / sum(P_ij) over pixels above threshold, in pixel
//!   coordinates with pixel (i, j) covering [i, i+1) x [j, j+1) (the contract's geometry).
//!   The paper divides the sum by the pixel count N instead of the mass sum(P_ij): that is not a
//!   centroid (it shrinks towards the image origin as the blob gets smaller or dimmer). We
//!   normalise by the total mass, so c is a weighted mean of the thresholded pixel centres;
//! - area (eqs. 8-9): A_t = (number of pixels above threshold) / N.
//!
//! Two gates make "no detection" an ordinary value: fewer than `min_area_px` pixels above
//! threshold (a few stray pixels are noise, not a leader), or more than `max_area_frac` of the
//! image (something covers the lens). A heatmap holding NaN or Inf is refused outright.

use crate::config::MeasureConfig;

/// The blob found in one heatmap.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Blob {
    /// Pixels with P >= h_m.
    pub pixels: usize,
    /// A_t: pixels / (w * h).
    pub area_frac: f64,
    /// Mass-weighted centroid, pixel coordinates (x right, y down); None when no pixel is above
    /// threshold.
    pub centroid_px: Option<[f64; 2]>,
    /// Sum of P over the thresholded pixels.
    pub mass: f64,
}

/// The outcome of measuring one heatmap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Measurement {
    /// A detection that passed the area gates.
    Detected(Blob),
    /// Something above threshold, but fewer pixels than `min_area_px` (or nothing at all).
    TooSmall(Blob),
    /// More than `max_area_frac` of the image above threshold.
    TooLarge(Blob),
    /// The heatmap holds NaN or Inf (first bad index given); nothing may be concluded from it.
    NonFinite { index: usize },
}

/// Measures a `w x h` heatmap.
pub fn measure(heatmap: &[f32], w: usize, h: usize, cfg: &MeasureConfig) -> Measurement {
    debug_assert_eq!(heatmap.len(), w * h);
    if let Some(index) = heatmap.iter().position(|v| !v.is_finite()) {
        return Measurement::NonFinite { index };
    }
    let blob = blob(heatmap, w, h, cfg.threshold);
    if blob.pixels < cfg.min_area_px {
        Measurement::TooSmall(blob)
    } else if blob.area_frac > cfg.max_area_frac {
        Measurement::TooLarge(blob)
    } else {
        Measurement::Detected(blob)
    }
}

/// Threshold, mass-normalised centroid and area of a finite heatmap (no gates).
pub fn blob(heatmap: &[f32], w: usize, h: usize, threshold: f32) -> Blob {
    let (mut n, mut m, mut sx, mut sy) = (0usize, 0.0f64, 0.0f64, 0.0f64);
    for (j, row) in heatmap.chunks_exact(w).enumerate().take(h) {
        for (i, &v) in row.iter().enumerate() {
            let p = v.min(1.0);
            if p >= threshold {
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cfg() -> MeasureConfig {
        MeasureConfig { threshold: 0.85, min_area_px: 3, max_area_frac: 0.5 }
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
        let Measurement::Detected(b) = measure(&hm, w, h, &cfg()) else { panic!() };
        assert_eq!(b.pixels, 6);
        assert_eq!(b.area_frac, 6.0 / 80.0);
        assert_eq!(b.centroid_px, Some([6.5, 3.0]));
    }

    #[test]
    fn centroid_is_mass_weighted_and_clipped_at_one() {
        // Two pixels above threshold: P=1 (H=7 clipped) at x=0 and P=0.9 at x=2.
        let hm = [7.0f32, 0.5, 0.9];
        let b = blob(&hm, 3, 1, 0.85);
        let want = (1.0 * 0.5 + 0.9f32 as f64 * 2.5) / (1.0 + 0.9f32 as f64);
        assert!((b.centroid_px.unwrap()[0] - want).abs() < 1e-12);
        assert_eq!(b.pixels, 2);
    }

    #[test]
    fn gates() {
        let mut hm = vec![0.0f32; 100];
        hm[0] = 1.0;
        hm[1] = 1.0;
        assert!(matches!(measure(&hm, 10, 10, &cfg()), Measurement::TooSmall(b) if b.pixels == 2));
        let hm = vec![0.9f32; 100];
        assert!(matches!(measure(&hm, 10, 10, &cfg()), Measurement::TooLarge(_)));
        let hm = vec![0.0f32; 100];
        assert!(matches!(measure(&hm, 10, 10, &cfg()), Measurement::TooSmall(b) if b.centroid_px.is_none()));
    }

    #[test]
    fn nan_and_inf_are_refused() {
        let mut hm = vec![1.0f32; 100];
        hm[42] = f32::NAN;
        assert_eq!(measure(&hm, 10, 10, &cfg()), Measurement::NonFinite { index: 42 });
        hm[42] = 1.0;
        hm[7] = f32::INFINITY;
        assert_eq!(measure(&hm, 10, 10, &cfg()), Measurement::NonFinite { index: 7 });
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
    }
}
