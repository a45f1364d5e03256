"""followersim.demo_report, the report at the end of scripts/demo.sh: its numbers on a tiny
synthetic telemetry/truth pair whose errors were worked out by hand, the camera mounting, the
colour Y4M reader, the files it writes, that it imports no torch, and (with a binary) the
report on a real replay of the bundled sample."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from followersim import demo_report as dr

REPO = Path(__file__).resolve().parents[2]


def _tel(frame: int, detected: bool, cam: list[float] | None, body: list[float] | None,
         track: str = "tracking") -> dict:
    return {"t": frame / 30, "frame": frame, "detected": detected, "leader_cam_m": cam,
            "leader_body_m": body, "track": track}


def _truth(frame: int, cam: list[float] | None) -> dict:
    return {"frame": frame, "t": round(frame / 30, 6), "visible": cam is not None, "leader_cam_m": cam}


# Six frames, default mounting (body = (z, x, y) of the camera). By hand:
#   in view: 0, 1, 2, 4, 5 (5 frames); fixes that reached the filter there: 0, 1, 4 -> 60 %
#   (frame 2 has none; frame 5's fix was gated: leader_cam_m without detected is not a fix);
#   frame 3: the leader is out of view and a fix came anyway -> 1 false fix;
#   raw errors: |(0.03, 0.04, 0)| = 5 cm, |(0, 0, 0.11)| = 11 cm, |(0, 0, 0.02)| = 2 cm
#     -> median 5.0 cm, mean 6.0 cm; range ratios 1, 1.055, 1.01 (median 1.01); lateral 5, 0, 0 cm;
#   track errors (body), frames 1, 2, 4, 5 (frame 0 has no track, frame 3 no truth):
#     (2, 0, 0.09) vs (2, 0, 0) = 9 cm; (2, 0.13, 0.04) vs (2, 0.1, 0) = 5 cm;
#     (2, 0, 0) vs (2, 0, 0) = 0; (2.3, 0, 0) vs (2, 0, 0) = 30 cm -> median 7.0 cm, mean 11.0 cm.
TELEMETRY = [
    _tel(0, True, [0.03, 0.04, 2.0], None, "confirming"),
    _tel(1, True, [0.0, 0.0, 2.11], [2.0, 0.0, 0.09]),
    _tel(2, False, None, [2.0, 0.13, 0.04], "coasting"),
    _tel(3, True, [0.0, 0.0, 3.0], [2.0, 0.0, 0.0]),
    _tel(4, True, [0.0, 0.0, 2.02], [2.0, 0.0, 0.0]),
    _tel(5, False, [1.0, 1.0, 1.0], [2.3, 0.0, 0.0]),
]
TRUTH = [_truth(0, [0.0, 0.0, 2.0]), _truth(1, [0.0, 0.0, 2.0]), _truth(2, [0.1, 0.0, 2.0]),
         _truth(3, None), _truth(4, [0.0, 0.0, 2.0]), _truth(5, [0.0, 0.0, 2.0])]


def test_numbers_worked_out_by_hand() -> None:
    ev = dr.evaluate(TELEMETRY, TRUTH)
    assert (ev.frames, ev.visible, ev.detected_visible, ev.detected_hidden) == (6, 5, 3, 1)
    assert ev.detection_rate == pytest.approx(0.6)
    assert ev.fps == pytest.approx(30) and ev.duration_s == pytest.approx(0.2)
    assert sorted(ev.raw_err_m) == pytest.approx([0.02, 0.05, 0.11])
    assert np.median(ev.raw_err_m) == pytest.approx(0.05) and np.mean(ev.raw_err_m) == pytest.approx(0.06)
    assert sorted(ev.raw_range_ratio) == pytest.approx([1.0, 1.01, 1.055])
    assert sorted(ev.raw_lateral_m) == pytest.approx([0.0, 0.0, 0.05])
    assert sorted(ev.track_err_m) == pytest.approx([0.0, 0.05, 0.09, 0.30])
    assert ev.track_states == {"confirming": 1, "tracking": 4, "coasting": 1}
    lines = "\n".join(dr.report_lines(ev, [], "clip.y4m"))
    assert "6 frames, 0.2 s of clip.y4m at 30 fps" in lines
    assert "3 of 5 frames with the leader in view (60.0 %); 1 fixes while it was out of view" in lines
    assert "raw fixes:       localisation error median 5.0 cm, mean 6.0 cm (3 fixes)" in lines
    assert "filtered track:  localisation error median 7.0 cm, mean 11.0 cm (4 frames in view)" in lines
    assert "range 1.01x the true one (median; error median 1 %), lateral (camera x, y) median 0.0 cm" in lines


def test_a_wrong_fix_shows_in_the_error() -> None:
    tel = [dict(r) for r in TELEMETRY]
    tel[4] = _tel(4, True, [0.0, 0.3, 2.4], [2.0, 0.0, 0.0])  # 50 cm off instead of 2 cm
    ev = dr.evaluate(tel, TRUTH)
    assert sorted(ev.raw_err_m) == pytest.approx([0.05, 0.11, 0.5])
    assert "median 11.0 cm, mean 22.0 cm" in "\n".join(dr.report_lines(ev, []))


def test_track_compared_in_the_body_frame_of_the_configured_mounting(tmp_path: Path) -> None:
    cfg = tmp_path / "follower.toml"
    cfg.write_text("[camera]\nmount_pitch_deg = 20.0\nmount_yaw_deg = -5.0\noffset_body_m = [0.1, 0.0, 0.05]\n")
    r, t = dr.camera_mount(cfg)
    assert r @ np.array([0.0, 0.0, 1.0]) == pytest.approx(
        [math.cos(math.radians(20)) * math.cos(math.radians(5)), -math.cos(math.radians(20)) * math.sin(math.radians(5)),
         -math.sin(math.radians(20))])  # camera forward, tilted up 20 deg (z down < 0), turned left
    assert t == pytest.approx([0.1, 0.0, 0.05])
    truth = [_truth(0, [0.2, -0.1, 2.5])]
    body = (r @ np.array([0.2, -0.1, 2.5]) + t).tolist()
    ev = dr.evaluate([_tel(0, True, [0.2, -0.1, 2.5], body)], truth, r, t)
    assert ev.track_err_m == pytest.approx([0.0], abs=1e-12) and ev.raw_err_m == pytest.approx([0.0])
    # The same track read with the default mounting is off by what the mounting moves.
    assert dr.evaluate([_tel(0, True, [0.2, -0.1, 2.5], body)], truth).track_err_m[0] > 0.5
    # Defaults: forward camera at the origin; no [camera] table, or no file, gives the same.
    assert dr.mount_rotation(0, 0, 0) @ np.array([1.0, 2.0, 3.0]) == pytest.approx([3.0, 1.0, 2.0])
    (tmp_path / "empty.toml").write_text("")
    for c in (tmp_path / "empty.toml", tmp_path / "missing.toml", None):
        r0, t0 = dr.camera_mount(c)
        assert r0 == pytest.approx(dr.mount_rotation(0, 0, 0)) and t0 == pytest.approx([0, 0, 0])


def test_mismatched_clip_is_an_error() -> None:
    truth = [dict(x, t=x["t"] + 0.5) for x in TRUTH]
    with pytest.raises(ValueError, match="not the same clip"):
        dr.evaluate(TELEMETRY, truth)
    with pytest.raises(ValueError, match="no line in the truth"):
        dr.evaluate(TELEMETRY, TRUTH[:3])


def _write_y4m(path: Path, w: int, h: int, frames: list[tuple[int, int, int]], cs: str = "420jpeg") -> None:
    with open(path, "wb") as fh:
        fh.write(f"YUV4MPEG2 W{w} H{h} F30:1 C{cs}\n".encode())
        for y, u, v in frames:
            fh.write(b"FRAME\n" + bytes([y]) * (w * h))
            if cs != "mono":
                n = ((w + 1) // 2) * ((h + 1) // 2)
                fh.write(bytes([u]) * n + bytes([v]) * n)


def test_y4m_colour_reader(tmp_path: Path) -> None:
    p = tmp_path / "c.y4m"
    _write_y4m(p, 4, 2, [(100, 128, 178), (50, 178, 128)])
    hdr, it = dr.read_y4m_rgb(p)
    a, b = list(it)
    assert (hdr["W"], hdr["H"], a.shape) == ("4", "2", (2, 4, 3))
    # Full-range BT.601 (JPEG): V = +50 -> R = 100 + 1.402 * 50, G = 100 - 0.714136 * 50.
    assert a[0, 0].tolist() == [170, 64, 100] and (a == a[0, 0]).all()
    assert b[1, 3].tolist() == [50, 33, 139]  # U = +50: G = 50 - 0.344136 * 50, B = 50 + 1.772 * 50
    _write_y4m(p, 3, 2, [(77, 0, 0)], "mono")
    (g,) = list(dr.read_y4m_rgb(p)[1])
    assert g.shape == (2, 3, 3) and (g == 77).all()
    p.write_bytes(b"not a video\n")
    with pytest.raises(ValueError, match="not a Y4M"):
        dr.read_y4m_rgb(p)


def test_main_writes_pictures_and_prints_the_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tel, truth, y4m = tmp_path / "telemetry.jsonl", tmp_path / "truth.jsonl", tmp_path / "overlay.y4m"
    tel.write_text("".join(json.dumps(r) + "\n" for r in TELEMETRY))
    truth.write_text("".join(json.dumps(r) + "\n" for r in TRUTH))
    _write_y4m(y4m, 32, 24, [(40 * i, 128, 128 + 10 * i) for i in range(6)])
    out = tmp_path / "out"
    assert dr.main(["--telemetry", str(tel), "--truth", str(truth), "--overlay", str(y4m), "--out-dir", str(out),
                    "--config", str(tmp_path / "none.toml")]) == 0
    text = capsys.readouterr().out
    assert "median 5.0 cm, mean 6.0 cm" in text and "(60.0 %)" in text
    from PIL import Image

    for name in ("overlay.gif", "overlay_frames.png", "position.png"):
        assert (out / name).stat().st_size > 0 and name in text
    gif = Image.open(out / "overlay.gif")
    assert gif.size == (32, 24) and gif.n_frames == 3  # every other frame
    assert Image.open(out / "position.png").format == "PNG"
    # A telemetry file of another clip is an error with a message, not a traceback.
    truth.write_text("".join(json.dumps(dict(r, t=r["t"] + 1)) + "\n" for r in TRUTH))
    assert dr.main(["--telemetry", str(tel), "--truth", str(truth), "--out-dir", str(out)]) == 1


def test_imports_no_torch_nor_the_training_side() -> None:
    """The demo's venv has no torch, cv2 or scipy: the report must not pull them in, and of
    followerml only the numpy-only modules it shares (the forward model, the Y4M reader)."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import followersim.demo_report, followerml.y4m; "
            "ok = {'followerml', 'followerml.forward', 'followerml.y4m'}; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'cv2', 'scipy', 'skimage') "
            "or (m.startswith('followerml') and m not in ok)]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code, str(REPO / "scripts")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_report_on_a_real_replay_of_the_sample(tmp_path: Path) -> None:
    """What scripts/demo.sh does, with whichever binary there is: the report runs on the real
    telemetry and overlay, and the shipped model finds the leader in the bundled sample."""
    from hardening import common

    exe = common.find_binary(required=False)
    if exe is None:
        pytest.skip("no target/release/follower or target/debug/follower (run cargo build)")
    fx = REPO / "tests" / "fixtures"
    tel, ovl = tmp_path / "telemetry.jsonl", tmp_path / "overlay.y4m"
    r = subprocess.run([str(exe), "replay", str(fx / "sample_flight.y4m"), "--telemetry", str(tel), "--overlay", str(ovl)],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    ev = dr.evaluate(dr.read_jsonl(tel), dr.read_jsonl(fx / "sample_flight_truth.jsonl"),
                     *dr.camera_mount(REPO / "config" / "follower.toml"))
    assert ev.frames == 240 and ev.visible == 210
    assert ev.detection_rate > 0.9 and ev.detected_hidden <= 3
    assert float(np.median(ev.raw_err_m)) < 0.8 and float(np.median(ev.raw_lateral_m)) < 0.1
    hdr, frames = dr.read_y4m_rgb(ovl)
    first = next(frames)
    assert first.shape == (int(hdr["H"]), int(hdr["W"]), 3)
