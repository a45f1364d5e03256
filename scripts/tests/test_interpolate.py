"""followerml interpolate: (1 - alpha) A + alpha B, parameter by parameter, exported with the mix
in the model card."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from followerml import cli, export
from followerml.model import FollowerNet


def _net(seed: int) -> FollowerNet:
    torch.manual_seed(seed)
    return FollowerNet().eval()


def test_the_mix_is_each_parameter_on_the_line_between_the_two(tmp_path: Path) -> None:
    a_onnx = tmp_path / "a.onnx"
    a = _net(1)
    export.export_onnx(a, a_onnx)
    a_onnx.with_suffix(".md").write_text("fine-tuned ...: 550016 passes in all\n")
    b = _net(2)
    meta = {"ws": 0.1, "w": 0.5, "batch": 32, "accum": 1, "world": 1, "passes_target": 9_450_000,
            "init": {"path": "a.onnx", "passes": 550016, "ws": None, "w": None}}
    b_ck = tmp_path / "checkpoint.pt"
    torch.save({"model": b.state_dict(), "meta": meta, "step": 1000}, b_ck)
    sa, sb = a.state_dict(), b.state_dict()
    for alpha in (0.0, 0.25, 1.0):
        out = tmp_path / f"mix_{alpha}.pt"
        assert cli.main(["interpolate", str(a_onnx), str(b_ck), "--alpha", str(alpha), "--out", str(out)]) == 0
        ck = torch.load(out, weights_only=False)
        for k in sb:
            assert torch.allclose(ck["model"][k], (1 - alpha) * sa[k] + alpha * sb[k], atol=1e-6), (alpha, k)
        mix = ck["meta"]["interpolated"]
        # B: 1000 steps of 64 passes on top of the 550 016 it started from.
        assert (mix["alpha"], mix["a_passes"], mix["b_passes"]) == (alpha, 550016, 64000 + 550016)
        assert ck["meta"]["ws"] == 0.1, "B's training metadata stays"
    onnx_path = tmp_path / "mix.onnx"
    assert cli.main(["export", str(tmp_path / "mix_0.25.pt"), str(onnx_path), "--area-gain", "none"]) == 0
    card = onnx_path.with_suffix(".md").read_text()
    assert f"- weights: 0.75 x `{a_onnx}` (550016 passes) + 0.25 x `{b_ck}` (614016 passes)" in card
    assert "image passes (both Siamese branches): 64000 (1000 optimizer steps)" in card and "614016 passes in all" in card


def test_a_bad_alpha_or_a_missing_model_is_refused(tmp_path: Path) -> None:
    b_ck = tmp_path / "final.pt"
    torch.save({"model": _net(3).state_dict(), "meta": {"passes": 96}}, b_ck)
    with pytest.raises(SystemExit, match="alpha"):
        cli.main(["interpolate", str(b_ck), str(b_ck), "--alpha", "1.5", "--out", str(tmp_path / "x.pt")])
    with pytest.raises(SystemExit, match="no such file"):
        cli.main(["interpolate", str(tmp_path / "none.pt"), str(b_ck), "--alpha", "0.5", "--out", str(tmp_path / "x.pt")])
    assert not (tmp_path / "x.pt").exists()


def test_a_fine_tune_of_a_checkpoint_counts_the_passes_behind_it(tmp_path: Path) -> None:
    """--init of a checkpoint.pt (a run stopped mid-way) counts its steps done: before, a
    checkpoint's metadata had no pass count and the fine-tune's card said 0 passes before it."""
    tiny = ["--bank-pairs", "48", "--procedural-only", "--batch", "8", "--threads", "1", "--ramp", "50",
            "--no-progress", "--seed", "7"]
    first, second = tmp_path / "first", tmp_path / "second"
    assert cli.main(["train", "--ws", "0.1", "--passes", "96", "--out", str(first), *tiny]) == 0
    assert cli.main(["train", "--ws", "0.1", "--passes", "32", "--out", str(second), *tiny,
                     "--init", str(first / "checkpoint.pt")]) == 0
    meta = torch.load(second / "final.pt", weights_only=False)["meta"]
    assert meta["init"]["passes"] == 96 and meta["total_passes"] == 128
