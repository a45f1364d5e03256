//! The ONNX Runtime library and the model: `onnxruntime` and `model`.

use super::*;

pub(super) fn check_onnxruntime(cfg: &Config) -> Line {
    let found = segment::find_onnxruntime(cfg.inference.onnxruntime_library.as_deref(), &cfg.base_dir);
    let (path, source) = match found {
        Ok(x) => x,
        Err(e) => return Line::new("onnxruntime", Status::Fail, format!("missing: {e}")),
    };
    if let Err(e) = segment::runtime(cfg.inference.onnxruntime_library.as_deref(), &cfg.base_dir) {
        return Line::new("onnxruntime", Status::Fail, e.to_string());
    }
    let loaded = segment::loaded_library().map(Path::to_path_buf).unwrap_or(path);
    let from = format!("{} ({})", loaded.display(), format!("{source:?}").to_lowercase());
    match ort_version(&loaded) {
        Ok(v) => {
            let minor = v.split('.').nth(1).and_then(|m| m.parse::<u32>().ok()).unwrap_or(0);
            if minor >= MIN_ORT_MINOR {
                Line::new(
                    "onnxruntime",
                    Status::Pass,
                    format!("version {v} from {from}; 1.{MIN_ORT_MINOR} or newer needed"),
                )
            } else {
                Line::new(
                    "onnxruntime",
                    Status::Fail,
                    format!("version {v} from {from} is too old: 1.{MIN_ORT_MINOR} or newer needed"),
                )
            }
        }
        Err(e) => {
            Line::new("onnxruntime", Status::Fail, format!("loaded from {from}, but its version is unknown: {e}"))
        }
    }
}

/// The version string of the ONNX Runtime library at `lib`, from its `OrtGetApiBase()`. The
/// library is already loaded by `ort`, so `dlopen` returns the same handle (reference counted).
pub fn ort_version(lib: &Path) -> Result<String, String> {
    use std::ffi::{CStr, CString};
    use std::os::unix::ffi::OsStrExt;
    let c = CString::new(lib.as_os_str().as_bytes()).map_err(|_| "the path has a NUL byte".to_string())?;
    // SAFETY: dlopen/dlsym/dlclose with valid C strings; the symbol, when present, is
    // `const OrtApiBase* OrtGetApiBase(void)`, and `GetVersionString` returns a static,
    // NUL-terminated string that must not be freed.
    unsafe {
        let h = libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL);
        if h.is_null() {
            let e = libc::dlerror();
            return Err(if e.is_null() {
                "dlopen failed".into()
            } else {
                CStr::from_ptr(e).to_string_lossy().into_owned()
            });
        }
        let sym = libc::dlsym(h, c"OrtGetApiBase".as_ptr());
        let result = if sym.is_null() {
            Err("it does not export OrtGetApiBase".to_string())
        } else {
            let get: unsafe extern "C" fn() -> *const ort::sys::OrtApiBase = std::mem::transmute(sym);
            let base = get();
            if base.is_null() {
                Err("OrtGetApiBase returned NULL".to_string())
            } else {
                let s = ((*base).GetVersionString)();
                if s.is_null() {
                    Err("GetVersionString returned NULL".to_string())
                } else {
                    Ok(CStr::from_ptr(s).to_string_lossy().into_owned())
                }
            }
        };
        libc::dlclose(h);
        result
    }
}

pub(super) fn check_model(cfg: &Config) -> Line {
    let t0 = Instant::now();
    let mut seg = match segment::OrtSegmenter::new(&cfg.inference, &cfg.base_dir) {
        Ok(s) => s,
        Err(e @ segment::SegmentError::ModelMissing { .. }) => {
            return Line::new("model", Status::Fail, format!("missing: {e}"))
        }
        Err(e) => return Line::new("model", Status::Fail, e.to_string()),
    };
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let (w, h) = seg.input_size();
    // A mid-grey frame with a brighter square: any real model gives finite output on it.
    let mut input = vec![0.5f32; w * h];
    for y in h / 3..2 * h / 3 {
        for x in w / 3..2 * w / 3 {
            input[y * w + x] = 0.9;
        }
    }
    let mut heat = vec![0f32; w * h];
    let t1 = Instant::now();
    if let Err(e) = seg.segment(&input, &mut heat) {
        return Line::new(
            "model",
            Status::Fail,
            format!("{} loaded, but inference failed: {e}", cfg.inference.model.display()),
        );
    }
    let run_ms = t1.elapsed().as_secs_f64() * 1e3;
    let mut line = finite_verdict(&cfg.inference.model, w, h, &heat, load_ms, run_ms);
    if line.status == Status::Pass {
        // The gain changes every range: the pilot should see which one flies.
        let gain = match segment::blob_area_gain(cfg.inference.blob_area_gain, &seg) {
            (g, GainSource::Config) => format!("blob area gain {g} (config)"),
            (g, GainSource::Model) => format!("blob area gain {g} (model metadata)"),
            (_, GainSource::Default) => "blob area gain 1 (the model declares none)".to_string(),
        };
        let range = match segment::range_model(cfg.inference.range_model, &seg).1 {
            segment::RangeModelSource::Model => "range from the model's fitted range model",
            segment::RangeModelSource::ConfigArea => "range from area (config inference.range_model = \"area\")",
            segment::RangeModelSource::ModelHasNone => "range from area (the model declares no fitted range model)",
        };
        line.detail = format!("{}; {gain}; {range}", line.detail);
    }
    line
}

pub(super) fn finite_verdict(model: &Path, w: usize, h: usize, heat: &[f32], load_ms: f64, run_ms: f64) -> Line {
    let bad = heat.iter().filter(|v| !v.is_finite()).count();
    if bad > 0 {
        return Line::new(
            "model",
            Status::Fail,
            format!("{}: {bad} of {} output values are not finite (NaN or infinite)", model.display(), heat.len()),
        );
    }
    let (lo, hi) = heat.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    Line::new(
        "model",
        Status::Pass,
        format!("{} ({w}x{h}): loaded in {load_ms:.0} ms, one inference in {run_ms:.1} ms, output finite in [{lo:.3}, {hi:.3}]", model.display()),
    )
}
