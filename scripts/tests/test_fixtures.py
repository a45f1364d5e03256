"""The replay clip for the Rust side: format, size, truth records, the absent stretch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from followerml import fixtures
from followerml.camera import Camera


def test_replay_clip(tmp_path: Path) -> None:
    y4m, tj = fixtures.write_clip(tmp_path)
    assert y4m.stat().st_size <= 1.5 * 1024 * 1024
    frames, head = fixtures.read_y4m(y4m)
    assert head["W"] == "96" and head["H"] == "72" and head["F"] == "24:1" and head["C"] == "mono"
    assert frames.shape == (144, 72, 96)
    truth = [json.loads(x) for x in tj.read_text().splitlines()]
    assert [r["frame"] for r in truth] == list(range(144))
    assert truth[24]["t"] == 1.0
    absent = [r["frame"] for r in truth if r["leader_cam_m"] is None]
    assert len(absent) == 36 and absent == list(range(absent[0], absent[0] + 36))  # 1.5 s
    assert all(not truth[i]["visible"] for i in absent)
    zs = [r["leader_cam_m"][2] for r in truth if r["leader_cam_m"] is not None]
    assert 1.0 <= min(zs) and max(zs) <= 4.0
    # Where the leader is visible the frame differs from the absent background statistics:
    # the projected centre is inside the image.
    cam = Camera()
    for r in truth:
        if r["visible"]:
            u, v = cam.project(np.array(r["leader_cam_m"]))
            assert 0 <= u < 96 and 0 <= v < 72


def test_pgm_roundtrip(tmp_path: Path) -> None:
    img = (np.arange(72 * 96) % 251).astype(np.uint8).reshape(72, 96)
    p = tmp_path / "f.pgm"
    fixtures.write_pgm(p, img)
    assert p.read_bytes().startswith(b"P5\n96 72\n255\n")
    assert np.array_equal(fixtures.read_pgm(p), img)


def test_golden_frames_match_onnxruntime(tmp_path: Path) -> None:
    import torch

    from followerml import export
    from followerml.model import FollowerNet

    y4m, _ = fixtures.write_clip(tmp_path)
    model = tmp_path / "m.onnx"
    torch.manual_seed(5)
    net = FollowerNet().eval()
    with torch.no_grad():
        net.deconv2.bias.fill_(0.1)  # a live output, so the comparison has something to compare
    export.export_onnx(net, model)
    idx_path = fixtures.write_golden(model, y4m, tmp_path / "golden")
    idx = json.loads(idx_path.read_text())
    assert idx["model_sha256"] == export.sha256(model)
    assert idx["frames"] == [f"frame_{k:02d}" for k in range(len(fixtures.GOLDEN_FRAMES))] + [fixtures.RESIZED_GOLDEN]
    frames, _ = fixtures.read_y4m(y4m)
    for name, src in zip(idx["frames"], fixtures.GOLDEN_FRAMES):
        img = fixtures.read_pgm(tmp_path / "golden" / f"{name}.pgm")
        assert np.array_equal(img, frames[src])
        raw = (tmp_path / "golden" / f"{name}.heatmap.f32").read_bytes()
        assert len(raw) == 72 * 96 * 4
        hm = np.frombuffer(raw, "<f4").reshape(72, 96)
        # Checked against torch on the same weights, an implementation independent of the
        # onnxruntime that wrote the file (as the Rust parity test checks ort against it).
        with torch.no_grad():
            ref = net(torch.from_numpy(img.astype(np.float32) / 255)[None, None])[0, 0].numpy()
        assert np.abs(hm - ref).max() <= 1e-5 * max(1.0, float(np.abs(ref).max()))
    # The full-size frame: its heatmap is the model on cv2's area resize of it (what the Rust
    # parity test compares its own resize against).
    import cv2

    big = fixtures.read_pgm(tmp_path / "golden" / f"{fixtures.RESIZED_GOLDEN}.pgm")
    assert big.shape == (240, 320)
    hm = np.frombuffer((tmp_path / "golden" / f"{fixtures.RESIZED_GOLDEN}.heatmap.f32").read_bytes(), "<f4")
    small = cv2.resize(big.astype(np.float32) / 255, (96, 72), interpolation=cv2.INTER_AREA)
    with torch.no_grad():
        ref = net(torch.from_numpy(small)[None, None])[0, 0].numpy()
    assert np.abs(hm.reshape(72, 96) - ref).max() <= 1e-5 * max(1.0, float(np.abs(ref).max()))
