//! The authors' real follower-webcam frames (../shared/data/quadcopterVision/webcam_square.zip,
//! 665 JPEGs, 64x48): unzipped into a temporary folder and replayed as a folder of frames. It
//! must run without error over every frame; the detection rate is printed (there is no ground
//! truth). With the shipped model when it exists, else with a Table I network of fixed
//! pseudo-random weights (then the rate means nothing, the run still exercises the path).
//! Skips, saying so, when the shared data is missing.

mod common;

#[test]
fn webcam_square_replays_and_reports_its_detection_rate() {
    let zip_path = common::shared_data("webcam_square.zip");
    if !zip_path.is_file() {
        return common::skip("webcam_square", &format!("{} is missing", zip_path.display()));
    }
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let mut z = zip::ZipArchive::new(std::fs::File::open(&zip_path).unwrap()).unwrap();
    let mut n = 0;
    for i in 0..z.len() {
        let mut e = z.by_index(i).unwrap();
        let Ok(full) = e.name() else { continue };
        let name = full.rsplit('/').next().unwrap_or("").to_string();
        if !name.to_ascii_lowercase().ends_with(".jpg") {
            continue;
        }
        let mut out = std::fs::File::create(frames.join(&name)).unwrap();
        std::io::copy(&mut e, &mut out).unwrap();
        n += 1;
    }
    assert!(n >= 600, "expected the 665 frames, found {n}");

    let (model, which) = match common::shipped_model() {
        Some(m) => (m, "the shipped model"),
        None => (
            common::write(d.path(), "t1.onnx", &common::onnx::table1(96, 72, 11)),
            "a random-weight Table I network (shipped model missing)",
        ),
    };
    let tel = d.path().join("t.jsonl");
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let out = common::follower(&["replay", &s(&frames), "--fps", "30", "--model", &s(&model), "--telemetry", &s(&tel)]);
    let txt = common::text(&out);
    assert!(out.status.success(), "{txt}");
    let lines = common::read_telemetry(&tel);
    assert_eq!(lines.len(), n);
    let detected = lines.iter().filter(|v| v["detected"] == true).count();
    let msg = format!(
        "webcam_square with {which}: {n} frames, detection rate {:.1} % ({detected} frames)",
        100.0 * detected as f64 / n as f64
    );
    println!("{msg}");
    eprintln!("{msg}");
    assert!(txt.contains(&format!("frames:           {n}")), "{txt}");
}
