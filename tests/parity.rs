//! Parity: the Rust heatmap (ort) against Python onnxruntime on the golden frames in
//! tests/fixtures/golden/ (written by `python -m followerml fixtures --golden-model M`), within
//! 1e-5, after checking that the model file is the one the goldens were made with (its sha256 in
//! index.json): a model changed without regenerating the goldens fails here, naming both hashes.
//! Skips, saying so, until the fixtures and the model they name exist.

mod common;

use follower::frame::{AreaResizer, FrameRef};
use follower::segment::{OrtSegmenter, Segmenter};

fn read_pgm(bytes: &[u8]) -> (usize, usize, Vec<u8>) {
    // Binary P5: "P5" ws W ws H ws MAX single-ws data; comments start with '#'.
    let mut fields = Vec::new();
    let mut i = 0;
    while fields.len() < 4 {
        while bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        if bytes[i] == b'#' {
            while bytes[i] != b'\n' {
                i += 1;
            }
            continue;
        }
        let start = i;
        while !bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        fields.push(String::from_utf8(bytes[start..i].to_vec()).unwrap());
    }
    assert_eq!(fields[0], "P5");
    assert_eq!(fields[3], "255");
    let (w, h): (usize, usize) = (fields[1].parse().unwrap(), fields[2].parse().unwrap());
    (w, h, bytes[i + 1..i + 1 + w * h].to_vec())
}

#[test]
fn rust_heatmaps_match_python_onnxruntime() {
    // FOLLOWER_GOLDEN_DIR points the test at another folder of the same layout (manual checks).
    let dir = std::env::var_os("FOLLOWER_GOLDEN_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| common::repo_root().join("tests/fixtures/golden"));
    let index = dir.join("index.json");
    if !index.is_file() {
        return common::skip(
            "parity",
            &format!("{} does not exist yet (python -m followerml golden writes it)", index.display()),
        );
    }
    let idx: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&index).unwrap()).unwrap();
    let model = common::repo_root().join(idx["model"].as_str().unwrap());
    if !model.is_file() {
        return common::skip("parity", &format!("the model {} named by index.json does not exist", model.display()));
    }
    let want = idx["model_sha256"].as_str().expect("index.json has model_sha256");
    let got = {
        use sha2::Digest;
        let digest = sha2::Sha256::digest(std::fs::read(&model).unwrap());
        digest.iter().map(|b| format!("{b:02x}")).collect::<String>()
    };
    assert_eq!(got, want, "{} is not the model the goldens were made with: regenerate them", model.display());
    let cfg = common::config_with_model(&model);
    let mut seg = OrtSegmenter::new(&cfg.inference, &cfg.base_dir).unwrap();
    let frames = idx["frames"].as_array().unwrap();
    assert!(!frames.is_empty());
    let mut worst = 0.0f32;
    let mut resizer = AreaResizer::new(96, 72);
    for name in frames {
        let name = name.as_str().unwrap();
        let (w, h, luma) = read_pgm(&std::fs::read(dir.join(format!("{name}.pgm"))).unwrap());
        // 96x72 frames go through the resize unchanged; the 320x240 one exercises it.
        assert!((w, h) == (96, 72) || (w, h) == (320, 240), "{name}: {w}x{h}");
        let golden: Vec<f32> = std::fs::read(dir.join(format!("{name}.heatmap.f32")))
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(golden.len(), 96 * 72, "{name}");
        // The same path as the pipeline: resize (exact at 96x72, area-averaged from 320x240)
        // then the segmenter.
        let mut input = vec![0.0f32; 96 * 72];
        resizer.resize(&FrameRef::new(&luma, w, h, 0.0, 0).unwrap(), &mut input);
        let mut heat = vec![0.0f32; 96 * 72];
        seg.segment(&input, &mut heat).unwrap();
        let d = heat.iter().zip(&golden).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        println!("{name}: max |rust - python| = {d:e}");
        worst = worst.max(d);
    }
    assert!(worst <= 1e-5, "max abs difference {worst:e} > 1e-5");
}
