//! The ONNX Runtime segmenter on generated models: exact output, shape and name checks, files
//! that are missing or not ONNX, and a model whose heatmap holds Inf (refused, zero command).

mod common;

use common::onnx::{self, Dim};
use follower::frame::FrameRef;
use follower::pipeline::{Pipeline, Refusal};
use follower::segment::{OrtSegmenter, SegmentError, Segmenter};

fn segmenter(model: &[u8]) -> (tempfile::TempDir, Result<OrtSegmenter, SegmentError>) {
    let d = tempfile::tempdir().unwrap();
    let p = common::write(d.path(), "m.onnx", model);
    let cfg = common::config_with_model(&p);
    let s = OrtSegmenter::new(&cfg.inference, &cfg.base_dir);
    (d, s)
}

#[test]
fn identity_model_returns_the_input_exactly() {
    let (_d, s) = segmenter(&onnx::elementwise("Identity", 96, 72));
    let mut s = s.unwrap();
    assert_eq!(s.input_size(), (96, 72));
    let input: Vec<f32> = (0..96 * 72).map(|i| (i % 256) as f32 / 255.0).collect();
    let mut heat = vec![0.0; 96 * 72];
    for _ in 0..3 {
        s.segment(&input, &mut heat).unwrap();
        assert_eq!(heat, input);
    }
    assert!(follower::segment::loaded_library().is_some());
}

#[test]
fn dynamic_dimensions_are_accepted() {
    let dims = [Dim::Sym("n"), Dim::N(1), Dim::Sym("h"), Dim::Sym("w")];
    let (_d, s) = segmenter(&onnx::single_op("Relu", "frame", "heatmap", &dims));
    let mut s = s.unwrap();
    let input = vec![0.25f32; 96 * 72];
    let mut heat = vec![0.0; 96 * 72];
    s.segment(&input, &mut heat).unwrap();
    assert_eq!(heat, input);
}

#[test]
fn table1_network_runs_at_96x72() {
    let (_d, s) = segmenter(&onnx::table1(96, 72, 7));
    let mut s = s.unwrap();
    let input: Vec<f32> = (0..96 * 72).map(|i| ((i * 31) % 256) as f32 / 255.0).collect();
    let mut heat = vec![-1.0; 96 * 72];
    s.segment(&input, &mut heat).unwrap();
    assert!(heat.iter().all(|v| v.is_finite() && *v >= 0.0), "ReLU output");
    assert!(heat.iter().any(|v| *v > 0.0));
}

#[test]
fn wrong_shape_is_refused_naming_both_shapes() {
    let (_d, s) = segmenter(&onnx::elementwise("Identity", 64, 48));
    let e = s.err().expect("a 64x48 model must be refused").to_string();
    assert!(e.contains("[1, 1, 48, 64]") && e.contains("[1, 1, 72, 96]"), "{e}");
}

#[test]
fn wrong_names_are_refused() {
    let dims = [Dim::N(1), Dim::N(1), Dim::N(72), Dim::N(96)];
    let (_d, s) = segmenter(&onnx::single_op("Identity", "input", "heatmap", &dims));
    let e = s.err().unwrap().to_string();
    assert!(e.contains("`input`") && e.contains("`frame`"), "{e}");
    let (_d, s) = segmenter(&onnx::single_op("Identity", "frame", "output", &dims));
    let e = s.err().unwrap().to_string();
    assert!(e.contains("`output`") && e.contains("`heatmap`"), "{e}");
}

#[test]
fn missing_and_non_onnx_files_are_clear_errors() {
    let d = tempfile::tempdir().unwrap();
    let cfg = common::config_with_model(&d.path().join("absent.onnx"));
    let e = OrtSegmenter::new(&cfg.inference, &cfg.base_dir).err().unwrap();
    assert!(matches!(e, SegmentError::ModelMissing { .. }), "{e}");
    assert!(e.to_string().contains("absent.onnx"));

    let (_d, s) = segmenter(b"this is not an ONNX model\n");
    let e = s.err().unwrap();
    assert!(matches!(e, SegmentError::ModelInvalid { .. }), "{e}");
    assert!(e.to_string().contains("could not be loaded as an ONNX model"), "{e}");
}

#[test]
fn a_heatmap_with_inf_is_refused_and_the_command_is_zero() {
    // Reciprocal: 1/x, so any black pixel gives +Inf.
    let d = tempfile::tempdir().unwrap();
    let p = common::write(d.path(), "recip.onnx", &onnx::elementwise("Reciprocal", 96, 72));
    let cfg = common::config_with_model(&p);
    let mut pipe = Pipeline::from_config(&cfg).unwrap();
    let mut luma = vec![200u8; 96 * 72];
    luma[100] = 0;
    let rec = pipe.step(FrameRef::new(&luma, 96, 72, 0.0, 0).unwrap());
    assert_eq!(rec.refusal, Some(Refusal::NonFiniteHeatmap));
    assert!(!rec.detected);
    assert_eq!(rec.cmd_body_mps, nalgebra::Vector3::zeros());
    let mut line = Vec::new();
    follower::telemetry::write_record(&mut line, rec).unwrap();
    assert!(String::from_utf8(line).unwrap().contains("\"refused\":\"non_finite_heatmap\""));
}

#[test]
fn the_model_declares_its_blob_area_gain_and_the_config_can_override_it() {
    use follower::segment::BLOB_AREA_GAIN_KEY;
    let (_d, s) = segmenter(&onnx::elementwise("Identity", 96, 72));
    assert_eq!(s.unwrap().blob_area_gain(), None, "no metadata: no gain");
    let (_d, s) = segmenter(&onnx::with_metadata(onnx::elementwise("Identity", 96, 72), BLOB_AREA_GAIN_KEY, "0.5"));
    assert_eq!(s.unwrap().blob_area_gain(), Some(0.5));
    for bad in ["zero", "0", "NaN", "100"] {
        let (_d, s) = segmenter(&onnx::with_metadata(onnx::elementwise("Identity", 96, 72), BLOB_AREA_GAIN_KEY, bad));
        let e = s.err().unwrap_or_else(|| panic!("{bad} accepted")).to_string();
        assert!(e.contains(BLOB_AREA_GAIN_KEY) && e.contains(bad), "{e}");
    }

    // The range of a blob scales as sqrt(gain): the pipeline takes the model's gain unless the
    // config names one.
    let d = tempfile::tempdir().unwrap();
    let p = common::write(
        d.path(),
        "g.onnx",
        &onnx::with_metadata(onnx::elementwise("Identity", 96, 72), BLOB_AREA_GAIN_KEY, "0.25"),
    );
    let mut frame = vec![0u8; 96 * 72];
    for j in 30..40 {
        for i in 40..60 {
            frame[j * 96 + i] = 255;
        }
    }
    let range = |cfg: &follower::config::Config| {
        let mut p = Pipeline::from_config(cfg).unwrap();
        let f = FrameRef::new(&frame, 96, 72, 0.0, 0).unwrap();
        p.step(f).leader_cam_m.expect("a blob").z
    };
    let mut cfg = common::config_with_model(&p);
    let with_model_gain = range(&cfg);
    cfg.inference.blob_area_gain = Some(1.0);
    let with_unit_gain = range(&cfg);
    assert!((with_model_gain / with_unit_gain - 0.5).abs() < 1e-9, "{with_model_gain} vs {with_unit_gain}");
}

#[test]
fn the_model_declares_its_fitted_range_model_and_a_bad_one_is_a_load_error() {
    use follower::range::{RangeEstimator, RangeModelMode};
    use follower::segment::RANGE_MODEL_KEY;
    let fit = |intercept: f64, extra: &str| {
        format!(
            r#"{{"version": 1, "features": ["ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px", "touches_border"],
               "intercept": {intercept}, "coef": [1, 0, 0, 0, 0], "spread": {{"base": 0.1, "per_sqrt_px": 0, "border": 0}}{extra}}}"#
        )
    };
    let identity = || onnx::elementwise("Identity", 96, 72);
    let (_d, s) = segmenter(&identity());
    assert_eq!(s.unwrap().range_model(), None, "no metadata: no range model");
    let (_d, s) =
        segmenter(&onnx::with_metadata(identity(), RANGE_MODEL_KEY, &fit(0.25, r#", "airframe": "procedural""#)));
    let m = s.unwrap().range_model().expect("a range model");
    assert_eq!((m.intercept, m.coef, m.spread_base), (0.25, [1.0, 0.0, 0.0, 0.0, 0.0], 0.1));
    for (bad, why) in [
        ("{}", "missing field"),
        ("[1, 2]", "not a range model"),
        (fit(0.25, "").replace("\"version\": 1", "\"version\": 3").as_str(), "version 3"),
    ] {
        let (_d, s) = segmenter(&onnx::with_metadata(identity(), RANGE_MODEL_KEY, bad));
        let e = s.err().unwrap_or_else(|| panic!("{bad} accepted")).to_string();
        assert!(e.contains(RANGE_MODEL_KEY) && e.contains(why), "{e}");
    }

    // The pipeline flies the fit ("model", the default) or range from area ("area"): with
    // n_sil = 4 blob pixels (intercept ln 4), the fitted range is half the area range at gain 1.
    let d = tempfile::tempdir().unwrap();
    let p = common::write(d.path(), "r.onnx", &onnx::with_metadata(identity(), RANGE_MODEL_KEY, &fit(4f64.ln(), "")));
    let mut frame = vec![0u8; 96 * 72];
    for j in 30..40 {
        for i in 40..60 {
            frame[j * 96 + i] = 255;
        }
    }
    let fix = |cfg: &follower::config::Config| {
        let mut p = Pipeline::from_config(cfg).unwrap();
        let r = p.step(FrameRef::new(&frame, 96, 72, 0.0, 0).unwrap());
        (r.leader_cam_m.expect("a blob").z, r.range_source, r.range_std_frac)
    };
    let mut cfg = common::config_with_model(&p);
    assert_eq!(cfg.inference.range_model, RangeModelMode::Area, "the shipped config's default");
    let (default, source, _) = fix(&cfg);
    assert_eq!(source, Some(RangeEstimator::Area), "the default ranges from area even when the model has a fit");
    cfg.inference.range_model = RangeModelMode::Model;
    let (fitted, source, std) = fix(&cfg);
    assert_eq!((source, std), (Some(RangeEstimator::Fitted), Some(0.05)));
    cfg.inference.range_model = RangeModelMode::Area;
    let (area, source, std) = fix(&cfg);
    assert_eq!((source, std), (Some(RangeEstimator::Area), Some(cfg.track.range_std_frac)));
    assert!((fitted / area - 0.5).abs() < 1e-9, "{fitted} vs {area}");
    assert_eq!(default, area);
}
