"""``scripts/bench``: the speed figures of issue 7, side by side, in one run, on the same clip.

What is measured (each on ``tests/fixtures/replay_clip.y4m``, one thread unless said):

- (a) bare ONNX Runtime inference, from Rust (``OrtSegmenter::segment``, one call per frame);
- (b) the frame-to-MAVLink-bytes step of ``follower fly``: the next frame from the Y4M source
  (the clip held in memory), ``Pipeline::step``, and ``Link::propose`` (failsafe, MAVLink 2
  ``SET_POSITION_TARGET_LOCAL_NED`` encoding, the UDP write to a stand-in autopilot on
  loopback). Both are ``examples/bench_step.rs``, interleaved batch by batch. Latency p50 / p99
  is per frame, from before the frame is read to after its setpoint bytes are written (wall
  time; the same figure in thread CPU time is shown too, since a loaded machine preempts);
- (c) the authors' style stack in Python: the same ONNX network through OpenCV's DNN module
  (``cv2.dnn.readNetFromONNX``, ``cv2.setNumThreads(1)``), ``cv2.resize`` (INTER_AREA),
  numpy threshold / centroid / area, range from area, a small numpy constant-velocity Kalman
  filter with a Mahalanobis gate, the saturated velocity law, and the setpoint encoded with
  pymavlink and written to a UDP socket: the same work as (b), frame for frame;
- (d) ``camera_step`` (issue 15), the whole per-frame path on a camera: 640x480 buffers made once
  from the clip (upscaled, nearest neighbour; YUYV with neutral chroma, and MJPEG from the
  ``image`` crate's JPEG encoder at quality 80), each through the camera's
  ``LumaConverter::frame`` (YUYV viewed in place), ``Pipeline::step`` (its AreaResizer to the model input first), ``Link::propose`` (encode +
  UDP write) and ``Recorder::step_model_input`` (a real recorder, configured as ``follower fly``
  does, writing into a temporary folder). Also ``examples/bench_step.rs``, interleaved with (a)
  batch by batch; its docstring says what is in it and what is not (the V4L2 ioctls);
- (a') bare OpenCV DNN inference: ``net.forward()`` alone on the clip's model inputs (blobs
  made before the timing), the same network, ``cv2.setNumThreads(1)``, in the Python process
  right after (c): what the runtime alone contributes to c / b;
- the Rust pair (a, b, d) and the Python stack (c, a') run alternately, three times each, and the
  figures are the medians of the three runs: a machine whose load changes slows both alike;
- 1 and 2 ONNX Runtime intra-op threads (a and b);
- multiply-adds: counted from the ONNX graph (Conv: output elements x C_in/group x k x k;
  ConvTranspose: input elements x C_out/group x k x k), divided by the median inference time,
  against the core's FP32 peak: clock (``/proc/cpuinfo``) x SIMD lanes (16 with AVX-512, 8 with
  AVX2) x 2 FMA units, an assumption stated in the output (AMX and VNNI, integer or bf16 only,
  are not counted); a single-thread numpy SGEMM is shown as a measured reference;
- peak RSS of ``follower fly`` on the clip (looped five times on its stdin, recorder on, the
  link ``udpout`` to a loopback port nobody listens on), from ``wait4``'s ``ru_maxrss``.

The last line is
``pipeline/inference=R1 opencv_python/pipeline=R2 p99_us=N rss_mb=M camera_step/inference=R3
camera_step_yuyv/inference=R4``,
with R1 = b / a (goal <= 1.15), R2 = c / b (goal >= 2.5) and R3 = d / a (goal <= 1.25; the worse
of YUYV and MJPEG, both printed above it; MJPEG's decode alone costs more than the inference, so
R4, YUYV alone, the format the follower asks a camera for before MJPEG, is printed beside it),
all on CPU time per frame (on an idle machine wall
time gives the same; on a loaded one only CPU time compares two processes fairly, and the
wall-clock ratios are printed beside them), N the wall-clock p99 latency of (b) in
microseconds, M the peak RSS in MB.

Every figure printed, and the provenance (command line, git commit with ``-dirty``, CPU model,
cores, load average at the start and the end, UTC date, the bench_step example's and the
follower binary's paths and SHA-256, the models' paths and SHA-256), go to
``benches/bench/bench.json`` (``--json PATH`` elsewhere, ``--no-json`` nowhere), along with the
printed lines themselves.

The examples come from ``$FOLLOWER_EXAMPLE_DIR``, else ``$CARGO_TARGET_DIR/release/examples``,
else ``target/release/examples``; the follower binary (peak RSS) from ``$FOLLOWER_BIN``, else
``$CARGO_TARGET_DIR/release/follower`` when ``CARGO_TARGET_DIR`` is set, else
``followerml.flightbin``'s choice.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from . import common
from .common import REPO, pct


# -- (c) the authors' style Python stack -------------------------------------------------------

class Kalman:
    """Constant-velocity filter on the leader's body-frame position (6 states), white-noise
    acceleration, a Mahalanobis gate: the "small Kalman filter" of the authors' stack."""

    def __init__(self, np, accel_std: float, v0_std: float, gate: float) -> None:
        self.np = np
        self.q = accel_std ** 2
        self.v0 = v0_std ** 2
        self.gate = gate
        self.x = None
        self.P = None
        self.t = 0.0

    def step(self, t: float, z, R):
        np = self.np
        if self.x is None:
            if z is None:
                return None
            self.x = np.concatenate([z, np.zeros(3)])
            self.P = np.zeros((6, 6))
            self.P[:3, :3] = R
            self.P[3:, 3:] = np.eye(3) * self.v0
            self.t = t
            return self.x[:3]
        dt = t - self.t
        self.t = t
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        i3 = np.eye(3)
        Q = self.q * np.block([[i3 * dt ** 4 / 4, i3 * dt ** 3 / 2], [i3 * dt ** 3 / 2, i3 * dt ** 2]])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q
        if z is not None:
            S = self.P[:3, :3] + R
            nu = z - self.x[:3]
            d2 = float(nu @ np.linalg.solve(S, nu))
            if d2 <= self.gate:
                K = self.P[:, :3] @ np.linalg.inv(S)
                self.x = self.x + K @ nu
                self.P = self.P - K @ self.P[:3, :]
        return self.x[:3]


def python_stack(model: Path, clip: Path, frames_to_run: int, port: int) -> dict:
    """Runs (c) on ``frames_to_run`` frames of the looped clip; returns per-frame figures (s)."""
    import cv2
    import numpy as np
    from pymavlink.dialects.v20 import common as mav

    cv2.setNumThreads(1)
    cfg = tomllib.loads((REPO / "config" / "follower.toml").read_text())
    W, H = cfg["inference"]["input_width"], cfg["inference"]["input_height"]
    thr = cfg["measure"]["threshold"]
    min_px = cfg["measure"]["min_area_px"]
    max_frac = cfg["measure"]["max_area_frac"]
    # Range from area and the mounting: the binary's forward model (src/localise.rs), through
    # its one Python copy. The model's blob area gain is not applied (1.0): this stack's
    # figures are timings.
    from followerml import forward

    cam = forward.CameraModel.from_config(W, H, cfg["camera"], cfg["leader"])
    fx, fy, r_bc = cam.fx, cam.fy, cam.body_from_camera
    tr = cfg["track"]
    ctl = cfg["control"]
    offset = np.array(ctl["formation_offset_m"], float)
    dead = ctl["dead_zone_diameter_m"] / 2
    vmax = ctl["max_speed_mps"]

    net = cv2.dnn.readNetFromONNX(str(model))
    blob = clip.read_bytes()
    nl = blob.index(b"\n")
    toks = blob[:nl].decode().split(" ")
    w = int(next(t[1:] for t in toks if t.startswith("W")))
    h = int(next(t[1:] for t in toks if t.startswith("H")))
    num, den = next(t[1:] for t in toks if t.startswith("F")).split(":")
    fps = int(num) / int(den)
    mono = "Cmono" in toks
    fsize = w * h if mono else w * h + 2 * ((w + 1) // 2) * ((h + 1) // 2)
    buf = memoryview(blob)
    n_clip = (len(blob) - nl - 1) // (6 + fsize)

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", port)
    link = mav.MAVLink(None, srcSystem=1, srcComponent=191)
    kf = Kalman(np, tr["accel_std_mps2"], tr["init_velocity_std_mps"], tr["gate_mahalanobis_sq"])
    xs_grid = np.arange(W, dtype=np.float64) + 0.5
    ys_grid = np.arange(H, dtype=np.float64) + 0.5

    total, total_cpu, infer, infer_cpu, commands = [], [], [], [], 0
    pos = nl + 1
    for k in range(frames_to_run + 20):
        t0, c0 = time.perf_counter(), time.process_time()
        # The frame "arrives": parse the Y4M record from memory.
        if pos >= len(blob):
            pos = nl + 1
        e = blob.index(b"\n", pos)
        img = np.frombuffer(buf[e + 1:e + 1 + w * h], np.uint8).reshape(h, w)
        pos = e + 1 + fsize
        t = k / fps
        small = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        net.setInput(cv2.dnn.blobFromImage(small, scalefactor=1.0 / 255.0))
        ti, ci = time.perf_counter(), time.process_time()
        heat = net.forward()[0, 0]
        ti, ci = time.perf_counter() - ti, time.process_time() - ci
        P = np.minimum(heat, 1.0)
        mask = P >= thr
        n = int(np.count_nonzero(mask))
        z = R = None
        if min_px <= n <= max_frac * W * H:
            m = np.where(mask, P, 0.0)
            mass = float(m.sum())
            cx = float((m.sum(axis=0) * xs_grid).sum() / mass)
            cy = float((m.sum(axis=1) * ys_grid).sum() / mass)
            area_frac = n / (W * H)
            # The area the level leader shows along the ray, front, side and top (no attitude:
            # the body taken as level), then the body frame (FRD).
            p_cam = cam.camera_point((cx, cy), area_frac)
            Z = float(p_cam[2])
            if tr["min_range_m"] <= Z <= tr["max_range_m"]:
                z = cam.to_body(p_cam)
                sl = max(tr["centroid_std_px"] * Z / fx, tr["min_std_m"])
                sv = max(tr["centroid_std_px"] * Z / fy, tr["min_std_m"])
                sz = max(tr["range_std_frac"] * Z, tr["min_std_m"])
                R = r_bc @ np.diag([sl * sl, sv * sv, sz * sz]) @ r_bc.T
        p = kf.step(t, z, R)
        cmd = np.zeros(3)
        if p is not None:
            s = p + offset
            d = float(np.linalg.norm(s))
            if d > dead:
                cmd = ctl["gain_per_s"] * s
                sp = float(np.linalg.norm(cmd))
                if sp > vmax:
                    cmd *= vmax / sp
        msg = link.set_position_target_local_ned_encode(int(round(t * 1000)) & 0xFFFFFFFF, 1, 1, 8, 3527, 0, 0, 0,
                                                        float(cmd[0]), float(cmd[1]), float(cmd[2]), 0, 0, 0, 0, 0)
        sock.sendto(msg.pack(link), dest)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if k >= 20:  # warm-up
            total.append(dt)
            total_cpu.append(dc)
            infer.append(ti)
            infer_cpu.append(ci)
            commands += bool(cmd.any())
    sock.close()
    return {"frames": len(total), "clip_frames": n_clip, "median_us": pct(total, 0.5) * 1e6,
            "p99_us": pct(total, 0.99) * 1e6, "dnn_median_us": pct(infer, 0.5) * 1e6,
            "cpu_median_us": pct(total_cpu, 0.5) * 1e6, "cpu_p99_us": pct(total_cpu, 0.99) * 1e6,
            "dnn_cpu_median_us": pct(infer_cpu, 0.5) * 1e6,
            "nonzero_commands": commands}


def cv2dnn_bare(model: Path, clip: Path, frames_to_run: int) -> dict:
    """(a'): ``net.forward()`` alone, one OpenCV thread, on the clip's model inputs (resized and
    made into blobs before the timing), one call per frame, as (a) times ``segment`` alone."""
    import cv2
    import numpy as np

    cv2.setNumThreads(1)
    cfg = tomllib.loads((REPO / "config" / "follower.toml").read_text())
    W, H = cfg["inference"]["input_width"], cfg["inference"]["input_height"]
    net = cv2.dnn.readNetFromONNX(str(model))
    _, _, w, h, frames = common.read_y4m(clip)
    blobs = [cv2.dnn.blobFromImage(cv2.resize(np.frombuffer(f, np.uint8).reshape(h, w), (W, H),
                                               interpolation=cv2.INTER_AREA), scalefactor=1.0 / 255.0)
             for f in frames]
    wall, cpu = [], []
    for k in range(frames_to_run + 20):
        net.setInput(blobs[k % len(blobs)])
        t0, c0 = time.perf_counter(), time.process_time()
        out = net.forward()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        assert out.shape[-2:] == (H, W)
        if k >= 20:  # warm-up
            wall.append(dt)
            cpu.append(dc)
    return {"frames": len(wall), "median_us": pct(wall, 0.5) * 1e6, "p99_us": pct(wall, 0.99) * 1e6,
            "cpu_median_us": pct(cpu, 0.5) * 1e6, "cpu_p99_us": pct(cpu, 0.99) * 1e6}


# -- multiply-adds and the core's peak ---------------------------------------------------------

def graph_macs(model: Path) -> tuple[float, list[str]]:
    import onnx
    from onnx import shape_inference

    m = shape_inference.infer_shapes(onnx.load(str(model)))
    shapes = {}
    for vi in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        shapes[vi.name] = [d.dim_value for d in vi.type.tensor_type.shape.dim]
    inits = {i.name: list(i.dims) for i in m.graph.initializer}
    total, lines = 0, []
    for n in m.graph.node:
        if n.op_type not in ("Conv", "ConvTranspose"):
            continue
        wt = inits[n.input[1]]
        if n.op_type == "Conv":
            o = shapes[n.output[0]]
            macs = math.prod(o) * wt[1] * wt[2] * wt[3]
        else:
            i = shapes[n.input[0]]
            macs = math.prod(i) * wt[1] * wt[2] * wt[3]
        lines.append(f"{n.op_type:<14} {str(shapes.get(n.input[0])):<18} -> {str(shapes.get(n.output[0])):<18} {macs / 1e6:7.3f} M")
        total += macs
    return float(total), lines


def core_peak() -> dict:
    info = Path("/proc/cpuinfo").read_text()
    flags = set(re.search(r"^flags\s*:(.*)$", info, re.M).group(1).split()) if "flags" in info else set()
    mhz_m = re.search(r"^cpu MHz\s*:\s*([\d.]+)", info, re.M)
    model_m = re.search(r"^model name\s*:\s*(.+)$", info, re.M)
    mhz = float(mhz_m.group(1)) if mhz_m else float("nan")
    try:
        mx = Path("/sys/devices/system/cpu/cpu0/cpufreq/cpuinfo_max_freq").read_text()
        mhz = max(mhz, int(mx) / 1000)
    except OSError:
        pass
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    fma = 2 if "fma" in flags or "avx512f" in flags else 1
    peak = mhz * 1e6 * lanes * fma
    return {"cpu": model_m.group(1).strip() if model_m else "?", "mhz": mhz, "lanes": lanes, "fma_units": fma,
            "peak_macs": peak,
            "how": f"{mhz:.0f} MHz x {lanes} FP32 lanes ({'AVX-512' if lanes == 16 else 'AVX2' if lanes == 8 else 'SSE'}) "
                   f"x {fma} FMA units (assumed) = {peak / 1e9:.1f} GMAC/s"}


def sgemm_reference() -> float:
    """Single-thread numpy SGEMM, GMAC/s (best of 5), in a child with one BLAS thread."""
    code = ("import numpy as np,time\n"
            "a=np.random.rand(768,768).astype(np.float32);b=np.random.rand(768,768).astype(np.float32);a@b\n"
            "best=min((lambda t:(a@b,time.perf_counter()-t)[1])(time.perf_counter()) for _ in range(7))\n"
            "print(768**3/best/1e9)\n")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    try:
        return float(out.stdout.strip())
    except ValueError:
        return float("nan")


# -- peak RSS of follower fly ------------------------------------------------------------------

def fly_peak_rss(model: Path, clip: Path, scratch: Path, loops: int = 5) -> dict:
    """Peak RSS of ``follower fly`` on the clip (looped ``loops`` times on its stdin): the
    largest ``VmHWM`` of /proc/PID/status, sampled every 5 ms until it exits. (Not wait4's
    ``ru_maxrss``: that survives exec and so counts the forked Python parent too.)"""
    import threading

    exe = follower_binary()
    rec = scratch / "rss_flights"
    cfg = common.write_config(scratch / "rss.toml", model, rec)
    header, fps, w, h, frames = common.read_y4m(clip)
    port = common.closed_udp_port()
    env = dict(os.environ, RUST_LOG="warn", NO_COLOR="1")
    t0 = time.monotonic()
    proc = subprocess.Popen([str(exe), "fly", "--config", str(cfg), "--source", "y4m:-", "--link",
                             f"udpout:127.0.0.1:{port}"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env)
    hwm = [0]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            hwm[0] = max(hwm[0], common.rss_kib(proc.pid)[1])
            time.sleep(0.005)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    assert proc.stdin is not None
    proc.stdin.write(common.mono_header(w, h, fps))
    for _ in range(loops):
        for f in frames:
            proc.stdin.write(b"FRAME\n" + f)
    proc.stdin.close()
    proc.stdin = None
    out, err = proc.communicate(timeout=60)
    done.set()
    th.join()
    m = re.search(r"frames:\s+(\d+)", out.decode(errors="replace"))
    return {"rc": proc.returncode, "peak_rss_mb": hwm[0] / 1024.0, "frames": int(m.group(1)) if m else None,
            "frames_fed": loops * len(frames), "wall_s": time.monotonic() - t0,
            "log_tail": "\n".join((out + err).decode(errors="replace").splitlines()[-8:])}


# -- the run -----------------------------------------------------------------------------------

def _target_dir() -> Path | None:
    t = os.environ.get("CARGO_TARGET_DIR")
    if not t:
        return None
    p = Path(t)
    return p if p.is_absolute() else REPO / p


def example_dir() -> Path:
    """Where the examples are: ``$FOLLOWER_EXAMPLE_DIR``, else ``$CARGO_TARGET_DIR/release/examples``,
    else ``target/release/examples``."""
    env = os.environ.get("FOLLOWER_EXAMPLE_DIR")
    if env:
        return Path(env).resolve()
    t = _target_dir()
    return (t if t is not None else REPO / "target") / "release" / "examples"


def bench_step_exe() -> Path:
    exe = example_dir() / "bench_step"
    if not exe.is_file():
        raise SystemExit(f"{exe} is missing: cargo build --release --example bench_step")
    return exe


def follower_binary() -> Path:
    """``$FOLLOWER_BIN``; else the release build scripts/bench just made
    (``$CARGO_TARGET_DIR/release/follower``, or ``target/release/follower``); else
    followerml.flightbin's choice. Not simply the newest build: a ``cargo test`` after the release
    build leaves a newer debug binary, and the committed run of 2026-12-21 14:40 measured that
    one's peak RSS (44.8 MB against the release build's 37.8)."""
    t = _target_dir()
    release = (t if t is not None else REPO / "target") / "release" / "follower"
    if not os.environ.get("FOLLOWER_BIN") and release.is_file():
        return release
    return common.find_binary()


def rust_bench(model: Path, clip: Path, threads: int, rounds: int, scratch: Path, cpu: int | None,
               size: tuple[int, int] | None = None, camera: bool = False) -> dict:
    exe = bench_step_exe()
    out = scratch / f"bench_step_{threads}_{time.monotonic_ns()}.json"
    cmd = [str(exe), "--clip", str(clip), "--model", str(model), "--threads", str(threads), "--rounds", str(rounds),
           "--json", str(out)]
    if cpu is not None:
        cmd += ["--cpu", str(cpu)]
    if size is not None:
        cmd += ["--size", f"{size[0]}x{size[1]}"]
    cmd += ["--camera", "640x480", "--jpeg-quality", "80"] if camera else ["--no-camera"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=dict(os.environ, RUST_LOG="warn"))
    if r.returncode != 0:
        raise SystemExit(f"bench_step failed:\n{r.stdout}\n{r.stderr}")
    return json.loads(out.read_text())


def model_size(model: Path) -> tuple[int, int]:
    import onnx

    dims = onnx.load(str(model)).graph.input[0].type.tensor_type.shape.dim
    return int(dims[3].dim_value), int(dims[2].dim_value)


def fine_model(args: argparse.Namespace, model: Path, scratch: Path, a_cpu: float, macs: float) -> dict:
    """The finer model against the main one, alternated on one thread (the paper's conclusion
    says a finer resolution needs a GPU: this is what it costs on one CPU core)."""
    size = model_size(args.fine)
    rounds = max(5, args.rounds // 3)
    main_runs, fine_runs = [], []
    for _ in range(args.repeats):
        main_runs.append(rust_bench(model, args.clip, 1, rounds, scratch, args.cpu))
        fine_runs.append(rust_bench(args.fine, args.clip, 1, rounds, scratch, args.cpu, size))
    a1 = med([r["inference_cpu_median_us"] for r in main_runs])
    a2 = med([r["inference_cpu_median_us"] for r in fine_runs])
    b2 = med([r["step_cpu_median_us"] for r in fine_runs])
    b2_p99 = med([r["step_p99_us"] for r in fine_runs])
    macs2, _ = graph_macs(args.fine)
    w, h = size
    say(f"finer model {args.fine.name} ({w}x{h}), one thread, alternated with the main model:")
    say(f"    bare inference {a2:.1f} us CPU (main model in the same runs {a1:.1f} us): ratio {a2 / a1:.2f}; "
          f"{macs2 / 1e6:.1f} M multiply-adds ({macs2 / macs:.2f}x), {macs2 / (a2 * 1e-6) / 1e9:.1f} GMAC/s")
    say(f"    whole step {b2:.1f} us CPU, p99 {b2_p99:.0f} us wall: {1e6 / b2:.0f} frames/s of CPU on one core "
          f"(the paper's XU4 ran 24 Hz at 96x72)")
    return {"model": str(args.fine), "size": [w, h], "a_cpu_us": a2, "a_main_cpu_us": a1, "ratio": a2 / a1,
            "b_cpu_us": b2, "b_p99_us": b2_p99, "macs_per_frame": macs2}


def med(xs: list[float]) -> float:
    return pct(xs, 0.5)


DEFAULT_JSON = REPO / "benches" / "bench" / "bench.json"
_PRINTED: list[str] = []


def say(*parts: object) -> None:
    """print(), and the line kept for the JSON (``printed``)."""
    line = " ".join(str(p) for p in parts)
    _PRINTED.append(line)
    print(line, flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="scripts/bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, help="ONNX model (default: the shipped one, else a Table I stand-in)")
    ap.add_argument("--clip", type=Path, default=common.CLIP)
    ap.add_argument("--rounds", type=int, default=30, help="Rust batches of 50 frames per run (default 30)")
    ap.add_argument("--repeats", type=int, default=3, help="alternations of the Rust and Python runs (default 3)")
    ap.add_argument("--cpu", type=int, help="pin the Rust bench thread to this CPU")
    ap.add_argument("--json", type=Path, help=f"where every figure goes (default {DEFAULT_JSON.relative_to(REPO)})")
    ap.add_argument("--no-json", action="store_true", help="write no JSON")
    ap.add_argument("--fine", type=Path, default=REPO / "models" / "follower_siamese_192x144.onnx",
                    help="a finer model to time against the main one on one core (default: the "
                         "shipped 192x144 one, when present; its input size is read from the file)")
    args = ap.parse_args(argv)
    json_path = None if args.no_json else (args.json or DEFAULT_JSON)
    if json_path is not None and not json_path.is_absolute():
        json_path = Path.cwd() / json_path
    _PRINTED.clear()

    scratch = Path(tempfile.mkdtemp(prefix="follower-bench-"))
    model, model_name = (args.model.resolve(), str(args.model)) if args.model else common.default_model(REPO / "target" / "bench")
    # Provenance, before anything runs: the files that ran, even if rebuilt meanwhile.
    step_exe = bench_step_exe()
    fly_exe = follower_binary()
    prov = {
        "command": "scripts/bench" + ("" if not argv else " " + shlex.join(argv)),
        "commit": common.git_commit(),
        "date_utc": common.utc_iso(time.time()),
        "cpu_model": common.cpu_model(),
        "cores": os.cpu_count(),
        "cores_allowed": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "loadavg_start": list(os.getloadavg()),
        "bench_nice": os.nice(0),
        "bench_step": common.file_provenance(step_exe),
        "follower_binary": common.file_provenance(fly_exe),
        "follower_bin_env": os.environ.get("FOLLOWER_BIN"),
        "model": {**common.file_provenance(model), "name": model_name},
        "fine_model": common.file_provenance(args.fine) if args.fine and args.fine.is_file() else None,
        "clip": common.file_provenance(args.clip.resolve()),
        "threads_env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                       "OPENCV_FOR_THREADS_NUM")},
    }
    say(f"model: {model_name}")
    say(f"clip:  {args.clip}")
    say(f"host:  {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} (other work on the machine slows "
        f"every figure; the ratios are measured side by side)")
    say(f"bench_step: {step_exe}")

    # A sink for the Python stack's setpoints (nobody reads it: the datagrams are dropped).
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
    port = sink.getsockname()[1]

    runs_r, runs_py, runs_dnn = [], [], []
    for k in range(args.repeats):
        runs_r.append(rust_bench(model, args.clip, 1, args.rounds, scratch, args.cpu, camera=True))
        runs_py.append(python_stack(model, args.clip, args.rounds * 50 // 2, port))
        runs_dnn.append(cv2dnn_bare(model, args.clip, args.rounds * 50 // 2))
        cams = {d["format"]: d for d in runs_r[-1]["camera"]["cases"]}
        say(f"  run {k + 1}/{args.repeats}: a {runs_r[-1]['inference_median_us']:.0f} us, "
            f"b {runs_r[-1]['step_median_us']:.0f} us, d YUYV {cams['yuyv']['median_us']:.0f} us, "
            f"d MJPEG {cams['mjpeg']['median_us']:.0f} us, c {runs_py[-1]['median_us']:.0f} us, "
            f"a' {runs_dnn[-1]['median_us']:.0f} us")
    two = rust_bench(model, args.clip, 2, max(5, args.rounds // 2), scratch, None)
    sink.close()

    # Wall clock (what a frame takes on this machine now) and thread / process CPU time (what it
    # costs: the same figure without the time the thread waited for a core). On an idle machine
    # they agree; on a loaded or `nice`d one only the CPU times compare fairly, so the ratios are
    # taken on CPU time, and the wall-clock ratios are printed beside them.
    a = med([r["inference_median_us"] for r in runs_r])
    a_p99 = med([r["inference_p99_us"] for r in runs_r])
    b = med([r["step_median_us"] for r in runs_r])
    b_enc = med([r["step_encode_only_median_us"] for r in runs_r])
    b_p99 = med([r["step_p99_us"] for r in runs_r])
    a_cpu = med([r["inference_cpu_median_us"] for r in runs_r])
    a_cpu_p99 = med([r["inference_cpu_p99_us"] for r in runs_r])
    b_cpu = med([r["step_cpu_median_us"] for r in runs_r])
    b_cpu_p99 = med([r["step_cpu_p99_us"] for r in runs_r])
    c = med([r["median_us"] for r in runs_py])
    c_p99 = med([r["p99_us"] for r in runs_py])
    c_cpu = med([r["cpu_median_us"] for r in runs_py])
    c_cpu_p99 = med([r["cpu_p99_us"] for r in runs_py])
    c_dnn = med([r["dnn_median_us"] for r in runs_py])
    c_dnn_cpu = med([r["dnn_cpu_median_us"] for r in runs_py])
    dnn = {key: med([r[key] for r in runs_dnn]) for key in ("median_us", "p99_us", "cpu_median_us", "cpu_p99_us")}
    r1, r2 = b_cpu / a_cpu, c_cpu / b_cpu
    r1_wall, r2_wall = b / a, c / b
    r_dnn, r_dnn_wall = dnn["cpu_median_us"] / a_cpu, dnn["median_us"] / a
    # (d), per format: the medians of the runs' medians.
    cam: dict[str, dict] = {}
    for fmt in ("yuyv", "mjpeg"):
        cases = [next(d for d in r["camera"]["cases"] if d["format"] == fmt) for r in runs_r]
        keys = [k for k, v in cases[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        cam[fmt] = {k: med([float(d[k]) for d in cases if d[k] is not None]) for k in keys
                    if any(d[k] is not None for d in cases)}
        cam[fmt]["ratio_cpu"] = cam[fmt]["cpu_median_us"] / a_cpu
        cam[fmt]["ratio_wall"] = cam[fmt]["median_us"] / a
        cam[fmt]["recorder_steps_written"] = sum(d["recorder"]["steps_written"] for d in cases)
        cam[fmt]["recorder_steps_dropped"] = sum(d["recorder"]["steps_dropped_queue_full"] for d in cases)
    r3_yuyv, r3_mjpeg = cam["yuyv"]["ratio_cpu"], cam["mjpeg"]["ratio_cpu"]
    r3 = max(r3_yuyv, r3_mjpeg)
    r3_worse = "yuyv" if r3_yuyv >= r3_mjpeg else "mjpeg"

    macs, mac_lines = graph_macs(model)
    peak = core_peak()
    sgemm = sgemm_reference()
    rss = fly_peak_rss(model, args.clip, scratch)

    say()
    say("us per frame                                wall: median      p99    CPU time: median      p99")
    say(f"(a) bare ONNX Runtime inference (Rust)          {a:9.1f} {a_p99:8.1f}              {a_cpu:9.1f} {a_cpu_p99:8.1f}")
    say(f"(a') bare cv2.dnn inference (forward() alone)   {dnn['median_us']:9.1f} {dnn['p99_us']:8.1f}              "
        f"{dnn['cpu_median_us']:9.1f} {dnn['cpu_p99_us']:8.1f}")
    say(f"(b) follower: frame -> setpoint bytes written   {b:9.1f} {b_p99:8.1f}              {b_cpu:9.1f} {b_cpu_p99:8.1f}")
    say(f"    (b without the link: step + encode only)    {b_enc:9.1f}")
    for fmt, label in (("yuyv", "YUYV "), ("mjpeg", "MJPEG")):
        d = cam[fmt]
        say(f"(d) camera_step {label} 640x480 -> recorder     {d['median_us']:9.1f} {d['p99_us']:8.1f}              "
            f"{d['cpu_median_us']:9.1f} {d['cpu_p99_us']:8.1f}")
    say(f"(c) Python: cv2.dnn + numpy + Kalman + pymavlink {c:8.1f} {c_p99:8.1f}              {c_cpu:9.1f} {c_cpu_p99:8.1f}")
    say(f"    (cv2.dnn forward alone, inside (c))         {c_dnn:9.1f}                       {c_dnn_cpu:9.1f}")
    say(f"latency frame arrival -> setpoint bytes (b): p50 {b:.0f} us, p99 {b_p99:.0f} us wall "
        f"(CPU time p50 {b_cpu:.0f} us, p99 {b_cpu_p99:.0f} us)")
    say(f"ratio b/a = {r1:.3f} on CPU time, {r1_wall:.3f} wall (goal <= 1.15: {'met' if r1 <= 1.15 else 'NOT met'}); "
        f"c/b = {r2:.2f} on CPU time, {r2_wall:.2f} wall (goal >= 2.5: {'met' if r2 >= 2.5 else 'NOT met'})")
    say(f"runtime alone: cv2dnn_bare/ort_bare = a'/a = {r_dnn:.2f} on CPU time, {r_dnn_wall:.2f} wall "
        f"(of c/b = {r2:.2f}, the rest is the Python around the network)")
    for fmt, label in (("yuyv", "YUYV"), ("mjpeg", "MJPEG")):
        d = cam[fmt]
        wcpu = d.get("recorder_writer_cpu_per_frame_us", float("nan"))
        say(f"camera_step/inference {label} = {d['ratio_cpu']:.3f} on CPU time, {d['ratio_wall']:.3f} wall "
            f"(paired per round {d['ratio_over_inference_cpu_paired_median']:.3f}; goal <= 1.25: "
            f"{'met' if d['ratio_cpu'] <= 1.25 else 'NOT met'})")
        say(f"    {label} wall medians: convert {d['convert_median_us']:.1f} us, Pipeline::step "
            f"{d['step_median_us']:.1f} us (resize {d['resize_within_step_median_us']:.1f}, segment "
            f"{d['segment_within_step_median_us']:.1f}), propose {d['propose_median_us']:.1f} us, recorder step "
            f"{d['record_median_us']:.1f} us; recorder writer thread {wcpu:.1f} us CPU per frame (off the flight "
            f"thread); buffer {d['buffer_bytes_mean'] / 1024:.1f} KiB; {d['recorder_steps_written']:.0f} steps "
            f"recorded, {d['recorder_steps_dropped']:.0f} dropped")
    say(f"intra-op threads: 1 -> a {a:.1f} us, b {b:.1f} us; 2 -> a {two['inference_median_us']:.1f} us, "
        f"b {two['step_median_us']:.1f} us, wall (a2/a1 = {two['inference_median_us'] / a:.2f}; with 2 threads the "
        f"thread CPU time misses the second thread, so only wall time compares)")
    say(f"multiply-adds per frame (from the graph): {macs / 1e6:.2f} M")
    for line in mac_lines:
        say(f"    {line}")
    ach_a, ach_b = macs / (a_cpu * 1e-6), macs / (b_cpu * 1e-6)
    say(f"achieved (on CPU time): {ach_a / 1e9:.1f} GMAC/s in bare inference, {ach_b / 1e9:.1f} GMAC/s over the whole step")
    say(f"core peak: {peak['cpu']}: {peak['how']}; inference reaches {100 * ach_a / peak['peak_macs']:.0f} % of it, "
        f"the whole step {100 * ach_b / peak['peak_macs']:.0f} %")
    say(f"    (measured reference: numpy SGEMM 768^3, one thread, best of 7: {sgemm:.1f} GMAC/s)")
    say(f"peak RSS of follower fly: {rss['peak_rss_mb']:.1f} MB ({rss['frames']} of {rss['frames_fed']} frames, "
        f"exit {rss['rc']}; goal <= 64 MB: {'met' if rss['peak_rss_mb'] <= 64 else 'NOT met'})")
    doc = {**prov, "model_name": model_name, "a_us": a, "a_p99_us": a_p99, "a_cpu_us": a_cpu,
           "a_cpu_p99_us": a_cpu_p99, "b_us": b, "b_p99_us": b_p99, "b_cpu_us": b_cpu,
           "b_cpu_p99_us": b_cpu_p99, "b_encode_only_us": b_enc, "c_us": c, "c_p99_us": c_p99, "c_cpu_us": c_cpu,
           "c_cpu_p99_us": c_cpu_p99, "c_dnn_us": c_dnn, "c_dnn_cpu_us": c_dnn_cpu,
           "cv2dnn_bare_us": dnn["median_us"], "cv2dnn_bare_p99_us": dnn["p99_us"],
           "cv2dnn_bare_cpu_us": dnn["cpu_median_us"], "cv2dnn_bare_cpu_p99_us": dnn["cpu_p99_us"],
           "ratio_cv2dnn_bare_ort_bare": r_dnn, "ratio_cv2dnn_bare_ort_bare_wall": r_dnn_wall,
           "ratio_b_a": r1, "ratio_c_b": r2, "ratio_b_a_wall": r1_wall, "ratio_c_b_wall": r2_wall,
           "camera_step": {"size": [640, 480], "jpeg_quality": 80, "yuyv": cam["yuyv"], "mjpeg": cam["mjpeg"]},
           "ratio_camera_step_inference": r3, "ratio_camera_step_inference_from": r3_worse,
           "ratio_camera_step_yuyv_inference": r3_yuyv, "ratio_camera_step_mjpeg_inference": r3_mjpeg,
           "ratio_camera_step_yuyv_inference_wall": cam["yuyv"]["ratio_wall"],
           "ratio_camera_step_mjpeg_inference_wall": cam["mjpeg"]["ratio_wall"],
           "threads2": two, "macs_per_frame": macs, "achieved_macs_inference": ach_a,
           "achieved_macs_step": ach_b, "peak": peak, "sgemm_gmacs": sgemm, "rss": rss, "runs_rust": runs_r,
           "runs_python": runs_py, "runs_cv2dnn_bare": runs_dnn}
    if args.fine and args.fine.is_file():
        doc["fine"] = fine_model(args, model, scratch, a_cpu, macs)
    last = (f"pipeline/inference={r1:.3f} opencv_python/pipeline={r2:.2f} p99_us={b_p99:.0f} "
            f"rss_mb={rss['peak_rss_mb']:.1f} camera_step/inference={r3:.3f} "
            f"camera_step_yuyv/inference={r3_yuyv:.3f}")
    doc["last_line"] = last
    doc["loadavg_end"] = list(os.getloadavg())
    doc["printed"] = _PRINTED + [last]
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {json_path}")
    print(last)
    return 0


if __name__ == "__main__":
    sys.exit(main())
