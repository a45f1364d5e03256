"""Hand labels of the webcam clip (file format, bounds) and the metrics on them, with synthetic heatmaps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from followerml import labels, paths

needs_clip = pytest.mark.skipif(not paths.have_data(paths.WEBCAM_NAME),
                                reason=paths.skip_reason(paths.WEBCAM_NAME))
H, W = 72, 96


def test_label_file_parses_and_boxes_lie_inside_the_frame() -> None:
    raw = json.loads(labels.LABELS_PATH.read_text())
    assert raw["source"] == "webcam_square.zip" and raw["frame_size"] == [64, 48]
    assert len(raw["method"]) > 100
    lab = labels.load_labels()
    assert len(lab) >= 150
    assert all(0 <= i < 665 for i in lab)
    present = [lb for lb in lab.values() if lb.box is not None]
    assert len(present) >= 150
    for i, lb in lab.items():
        if lb.box is None:
            continue
        x0, y0, x1, y1 = lb.box
        assert 0 <= x0 < x1 <= 64 and 0 <= y0 < y1 <= 48, (i, lb.box)
    # spread over the whole clip, not one stretch of it
    assert min(lab) < 20 and max(lab) > 645 and max(np.diff(sorted(lab))) <= 8


def test_load_labels_refuses_a_malformed_box(tmp_path: Path) -> None:
    p = tmp_path / "l.json"
    p.write_text(json.dumps({"labels": {"0": [1, 2, 3], "4": "absent"}}))
    with pytest.raises(ValueError):
        labels.load_labels(p)
    p.write_text(json.dumps({"labels": {"0": {"box": [1, 2, 3, 4], "partial": True}, "4": "absent"}}))
    lab = labels.load_labels(p)
    assert lab[0] == labels.Label((1, 2, 3, 4), True) and lab[4].box is None


def blob(p: np.ndarray, x: int, y: int, r: int = 1, v: float = 1.0) -> None:
    p[y - r:y + r + 1, x - r:x + r + 1] = v


def test_score_hit_wrong_miss_far_fp_by_hand() -> None:
    box = (30.0, 20.0, 45.0, 35.0)
    p = np.zeros((5, H, W), np.float32)
    blob(p[0], 37, 27)  # 3x3 at the box centre: hit, no far FP
    blob(p[1], 80, 60)  # far away only: wrong and far FP
    p[2, 60, 80] = 1.0  # one pixel (< min_area_px): ignored -> miss
    blob(p[3], 37, 27)
    blob(p[3], 80, 60, r=2)  # a larger far blob is the chosen one: wrong, far FP
    blob(p[4], 10, 10)  # absent frame: any kept blob is a far FP
    recs = labels.score(p, [box, box, box, box, None])
    assert [r["outcome"] for r in recs] == ["hit", "wrong", "miss", "wrong", "detect"]
    assert [r["far_fp"] for r in recs] == [False, True, False, True, True]
    assert recs[0]["err_px"] == pytest.approx(0.0)  # centroid (37.5, 27.5) = box centre
    assert recs[1]["err_px"] is None and recs[2]["blobs"] == 0 and recs[3]["blobs"] == 2


def test_score_near_blob_is_no_far_fp_and_ties_go_to_the_larger_mass() -> None:
    box = (30.0, 20.0, 45.0, 35.0)
    p = np.zeros((2, H, W), np.float32)
    blob(p[0], 37, 27)
    blob(p[0], 52, 27)  # pixel centres 51.5.. : 6.5 px right of the box -> near, not far
    blob(p[1], 37, 27, v=0.9)
    blob(p[1], 70, 27, v=1.0)  # same area, larger mass: chosen -> wrong
    r0, r1 = labels.score(p, [box, box])
    assert r0["outcome"] == "hit" and not r0["far_fp"]
    assert r1["outcome"] == "wrong" and r1["far_fp"]


def test_static_share() -> None:
    p = np.zeros((10, H, W), np.float32)
    p[:, 5, 5] = 1.0  # one pixel fires on every frame
    s = labels.static_share(p)
    assert s["share"] == pytest.approx(1.0) and s["pixel_fraction"] == pytest.approx(1 / (H * W))
    p[:4, 40, 40] = 1.0  # fires on 4 of 10 frames: not static
    assert labels.static_share(p)["share"] == pytest.approx(10 / 14)
    assert labels.static_share(np.zeros((3, H, W)))["share"] == 0.0


def test_model_size_reads_the_onnx_input(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("frame", TensorProto.FLOAT, [1, 1, 144, 192])
    y = helper.make_tensor_value_info("heatmap", TensorProto.FLOAT, [1, 1, 144, 192])
    g = helper.make_graph([helper.make_node("Identity", ["frame"], ["heatmap"])], "id", [x], [y])
    f = tmp_path / "id.onnx"
    onnx.save(helper.make_model(g), str(f))
    assert labels.model_size(f) == (192, 144)
    assert labels.model_size(torch.nn.Identity()) == labels.DEFAULT_SIZE


class Replay(torch.nn.Module):
    """A fake model: returns the given heatmaps [N, H, W] in order, checking the input size."""

    def __init__(self, maps: np.ndarray) -> None:
        super().__init__()
        self.maps = torch.from_numpy(maps.astype(np.float32))
        self.i = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assert tuple(x.shape[1:]) == (1, *self.maps.shape[1:])
        out = self.maps[self.i:self.i + len(x)]
        self.i += len(x)
        return out[:, None]


def fake_maps(where: str, size: tuple[int, int] = (W, H), n: int = 665) -> np.ndarray:
    """Heatmaps with a 3x3 blob at each labelled box's centre ("centre"), at the image corner
    farthest from the box ("far"), or one pixel firing on every frame ("static")."""
    w, h = size
    maps = np.zeros((n, h, w), np.float32)
    if where == "static":
        maps[:, 3, 3] = 1.0
        return maps
    sx, sy = w / 64, h / 48
    for i, lb in labels.load_labels().items():
        x0, y0, x1, y1 = lb.box
        cx, cy = (x0 + x1) / 2 * sx, (y0 + y1) / 2 * sy
        if where == "far":
            cx, cy = (2 if cx > w / 2 else w - 3), (2 if cy > h / 2 else h - 3)
        blob(maps[i], int(cx), int(cy))
    return maps


@needs_clip
def test_webcam_metrics_with_fake_models() -> None:
    r = labels.webcam_metrics(Replay(fake_maps("centre")))
    n = r["present"]
    assert n >= 150 and r["frames"] == n + r["absent"]
    assert r["hits"] == n and r["hit_rate"] == 1.0 and r["detection_rate"] == 1.0
    assert r["far_fp_frames"]["present"] == 0 and r["median_centroid_err_px"] < 1.0
    assert r["static"]["share"] < 0.2

    r = labels.webcam_metrics(Replay(fake_maps("far")))
    assert r["wrong"] == n and r["hit_rate"] == 0.0 and r["detection_rate"] == 1.0
    assert r["far_fp_frames"]["present"] == n and r["median_centroid_err_px"] is None

    r = labels.webcam_metrics(Replay(fake_maps("static")))
    assert r["misses"] == n and r["detection_rate"] == 0.0  # one pixel < min_area_px
    assert r["static"]["share"] == pytest.approx(1.0)
    assert r["static"]["pixel_fraction"] == pytest.approx(1 / (H * W))

    # a model at another input size: frames resized to it, boxes scaled to it
    r = labels.webcam_metrics(Replay(fake_maps("centre", (192, 144))), size=(192, 144))
    assert r["input_size"] == [192, 144] and r["hit_rate"] == 1.0


def test_compare_sheet_puts_each_models_firing_pixels_side_by_side() -> None:
    """`followerml label compare`: frame, then per model its pixels at P >= h_m in red and P."""
    frames = np.full((2, H, W), 128, np.uint8)
    fires = np.zeros((2, H, W), np.float32)
    fires[:, 5, 7] = 1.0
    fires[1, 10, 20] = 0.5  # under h_m: gray in the heatmap column, not red
    sheet = labels.compare_sheet([Replay(fires), Replay(np.zeros((2, H, W), np.float32))], frames, scale=2)
    assert sheet.shape == (2 * H * 2, 5 * W * 2, 3)
    red = (0, 0, 255)
    tile = lambda row, col: sheet[row * 2 * H:(row + 1) * 2 * H, col * 2 * W:(col + 1) * 2 * W]  # noqa: E731
    for row in (0, 1):
        assert tuple(tile(row, 1)[5 * 2, 7 * 2]) == red, "model 1 fires at (7, 5)"
        assert (tile(row, 1) == red).all(axis=2).sum() == 4, "one pixel, 2x2 when upscaled"
        assert tuple(tile(row, 2)[5 * 2, 7 * 2]) == (255, 255, 255)
        assert not (tile(row, 3) == red).all(axis=2).any(), "model 2 fires nowhere"
        assert tuple(tile(row, 0)[0, 0]) == (128, 128, 128), "the frame itself first"
    assert tuple(tile(1, 2)[20, 40]) == (127, 127, 127) and tuple(tile(1, 1)[20, 40]) == (128, 128, 128)


@needs_clip
def test_the_flight_binary_keeps_the_shipped_models_track_on_the_real_clip() -> None:
    """`followerml label flight`: all 665 webcam frames through `follower replay` (track mode, the
    project's config); the fix it steers by lies in the hand-drawn box. Measured 167 of 167 with
    the shipped Siamese model (2026-12-21): a model or a tracker change that loses the real
    leader on more than 8 labelled frames fails here."""
    from followerml import flightbin

    exe, model = flightbin.find_binary(), paths.MODELS_DIR / "follower_siamese_96x72.onnx"
    if exe is None or not model.is_file():
        pytest.skip("needs the follower binary and the shipped model (scripts/setup.sh)")
    r = labels.flight_metrics(model, binary=exe)
    assert r["frames_replayed"] == 665 and r["present"] == r["labelled"] >= 150
    assert r["hit"] + r["wrong"] + r["miss"] == r["present"]
    assert r["hit_rate"] >= 0.95, f"hit {r['hit']} of {r['present']}, wrong {r['wrong']}, no fix {r['miss']}"
    assert r["far"] <= 2, f"{r['far']} fixes far from the leader"
    assert r["config"]["measure.blob"] == "track"


@needs_clip
def test_label_flight_sets_config_values_over_the_projects(capsys: pytest.CaptureFixture[str]) -> None:
    """``label flight --set``: the values reach the binary (one it refuses fails the replay, naming
    the key) and are recorded beside the figures."""
    from followerml import flightbin

    exe, model = flightbin.find_binary(), paths.MODELS_DIR / "follower_siamese_96x72.onnx"
    if exe is None or not model.is_file():
        pytest.skip("needs the follower binary and the shipped model (scripts/setup.sh)")
    bad = flightbin.parse_set(["measure.reacquire_area_ratio=0.5"])
    with pytest.raises(labels.FlightError, match="measure.reacquire_area_ratio"):
        labels.flight_metrics(model, binary=exe, overrides=bad)
    r = labels.flight_metrics(model, binary=exe, overrides=flightbin.parse_set(["measure.reacquire_after_s=0.0"]))
    assert r["config"]["measure.reacquire_after_s"] == 0.0 and r["present"] >= 150
    from followerml.provenance import sha256_file

    assert r["binary_sha256"] == sha256_file(exe), "the figure names the binary that picked"
    # ... and the config it picked with, whichever model it ran.
    baseline = paths.MODELS_DIR / "follower_baseline_96x72.onnx"
    same = labels.flight_metrics(baseline, binary=exe, overrides=flightbin.parse_set(["measure.reacquire_after_s=0.0"]))
    default = labels.flight_metrics(baseline, binary=exe)
    assert same["config_sha256"] == r["config_sha256"] != default["config_sha256"]
    # From the command line, a value the binary refuses or a malformed --set is one clear line.
    from followerml import cli

    assert cli.main(["label", "flight", str(model), "--set", "measure.reacquire_area_ratio=0.5"]) == 1
    err = capsys.readouterr().err
    assert "measure.reacquire_area_ratio" in err and "Traceback" not in err
    assert cli.main(["label", "flight", str(model), "--set", "measure.reacquire_after_s"]) == 2
    assert "SECTION.KEY=VALUE" in capsys.readouterr().err
