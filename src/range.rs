//! The fitted range model (issue 13): the pixels the leader's true silhouette covers, predicted
//! from the chosen blob's features, for range from area without the blob area gain.
//!
//! Why: the blob area gain g (blob pixels / silhouette pixels, [`crate::localise`]) is one
//! number for every blob, but what a network misses or bleeds depends on the blob: a small or
//! dim blob loses a larger share of the leader to the threshold, one cut off by the image border
//! is missing what lies outside. A least-squares fit over the greenscreen banks (the owner's
//! Python side) maps the blob's [`BlobFeatures`] to ln n_sil, the natural log of the leader's
//! silhouette pixels, and stores it in the model file under [`crate::segment::RANGE_MODEL_KEY`]
//! as JSON:
//!
//! ```text
//! {"version": 1,
//!  "features": ["ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px", "touches_border"],
//!  "intercept": b, "coef": [c1, c2, c3, c4, c5],
//!  "spread": {"base": s0, "per_sqrt_px": s1, "border": s2}, ...}
//! ```
//!
//! (other keys, e.g. `airframe` and `fit`, are allowed and ignored). With
//! x = [ln area_px, ln soft_mass, ln hysteresis_px, ln(bbox_w_px bbox_h_px), touches_border]
//! (touches_border = 1 when `border_px` is 0, else 0):
//!
//! ```text
//! n_sil    = exp(b + c . x)                                  (pixels)
//! sigma_ln = sqrt(s0^2 + s1^2 / area_px + s2^2 touches_border)   (std of ln n_sil)
//! ```
//!
//! and the range is Z = sqrt(a(q) fx fy / n_sil), with a(q) the leader's shown area *without*
//! the gain ([`crate::localise::CameraModel::camera_point_from_silhouette`]); since
//! Z ~ n_sil^(-1/2), the relative range std is sigma_ln / 2. The gain model is the special case
//! c = [1, 0, 0, 0, 0], b = -ln g: n_sil = area_px / g.

use serde::Deserialize;

use crate::measure::BlobFeatures;

/// The feature names of version 1, in the order of [`RangeModel::coef`].
pub const FEATURE_NAMES: [&str; 5] = ["ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px", "touches_border"];

/// The largest |intercept| and |coef| a model may declare: beyond it the fit is broken (a
/// coefficient of 50 on ln px already spans hundreds of decades).
pub const MAX_ABS_COEF: f64 = 50.0;

/// Which range estimator flies: config key `inference.range_model`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RangeModelMode {
    /// `"model"`: the model file's fitted range model when it has one, else range from area
    /// with the blob area gain.
    Model,
    /// `"model_greenscreen"`: the model file's range model fitted on the authors' real
    /// quadcopter (metadata `follower.range_model_greenscreen`), for flying that airframe (with
    /// its own `[leader]` measurements), else range from area with the blob area gain.
    ModelGreenscreen,
    /// `"area"` (default): range from area with the blob area gain. The default because in
    /// the simulator's closed loop the fitted models, which are better on held-out frames of
    /// the look they were fitted on, are not better enough: with the shipped Siamese model the
    /// fitted estimator lowered the mean track error on 6 scenarios of 10 (vertical_circle
    /// 38.8 -> 23.9 cm) but raised it on 4, twice by far (far_circle 73.4 -> 156.5 cm,
    /// ci_short 27.4 -> 41.1 cm), and with exact segmentation it was worse on all 10
    /// (`benches/sim/bench.md`). A default that is much worse in its worst case does not fly.
    #[default]
    Area,
}

impl RangeModelMode {
    /// The values `inference.range_model` accepts, in the file's spelling.
    pub const NAMES: [&'static str; 3] = ["model", "model_greenscreen", "area"];

    pub fn as_str(self) -> &'static str {
        match self {
            RangeModelMode::Model => "model",
            RangeModelMode::ModelGreenscreen => "model_greenscreen",
            RangeModelMode::Area => "area",
        }
    }

    /// Parses the file's spelling; None for anything else.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "model" => Some(RangeModelMode::Model),
            "model_greenscreen" => Some(RangeModelMode::ModelGreenscreen),
            "area" => Some(RangeModelMode::Area),
            _ => None,
        }
    }
}

/// Which estimator gave a fix its range (telemetry `range_source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RangeEstimator {
    /// The fitted range model on the blob's features.
    Fitted,
    /// Range from the blob's area with the blob area gain.
    Area,
}

impl RangeEstimator {
    pub fn as_str(self) -> &'static str {
        match self {
            RangeEstimator::Fitted => "fitted",
            RangeEstimator::Area => "area",
        }
    }
}

/// A fitted range model (version 1; see the module notes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeModel {
    /// b: the intercept of ln n_sil, ln px.
    pub intercept: f64,
    /// c: the coefficients of the features, in the order of [`FEATURE_NAMES`]: dimensionless
    /// for the four logs (ln px per ln px), ln px for `touches_border`.
    pub coef: [f64; 5],
    /// s0: the spread of ln n_sil for any blob (dimensionless, ln px).
    pub spread_base: f64,
    /// s1: the spread that shrinks as 1/sqrt(area_px), ln px times sqrt(px).
    pub spread_per_sqrt_px: f64,
    /// s2: the extra spread of a blob that touches the image border, ln px.
    pub spread_border: f64,
}

#[derive(Deserialize)]
struct RawModel {
    version: serde_json::Value,
    features: Vec<String>,
    intercept: f64,
    coef: Vec<f64>,
    spread: RawSpread,
}

#[derive(Deserialize)]
struct RawSpread {
    base: f64,
    per_sqrt_px: f64,
    border: f64,
}

impl RangeModel {
    /// Parses the JSON text stored under [`crate::segment::RANGE_MODEL_KEY`]. Refuses, saying
    /// why: anything but version 1, a feature list other than exactly [`FEATURE_NAMES`] in
    /// that order, not five coefficients, a non-finite number, a negative spread term, or an
    /// |intercept| or |coefficient| above [`MAX_ABS_COEF`]. Other keys are ignored.
    pub fn from_metadata_json(text: &str) -> Result<RangeModel, String> {
        let raw: RawModel = serde_json::from_str(text).map_err(|e| format!("not a range model: {e}"))?;
        if raw.version.as_u64() != Some(1) {
            return Err(format!("version {} is not supported (this build reads version 1)", raw.version));
        }
        if raw.features.len() != FEATURE_NAMES.len() || raw.features.iter().zip(FEATURE_NAMES).any(|(a, b)| a != b) {
            return Err(format!("features {:?} are not {:?} (in that order)", raw.features, FEATURE_NAMES));
        }
        let coef: [f64; 5] = raw
            .coef
            .as_slice()
            .try_into()
            .map_err(|_| format!("{} coefficients, expected {}", raw.coef.len(), FEATURE_NAMES.len()))?;
        for (name, v) in std::iter::once(("intercept", raw.intercept)).chain(FEATURE_NAMES.into_iter().zip(coef)) {
            if !v.is_finite() {
                return Err(format!("{name} is {v}, not a finite number"));
            }
            if v.abs() > MAX_ABS_COEF {
                return Err(format!("{name} is {v}, beyond +-{MAX_ABS_COEF}"));
            }
        }
        let s = &raw.spread;
        for (name, v) in [("spread.base", s.base), ("spread.per_sqrt_px", s.per_sqrt_px), ("spread.border", s.border)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} is {v}, expected a finite number >= 0"));
            }
        }
        Ok(RangeModel {
            intercept: raw.intercept,
            coef,
            spread_base: s.base,
            spread_per_sqrt_px: s.per_sqrt_px,
            spread_border: s.border,
        })
    }

    /// The features x of a blob, in the order of [`FEATURE_NAMES`] (a log of 0 is -inf).
    pub fn features(f: &BlobFeatures) -> [f64; 5] {
        [
            (f.area_px as f64).ln(),
            f.soft_mass.ln(),
            (f.hysteresis_px as f64).ln(),
            ((f.bbox_w_px * f.bbox_h_px) as f64).ln(),
            touches_border(f),
        ]
    }

    /// n_sil: the pixels the leader's true silhouette covers, predicted from the blob's
    /// features, px. None when the blob is empty (`area_px` 0), its soft mass is not positive,
    /// or the prediction is not a finite positive number.
    pub fn silhouette_px(&self, f: &BlobFeatures) -> Option<f64> {
        if f.area_px == 0 || f.soft_mass.is_nan() || f.soft_mass <= 0.0 {
            return None;
        }
        let x = Self::features(f);
        let ln_n = self.intercept + self.coef.iter().zip(x).map(|(c, x)| c * x).sum::<f64>();
        let n = ln_n.exp();
        (n.is_finite() && n > 0.0).then_some(n)
    }

    /// sigma_ln: the standard deviation of ln n_sil for this blob (dimensionless); the relative
    /// range std is half of it. Infinite for an empty blob.
    pub fn log_spread(&self, f: &BlobFeatures) -> f64 {
        let b = touches_border(f);
        (self.spread_base.powi(2) + self.spread_per_sqrt_px.powi(2) / f.area_px as f64 + self.spread_border.powi(2) * b)
            .sqrt()
    }
}

/// 1 when the blob's bounding box touches the image border, else 0.
fn touches_border(f: &BlobFeatures) -> f64 {
    if f.border_px == 0 {
        1.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VALID: &str = r#"{"version": 1, "features": ["ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px", "touches_border"],
        "intercept": 0.12, "coef": [0.7, 0.2, 0.1, 0.05, 0.3], "spread": {"base": 0.08, "per_sqrt_px": 0.5, "border": 0.3},
        "airframe": "procedural", "fit": {"n": 1234, "rmse": 0.09}}"#;

    fn blob(area_px: usize, border_px: usize) -> BlobFeatures {
        BlobFeatures {
            area_px,
            soft_mass: area_px as f64 * 1.25,
            hysteresis_px: area_px + 10,
            bbox_w_px: 12,
            bbox_h_px: 8,
            major_std_px: 3.0,
            minor_std_px: 2.0,
            major_angle_rad: 0.0,
            border_px,
        }
    }

    fn with(key: &str, value: &str) -> String {
        let mut v: serde_json::Value = serde_json::from_str(VALID).unwrap();
        v[key] = serde_json::from_str(value).unwrap();
        v.to_string()
    }

    #[test]
    fn a_valid_model_parses_and_ignores_other_keys() {
        let m = RangeModel::from_metadata_json(VALID).unwrap();
        assert_eq!(m.intercept, 0.12);
        assert_eq!(m.coef, [0.7, 0.2, 0.1, 0.05, 0.3]);
        assert_eq!((m.spread_base, m.spread_per_sqrt_px, m.spread_border), (0.08, 0.5, 0.3));
    }

    #[test]
    fn invalid_models_are_refused_saying_why() {
        let cases: Vec<(String, &str)> = vec![
            ("not json".into(), "not a range model"),
            ("{}".into(), "missing field"),
            (with("version", "2"), "version 2"),
            (with("version", "\"1\""), "version"),
            (
                with(
                    "features",
                    r#"["ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "touches_border", "ln_bbox_px"]"#,
                ),
                "features",
            ),
            (with("features", r#"["ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px"]"#), "features"),
            (with("coef", "[0.7, 0.2, 0.1, 0.05]"), "4 coefficients"),
            (with("coef", "[0.7, 0.2, 0.1, 0.05, 0.3, 0.0]"), "6 coefficients"),
            (with("coef", "[0.7, 0.2, 0.1, 0.05, 51]"), "touches_border is 51"),
            (with("intercept", "-60"), "intercept is -60"),
            (VALID.replace("\"intercept\": 0.12", "\"intercept\": 1e400"), "not a range model"),
            (with("spread", r#"{"base": -0.1, "per_sqrt_px": 0.5, "border": 0.3}"#), "spread.base"),
            (with("spread", r#"{"base": 0.1, "per_sqrt_px": 0.5}"#), "missing field `border`"),
        ];
        for (text, why) in cases {
            let e = RangeModel::from_metadata_json(&text).expect_err(&text);
            assert!(e.contains(why), "{text}: {e}");
        }
        // JSON has no NaN or Infinity.
        assert!(RangeModel::from_metadata_json(&VALID.replace("0.12", "NaN")).is_err());
    }

    #[test]
    fn the_prediction_is_the_documented_formula() {
        let m = RangeModel::from_metadata_json(VALID).unwrap();
        // 60 px, soft mass 75, hysteresis 70, box 12 x 8, clear of the border.
        let f = blob(60, 3);
        let ln_n = 0.12 + 0.7 * 60f64.ln() + 0.2 * 75f64.ln() + 0.1 * 70f64.ln() + 0.05 * 96f64.ln();
        let n = m.silhouette_px(&f).unwrap();
        assert!((n - ln_n.exp()).abs() < 1e-12 * n, "{n}");
        // By hand: ln n = 0.12 + 2.86603 + 0.86350 + 0.42485 + 0.22822 = 4.50260, n = 90.25.
        assert!((n - 90.25).abs() < 0.02, "{n}");
        assert!((m.log_spread(&f) - (0.08f64.powi(2) + 0.25 / 60.0).sqrt()).abs() < 1e-15);
        // Touching the border: + 0.3 on ln n and 0.3^2 on the variance.
        let g = blob(60, 0);
        assert!((m.silhouette_px(&g).unwrap() / n - 0.3f64.exp()).abs() < 1e-12);
        assert!((m.log_spread(&g) - (0.08f64.powi(2) + 0.25 / 60.0 + 0.09).sqrt()).abs() < 1e-15);
        // Nothing to predict from.
        assert_eq!(m.silhouette_px(&BlobFeatures::default()), None);
        assert_eq!(m.silhouette_px(&BlobFeatures { soft_mass: 0.0, ..f }), None);
        assert_eq!(m.silhouette_px(&BlobFeatures { soft_mass: f64::NAN, ..f }), None);
        // An overflowing prediction is none either.
        let huge = RangeModel { intercept: 50.0, coef: [50.0; 5], ..m };
        assert_eq!(huge.silhouette_px(&blob(5000, 3)), None);
    }

    #[test]
    fn the_gain_model_is_coefficients_one_zero_and_intercept_minus_ln_g() {
        for g in [0.5, 1.0, 1.7] {
            let text = format!(
                r#"{{"version": 1, "features": {:?}, "intercept": {}, "coef": [1, 0, 0, 0, 0], "spread": {{"base": 0, "per_sqrt_px": 0, "border": 0}}}}"#,
                FEATURE_NAMES,
                -f64::ln(g)
            );
            let m = RangeModel::from_metadata_json(&text).unwrap();
            for area in [6, 61, 900] {
                let f = blob(area, area % 2);
                let n = m.silhouette_px(&f).unwrap();
                assert!((n - area as f64 / g).abs() < 1e-12 * n, "g {g}, {area} px: {n}");
                assert_eq!(m.log_spread(&f), 0.0);
            }
        }
    }

    #[test]
    fn mode_names_round_trip() {
        for n in RangeModelMode::NAMES {
            assert_eq!(RangeModelMode::from_name(n).unwrap().as_str(), n);
        }
        assert_eq!(RangeModelMode::from_name("fitted"), None);
        assert_eq!(RangeModelMode::default(), RangeModelMode::Area);
    }
}
