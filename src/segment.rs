//! Segmentation: model input (luma / 255) -> heatmap, through ONNX Runtime.
//!
//! [`Segmenter`] is the seam. [`OrtSegmenter`] is the product's implementation (`ort`
//! 2.0.0-rc.15, `load-dynamic`); tests plug a fixed-heatmap implementation only where ONNX
//! Runtime is not the thing under test.
//!
//! Start-up does all the checking and allocating: the model file must exist and parse, its
//! single input and output must carry the configured names, be float32 and have the shape
//! [1, 1, H, W] (a dynamic dimension is accepted and fixed to the configured size). The input
//! and output tensors are allocated once; the output is preallocated through `RunOptions`, so
//! ONNX Runtime writes into the same buffer every frame. One intra-op thread by default, no
//! spinning: all compute runs on the calling thread.
//!
//! The model file may declare, in its ONNX metadata, its blob area gain ([`BLOB_AREA_GAIN_KEY`])
//! and a fitted range model ([`RANGE_MODEL_KEY`], [`crate::range`]); a value that is present but
//! invalid is a load error naming the key, never silently ignored.
//!
//! The ONNX Runtime shared library is found by [`find_onnxruntime`], in this order:
//! 1. the config (`inference.onnxruntime_library`);
//! 2. the `ORT_DYLIB_PATH` environment variable;
//! 3. the project's venv: `.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.*`
//!    (what the PyPI `onnxruntime` wheel ships), looked for under the repository root (the
//!    config's base folder), the folders above the executable, and the current folder;
//! 4. the system's `libonnxruntime.so.1` (Debian/Ubuntu `libonnxruntime1.21` or newer).
//!
//! A path named by 1 or 2 must exist: a wrong path is an error, never a silent fall-through.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::memory::Allocator;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{HasSelectedOutputs, OutputSelector, RunOptions, Session};
use ort::value::{Tensor, TensorElementType, ValueType};

use crate::range::{RangeModel, RangeModelMode};

/// The blob area gains a config or a model file may declare, inclusive.
pub const BLOB_AREA_GAIN_RANGE: (f64, f64) = (0.05, 20.0);

/// `[inference]`, validated (owned here; `crate::config` loads it).
#[derive(Debug, Clone)]
pub struct InferenceConfig {
    /// Resolved model path.
    pub model: PathBuf,
    /// Resolved library path, if configured.
    pub onnxruntime_library: Option<PathBuf>,
    pub input_name: String,
    pub output_name: String,
    pub input_width: usize,
    pub input_height: usize,
    pub intra_threads: usize,
    /// CPUs to pin the flight core's thread to (see `crate::affinity`); empty: not pinned.
    pub cpu_affinity: Vec<usize>,
    /// `inference.blob_area_gain`: Some(gain) overrides the model's own; None takes the model's
    /// metadata (1.0 when it has none).
    pub blob_area_gain: Option<f64>,
    /// `inference.range_model`: whether the model's fitted range model flies when its file has
    /// one (`Model`), or range from area with the gain always does (`Area`).
    pub range_model: RangeModelMode,
}

/// The segmentation seam: fills a heatmap the size of the input.
pub trait Segmenter: Send {
    /// Input (and heatmap) size, (width, height).
    fn input_size(&self) -> (usize, usize);
    /// `input` is `w * h` values of luma / 255, row-major; `heatmap` receives `w * h` values.
    fn segment(&mut self, input: &[f32], heatmap: &mut [f32]) -> Result<(), SegmentError>;
    /// The blob area gain the model declares (thresholded blob area / true silhouette area,
    /// measured when it was exported), if it declares one.
    fn blob_area_gain(&self) -> Option<f64> {
        None
    }
    /// The fitted range model the model declares (silhouette pixels from the blob's features,
    /// [`RangeModel`]), if it declares one.
    fn range_model(&self) -> Option<RangeModel> {
        None
    }
    /// The range model fitted on the authors' real quadcopter (greenscreen frames), if the
    /// model declares one.
    fn range_model_greenscreen(&self) -> Option<RangeModel> {
        None
    }
}

/// The ONNX metadata key under which the export stores the model's blob area gain.
pub const BLOB_AREA_GAIN_KEY: &str = "follower.blob_area_gain";

/// The ONNX metadata key under which the range fit stores the model's fitted range model (the
/// JSON text [`RangeModel::from_metadata_json`] reads).
pub const RANGE_MODEL_KEY: &str = "follower.range_model";
/// The ONNX metadata key of the range model fitted on the authors' real quadcopter.
pub const GREENSCREEN_RANGE_MODEL_KEY: &str = "follower.range_model_greenscreen";

/// Where the blob area gain that flies comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GainSource {
    /// `inference.blob_area_gain` is a number.
    Config,
    /// The model file's metadata.
    Model,
    /// Neither: 1.
    Default,
}

/// The blob area gain that flies: the config's number (`configured`), else the model's own,
/// else 1; with where it came from.
pub fn blob_area_gain(configured: Option<f64>, segmenter: &dyn Segmenter) -> (f64, GainSource) {
    match (configured, segmenter.blob_area_gain()) {
        (Some(g), _) => (g, GainSource::Config),
        (None, Some(g)) => (g, GainSource::Model),
        (None, None) => (1.0, GainSource::Default),
    }
}

/// Which range estimator flies, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RangeModelSource {
    /// The model file's fitted range model (`inference.range_model = "model"`, or
    /// `"model_greenscreen"` for the real quadcopter's).
    Model,
    /// Range from area: `inference.range_model = "area"`.
    ConfigArea,
    /// Range from area: the model file declares no fitted range model.
    ModelHasNone,
}

/// The fitted range model that flies (None: range from area with the blob area gain), with why:
/// the segmenter's own when `mode` is `"model"` and it declares one.
pub fn range_model(mode: RangeModelMode, segmenter: &dyn Segmenter) -> (Option<RangeModel>, RangeModelSource) {
    let declared = match mode {
        RangeModelMode::Area => return (None, RangeModelSource::ConfigArea),
        RangeModelMode::Model => segmenter.range_model(),
        RangeModelMode::ModelGreenscreen => segmenter.range_model_greenscreen(),
    };
    match declared {
        Some(m) => (Some(m), RangeModelSource::Model),
        None => (None, RangeModelSource::ModelHasNone),
    }
}

/// Why the segmenter could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    #[error("{0}")]
    Library(String),
    #[error("model file {path} not found (config key `inference.model` or --model; relative paths in the config resolve against the folder above the config's folder)")]
    ModelMissing { path: PathBuf },
    #[error("model file {path} could not be loaded as an ONNX model: {message}")]
    ModelInvalid { path: PathBuf, message: String },
    #[error("model {path} does not match the config: {message}")]
    ModelMismatch { path: PathBuf, message: String },
    #[error("inference failed: {0}")]
    Run(String),
}

/// The install hint printed when no library is found.
pub const INSTALL_HINT: &str =
    "install one: run the README's setup command (it creates .venv with the PyPI onnxruntime \
wheel), or `python3 -m venv .venv && .venv/bin/pip install onnxruntime` in the repository, or \
`apt install libonnxruntime1.21` (Debian trixie / Ubuntu 25.04 or newer); or point `inference.onnxruntime_library` \
or ORT_DYLIB_PATH at a libonnxruntime.so.1.* (ONNX Runtime 1.21 or newer)";

/// Where a library was found, for logs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LibrarySource {
    Config,
    Env,
    Venv,
    System,
}

/// Finds the ONNX Runtime shared library (see the module docs for the order).
/// `repo_root` is the config's base folder.
pub fn find_onnxruntime(configured: Option<&Path>, repo_root: &Path) -> Result<(PathBuf, LibrarySource), SegmentError> {
    find_onnxruntime_with(configured, std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from), &search_roots(repo_root))
}

fn search_roots(repo_root: &Path) -> Vec<PathBuf> {
    let mut roots = vec![repo_root.to_path_buf()];
    if let Ok(exe) = std::env::current_exe() {
        // target/debug/follower, target/debug/deps/test-..., target/release/follower
        roots.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    if let Ok(cwd) = std::env::current_dir() {
        roots.push(cwd);
    }
    roots
}

/// As [`find_onnxruntime`], with the environment and the venv search roots given.
pub fn find_onnxruntime_with(
    configured: Option<&Path>,
    env: Option<PathBuf>,
    roots: &[PathBuf],
) -> Result<(PathBuf, LibrarySource), SegmentError> {
    if let Some(p) = configured {
        return if p.is_file() {
            Ok((p.to_path_buf(), LibrarySource::Config))
        } else {
            Err(SegmentError::Library(format!(
                "config key `inference.onnxruntime_library` names {}, which does not exist; fix the path, or leave it empty to search, or {INSTALL_HINT}",
                p.display()
            )))
        };
    }
    if let Some(p) = env.filter(|p| !p.as_os_str().is_empty()) {
        return if p.is_file() {
            Ok((p, LibrarySource::Env))
        } else {
            Err(SegmentError::Library(format!(
                "ORT_DYLIB_PATH names {}, which does not exist; unset it to search, or {INSTALL_HINT}",
                p.display()
            )))
        };
    }
    for root in roots {
        if let Some(p) = venv_library(root) {
            return Ok((p, LibrarySource::Venv));
        }
    }
    if let Some(p) = system_library() {
        return Ok((p, LibrarySource::System));
    }
    Err(SegmentError::Library(format!(
        "no ONNX Runtime library found (looked at inference.onnxruntime_library, ORT_DYLIB_PATH, .venv/lib/python3*/site-packages/onnxruntime/capi/ under {}, and the system's libonnxruntime.so.1); {INSTALL_HINT}",
        roots.iter().map(|r| r.display().to_string()).collect::<Vec<_>>().join(", ")
    )))
}

/// `<root>/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.*`, the
/// highest version by name if several.
fn venv_library(root: &Path) -> Option<PathBuf> {
    let lib = root.join(".venv").join("lib");
    let mut found: Vec<PathBuf> = Vec::new();
    for py in std::fs::read_dir(&lib).ok()?.flatten() {
        if !py.file_name().to_string_lossy().starts_with("python3") {
            continue;
        }
        let capi = py.path().join("site-packages/onnxruntime/capi");
        let Ok(entries) = std::fs::read_dir(&capi) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("libonnxruntime.so.1.") && e.path().is_file() {
                found.push(e.path());
            }
        }
    }
    found.sort();
    found.pop()
}

/// The newest `libonnxruntime.so.1.*` in `dir` by version (Debian's `libonnxruntime1.21` ships
/// only `libonnxruntime.so.1.21` and `.so.1.21.0`: no `libonnxruntime.so.1`).
fn versioned_library(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<(Vec<u32>, PathBuf)> = std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let v: Vec<u32> =
                name.strip_prefix("libonnxruntime.so.1.")?.split('.').map(|p| p.parse().ok()).collect::<Option<_>>()?;
            e.path().is_file().then(|| (v, e.path()))
        })
        .collect();
    found.sort();
    found.pop().map(|(_, p)| p)
}

/// The system's `libonnxruntime.so.1`, else its newest `libonnxruntime.so.1.*`, in the usual
/// library folders.
fn system_library() -> Option<PathBuf> {
    let dirs = [
        "/usr/local/lib",
        "/usr/lib",
        "/usr/lib/x86_64-linux-gnu",
        "/usr/lib/aarch64-linux-gnu",
        "/usr/lib/arm-linux-gnueabihf",
        "/lib/x86_64-linux-gnu",
        "/lib/aarch64-linux-gnu",
        "/lib/arm-linux-gnueabihf",
    ];
    let mut extra: Vec<PathBuf> =
        std::env::var_os("LD_LIBRARY_PATH").map(|v| std::env::split_paths(&v).collect()).unwrap_or_default();
    extra.extend(dirs.iter().map(PathBuf::from));
    extra
        .into_iter()
        .find_map(|d| Some(d.join("libonnxruntime.so.1")).filter(|p| p.is_file()).or_else(|| versioned_library(&d)))
}

struct Runtime {
    env: Environment,
    library: PathBuf,
}

static RUNTIME: OnceLock<Result<Runtime, String>> = OnceLock::new();

/// Loads ONNX Runtime once per process and returns its environment. The first successful
/// load wins: a later call that would pick another library logs a warning and reuses it.
pub fn runtime(configured: Option<&Path>, repo_root: &Path) -> Result<&'static Environment, SegmentError> {
    let wanted = find_onnxruntime(configured, repo_root)?;
    let rt = RUNTIME.get_or_init(|| {
        let (path, source) = &wanted;
        tracing::info!(library = %path.display(), ?source, "loading ONNX Runtime");
        let builder = ort::init_from(path).map_err(|e| {
            format!(
                "cannot load ONNX Runtime from {}: {e}; the library must be ONNX Runtime 1.21 or newer; {INSTALL_HINT}",
                path.display()
            )
        })?;
        let env = builder.with_name("follower").build().map_err(|e| format!("cannot start ONNX Runtime: {e}"))?;
        Ok(Runtime { env, library: path.clone() })
    });
    match rt {
        Ok(rt) => {
            if rt.library != wanted.0 {
                tracing::warn!(loaded = %rt.library.display(), wanted = %wanted.0.display(), "ONNX Runtime already loaded in this process; keeping it");
            }
            Ok(&rt.env)
        }
        Err(e) => Err(SegmentError::Library(e.clone())),
    }
}

/// The path of the ONNX Runtime library loaded in this process, if any.
pub fn loaded_library() -> Option<&'static Path> {
    RUNTIME.get().and_then(|r| r.as_ref().ok()).map(|r| r.library.as_path())
}

/// The ONNX Runtime implementation.
pub struct OrtSegmenter {
    session: Session,
    input: Tensor<f32>,
    run_options: RunOptions<HasSelectedOutputs>,
    output_name: String,
    width: usize,
    height: usize,
    blob_area_gain: Option<f64>,
    range_model: Option<RangeModel>,
    range_model_greenscreen: Option<RangeModel>,
}

fn ort_err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Checks one model port against the configured name and [1, 1, h, w] float32.
fn check_port(kind: &str, name: &str, dtype: &ValueType, want_name: &str, w: usize, h: usize) -> Result<(), String> {
    if name != want_name {
        return Err(format!("its {kind} is named `{name}`, the config expects `{want_name}` (inference.{kind}_name)"));
    }
    let (ty, shape) = match dtype {
        ValueType::Tensor { ty, shape, .. } => (*ty, shape),
        other => return Err(format!("its {kind} `{name}` is {other}, not a tensor")),
    };
    if ty != TensorElementType::Float32 {
        return Err(format!("its {kind} `{name}` is {ty}, not float32"));
    }
    let want = [1i64, 1, h as i64, w as i64];
    let dims: &[i64] = shape;
    let ok = dims.len() == 4 && dims.iter().zip(want).all(|(&d, w)| d == w || d < 0);
    if !ok {
        return Err(format!(
            "its {kind} `{name}` has shape {dims:?}, the config expects [1, 1, {h}, {w}] (N, C, H, W; inference.input_height/input_width)"
        ));
    }
    Ok(())
}

impl OrtSegmenter {
    /// Loads the library (once per process), then the model, checking it against the config.
    pub fn new(cfg: &InferenceConfig, repo_root: &Path) -> Result<Self, SegmentError> {
        let env = runtime(cfg.onnxruntime_library.as_deref(), repo_root)?;
        Self::with_environment(env, cfg)
    }

    /// Loads the model with an already started runtime.
    pub fn with_environment(env: &Environment, cfg: &InferenceConfig) -> Result<Self, SegmentError> {
        let path = &cfg.model;
        if !path.is_file() {
            return Err(SegmentError::ModelMissing { path: path.clone() });
        }
        let invalid = |message: String| SegmentError::ModelInvalid { path: path.clone(), message };
        let mismatch = |message: String| SegmentError::ModelMismatch { path: path.clone(), message };
        let session = Session::builder(env)
            .map_err(ort_err)
            .and_then(|b| b.with_optimization_level(GraphOptimizationLevel::All).map_err(ort_err))
            .and_then(|b| b.with_intra_threads(cfg.intra_threads).map_err(ort_err))
            .and_then(|b| b.with_inter_threads(1).map_err(ort_err))
            .and_then(|b| b.with_intra_op_spinning(false).map_err(ort_err))
            .map_err(|m| SegmentError::Run(format!("cannot configure the session: {m}")))?
            .commit_from_file(path)
            .map_err(|e| invalid(e.to_string()))?;

        let (w, h) = (cfg.input_width, cfg.input_height);
        if session.inputs().len() != 1 || session.outputs().len() != 1 {
            return Err(mismatch(format!(
                "it has {} inputs and {} outputs, the config expects one input `{}` and one output `{}`",
                session.inputs().len(),
                session.outputs().len(),
                cfg.input_name,
                cfg.output_name
            )));
        }
        let i = &session.inputs()[0];
        check_port("input", i.name(), i.dtype(), &cfg.input_name, w, h).map_err(mismatch)?;
        let o = &session.outputs()[0];
        check_port("output", o.name(), o.dtype(), &cfg.output_name, w, h).map_err(mismatch)?;

        let blob_area_gain = match session.metadata().ok().and_then(|m| m.custom(BLOB_AREA_GAIN_KEY)) {
            None => None,
            Some(text) => {
                let (lo, hi) = BLOB_AREA_GAIN_RANGE;
                match text.trim().parse::<f64>() {
                    Ok(g) if (lo..=hi).contains(&g) => Some(g),
                    _ => {
                        return Err(invalid(format!(
                            "its metadata `{BLOB_AREA_GAIN_KEY}` is \"{text}\", expected a number in [{lo}, {hi}]"
                        )))
                    }
                }
            }
        };
        let declared = |key: &str| -> Result<Option<RangeModel>, SegmentError> {
            match session.metadata().ok().and_then(|m| m.custom(key)) {
                None => Ok(None),
                Some(text) => RangeModel::from_metadata_json(&text)
                    .map(Some)
                    .map_err(|why| invalid(format!("its metadata `{key}` is not a valid fitted range model: {why}"))),
            }
        };
        let range_model = declared(RANGE_MODEL_KEY)?;
        let range_model_greenscreen = declared(GREENSCREEN_RANGE_MODEL_KEY)?;

        let shape = [1usize, 1, h, w];
        let alloc = Allocator::default();
        let input = Tensor::<f32>::new(&alloc, shape).map_err(|e| SegmentError::Run(e.to_string()))?;
        let output = Tensor::<f32>::new(&alloc, shape).map_err(|e| SegmentError::Run(e.to_string()))?;
        let run_options = RunOptions::new().map_err(|e| SegmentError::Run(e.to_string()))?.with_outputs(
            OutputSelector::no_default().with(cfg.output_name.clone()).preallocate(cfg.output_name.clone(), output),
        );
        let mut seg = Self {
            session,
            input,
            run_options,
            output_name: cfg.output_name.clone(),
            width: w,
            height: h,
            blob_area_gain,
            range_model,
            range_model_greenscreen,
        };
        // One warm-up run: ONNX Runtime plans its memory on the first run, and the shape of what
        // the model really produces is checked here, not on the first flight frame.
        let zeros = vec![0.0f32; w * h];
        let mut heat = vec![0.0f32; w * h];
        seg.segment(&zeros, &mut heat).map_err(|e| mismatch(format!("a trial run failed: {e}")))?;
        Ok(seg)
    }
}

impl Segmenter for OrtSegmenter {
    fn input_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn blob_area_gain(&self) -> Option<f64> {
        self.blob_area_gain
    }

    fn range_model(&self) -> Option<RangeModel> {
        self.range_model
    }

    fn range_model_greenscreen(&self) -> Option<RangeModel> {
        self.range_model_greenscreen
    }

    fn segment(&mut self, input: &[f32], heatmap: &mut [f32]) -> Result<(), SegmentError> {
        let n = self.width * self.height;
        if input.len() != n || heatmap.len() != n {
            return Err(SegmentError::Run(format!(
                "buffers of {} and {} values, the model needs {n}",
                input.len(),
                heatmap.len()
            )));
        }
        self.input.extract_tensor_mut().1.copy_from_slice(input);
        let outputs = self
            .session
            .run_with_options(ort::inputs![&self.input], &self.run_options)
            .map_err(|e| SegmentError::Run(e.to_string()))?;
        let value = outputs
            .get(&self.output_name)
            .ok_or_else(|| SegmentError::Run(format!("no output `{}`", self.output_name)))?;
        let (_, data) = value.try_extract_tensor::<f32>().map_err(|e| SegmentError::Run(e.to_string()))?;
        if data.len() != n {
            return Err(SegmentError::Run(format!("the model produced {} values, expected {n}", data.len())));
        }
        heatmap.copy_from_slice(data);
        Ok(())
    }
}

/// A segmenter that returns a heatmap computed by a closure from the input; for tests of the
/// stages after segmentation (not of ONNX Runtime).
pub struct FnSegmenter<F: FnMut(&[f32], &mut [f32]) + Send> {
    pub width: usize,
    pub height: usize,
    pub f: F,
}

impl<F: FnMut(&[f32], &mut [f32]) + Send> Segmenter for FnSegmenter<F> {
    fn input_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
    fn segment(&mut self, input: &[f32], heatmap: &mut [f32]) -> Result<(), SegmentError> {
        (self.f)(input, heatmap);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"x").unwrap();
    }

    #[test]
    fn search_order_config_then_env_then_venv() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("repo");
        let venv = root.join(".venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.21.0");
        touch(&venv);
        let newer = root.join(".venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.22.1");
        touch(&newer);
        let cfg = d.path().join("cfg/libonnxruntime.so.1");
        touch(&cfg);
        let env = d.path().join("env/libonnxruntime.so.1");
        touch(&env);
        let roots = vec![root.clone()];
        assert_eq!(
            find_onnxruntime_with(Some(&cfg), Some(env.clone()), &roots).unwrap(),
            (cfg.clone(), LibrarySource::Config)
        );
        assert_eq!(find_onnxruntime_with(None, Some(env.clone()), &roots).unwrap(), (env.clone(), LibrarySource::Env));
        assert_eq!(find_onnxruntime_with(None, None, &roots).unwrap(), (newer, LibrarySource::Venv));
        assert_eq!(find_onnxruntime_with(None, Some(PathBuf::new()), &roots).unwrap().1, LibrarySource::Venv);
    }

    #[test]
    fn debian_versioned_names_are_found_newest_first() {
        let d = tempfile::tempdir().unwrap();
        assert_eq!(versioned_library(d.path()), None);
        for n in [
            "libonnxruntime.so.1.9.0",
            "libonnxruntime.so.1.21",
            "libonnxruntime.so.1.21.0",
            "libonnxruntime.so.1.21.0.dbg-x",
            "libonnxruntime_providers_shared.so",
        ] {
            touch(&d.path().join(n));
        }
        assert_eq!(versioned_library(d.path()), Some(d.path().join("libonnxruntime.so.1.21.0")));
        assert_eq!(versioned_library(&d.path().join("missing")), None);
    }

    #[test]
    fn a_wrong_explicit_path_is_an_error_not_a_fall_through() {
        let d = tempfile::tempdir().unwrap();
        let missing = d.path().join("nope.so");
        let e = find_onnxruntime_with(Some(&missing), None, &[]).unwrap_err().to_string();
        assert!(e.contains("inference.onnxruntime_library") && e.contains("nope.so"), "{e}");
        let e = find_onnxruntime_with(None, Some(missing.clone()), &[]).unwrap_err().to_string();
        assert!(e.contains("ORT_DYLIB_PATH"), "{e}");
    }

    #[test]
    fn nothing_found_says_how_to_install() {
        if system_library().is_some() {
            eprintln!("skipped: this machine has a system libonnxruntime.so.1");
            return;
        }
        let d = tempfile::tempdir().unwrap();
        let e = find_onnxruntime_with(None, None, &[d.path().to_path_buf()]).unwrap_err().to_string();
        assert!(e.contains("pip install onnxruntime") && e.contains("apt install libonnxruntime1.21"), "{e}");
    }

    #[test]
    fn port_check_names_the_problem() {
        let t = |shape: Vec<i64>| ValueType::Tensor {
            ty: TensorElementType::Float32,
            shape: ort::value::Shape::new(shape),
            dimension_symbols: ort::value::SymbolicDimensions::empty(4),
        };
        assert!(check_port("input", "frame", &t(vec![1, 1, 72, 96]), "frame", 96, 72).is_ok());
        assert!(check_port("input", "frame", &t(vec![-1, 1, -1, -1]), "frame", 96, 72).is_ok());
        let e = check_port("input", "frame", &t(vec![1, 1, 48, 64]), "frame", 96, 72).unwrap_err();
        assert!(e.contains("[1, 1, 48, 64]") && e.contains("[1, 1, 72, 96]"), "{e}");
        let e = check_port("output", "out", &t(vec![1, 1, 72, 96]), "heatmap", 96, 72).unwrap_err();
        assert!(e.contains("`out`") && e.contains("heatmap"), "{e}");
    }
}
