"""End to end: a few optimizer steps on a tiny bank, export to ONNX, onnxruntime parity;
exact resume; dead-output detection."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from followerml import cli, export, paths, train
from followerml.model import FollowerNet

# The w ramp is longer than these runs, so only the all-zero check of the dead-output detector
# applies (a 6-step model has not learnt the target yet; the recall check would rightly fire).
TINY = ["--bank-pairs", "48", "--procedural-only", "--batch", "8", "--threads", "1",
        "--ramp", "50", "--no-progress", "--seed", "7"]


def test_train_export_parity(tmp_path: Path) -> None:
    run = tmp_path / "run"
    # 96 passes / (2 * 8 pairs) = 6 optimizer steps
    assert cli.main(["train", "--ws", "0.1", "--passes", "96", "--out", str(run), *TINY]) == 0
    final = run / "final.pt"
    assert final.is_file() and (run / "checkpoint.pt").is_file()
    meta = torch.load(final, weights_only=False)["meta"]
    assert meta["passes"] == 96 and meta["steps"] == 6 and meta["ws"] == 0.1
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 6 and {"L_H", "L_S", "w", "images_per_s"} <= set(log[-1])

    onnx_path = tmp_path / "m.onnx"
    assert cli.main(["export", str(final), str(onnx_path), "--area-gain", "0.5"]) == 0
    assert not (tmp_path / "m.onnx.data").exists()
    m = onnx.load(str(onnx_path))
    assert m.opset_import[0].version == export.OPSET
    assert [i.name for i in m.graph.input] == ["frame"]
    assert [o.name for o in m.graph.output] == ["heatmap"]
    dims = [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 1, 72, 96]
    card = (tmp_path / "m.md").read_text()
    assert export.sha256(onnx_path) in card and "0.85" in card
    assert {p.key: p.value for p in m.metadata_props} == {"follower.blob_area_gain": "0.5000"}
    assert "blob area gain 0.500" in card

    # Independent parity check with onnxruntime.
    import onnxruntime as ort

    model, _ = train.load_final(final)
    x = np.random.default_rng(1).random((1, 1, 72, 96), dtype=np.float32)
    got = ort.InferenceSession(str(onnx_path)).run(["heatmap"], {"frame": x})[0]
    with torch.no_grad():
        ref = model(torch.from_numpy(x)).numpy()
    assert np.abs(np.minimum(got, 1) - np.minimum(ref, 1)).max() <= 1e-5


def test_dynamic_export(tmp_path: Path) -> None:
    model = FollowerNet().eval()
    p = tmp_path / "d.onnx"
    export.export_onnx(model, p, dynamic=True)
    err = export.parity(model, p, [(72, 96), (144, 192), (48, 64)])
    assert err["max_abs_P"] <= 1e-5
    assert err["ort_vs_float64"] <= 1e-5 and err["tolerance_ratio"] <= 1.0


def test_trained_checkpoint_passes_parity(tmp_path: Path) -> None:
    """A trained network's raw output reaches tens, where torch's own float32 error passes
    1e-5: the campaign2 baseline at 2.34 M passes (torch 1.1e-5 from float64, onnxruntime
    6.4e-6) failed the earlier fixed onnxruntime-vs-torch limit. Judged against float64, the
    committed campaign checkpoints export."""
    ck = paths.MODELS_DIR / "campaign2" / "baseline" / "checkpoint.pt"
    if not ck.is_file():
        pytest.skip(f"{ck} is not in this checkout")
    model, _ = train.load_final(ck)
    p = tmp_path / "b.onnx"
    export.export_onnx(model, p, height=72, width=96)
    err = export.parity(model, p, [(72, 96)])
    assert err["tolerance_ratio"] <= 1.0
    assert err["ort_vs_float64"] <= max(1e-5, 2 * err["torch_vs_float64"])


def test_parity_detects_a_wrong_model(tmp_path: Path) -> None:
    a, b = FollowerNet().eval(), FollowerNet().eval()
    with torch.no_grad():
        b.deconv2.bias += 0.5  # guarantees a visible output difference
    p = tmp_path / "a.onnx"
    export.export_onnx(a, p)
    with pytest.raises(export.ParityError):
        export.parity(b, p, [(72, 96)])


def _stopped_and_resumed_matches_straight(tmp_path: Path, args: list[str]) -> Path:
    """Trains 128 passes straight (in a/) and 64 + a resume to 128 (in b/); asserts equal weights."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli.main(["train", "--passes", "128", "--out", str(a), *args]) == 0
    assert cli.main(["train", "--passes", "64", "--out", str(b), *args]) == 0
    assert cli.main(["train", "--passes", "128", "--out", str(b), "--resume", *args]) == 0
    sa = torch.load(a / "final.pt", weights_only=False)["state_dict"]
    sb = torch.load(b / "final.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    return a


def test_resume_is_exact(tmp_path: Path) -> None:
    _stopped_and_resumed_matches_straight(tmp_path, TINY)


def test_dead_output_aborts_without_final(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    orig = FollowerNet.__init__

    def dead_init(self: FollowerNet) -> None:
        orig(self)
        with torch.no_grad():
            self.deconv2.bias.fill_(-1e3)  # final ReLU never fires: no gradient can revive it

    monkeypatch.setattr(FollowerNet, "__init__", dead_init)
    run = tmp_path / "dead"
    rc = cli.main(["train", "--passes", "96", "--out", str(run), *TINY])
    assert rc == train.EXIT_DEAD
    assert not (run / "final.pt").exists()
    assert "dead" in (run / "log.jsonl").read_text().splitlines()[-1]


def test_check_alive_accepts_a_live_output() -> None:
    net = FollowerNet()
    with torch.no_grad():
        net.deconv2.bias.fill_(1.0)
    frames = np.full((2, 2, 72, 96), 100, np.uint8)
    masks = np.zeros((2, 2, 72, 96), bool)
    masks[..., 30:40, 40:50] = True
    stats = train.check_alive(net, frames, masks, torch.device("cpu"), after_ramp=True)
    assert stats["recall_05"] == 1.0


def test_saturated_output_is_detected() -> None:
    net = FollowerNet()
    with torch.no_grad():
        net.deconv2.bias.fill_(5.0)  # H >= 1 everywhere: the all-on trap
    frames = np.full((2, 2, 72, 96), 100, np.uint8)
    masks = np.zeros((2, 2, 72, 96), bool)
    masks[..., 30:40, 40:50] = True
    stats = train.check_alive(net, frames, masks, torch.device("cpu"), after_ramp=False,
                              max_saturated=0.9)
    assert stats["bg_saturated"] > 0.99  # reported, not fatal, during the ramp
    with pytest.raises(train.DeadOutput, match="saturated"):
        train.check_alive(net, frames, masks, torch.device("cpu"), after_ramp=True, max_saturated=0.9)


def test_fine_tune_at_another_size(tmp_path: Path) -> None:
    """--init starts from a finished run (the budget is summed), --size renders the bank at
    another input size, and the export keeps the size the model was trained at."""
    first, second = tmp_path / "first", tmp_path / "second"
    assert cli.main(["train", "--passes", "64", "--out", str(first), *TINY]) == 0
    assert cli.main(["train", "--passes", "32", "--out", str(second), "--size", "64x48",
                     "--init", str(first / "final.pt"), *TINY]) == 0
    meta = torch.load(second / "final.pt", weights_only=False)["meta"]
    assert meta["input_size"] == [64, 48]
    assert meta["init"]["passes"] == 64 and meta["total_passes"] == 96
    # The weights really came from the first run: one step of Adam moves them only a little.
    w0 = torch.load(first / "final.pt", weights_only=False)["state_dict"]["conv1.weight"]
    w1 = torch.load(second / "final.pt", weights_only=False)["state_dict"]["conv1.weight"]
    fresh = FollowerNet().state_dict()["conv1.weight"]
    assert (w1 - w0).abs().max() < 0.5 * (fresh - w0).abs().max()
    onnx_path = tmp_path / "fine.onnx"
    assert cli.main(["export", str(second / "final.pt"), str(onnx_path), "--area-gain", "none"]) == 0
    m = onnx.load(str(onnx_path))
    assert [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim] == [1, 1, 48, 64]
    assert not m.metadata_props
    with pytest.raises(SystemExit):
        cli.main(["train", "--passes", "32", "--out", str(tmp_path / "x"), "--size", "60x48", *TINY])
    with pytest.raises(SystemExit):
        cli.main(["train", "--passes", "32", "--out", str(tmp_path / "y"), "--init", str(tmp_path / "nope.pt"), *TINY])


def test_bank_rotation_and_warmup_resume_exactly(tmp_path: Path) -> None:
    """A fresh bank every 32 passes and a 48-pass logistic warm-up: a run stopped at 64 passes
    (on a bank boundary) and resumed ends with the weights of a run that never stopped."""
    rot = [*TINY, "--bank-every", "32", "--warmup", "48", "--log-every", "1"]
    a = _stopped_and_resumed_matches_straight(tmp_path, rot)
    log = [json.loads(x) for x in (a / "log.jsonl").read_text().splitlines() if "loss" in x]
    assert [r["bank"] for r in log] == [0, 0, 1, 1, 2, 2, 3, 3]
    assert [r["loss"] for r in log] == ["warmup_logistic"] * 3 + ["eq3"] * 5
    meta = torch.load(a / "final.pt", weights_only=False)["meta"]
    assert meta["warmup_passes"] == 48 and meta["bank_every"] == 32 and meta["engine"] == "fast"


def test_reference_engine_still_trains(tmp_path: Path) -> None:
    """--engine reference (the plain modules, the bench's "before") runs, and refuses the warm-up,
    which needs the pre-ReLU output only the fast layout gives (gradient parity of the two
    layouts: tests/test_model.py)."""
    out = tmp_path / "ref"
    assert cli.main(["train", "--passes", "32", "--out", str(out), "--engine", "reference",
                     "--heap", "default", *TINY]) == 0
    assert torch.load(out / "final.pt", weights_only=False)["meta"]["engine"] == "reference"
    with pytest.raises(SystemExit, match="warmup"):
        cli.main(["train", "--passes", "32", "--out", str(tmp_path / "x"), "--engine", "reference",
                  "--warmup", "16", *TINY])


_HEAP_PROBE = """
import ctypes, json, sys
import numpy as np
sys.path.insert(0, {scripts!r})
from followerml import train
if {keep}:
    assert train.keep_heap()
class Info(ctypes.Structure):  # glibc >= 2.33
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
start = libc.mallinfo2()
a = np.ones(16 * 2**20, dtype=np.float32)  # 64 MB: one of a step's activations
alive = libc.mallinfo2()
del a
freed = libc.mallinfo2()
print(json.dumps({{"mmapped_alive": alive.hblkhd - start.hblkhd,
                  "heap_kept_after_free": freed.arena - start.arena}}))
"""


def test_keep_heap_keeps_a_freed_activation_for_the_next_step() -> None:
    """--heap keep: a large block comes from the heap and stays there once freed, so the next
    step reuses its pages; with the allocator's defaults it is mmapped and handed back on free,
    and every step's new one is zero-filled by the kernel again (1.5x slower steps, measured)."""
    import subprocess
    import sys

    def probe(keep: bool) -> dict:
        code = _HEAP_PROBE.format(scripts=str(paths.REPO_ROOT / "scripts"), keep=keep)
        return json.loads(subprocess.run([sys.executable, "-c", code], check=True,
                                         capture_output=True, text=True).stdout.splitlines()[-1])

    block = 64 * 2**20
    kept, default = probe(True), probe(False)
    assert default["mmapped_alive"] >= block and default["heap_kept_after_free"] < block // 2, default
    assert kept["mmapped_alive"] < block and kept["heap_kept_after_free"] >= block // 2, kept


def test_scheduled_lr_drops_once_the_passes_are_done() -> None:
    # 64 passes a step: the drop at 6400 passes starts at step 100, and not one step before.
    assert train.scheduled_lr(99, 1000, 64, 1e-3, None, 6400, 0.3) == pytest.approx(1e-3)
    assert train.scheduled_lr(100, 1000, 64, 1e-3, None, 6400, 0.3) == pytest.approx(3e-4)
    cos = train.cosine_lr(500, 1000, 1e-3, 1e-4)
    assert train.scheduled_lr(500, 1000, 64, 1e-3, 1e-4, 6400, 0.3) == pytest.approx(0.3 * cos)
    assert train.scheduled_lr(500, 1000, 64, 1e-3, 1e-4, None, 0.3) == pytest.approx(cos)


def test_cosine_lr() -> None:
    assert train.cosine_lr(0, 100, 1e-3, 1e-4) == pytest.approx(1e-3)
    assert train.cosine_lr(50, 100, 1e-3, 1e-4) == pytest.approx(5.5e-4)
    assert train.cosine_lr(100, 100, 1e-3, 1e-4) == pytest.approx(1e-4)


def test_a_bank_lock_left_by_a_dead_process_is_taken_over(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A build killed mid-way leaves its lock file; the next run must not wait on it for hours."""
    import subprocess

    from followerml import inject

    monkeypatch.setattr(inject.paths, "CACHE_DIR", tmp_path)
    spec = inject.BankSpec(n_pairs=4, seed=3, frac_procedural=1.0)
    proc = subprocess.Popen(["sleep", "0"])
    proc.wait()
    lock = inject.bank_path(spec).with_name(inject.bank_path(spec).name + ".lock")
    lock.write_text(str(proc.pid))
    assert train._lock_is_stale(lock)
    lock.write_text(str(__import__("os").getpid()))  # a live owner: not stale
    assert not train._lock_is_stale(lock)
    import os
    import time

    lock.write_text("")  # being written: not stale at first ...
    assert not train._lock_is_stale(lock)
    old = time.time() - 120
    os.utime(lock, (old, old))  # ... but still empty two minutes on: its owner died
    assert train._lock_is_stale(lock)
    lock.write_text(str(proc.pid))
    monkeypatch.setattr(inject, "load_or_build", lambda spec, **kw: "built")
    assert train.shared_bank(spec, need_greenscreen=True) == "built"
    assert not lock.exists()


def test_a_stop_signal_writes_the_checkpoint_and_resume_continues(tmp_path: Path) -> None:
    """SIGTERM mid-run: the trainer finishes its step, writes checkpoint.pt (no final.pt) and
    exits with EXIT_STOPPED; --resume then carries on from that step."""
    import os
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(Path(train.__file__).resolve().parents[1]))
    cmd = [sys.executable, "-m", "followerml", "train", "--passes", "100000", "--out", str(run),
           "--log-every", "1", *TINY]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = run / "log.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (log.is_file() and len(log.read_text().splitlines()) >= 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == train.EXIT_STOPPED, out
    assert (run / "checkpoint.pt").is_file() and not (run / "final.pt").exists()
    step = torch.load(run / "checkpoint.pt", weights_only=False)["step"]
    assert step >= 3 and "stopped" in log.read_text().splitlines()[-1]
    assert cli.main(["train", "--passes", str(16 * (step + 2)), "--out", str(run), "--resume", *TINY]) == 0
    assert torch.load(run / "final.pt", weights_only=False)["meta"]["steps"] == step + 2


def test_bench_train_times_every_engine_and_prints_the_ratio(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """scripts/bench_train end to end on a tiny procedural bank: each engine is a real trainer
    process, the JSON holds every round's rate and the last line is the ratio of the medians."""
    from followerml import bench_train

    out = tmp_path / "bench.json"
    assert bench_train.main(["--rounds", "1", "--steps", "4", "--batch", "2", "--bank-pairs", "8",
                             "--threads", "1", "--procedural-only", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result["passes_per_s"]) == set(bench_train.ENGINES)
    assert all(len(r) == 1 and r[0] > 0 for r in result["passes_per_s"].values())
    assert result["ratio"] == pytest.approx(result["median_after"] / result["median_before"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == (f"train_passes_per_s={result['median_after']:.1f} "
                    f"before={result['median_before']:.1f} ratio={result['ratio']:.2f}")
