//! Frames and the resize to the model input.
//!
//! A frame is 8-bit luma of any size with the source's timestamp in seconds (a V4L2 timestamp,
//! or frame index / frame rate for a recording). The core never reads the wall clock: `dt` for
//! the filter comes from these timestamps, which keeps a replay bit-for-bit repeatable.
//!
//! A frame may also carry the follower's roll and pitch when it was taken
//! ([`FrameRef::with_attitude`]): the core then de-rotates the camera measurement into the
//! level, yaw-only body frame before its filter (see `crate::pipeline`). It travels with the
//! frame, like the timestamp, so that the flight recorder can store it next to the frame and a
//! replay feeds the core the same attitude the flight did.
//!
//! [`AreaResizer`] maps the whole frame (full field of view, no crop) onto the model's input
//! grid. Down (a camera's 640x480 or 320x240 to 96x72) it averages areas: each output pixel is
//! the mean of the source area it covers, with fractional weights at the edges, so it works for
//! any ratio, as the training pipeline's `cv2.INTER_AREA`. Up, along an axis where the source
//! has fewer pixels than the model input (the authors' 64x48 webcam clip), it interpolates
//! linearly, as `cv2.INTER_LINEAR` brings the training pipeline's small captures back up and
//! `followerml label eval` resizes that clip: area averaging there made blocks with hard edges
//! that the Python evaluation never showed the models (on the clip's 167 labelled frames the
//! campaign2 checkpoints at 2.95 M passes steered by the quadcopter on 122 and 106 frames with
//! those blocks, 146 and 146 without). The weight tables are built when the source size changes
//! and reused for every frame after that (no allocation per frame). Same size is an exact copy
//! (`v / 255`), which keeps the Rust/Python parity exact.

/// A borrowed frame of 8-bit luma. Pixel (x, y) is `data[y * row_stride + x * pixel_step]`:
/// packed luma (`FrameRef::new`: step 1, rows of `width` bytes), or a view of a camera's buffer
/// as the driver filled it (`FrameRef::strided`: padded rows, or YUYV's Y bytes at step 2), so
/// that the resize to the model input reads the driver's buffer once and no copy is made.
#[derive(Debug, Clone, Copy)]
pub struct FrameRef<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    /// Bytes from the start of one row to the start of the next (>= width * pixel_step).
    row_stride: usize,
    /// Bytes from one pixel to the next in a row: 1 (luma) or 2 (YUYV, Y0 U Y1 V).
    pixel_step: usize,
    /// Source timestamp, seconds.
    t_s: f64,
    /// Frame number from the source (0-based, counts frames delivered).
    index: u64,
    /// The follower's [roll, pitch] (rad) when the frame was taken, if known.
    attitude_rad: Option<[f64; 2]>,
}

/// Why a frame was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("frame size {width}x{height} is empty")]
    Empty { width: usize, height: usize },
    #[error("frame buffer holds {got} bytes, {width}x{height} needs {need}")]
    Length { width: usize, height: usize, need: usize, got: usize },
    #[error("frame layout: pixel step {pixel_step} (1 or 2) with rows of {row_stride} bytes for width {width}")]
    Layout { width: usize, row_stride: usize, pixel_step: usize },
    #[error("frame timestamp {0} is not finite")]
    Timestamp(f64),
}

impl<'a> FrameRef<'a> {
    /// Packed luma, `width * height` bytes, row-major, no padding. Checks that the buffer
    /// matches the size and that the timestamp is finite.
    pub fn new(luma: &'a [u8], width: usize, height: usize, t_s: f64, index: u64) -> Result<Self, FrameError> {
        let need = width.checked_mul(height).ok_or(FrameError::Empty { width, height })?;
        // An empty size passes here (0 bytes for 0 pixels) and is refused by `strided`.
        if luma.len() != need {
            return Err(FrameError::Length { width, height, need, got: luma.len() });
        }
        Self::strided(luma, width, height, width, 1, t_s, index)
    }

    /// A view of luma inside a larger layout: rows `row_stride` bytes apart, pixels
    /// `pixel_step` bytes apart within a row (1: GREY, 2: the Y bytes of YUYV). `data` must
    /// hold every row's `width * pixel_step` bytes (the last row needs no padding after it).
    pub fn strided(
        data: &'a [u8],
        width: usize,
        height: usize,
        row_stride: usize,
        pixel_step: usize,
        t_s: f64,
        index: u64,
    ) -> Result<Self, FrameError> {
        if width == 0 || height == 0 {
            return Err(FrameError::Empty { width, height });
        }
        let row = width.checked_mul(pixel_step).ok_or(FrameError::Empty { width, height })?;
        if !(1..=2).contains(&pixel_step) || row_stride < row {
            return Err(FrameError::Layout { width, row_stride, pixel_step });
        }
        let need = row_stride
            .checked_mul(height - 1)
            .and_then(|b| b.checked_add(row))
            .ok_or(FrameError::Empty { width, height })?;
        if data.len() < need {
            return Err(FrameError::Length { width, height, need, got: data.len() });
        }
        if !t_s.is_finite() {
            return Err(FrameError::Timestamp(t_s));
        }
        Ok(Self { data, width, height, row_stride, pixel_step, t_s, index, attitude_rad: None })
    }

    /// The same frame with the follower's [roll, pitch] (rad, the autopilot's ATTITUDE
    /// convention) when it was taken; `None` for unknown. The core ignores a non-finite pair.
    pub fn with_attitude(self, attitude_rad: Option<[f64; 2]>) -> Self {
        Self { attitude_rad, ..self }
    }

    /// The luma as packed bytes (`width * height`, row-major) when that is how it is laid out;
    /// `None` for a strided view (see [`FrameRef::packed_into`]).
    pub fn packed(&self) -> Option<&'a [u8]> {
        (self.pixel_step == 1 && self.row_stride == self.width).then(|| &self.data[..self.width * self.height])
    }

    /// The luma as packed bytes: the frame's own when packed, else copied into `scratch`
    /// ([`FrameRef::copy_luma_into`]).
    pub fn packed_into<'s>(&self, scratch: &'s mut Vec<u8>) -> &'s [u8]
    where
        'a: 's,
    {
        if let Some(p) = self.packed() {
            return p;
        }
        self.copy_luma_into(scratch);
        scratch
    }

    /// The luma copied into `out` as packed bytes (`out` is resized to `width * height`): the
    /// camera conversions to packed luma (`crate::camera::convert`) are this on a view.
    pub fn copy_luma_into(&self, out: &mut Vec<u8>) {
        out.resize(self.width * self.height, 0);
        for (y, dst) in out.chunks_exact_mut(self.width).enumerate() {
            let row = self.row_bytes(y);
            if self.pixel_step == 1 {
                dst.copy_from_slice(row);
                continue;
            }
            // Fixed-size blocks, so the compiler turns the even-byte gather into vector shuffles
            // (AVX2 here, NEON on the drone): about half the time of the per-pixel loop at 640x480.
            let mut luma = dst.chunks_exact_mut(32);
            let mut pairs = row.chunks_exact(64);
            for (d, p) in (&mut luma).zip(&mut pairs) {
                for i in 0..32 {
                    d[i] = p[2 * i];
                }
            }
            for (d, pair) in luma.into_remainder().iter_mut().zip(pairs.remainder().chunks_exact(2)) {
                *d = pair[0];
            }
        }
    }

    /// Pixel (x, y); panics outside the frame, as slice indexing does.
    pub fn pixel(&self, x: usize, y: usize) -> u8 {
        assert!(x < self.width && y < self.height, "pixel ({x}, {y}) outside {}x{}", self.width, self.height);
        self.data[y * self.row_stride + x * self.pixel_step]
    }

    /// Row `y`'s `width * pixel_step` bytes (its pixels at every `pixel_step`-th byte).
    fn row_bytes(&self, y: usize) -> &'a [u8] {
        let start = y * self.row_stride;
        &self.data[start..start + self.width * self.pixel_step]
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn t_s(&self) -> f64 {
        self.t_s
    }
    pub fn index(&self) -> u64 {
        self.index
    }
    /// The follower's [roll, pitch] (rad) when the frame was taken, if the source knows it.
    pub fn attitude_rad(&self) -> Option<[f64; 2]> {
        self.attitude_rad
    }
}

/// An owned frame whose buffer is reused from frame to frame by sources.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    pub luma: Vec<u8>,
    pub width: usize,
    pub height: usize,
    pub t_s: f64,
    pub index: u64,
}

impl Frame {
    pub fn as_ref(&self) -> Result<FrameRef<'_>, FrameError> {
        FrameRef::new(&self.luma, self.width, self.height, self.t_s, self.index)
    }
}

/// One axis of the area-averaging map: for each output index, the source range it covers and
/// the weight of each source index (overlap length, in source pixels).
#[derive(Debug, Clone, Default)]
struct AxisMap {
    /// For output `o`: `taps[spans[o].0 .. spans[o].0 + spans[o].2]` are the weights of source
    /// pixels `spans[o].1 ..`.
    spans: Vec<(usize, usize, usize)>,
    taps: Vec<f32>,
    /// Source pixels per output pixel.
    scale: f64,
}

impl AxisMap {
    fn new(src: usize, dst: usize) -> Self {
        if dst > src {
            return Self::bilinear(src, dst);
        }
        let scale = src as f64 / dst as f64;
        let mut spans = Vec::with_capacity(dst);
        let mut taps = Vec::new();
        for o in 0..dst {
            let a = o as f64 * scale;
            let b = (o + 1) as f64 * scale;
            let first = a.floor() as usize;
            let last = ((b.ceil() as usize).min(src)).max(first + 1);
            let start = taps.len();
            for s in first..last {
                let w = (b.min((s + 1) as f64) - a.max(s as f64)).max(0.0);
                taps.push(w as f32);
            }
            spans.push((start, first, last - first));
        }
        Self { spans, taps, scale }
    }

    /// The upscaling map: linear interpolation between the two source pixels nearest output
    /// `o`'s centre, at source position `(o + 0.5) * scale - 0.5` clamped to the first and last
    /// pixel (the convention of OpenCV's `INTER_LINEAR`, which the training pipeline's camera
    /// looks use to bring a small capture back to the model input). Area averaging an upscale
    /// instead copies each source pixel into blocks with hard steps between them, and on the
    /// authors' 64x48 webcam clip the campaign checkpoints fired on those edges (issue 12; see
    /// `AreaResizer`). The taps sum to `scale`, like the area map's, so the passes are the same.
    fn bilinear(src: usize, dst: usize) -> Self {
        let scale = src as f64 / dst as f64;
        let mut spans = Vec::with_capacity(dst);
        let mut taps = Vec::with_capacity(2 * dst);
        for o in 0..dst {
            let x = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let first = (x.floor() as usize).min(src - 1);
            let frac = if first + 1 < src { x - first as f64 } else { 0.0 };
            let start = taps.len();
            taps.push(((1.0 - frac) * scale) as f32);
            if frac > 0.0 {
                taps.push((frac * scale) as f32);
            }
            spans.push((start, first, taps.len() - start));
        }
        Self { spans, taps, scale }
    }

    /// The taps as whole multiples of `1 / q`, for the smallest `q` up to 16 that makes every
    /// tap whole (640 -> 96 and 480 -> 72 are in thirds), or `None` for a ratio with no such `q`.
    fn whole_taps(&self) -> Option<(u32, Vec<u16>)> {
        (1..=16u32).find_map(|q| {
            let whole: Option<Vec<u16>> = self
                .taps
                .iter()
                .map(|&t| {
                    let v = t as f64 * q as f64;
                    ((v - v.round()).abs() < 1e-5).then_some(v.round() as u16)
                })
                .collect();
            whole.map(|w| (q, w))
        })
    }
}

/// The resize in whole numbers, for source sizes whose weights are all multiples of `1 / q`
/// on both axes (the camera's 640x480, 320x240 and 1280x720 to 96x72 are in thirds): the sums
/// are exact, and each output is one rounding of `sum * norm`. The vertical sums of 16 pixels
/// fit one AVX2 register of u16 (16 at a time, against 8 f32), and the horizontal pass becomes
/// multiply-adds of 16-tap windows: together about a third of the time of the f32 passes.
#[derive(Debug, Clone)]
struct WholeMap {
    /// Vertical taps (multiples of `1 / qy`), indexed like `AxisMap::taps`.
    y_taps: Vec<u16>,
    /// For output column `o`: its 16-tap window of horizontal weights (multiples of `1 / qx`),
    /// starting at source column `x.spans[o].1`, zero past the span.
    x_windows: Vec<[i16; WINDOW]>,
    /// `1 / (qx * qy * scale_x * scale_y * 255)`.
    norm: f32,
    /// Vertical pass result: out_h rows of `src_w + WINDOW` sums (the tail stays zero, so a
    /// window may run past the last column).
    rows: Vec<u16>,
}

/// Taps per horizontal window: one AVX2 register of i16.
const WINDOW: usize = 16;

impl WholeMap {
    /// `None` where the sums could overflow (a vertical sum must fit i16, a whole sum the 24
    /// bits an f32 holds exactly), a span is wider than a window, or a tap is not whole.
    fn new(x: &AxisMap, y: &AxisMap, src_w: usize, out_h: usize) -> Option<Self> {
        let ((qx, x_taps), (qy, y_taps)) = (x.whole_taps()?, y.whole_taps()?);
        let most = |m: &AxisMap, taps: &[u16]| {
            m.spans.iter().map(|&(s, _, n)| taps[s..s + n].iter().map(|&t| t as u32).sum::<u32>()).max().unwrap_or(0)
        };
        let (most_x, most_y) = (most(x, &x_taps), most(y, &y_taps));
        if most_y * 255 > i16::MAX as u32 || most_x * most_y * 255 >= 1 << 24 {
            return None;
        }
        let mut x_windows = Vec::with_capacity(x.spans.len());
        for &(start, _, n) in &x.spans {
            if n > WINDOW {
                return None;
            }
            let mut win = [0i16; WINDOW];
            for (w, &t) in win.iter_mut().zip(&x_taps[start..start + n]) {
                *w = t as i16;
            }
            x_windows.push(win);
        }
        let norm = (1.0 / (qx as f64 * qy as f64 * x.scale * y.scale * 255.0)) as f32;
        Some(Self { y_taps, x_windows, norm, rows: vec![0; out_h * (src_w + WINDOW)] })
    }
}

/// Resize from any luma size to a fixed output size, output in [0, 1]: area averaging along an
/// axis that shrinks or keeps its size, linear interpolation along one that grows.
#[derive(Debug, Clone)]
pub struct AreaResizer {
    out_w: usize,
    out_h: usize,
    src_w: usize,
    src_h: usize,
    x: AxisMap,
    y: AxisMap,
    /// Vertical pass result: out_h rows of src_w values.
    rows: Vec<f32>,
    /// The exact whole-number passes, where this source size allows them.
    whole: Option<WholeMap>,
}

impl AreaResizer {
    pub fn new(out_w: usize, out_h: usize) -> Self {
        Self {
            out_w,
            out_h,
            src_w: 0,
            src_h: 0,
            x: AxisMap::default(),
            y: AxisMap::default(),
            rows: Vec::new(),
            whole: None,
        }
    }

    pub fn out_size(&self) -> (usize, usize) {
        (self.out_w, self.out_h)
    }

    fn prepare(&mut self, w: usize, h: usize) {
        if (w, h) != (self.src_w, self.src_h) {
            self.src_w = w;
            self.src_h = h;
            self.x = AxisMap::new(w, self.out_w);
            self.y = AxisMap::new(h, self.out_h);
            self.whole = WholeMap::new(&self.x, &self.y, w, self.out_h);
            self.rows = if self.whole.is_some() { Vec::new() } else { vec![0.0; self.out_h * w] };
        }
    }

    /// Resizes `frame` into `out` (`out_w * out_h` values, luma / 255).
    pub fn resize(&mut self, frame: &FrameRef<'_>, out: &mut [f32]) {
        assert_eq!(out.len(), self.out_w * self.out_h, "output buffer size");
        let (w, h) = (frame.width(), frame.height());
        if (w, h) == (self.out_w, self.out_h) {
            // Exact: the same f32 division Python does for `frame / 255`.
            for (y, dst) in out.chunks_exact_mut(w).enumerate() {
                let row = frame.row_bytes(y);
                for (o, &p) in dst.iter_mut().zip(row.iter().step_by(frame.pixel_step)) {
                    *o = p as f32 / 255.0;
                }
            }
            return;
        }
        self.prepare(w, h);
        if let Some(whole) = &mut self.whole {
            run_passes(WholePasses { x: &self.x, y: &self.y, map: whole, src: frame, out_w: self.out_w, out });
            return;
        }
        let norm = (1.0 / (self.x.scale * self.y.scale * 255.0)) as f32;
        run_passes(Passes { x: &self.x, y: &self.y, rows: &mut self.rows, src: frame, out_w: self.out_w, norm, out });
    }
}

/// The two passes of one resize, apart from the resizer so that they can be compiled twice:
/// for the build's baseline CPU and, on x86-64, with AVX2 chosen at run time (the release build
/// targets plain x86-64, SSE2, where the vertical pass took 88 us at 640x480). No FMA: each
/// product and sum is rounded as in the baseline build, so both give the same bits.
struct Passes<'a> {
    x: &'a AxisMap,
    y: &'a AxisMap,
    rows: &'a mut [f32],
    src: &'a FrameRef<'a>,
    out_w: usize,
    norm: f32,
    out: &'a mut [f32],
}

/// The two passes of a resize, compiled twice by [`run_passes`].
trait TwoPasses: Sized {
    /// With `AVX2` only where the CPU has it (see [`add_yuyv_row`]).
    fn passes<const AVX2: bool>(self);
}

/// Runs `p` compiled with AVX2 where the CPU has it, for the build's baseline CPU otherwise.
fn run_passes<P: TwoPasses>(p: P) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        unsafe { run_passes_avx2(p) };
        return;
    }
    p.passes::<false>();
}

/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_passes_avx2<P: TwoPasses>(p: P) {
    p.passes::<true>();
}

impl TwoPasses for Passes<'_> {
    #[inline(always)]
    fn passes<const AVX2: bool>(self) {
        let Passes { x, y, rows, src, out_w, norm, out } = self;
        let w = src.width();
        // Vertical pass first: whole source rows, contiguous, which the compiler vectorises;
        // it leaves out_h rows of src_w sums. Then the horizontal pass on those few rows.
        for (oy, &(start, first, n)) in y.spans.iter().enumerate() {
            let acc = &mut rows[oy * w..(oy + 1) * w];
            acc.fill(0.0);
            for (k, &wt) in y.taps[start..start + n].iter().enumerate() {
                let r = src.row_bytes(first + k);
                if src.pixel_step == 1 {
                    for (a, &p) in acc.iter_mut().zip(r) {
                        *a += wt * p as f32;
                    }
                } else {
                    add_yuyv_row::<AVX2>(acc, r, wt);
                }
            }
        }
        for (row, dst) in rows.chunks_exact(w).zip(out.chunks_exact_mut(out_w)) {
            for (d, &(start, first, n)) in dst.iter_mut().zip(&x.spans) {
                let taps = &x.taps[start..start + n];
                let px = &row[first..first + n];
                let mut acc = 0.0f32;
                for (wt, &v) in taps.iter().zip(px) {
                    acc += wt * v;
                }
                *d = acc * norm;
            }
        }
    }
}

/// `acc[i] += wt * Y_i` over one YUYV row (`r` holds `2 * acc.len()` bytes, Y at the even
/// ones), each product and sum rounded as in the packed rows' loop, so both give the same bits.
/// The plain loop is what LLVM turns into de-interleaving loads on ARM (NEON `vld2`); on x86-64
/// it became a byte gather about 100 us slower per 640x480 frame than the packed rows (the
/// 16-bit form of the same loop was slower still), hence the AVX2 path, which widens each
/// Y-chroma pair as one 16-bit lane and masks the chroma off.
#[inline(always)]
fn add_yuyv_row<const AVX2: bool>(acc: &mut [f32], r: &[u8], wt: f32) {
    assert_eq!(r.len(), 2 * acc.len(), "a YUYV row");
    #[cfg(target_arch = "x86_64")]
    let done = if AVX2 {
        // SAFETY: AVX2 is only asked for from `run_passes_avx2`, after the CPU check; the
        // loads and stores stay inside `acc` and `r` (8 outputs from 16 bytes per block).
        unsafe {
            use std::arch::x86_64::*;
            let w = _mm256_set1_ps(wt);
            let low_byte = _mm256_set1_epi32(0xFF);
            for b in 0..acc.len() / 8 {
                let pairs = _mm_loadu_si128(r.as_ptr().add(16 * b) as *const __m128i);
                let y = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_cvtepu16_epi32(pairs), low_byte));
                let a = acc.as_mut_ptr().add(8 * b);
                _mm256_storeu_ps(a, _mm256_add_ps(_mm256_loadu_ps(a), _mm256_mul_ps(w, y)));
            }
        }
        acc.len() / 8 * 8
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    // The rest (all of it without AVX2).
    for (a, p) in acc[done..].iter_mut().zip(r[2 * done..].chunks_exact(2)) {
        *a += wt * p[0] as f32;
    }
}

/// The passes of one whole-number resize ([`WholeMap`]), compiled for the baseline CPU and,
/// on x86-64, with AVX2 chosen at run time; the sums are whole, so both give the same bits.
struct WholePasses<'a> {
    x: &'a AxisMap,
    y: &'a AxisMap,
    map: &'a mut WholeMap,
    src: &'a FrameRef<'a>,
    out_w: usize,
    out: &'a mut [f32],
}

impl TwoPasses for WholePasses<'_> {
    #[inline(always)]
    fn passes<const AVX2: bool>(self) {
        let WholePasses { x, y, map, src, out_w, out } = self;
        let w = src.width();
        let stride = w + WINDOW;
        for (oy, &(start, first, n)) in y.spans.iter().enumerate() {
            let acc = &mut map.rows[oy * stride..oy * stride + w];
            acc.fill(0);
            for (k, &wt) in map.y_taps[start..start + n].iter().enumerate() {
                let r = src.row_bytes(first + k);
                if src.pixel_step == 1 {
                    for (a, &p) in acc.iter_mut().zip(r) {
                        *a += wt * p as u16;
                    }
                } else {
                    add_yuyv_row_whole::<AVX2>(acc, r, wt);
                }
            }
        }
        let norm = map.norm;
        for (row, dst) in map.rows.chunks_exact(stride).zip(out.chunks_exact_mut(out_w)) {
            #[cfg(target_arch = "x86_64")]
            let done = if AVX2 {
                // SAFETY: AVX2 is only asked for from `run_passes_avx2`, after the CPU check. Each
                // window reads 16 sums from its span's first column, inside `row` (a row has
                // `WINDOW` zeros after its last column); the stores are inside `dst`.
                unsafe { windows_avx2(row, &x.spans, &map.x_windows, norm, dst) }
            } else {
                0
            };
            #[cfg(not(target_arch = "x86_64"))]
            let done = 0;
            for ((d, &(_, first, _)), win) in dst.iter_mut().zip(&x.spans).zip(&map.x_windows).skip(done) {
                let sum: u32 = win.iter().zip(&row[first..first + WINDOW]).map(|(&t, &v)| t as u32 * v as u32).sum();
                *d = sum as f32 * norm;
            }
        }
    }
}

/// `acc[i] += wt * Y_i` over one YUYV row (`r` holds `2 * acc.len()` bytes, Y at the even
/// ones), in whole numbers; with AVX2, 16 pixels at a time (chroma masked off each 16-bit pair).
#[inline(always)]
fn add_yuyv_row_whole<const AVX2: bool>(acc: &mut [u16], r: &[u8], wt: u16) {
    assert_eq!(r.len(), 2 * acc.len(), "a YUYV row");
    #[cfg(target_arch = "x86_64")]
    let done = if AVX2 {
        // SAFETY: AVX2 is only asked for from `run_passes_avx2`, after the CPU check; the
        // loads and stores stay inside `acc` and `r` (16 outputs from 32 bytes per block).
        unsafe {
            use std::arch::x86_64::*;
            let w = _mm256_set1_epi16(wt as i16);
            let low_byte = _mm256_set1_epi16(0xFF);
            for b in 0..acc.len() / 16 {
                let pairs = _mm256_loadu_si256(r.as_ptr().add(32 * b) as *const __m256i);
                let y = _mm256_mullo_epi16(_mm256_and_si256(pairs, low_byte), w);
                let a = acc.as_mut_ptr().add(16 * b) as *mut __m256i;
                _mm256_storeu_si256(a, _mm256_add_epi16(_mm256_loadu_si256(a), y));
            }
        }
        acc.len() / 16 * 16
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    for (a, p) in acc[done..].iter_mut().zip(r[2 * done..].chunks_exact(2)) {
        *a += wt * p[0] as u16;
    }
}

/// The horizontal pass of one row of vertical sums, 8 outputs at a time: each output is one
/// 16-lane multiply-add of its window, and the eight results are summed across lanes together.
/// Returns how many outputs it wrote (a multiple of 8; the caller does the rest).
///
/// # Safety
/// AVX2 must be present; `row` must hold `WINDOW` values from every span's first column.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn windows_avx2(
    row: &[u16],
    spans: &[(usize, usize, usize)],
    windows: &[[i16; WINDOW]],
    norm: f32,
    dst: &mut [f32],
) -> usize {
    use std::arch::x86_64::*;
    let blocks = dst.len() / 8;
    let scale = _mm256_set1_ps(norm);
    for b in 0..blocks {
        let mut v = [_mm256_setzero_si256(); 8];
        for (j, vj) in v.iter_mut().enumerate() {
            let o = 8 * b + j;
            let first = spans[o].1;
            debug_assert!(first + WINDOW <= row.len());
            let sums = _mm256_loadu_si256(row.as_ptr().add(first) as *const __m256i);
            let win = _mm256_loadu_si256(windows[o].as_ptr() as *const __m256i);
            *vj = _mm256_madd_epi16(sums, win);
        }
        let t0 = _mm256_hadd_epi32(v[0], v[1]);
        let t1 = _mm256_hadd_epi32(v[2], v[3]);
        let t2 = _mm256_hadd_epi32(v[4], v[5]);
        let t3 = _mm256_hadd_epi32(v[6], v[7]);
        let u0 = _mm256_hadd_epi32(t0, t1);
        let u1 = _mm256_hadd_epi32(t2, t3);
        let total = _mm256_add_epi32(_mm256_permute2x128_si256(u0, u1, 0x20), _mm256_permute2x128_si256(u0, u1, 0x31));
        _mm256_storeu_ps(dst.as_mut_ptr().add(8 * b), _mm256_mul_ps(_mm256_cvtepi32_ps(total), scale));
    }
    blocks * 8
}

/// Converts a model-input image in [0, 1] back to 8-bit luma (rounded, clamped).
pub fn to_luma8(input: &[f32], out: &mut [u8]) {
    for (o, &v) in out.iter_mut().zip(input) {
        *o = unit_to_luma8(v);
    }
}

/// `(v * 255).round().clamp(0, 255) as u8`, bit for bit (NaN gives 0), without `f32::round`:
/// on the x86-64 baseline (no SSE4.1) that is a call to libm's `roundf` per pixel (the
/// recorder's step took 32-33 us with it, 25 us without, side by side). Clamping before
/// rounding gives the same bytes, and the fraction `x - whole` is exact.
#[inline]
pub fn unit_to_luma8(v: f32) -> u8 {
    // `max` first: it takes 0 for NaN (`clamp` would keep the NaN).
    #[allow(clippy::manual_clamp)]
    let x = (v * 255.0).max(0.0).min(255.0);
    // SAFETY: x is finite and in [0, 255], so the truncation is defined; unlike `as`, it has no
    // saturation checks, so a loop of it vectorises (the recorder's 96x72 frame: 10.8 us with
    // `as`, scalar).
    let whole = unsafe { x.to_int_unchecked::<i32>() };
    (whole + i32::from(x - whole as f32 >= 0.5)) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resize(w: usize, h: usize, luma: &[u8], ow: usize, oh: usize) -> Vec<f32> {
        let f = FrameRef::new(luma, w, h, 0.0, 0).unwrap();
        let mut r = AreaResizer::new(ow, oh);
        let mut out = vec![0.0; ow * oh];
        r.resize(&f, &mut out);
        out
    }

    #[test]
    fn frame_ref_checks_its_buffer() {
        assert!(matches!(FrameRef::new(&[0; 5], 2, 3, 0.0, 0), Err(FrameError::Length { need: 6, .. })));
        assert!(matches!(FrameRef::new(&[], 0, 3, 0.0, 0), Err(FrameError::Empty { .. })));
        assert!(matches!(FrameRef::new(&[0; 6], 2, 3, f64::NAN, 0), Err(FrameError::Timestamp(_))));
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_passes_give_the_baseline_bits() {
        if !std::is_x86_feature_detected!("avx2") {
            return; // nothing to compare on this CPU: the baseline passes are the only ones
        }
        let (w, h, ow, oh) = (640, 480, 96, 72);
        let luma: Vec<u8> = (0..w * h).map(|i| ((i * 2654435761usize) >> 13) as u8).collect();
        let (x, y) = (AxisMap::new(w, ow), AxisMap::new(h, oh));
        let norm = (1.0 / (x.scale * y.scale * 255.0)) as f32;
        let frame = FrameRef::new(&luma, w, h, 0.0, 0).unwrap();
        let yuyv: Vec<u8> = luma.iter().flat_map(|&p| [p, 77]).collect();
        let yuyv_frame = FrameRef::strided(&yuyv, w, h, 2 * w, 2, 0.0, 0).unwrap();
        let run = |avx2: bool, src: &FrameRef<'_>| {
            let (mut rows, mut out) = (vec![0.0; oh * w], vec![0.0; ow * oh]);
            let passes = Passes { x: &x, y: &y, rows: &mut rows, src, out_w: ow, norm, out: &mut out };
            if avx2 {
                // SAFETY: AVX2 is present, checked above.
                unsafe { run_passes_avx2(passes) }
            } else {
                passes.passes::<false>()
            }
            out
        };
        let (base, avx2) = (run(false, &frame), run(true, &frame));
        assert!(base.iter().zip(&avx2).all(|(a, b)| a.to_bits() == b.to_bits()), "the AVX2 build rounds differently");
        let (base2, avx2_2) = (run(false, &yuyv_frame), run(true, &yuyv_frame));
        assert!(base2.iter().zip(&base).all(|(a, b)| a.to_bits() == b.to_bits()), "YUYV in place differs");
        assert!(avx2_2.iter().zip(&base).all(|(a, b)| a.to_bits() == b.to_bits()), "YUYV in place (AVX2) differs");
        assert!(base.iter().any(|&v| v > 0.1), "a resize of a textured frame");

        // The whole-number passes: the same bits with and without AVX2, packed or YUYV.
        let whole = |avx2: bool, src: &FrameRef<'_>| {
            let mut map = WholeMap::new(&x, &y, w, oh).expect("640x480 -> 96x72 is in thirds");
            let mut out = vec![0.0; ow * oh];
            let passes = WholePasses { x: &x, y: &y, map: &mut map, src, out_w: ow, out: &mut out };
            if avx2 {
                // SAFETY: AVX2 is present, checked above.
                unsafe { run_passes_avx2(passes) }
            } else {
                passes.passes::<false>()
            }
            out
        };
        let plain = whole(false, &frame);
        for (avx2, src, what) in
            [(true, &frame, "AVX2"), (false, &yuyv_frame, "YUYV"), (true, &yuyv_frame, "YUYV AVX2")]
        {
            let got = whole(avx2, src);
            assert!(
                got.iter().zip(&plain).all(|(a, b)| a.to_bits() == b.to_bits()),
                "whole passes, {what}: other bits"
            );
        }
        // And the f32 passes' values, to their rounding.
        let worst = plain.iter().zip(&base).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "whole and f32 passes differ by {worst}");
    }

    #[test]
    fn whole_passes_are_exact_where_the_weights_allow() {
        // Thirds (the camera sizes), halves, and a ratio in 48ths that stays on the f32 passes.
        for (w, h, whole) in [
            (640, 480, true),
            (320, 240, true),
            (1280, 720, true),
            (64, 48, true),
            (192, 144, true),
            (50, 30, false),
            (97, 71, false),
            (1920, 1080, false),
        ] {
            let (x, y) = (AxisMap::new(w, 96), AxisMap::new(h, 72));
            assert_eq!(WholeMap::new(&x, &y, w, 72).is_some(), whole, "{w}x{h}");
        }
        // Against f64 area sums with the exact weights (thirds): one f32 rounding at most.
        let (w, h) = (640, 480);
        let luma: Vec<u8> = (0..w * h).map(|i| ((i * 2654435761usize) >> 7) as u8).collect();
        let out = resize(w, h, &luma, 96, 72);
        let (x, y) = (AxisMap::new(w, 96), AxisMap::new(h, 72));
        let mut worst = 0.0f64;
        for (oy, &(ys, yf, yn)) in y.spans.iter().enumerate() {
            for (ox, &(xs, xf, xn)) in x.spans.iter().enumerate() {
                let mut sum = 0.0f64;
                for j in 0..yn {
                    for i in 0..xn {
                        let t =
                            (y.taps[ys + j] as f64 * 3.0).round() / 3.0 * (x.taps[xs + i] as f64 * 3.0).round() / 3.0;
                        sum += t * luma[(yf + j) * w + xf + i] as f64;
                    }
                }
                let want = sum / (x.scale * y.scale * 255.0);
                worst = worst.max((out[oy * 96 + ox] as f64 - want).abs() / want.max(1e-3));
            }
        }
        assert!(worst <= f32::EPSILON as f64, "relative error {worst}: more than one rounding");
    }

    /// `luma` laid out as a driver fills a buffer: GREY rows padded to `stride` bytes, or YUYV
    /// (chroma bytes made up) with rows of `stride` bytes.
    fn layout(luma: &[u8], w: usize, h: usize, step: usize, stride: usize) -> Vec<u8> {
        let mut out = vec![0xA5u8; stride * (h - 1) + w * step];
        for y in 0..h {
            for x in 0..w {
                out[y * stride + x * step] = luma[y * w + x];
                if step == 2 {
                    out[y * stride + x * step + 1] = (x * 7 + y) as u8;
                }
            }
        }
        out
    }

    #[test]
    fn a_strided_view_resizes_to_the_bits_of_its_packed_luma() {
        // 640x480 YUYV and padded GREY (down), 96x72 (the exact path), 50x30 (a remainder
        // after the 16-pixel blocks) and 64x48 (up).
        for (w, h) in [(640, 480), (96, 72), (50, 30), (64, 48)] {
            let luma: Vec<u8> = (0..w * h).map(|i| ((i * 2654435761usize) >> 11) as u8).collect();
            let want = resize(w, h, &luma, 96, 72);
            for (step, stride) in [(2, 2 * w), (2, 2 * w + 64), (1, w + 8)] {
                let buf = layout(&luma, w, h, step, stride);
                let f = FrameRef::strided(&buf, w, h, stride, step, 0.0, 0).unwrap();
                assert!(f.packed().is_none());
                assert_eq!(f.pixel(w - 1, h - 1), luma[w * h - 1]);
                let mut scratch = Vec::new();
                assert_eq!(f.packed_into(&mut scratch), &luma[..], "{w}x{h} step {step} stride {stride}");
                let mut out = vec![0.0; 96 * 72];
                AreaResizer::new(96, 72).resize(&f, &mut out);
                assert!(
                    out.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{w}x{h} step {step} stride {stride}: not the packed frame's bits"
                );
            }
        }
    }

    #[test]
    fn an_upscale_interpolates_linearly_between_pixel_centres() {
        // The f64 reference of OpenCV's INTER_LINEAR: source position (o + 0.5) * scale - 0.5,
        // clamped to the first and last pixel, on each axis.
        fn axis(src: usize, dst: usize, o: usize) -> (usize, usize, f64) {
            let x = ((o as f64 + 0.5) * src as f64 / dst as f64 - 0.5).clamp(0.0, (src - 1) as f64);
            let i = x.floor() as usize;
            (i, (i + 1).min(src - 1), x - i as f64)
        }
        // 64x48 (the authors' webcam clip, weights in ninths: the whole-number passes) and 50x30
        // (the f32 passes) up to 96x72.
        for (w, h) in [(64, 48), (50, 30)] {
            let luma: Vec<u8> = (0..w * h).map(|i| ((i * 2654435761usize) >> 13) as u8).collect();
            let out = resize(w, h, &luma, 96, 72);
            let mut worst = 0.0f64;
            for oy in 0..72 {
                let (y0, y1, fy) = axis(h, 72, oy);
                for ox in 0..96 {
                    let (x0, x1, fx) = axis(w, 96, ox);
                    let p = |x: usize, y: usize| luma[y * w + x] as f64;
                    let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
                    let bottom = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
                    let want = (top * (1.0 - fy) + bottom * fy) / 255.0;
                    worst = worst.max((out[oy * 96 + ox] as f64 - want).abs());
                }
            }
            assert!(worst < 1e-5, "{w}x{h}: off the bilinear reference by {worst}");
        }
        // A step between two source pixels becomes a ramp, not a block edge: no output copies
        // a source pixel's value across the whole of its footprint.
        let step: Vec<u8> = (0..64 * 48).map(|i| if i % 64 < 32 { 0 } else { 255 }).collect();
        let row: Vec<f32> = resize(64, 48, &step, 96, 72)[..96].to_vec();
        assert_eq!((row[46], row[49]), (0.0, 1.0));
        assert!(
            row[47] > 0.0 && row[47] < row[48] && row[48] < 1.0,
            "the step's two outputs between: {:?}",
            &row[46..50]
        );
        // A uniform frame stays uniform; a downscale is still an area average.
        assert!(resize(64, 48, &[77; 64 * 48], 96, 72).iter().all(|&v| (v - 77.0 / 255.0).abs() < 1e-6));
        let quad: Vec<u8> = (0..192 * 144).map(|i| if (i / 192) % 2 == 0 { 0 } else { 200 }).collect();
        assert!(resize(192, 144, &quad, 96, 72).iter().all(|&v| (v - 100.0 / 255.0).abs() < 1e-6));
    }

    #[test]
    fn a_strided_view_checks_its_layout() {
        let buf = [0u8; 100];
        // 4x3 YUYV needs 2 rows of 10 bytes and a last row of 8.
        assert!(FrameRef::strided(&buf[..28], 4, 3, 10, 2, 0.0, 0).is_ok());
        assert!(matches!(FrameRef::strided(&buf[..27], 4, 3, 10, 2, 0.0, 0), Err(FrameError::Length { need: 28, .. })));
        assert!(matches!(FrameRef::strided(&buf, 4, 3, 7, 2, 0.0, 0), Err(FrameError::Layout { .. })));
        assert!(matches!(FrameRef::strided(&buf, 4, 3, 12, 3, 0.0, 0), Err(FrameError::Layout { .. })));
        assert!(matches!(FrameRef::strided(&buf, 4, 3, 12, 0, 0.0, 0), Err(FrameError::Layout { .. })));
        assert!(matches!(FrameRef::strided(&buf, 0, 3, 12, 1, 0.0, 0), Err(FrameError::Empty { .. })));
        assert!(matches!(FrameRef::strided(&buf, 4, 3, 12, 1, f64::INFINITY, 0), Err(FrameError::Timestamp(_))));
        assert!(matches!(FrameRef::strided(&buf, usize::MAX, 3, 12, 2, 0.0, 0), Err(FrameError::Empty { .. })));
        let packed = FrameRef::new(&buf[..12], 4, 3, 0.0, 0).unwrap();
        assert_eq!(packed.packed().map(<[u8]>::len), Some(12));
    }

    #[test]
    fn unit_to_luma8_is_round_then_clamp() {
        let reference = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
        let mut values = vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, 0.0, 1.0, -1.0, 2.0, f32::MAX];
        for k in 0..=512u32 {
            // Every half step, and the floats either side of it.
            let half = k as f32 * 0.5 / 255.0;
            values.extend([half, f32::from_bits(half.to_bits() + 1), f32::from_bits(half.to_bits().max(1) - 1)]);
        }
        // And a stride through every float bit pattern from -2 to 2.
        let (lo, hi) = (0u32, 0x4000_0000u32);
        values.extend((lo..hi).step_by(4099).flat_map(|b| [f32::from_bits(b), -f32::from_bits(b)]));
        for v in values {
            assert_eq!(unit_to_luma8(v), reference(v), "{v:e} ({:#x})", v.to_bits());
        }
    }

    #[test]
    fn same_size_is_exact_division() {
        let luma: Vec<u8> = (0..=255).collect();
        let out = resize(16, 16, &luma, 16, 16);
        for (o, &p) in out.iter().zip(&luma) {
            assert_eq!(*o, p as f32 / 255.0);
        }
    }

    #[test]
    fn downscale_by_two_averages_blocks() {
        // 4x2 -> 2x1: means of 2x2 blocks.
        let luma = [0u8, 255, 10, 20, 255, 0, 30, 40];
        let out = resize(4, 2, &luma, 2, 1);
        assert!((out[0] - 127.5 / 255.0).abs() < 1e-6);
        assert!((out[1] - 25.0 / 255.0).abs() < 1e-6);
    }

    #[test]
    fn fractional_scales_preserve_the_mean_and_constants() {
        // 64x48 -> 96x72 (the webcam strip), 320x240 -> 96x72 (the authors' video).
        for (w, h) in [(64, 48), (320, 240), (97, 71)] {
            let luma: Vec<u8> = (0..w * h).map(|i| ((i * 37 + i / w * 11) % 256) as u8).collect();
            let out = resize(w, h, &luma, 96, 72);
            let mean_in = luma.iter().map(|&p| p as f64).sum::<f64>() / (w * h) as f64 / 255.0;
            let mean_out = out.iter().map(|&p| p as f64).sum::<f64>() / out.len() as f64;
            assert!((mean_in - mean_out).abs() < 1e-4, "{w}x{h}: {mean_in} vs {mean_out}");
            let flat = vec![200u8; w * h];
            let out = resize(w, h, &flat, 96, 72);
            assert!(out.iter().all(|&v| (v - 200.0 / 255.0).abs() < 1e-5), "{w}x{h} constant");
        }
    }

    #[test]
    fn a_bright_pixel_lands_at_the_matching_place() {
        // One bright pixel at (30, 20) of 320x240 maps to output (9, 6) of 96x72.
        let (w, h) = (320, 240);
        let mut luma = vec![0u8; w * h];
        luma[20 * w + 30] = 255;
        let out = resize(w, h, &luma, 96, 72);
        let (i, _) = out.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        assert_eq!((i % 96, i / 96), (9, 6));
    }

    #[test]
    fn size_change_rebuilds_tables() {
        let mut r = AreaResizer::new(2, 2);
        let mut out = vec![0.0; 4];
        r.resize(&FrameRef::new(&[255; 16], 4, 4, 0.0, 0).unwrap(), &mut out);
        assert!(out.iter().all(|&v| (v - 1.0).abs() < 1e-6));
        r.resize(&FrameRef::new(&[0; 36], 6, 6, 0.0, 1).unwrap(), &mut out);
        assert!(out.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn luma8_round_trip_is_exact() {
        let luma: Vec<u8> = (0..=255).collect();
        let f: Vec<f32> = luma.iter().map(|&p| p as f32 / 255.0).collect();
        let mut back = vec![0u8; 256];
        to_luma8(&f, &mut back);
        assert_eq!(back, luma);
    }
}
