//! `cargo run --example standin_model -- OUT.onnx [WIDTH HEIGHT]`: writes a stand-in
//! segmentation model, the paper's Table I network with fixed pseudo-random weights (the shape
//! and cost of the real model, not its skill; the same generator as the tests and benches,
//! tests/common/onnx.rs). The armv7 emulation run and the CI packages use it while no trained
//! model is committed in models/; it must never fly.

#[path = "../tests/common/onnx.rs"]
mod onnx;

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first() else {
        eprintln!("usage: standin_model OUT.onnx [WIDTH HEIGHT]");
        return std::process::ExitCode::from(2);
    };
    let dim = |i: usize, d: i64| args.get(i).map_or(Ok(d), |s| s.parse::<i64>());
    let (Ok(w), Ok(h)) = (dim(1, 96), dim(2, 72)) else {
        eprintln!("WIDTH and HEIGHT are whole numbers");
        return std::process::ExitCode::from(2);
    };
    if let Err(e) = std::fs::write(out, onnx::table1(w, h, 5)) {
        eprintln!("cannot write {out}: {e}");
        return std::process::ExitCode::FAILURE;
    }
    std::process::ExitCode::SUCCESS
}
