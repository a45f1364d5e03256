"""Unit tests of the closed-loop simulator (scripts/followersim): scenario format, autopilot
rules, airframe dynamics, leader paths, camera geometry, metrics, and the loop itself with the
ground-truth stand-in controller. None of these needs the binary or a model."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from followersim import autopilot as ap
from followersim import scenario as scmod
from followersim.dynamics import Follower
from followersim.geometry import camera_from_body, euler_to_matrix, matrix_to_euler
from followersim.leader import Leader, Waypoints, pyramid_points
from followersim.scenario import AutopilotSpec, FollowerSpec, LeaderSpec, Scenario

SCEN_DIR = Path(__file__).resolve().parents[1] / "scenarios"


# -- scenario format ---------------------------------------------------------------------------

def test_every_bundled_scenario_loads() -> None:
    files = sorted(SCEN_DIR.glob("*.toml"))
    assert len(files) >= 8
    names = set()
    for f in files:
        s = scmod.load(f)
        assert s.name == f.stem, f"{f.name}: name should match the file name"
        assert s.n_frames > 0
        names.add(s.name)
    for need in ("vertical_circle", "pyramid", "fast_manoeuvre", "leave_fov", "random_smooth", "ci_short"):
        assert need in names


@pytest.mark.parametrize("text, key", [
    ("duration_s = 10\n[leader]\nradius = 1\n", "leader.radius"),
    ("durations = 3\n", "durations"),
    ("[leader]\nradius_m = -1\n", "leader.radius_m"),
    ("[leader]\npath = \"spiral\"\n", "leader.path"),
    ("[leader]\norigin_m = [1, 2]\n", "leader.origin_m"),
    ("[camera]\nwidth = 90\n", "camera.width"),
    ("[autopilot]\nmode_switches = [[3.0, \"acro\"]]\n", "autopilot.mode_switches[0]"),
    ("fps = nan\n", "fps"),
    ("[leader]\npath = \"waypoints\"\n", "leader.waypoints_m"),
    ("seed = 1.5\n", "seed"),
])
def test_bad_scenarios_name_the_key(tmp_path: Path, text: str, key: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(scmod.ScenarioError) as e:
        scmod.load(p)
    assert key in str(e.value), str(e.value)
    assert "bad.toml" in str(e.value)


def test_readme_documents_every_key_with_its_default() -> None:
    readme = (SCEN_DIR / "README.md").read_text()
    sections = {"": Scenario}
    for f in dataclasses.fields(Scenario):
        if dataclasses.is_dataclass(f.type) or f.name in ("camera", "leader", "formation", "follower",
                                                           "autopilot", "background", "clutter", "metrics"):
            sections[f.name] = type(getattr(Scenario(), f.name))
    parts = re.split(r"^## ", readme, flags=re.M)
    for sec, cls in sections.items():
        if sec:
            body = next((p for p in parts if p.startswith(f"`[{sec}]`")), None)
            assert body is not None, f"README has no section for [{sec}]"
        else:
            body = next(p for p in parts if p.startswith("Top level"))
        inst = cls()
        for f in dataclasses.fields(cls):
            if f.name == "source" or (not sec and dataclasses.is_dataclass(getattr(inst, f.name))):
                continue
            row = re.search(rf"^\| `{f.name}` \|[^|]*\|([^|]*)\|", body, flags=re.M)
            assert row, f"README does not document {sec}.{f.name}"
            default = getattr(inst, f.name)
            if f.name == "name":
                continue
            cell = row.group(1).strip().strip("`")
            if isinstance(default, bool):
                assert cell == str(default).lower(), f"{sec}.{f.name}: README says {cell}, code {default}"
            elif isinstance(default, (int, float)):
                assert float(cell) == float(default), f"{sec}.{f.name}: README says {cell}, code {default}"
            elif isinstance(default, str):
                assert cell.strip('"') == default, f"{sec}.{f.name}: README says {cell}, code {default!r}"
            elif isinstance(default, tuple):
                assert json.loads(cell) == [list(x) if isinstance(x, tuple) else x for x in default], \
                    f"{sec}.{f.name}: README says {cell}, code {default}"


# -- geometry ----------------------------------------------------------------------------------

def test_euler_roundtrip_and_camera_axes() -> None:
    for rpy in ((0.1, -0.2, 0.3), (0.0, 0.0, -2.5), (-0.4, 0.3, 1.0)):
        assert np.allclose(matrix_to_euler(euler_to_matrix(*rpy)), rpy)
    c = camera_from_body()
    assert np.allclose(c @ [1, 0, 0], [0, 0, 1])  # forward -> optical axis
    assert np.allclose(c @ [0, 1, 0], [1, 0, 0])  # right -> image x
    assert np.allclose(c @ [0, 0, 1], [0, 1, 0])  # down -> image y
    up = camera_from_body(mount_pitch_deg=10.0)
    # A camera tilted up sees a point straight ahead below its axis (positive image y).
    assert (up @ [1, 0, 0])[1] > 0


# -- autopilot rules ---------------------------------------------------------------------------

def _sp(core: ap.Px4Offboard, t: float, v=(0.1, 0.0, 0.0), frame=8, mask=3527, sysid=1) -> ap.Setpoint:
    v = np.asarray(v, float)
    reason = core.check_setpoint(frame, mask, v, 0.0, sysid)
    sp = ap.Setpoint(t, int(t * 1000), frame, mask, v, 0.0, reason == "", reason)
    core.on_setpoint(t, sp)
    return sp


def test_offboard_needs_more_than_one_second_of_stream() -> None:
    core = ap.Px4Offboard(AutopilotSpec())
    assert not core.request_mode(0.0, "offboard", "pilot")
    for k in range(31):
        _sp(core, k / 30)
    assert core.stream_age(1.0) == pytest.approx(1.0)
    assert not core.request_mode(1.0, "offboard", "pilot"), "exactly 1 s is not more than 1 s"
    assert core.mode == "position"
    _sp(core, 1.05)
    assert core.request_mode(1.05, "offboard", "pilot")
    assert core.mode == "offboard"
    assert [e.kind for e in core.events] == ["offboard_refused", "offboard_refused", "mode"]


def test_stream_gap_restarts_the_count() -> None:
    core = ap.Px4Offboard(AutopilotSpec())
    for k in range(40):
        _sp(core, k / 30)
    _sp(core, 2.0)  # 0.7 s gap: slower than 2 Hz, a new stream
    assert core.stream_age(2.0) == 0.0
    assert not core.request_mode(2.0, "offboard", "pilot")


def test_offboard_loss_failsafe_after_com_of_loss_t() -> None:
    core = ap.Px4Offboard(AutopilotSpec(loss_action="land"))
    for k in range(60):
        _sp(core, k / 30)
    assert core.request_mode(2.0, "offboard", "pilot")
    last = 59 / 30
    core.update(last + 0.99)
    assert core.mode == "offboard"
    core.update(last + 1.01)
    assert core.mode == "land"
    assert core.events[-1].kind == "offboard_loss"
    v, _ = core.velocity_target(0.0)
    assert v[2] > 0  # descending
    # It does not come back by itself when setpoints resume.
    _sp(core, last + 1.1)
    core.update(last + 1.2)
    assert core.mode == "land"


@pytest.mark.parametrize("frame, mask, sysid, word", [
    (1, 3527, 1, "coordinate_frame"),
    (9, 3527, 1, "coordinate_frame"),
    (8, 0, 1, "type_mask"),
    (8, 3527, 2, "target_system"),
])
def test_only_frame_8_velocity_setpoints_count(frame: int, mask: int, sysid: int, word: str) -> None:
    core = ap.Px4Offboard(AutopilotSpec())
    for k in range(60):
        sp = _sp(core, k / 30, frame=frame, mask=mask, sysid=sysid)
    assert not sp.accepted and word in sp.reason
    assert core.last_setpoint is None
    assert not core.request_mode(2.0, "offboard", "pilot")
    assert sum(core.refused.values()) == 60


def test_non_finite_setpoint_is_refused() -> None:
    core = ap.Px4Offboard(AutopilotSpec())
    sp = _sp(core, 0.0, v=(math.nan, 0, 0))
    assert not sp.accepted


def test_body_ned_velocity_is_rotated_by_yaw_only() -> None:
    core = ap.Px4Offboard(AutopilotSpec())
    for k in range(40):
        _sp(core, k / 30, v=(0.1, 0.0, 0.05))
    assert core.request_mode(40 / 30, "offboard", "pilot")
    v, _ = core.velocity_target(math.pi / 2)  # facing east
    assert np.allclose(v, [0.0, 0.1, 0.05], atol=1e-12)
    core.request_mode(2.0, "position", "pilot")
    v, _ = core.velocity_target(math.pi / 2)
    assert np.allclose(v, 0.0), "outside OFFBOARD the setpoints do not move the vehicle"


def test_custom_mode_encoding_is_px4s() -> None:
    assert ap.MODE_CUSTOM["offboard"] == 6 << 16 == 393216
    assert ap.MODE_CUSTOM["position"] >> 16 & 0xFF == 3
    assert ap.custom_mode_name(ap.MODE_CUSTOM["hold"]) == "hold"


def test_mavlink_autopilot_over_udp() -> None:
    """A pymavlink companion talks to the emulated autopilot over loopback UDP."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    core = ap.Px4Offboard(AutopilotSpec())
    port = ap.free_udp_port()
    auto = ap.MavlinkAutopilot(core, port, listen=True)
    comp = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191,
                                      dialect="common")
    try:
        m = mavutil.mavlink
        comp.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        deadline = time.monotonic() + 3
        while auto.companion_heartbeats == 0 and time.monotonic() < deadline:
            auto.poll(0.0, timeout=0.05)
        assert auto.companion_heartbeats == 1 and not auto.companion_bad_heartbeat
        auto.send_heartbeat(0.0)
        hb = comp.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and hb.autopilot == m.MAV_AUTOPILOT_PX4
        assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == ap.MODE_CUSTOM["position"]

        def command_mode(t: float) -> int:
            comp.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline:
                auto.poll(t, timeout=0.05)
                ack = comp.recv_match(type="COMMAND_ACK", blocking=False)
                if ack is not None:
                    return int(ack.result)
            raise AssertionError("no COMMAND_ACK")

        assert command_mode(0.0) == m.MAV_RESULT_TEMPORARILY_REJECTED
        for k in range(40):
            comp.mav.set_position_target_local_ned_send(int(k * 1000 / 30), 1, 1, 8, 3527, 0, 0, 0,
                                                        0.05, 0.0, 0.0, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + 3
        while len(auto.setpoints) < 40 and time.monotonic() < deadline:
            auto.poll(0.0, timeout=0.05)
        assert len(auto.setpoints) == 40 and all(sp.accepted for sp in auto.setpoints)
        assert [sp.time_boot_ms for sp in auto.setpoints][:3] == [0, 33, 66]
        for sp in auto.setpoints:
            core.on_setpoint(sp.time_boot_ms / 1000, sp)
        assert command_mode(1.4) == m.MAV_RESULT_ACCEPTED
        assert core.mode == "offboard"
    finally:
        comp.close()
        auto.close()


# -- dynamics ----------------------------------------------------------------------------------

def test_first_order_lag_and_acceleration_limit() -> None:
    spec = FollowerSpec(tau_s=0.3, max_accel_mps2=10.0, wind_std_mps=0.0, pos_noise_m=0.0)
    f = Follower.at(spec, np.random.default_rng(0), np.zeros(3))
    for _ in range(30):  # 0.3 s at 100 Hz frames
        f.step(0.01, np.array([0.2, 0.0, 0.0]))
    assert f.state().velocity[0] == pytest.approx(0.2 * (1 - math.exp(-1)), rel=0.02)
    slow = Follower.at(dataclasses.replace(spec, max_accel_mps2=0.1), np.random.default_rng(0), np.zeros(3))
    slow.step(0.5, np.array([0.2, 0.0, 0.0]))
    assert slow.state().velocity[0] == pytest.approx(0.05, rel=1e-6)
    assert np.linalg.norm(slow.state().accel) <= 0.1 + 1e-9


def test_noise_is_seeded_and_small() -> None:
    spec = FollowerSpec()
    a = Follower.at(spec, np.random.default_rng(5), np.zeros(3))
    b = Follower.at(spec, np.random.default_rng(5), np.zeros(3))
    for _ in range(300):
        a.step(1 / 30, np.zeros(3))
        b.step(1 / 30, np.zeros(3))
    assert np.array_equal(a.state().position, b.state().position)
    assert 0 < np.linalg.norm(a.state().position) < 0.5  # drifts a little in the wind


# -- leader paths ------------------------------------------------------------------------------

def test_circle_radius_period_and_start_at_rest() -> None:
    spec = LeaderSpec(path="circle", radius_m=0.5, period_s=20.0, ramp_s=2.0, wobble_deg=0.0)
    ld = Leader(spec, np.random.default_rng(0))
    o = np.asarray(spec.origin_m)
    for t in np.linspace(0, 60, 200):
        d = ld.position(t) - o
        assert d[0] == pytest.approx(0.0) and np.linalg.norm(d) == pytest.approx(0.5)
    assert np.linalg.norm(ld.state(0.0).velocity) < 1e-3
    assert np.linalg.norm(ld.state(10.0).velocity) == pytest.approx(2 * math.pi * 0.5 / 20, rel=1e-3)
    # One revolution after the ramp: back to the same point.
    assert np.allclose(ld.position(5.0), ld.position(25.0), atol=1e-9)


def test_waypoints_respect_speed_and_reach_each_point() -> None:
    pts = [np.zeros(3), np.array([1.0, 0, 0]), np.array([1.0, 1.0, -0.5])]
    w = Waypoints(pts, speed=0.3, accel=0.5, dwell=1.0, loop=False)
    ts = np.arange(0, w.period + 2, 0.01)
    p = np.stack([w.offset(t) for t in ts])
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.01
    assert v.max() <= 0.3 + 1e-6
    for q in pts:
        assert np.min(np.linalg.norm(p - q, axis=1)) < 1e-6
    assert np.allclose(p[-1], pts[-1])


def test_pyramid_visits_apex_and_loops() -> None:
    pts = pyramid_points(1.0, 0.6)
    assert min(p[2] for p in pts) == pytest.approx(-0.6)
    w = Waypoints(pts, speed=0.1, accel=0.1, dwell=0.0, loop=True)
    assert np.allclose(w.offset(0.0), w.offset(w.period))


def test_random_path_peak_speed() -> None:
    spec = LeaderSpec(path="random", max_speed_mps=0.12, ramp_s=0.0)
    ld = Leader(spec, np.random.default_rng(3))
    ts = np.arange(0, 120, 0.05)
    p = np.stack([ld.position(t) for t in ts])
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.05
    assert 0.08 < v.max() <= 0.12 * 1.02


def test_hidden_intervals() -> None:
    ld = Leader(LeaderSpec(hidden=((1.0, 2.0),)), np.random.default_rng(0))
    assert not ld.state(0.99).hidden and ld.state(1.0).hidden and not ld.state(2.0).hidden


# -- camera ------------------------------------------------------------------------------------

def _flat_scene(**kw) -> Scenario:
    sc = Scenario(name="t", duration_s=1.0, seed=1)
    return scmod.replace(sc, background__kind="flat", camera__noise_sigma=0.0, leader__airframe="procedural", **kw)


def test_rendered_leader_sits_at_its_projection() -> None:
    """The leader's bounding-box centre at a known camera position lands on the contract's
    projection, and far off-axis it is not visible."""
    from followersim.scene import CameraSim

    from followerml.camera import Camera

    sc = _flat_scene()
    cs = CameraSim(sc, np.random.default_rng(0))
    cam = Camera()
    view = cs.view(np.zeros(3), np.eye(3))
    for p_world in (np.array([2.0, 0.3, -0.2]), np.array([3.0, -0.5, 0.3]), np.array([1.5, 0.0, 0.0])):
        img, truth = cs.frame(0, 0.0, view, p_world, np.eye(3), False)
        assert truth.visible
        # World NED with identity attitude: camera = (east, down, north).
        assert np.allclose(truth.leader_cam_m, [p_world[1], p_world[2], p_world[0]])
        u, v = cam.project(truth.leader_cam_m)
        dark = img < 100  # the airframe is darker than the flat 0.5 background in most parts
        ys, xs = np.nonzero(img.astype(int) != 128)
        assert xs.min() <= u <= xs.max() + 1 and ys.min() <= v <= ys.max() + 1
        # Everything drawn lies within the projected airframe's vertices, and fills them (its
        # 2-D box is not centred on u, v off-axis: perspective makes near parts larger).
        from followerml import render as fml_render

        pv = fml_render.projected_vertices(fml_render.Pose(tuple(truth.leader_cam_m)), cam, mask_only=False)
        assert xs.min() == pytest.approx(pv[:, 0].min(), abs=1.5) and xs.max() + 1 == pytest.approx(pv[:, 0].max(), abs=1.5)
        assert ys.min() == pytest.approx(pv[:, 1].min(), abs=1.5) and ys.max() + 1 == pytest.approx(pv[:, 1].max(), abs=1.5)
        assert dark.any()
        # Width about 0.50 m at that range (wider off-axis: the near arms are nearer).
        assert xs.max() + 1 - xs.min() == pytest.approx(cam.fx * 0.5 / truth.leader_cam_m[2], rel=0.25)
    _, truth = cs.frame(0, 0.0, view, np.array([2.0, 2.0, 0.0]), np.eye(3), False)
    assert not truth.visible
    img, truth = cs.frame(0, 0.0, view, np.array([2.0, 0.0, 0.0]), np.eye(3), True)
    assert not truth.visible and (img == 128).all()


def test_photo_wall_moves_with_the_follower() -> None:
    """Parallax: when the follower moves right, the wall behind the leader moves left."""
    import cv2

    from followersim.scene import CameraSim

    sc = scmod.replace(Scenario(name="t", duration_s=1.0, seed=2), background__kind="photo",
                       background__photo="brick", camera__noise_sigma=0.0)
    cs = CameraSim(sc, np.random.default_rng(0))
    far = np.array([0.0, 0.0, 100.0])  # leader out of the way (behind)
    a, _ = cs.frame(0, 0.0, cs.view(np.zeros(3), np.eye(3)), far, np.eye(3), True)
    b, _ = cs.frame(0, 0.0, cs.view(np.array([0.0, 0.5, 0.0]), np.eye(3)), far, np.eye(3), True)
    (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float64), b.astype(np.float64))
    expect = -0.5 * cs.cam.fx / (sc.background.distance_m + 0.0)  # wall 8 m ahead of the start
    assert dx == pytest.approx(expect, abs=1.0), (dx, dy)
    assert abs(dy) < 0.5


def test_indoor_background_is_a_scene_training_never_drew() -> None:
    """``indoor``: a procedural room decided by the scenario seed alone, not a training bank's room."""
    from followerml import backgrounds
    from followersim.scene import INDOOR_STREAM, CameraSim

    def first_frame(seed: int) -> np.ndarray:
        sc = scmod.replace(Scenario(name="t", duration_s=1.0, seed=seed), background__kind="indoor",
                           camera__noise_sigma=0.0)
        cs = CameraSim(sc, np.random.default_rng(0))
        return cs.frame(0, 0.0, cs.view(np.zeros(3), np.eye(3)), np.array([0.0, 0.0, 100.0]), np.eye(3), True)[0]

    a, b, c = first_frame(5), first_frame(5), first_frame(6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.std() > 5  # a scene, not a flat wall
    room = backgrounds.indoor_scene(np.random.default_rng([5, INDOOR_STREAM]))
    bank_room = backgrounds.indoor_scene(np.random.default_rng([5, 0]))  # a bank's sample 0 of seed 5
    assert not np.array_equal(room, bank_room)


def test_clutter_is_decided_by_the_seed() -> None:
    from followersim.scene import CameraSim

    sc = scmod.replace(Scenario(name="t", duration_s=3.0, seed=4), background__kind="photo",
                       clutter__robots=2, clutter__blobs_per_s=3.0, clutter__birds=1, clutter__balls=1,
                       clutter__cables=1, clutter__hands=20.0, clutter__flicker=0.1)
    frames = []
    for _ in range(2):
        cs = CameraSim(sc, np.random.default_rng([sc.seed, 3]))
        kinds = {s.kind for s in cs.sprites}
        assert {"robot", "blob", "bird", "ball", "cable"} <= kinds
        view = cs.view(np.zeros(3), np.eye(3))
        frames.append([cs.frame(k, k / 30, view, np.array([2.0, 0, 0]), np.eye(3), False)[0] for k in range(0, 90, 10)])
    assert all(np.array_equal(x, y) for x, y in zip(*frames))


# -- y4m ---------------------------------------------------------------------------------------

def test_y4m_roundtrip(tmp_path: Path) -> None:
    from followerml.y4m import Y4mWriter, read

    p = tmp_path / "a.y4m"
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (72, 96), dtype=np.uint8) for _ in range(3)]
    with open(p, "wb") as fh:
        w = Y4mWriter(fh, 96, 72, 30.0)
        for f in frames:
            w.write(f)
    hdr, it = read(str(p))
    assert hdr["W"] == "96" and hdr["H"] == "72" and hdr["F"] == "30:1" and hdr["C"] == "mono"
    got = list(it)
    assert len(got) == 3 and all(np.array_equal(a, b) for a, b in zip(frames, got))


# -- the loop, with the ground-truth stand-in ---------------------------------------------------

def _short(tmp: Path, name: str, **kw):
    from followersim.runner import run

    base = scmod.load(SCEN_DIR / "ci_short.toml")
    sc = scmod.replace(base, duration_s=8.0, **kw)
    return run(sc, tmp / name, controller="oracle", progress=False)


def test_oracle_loop_follows_and_repeats(tmp_path: Path) -> None:
    from followersim import metrics

    a = _short(tmp_path, "a")
    b = _short(tmp_path, "b")
    strip = lambda res: [dataclasses.replace(r, wall_ms=0.0) for r in res.records]  # noqa: E731
    assert strip(a) == strip(b), "same scenario and seed must give the same run"
    assert (tmp_path / "a" / "truth.jsonl").read_bytes() == (tmp_path / "b" / "truth.jsonl").read_bytes()
    m = metrics.compute(a)
    assert m["track_error_mean_m"] < 0.2
    assert m["max_cmd_mps"] <= 0.2 and m["cmd_limit_ok"]
    assert m["offboard_frac"] == 1.0 and m["offboard_refusals"] == 0
    # The contract's truth format.
    lines = [json.loads(x) for x in (tmp_path / "a" / "truth.jsonl").read_text().splitlines()]
    assert len(lines) == 240 and set(lines[0]) == {"frame", "t", "visible", "leader_cam_m"}
    assert lines[30]["t"] == pytest.approx(1.0) and lines[30]["visible"]
    assert 1.8 < lines[30]["leader_cam_m"][2] < 2.2


def test_pilot_switch_too_early_is_refused(tmp_path: Path) -> None:
    from followersim import metrics

    res = _short(tmp_path, "early", autopilot__offboard_at_s=0.5,
                 autopilot__mode_switches=((3.0, "offboard"), (6.0, "position")))
    kinds = [(round(e.t, 2), e.kind) for e in res.events]
    assert (0.5, "offboard_refused") in kinds and (3.0, "mode") in kinds
    modes = {r.t: r.mode for r in res.records}
    assert modes[1.0] == "position" and modes[4.0] == "offboard" and modes[7.0] == "position"
    m = metrics.compute(res)
    assert m["offboard_refusals"] == 1


def test_metrics_on_a_synthetic_run() -> None:
    """Known errors in, known figures out (localisation, detection, false locks, chatter)."""
    from followersim import metrics
    from followersim.runner import FrameRecord, RunResult

    sc = scmod.replace(Scenario(name="syn", duration_s=4.0, fps=10.0), metrics__start_s=0.0)
    recs, tel, sps = [], [], []
    for k in range(40):
        t = k / 10
        visible = not (20 <= k < 30)
        truth = [2.0, 0.0, 0.0]
        est_err = 0.1 if k < 10 else (0.6 if k < 15 else 0.05)
        recs.append(FrameRecord(k, t, "offboard", visible, False, [2.0, 0, 0], [0.1, 0, 0], [0.0, 0, 0],
                                [0, 0, 2.0], truth, truth, 0.0, 30.0, [0.1 if k % 2 else 0.0, 0, 0], True, 1.0))
        tel.append({"frame": k, "detected": visible, "track": "tracking" if visible else "coasting",
                    "leader_body_m": [2.0 + est_err, 0.0, 0.0]})
        sps.append(ap.Setpoint(t, k * 100, 8, 3527, np.array([0.1 if k % 2 else 0.0, 0, 0]), 0.0, True))
    res = RunResult(sc, recs, sps, 0, 0, [], [], tel, {})
    m = metrics.compute(res)
    assert m["track_error_mean_m"] == pytest.approx(0.1)
    vis_err = [0.1] * 10 + [0.6] * 5 + [0.05] * 15
    assert m["localization_error_mean_m"] == pytest.approx(np.mean(vis_err), abs=1e-4)
    assert m["detection_rate"] == 1.0 and m["false_detection_rate"] == 0.0
    assert m["false_lock_frac"] == pytest.approx(5 / 40)
    assert m["chatter_mps"] == pytest.approx(0.1)
    assert m["max_cmd_mps"] == pytest.approx(0.1) and m["cmd_limit_ok"]
    assert m["reacquire_s"] == [0.0]


def test_bundled_sample_flight_fixture() -> None:
    """tests/fixtures/sample_flight.*: small, contract format, one truth line per frame, and the
    leader both visible and absent in it (so a replay shows loss and reacquisition)."""
    from followerml.y4m import read

    fx = Path(__file__).resolve().parents[2] / "tests" / "fixtures"
    y4m, truth = fx / "sample_flight.y4m", fx / "sample_flight_truth.jsonl"
    if not y4m.is_file():
        pytest.skip(f"{y4m} not recorded yet (python -m followersim.record)")
    assert y4m.stat().st_size <= 2 * 1024 * 1024
    hdr, it = read(str(y4m))
    assert (hdr["W"], hdr["H"], hdr["C"]) == ("96", "72", "mono")
    n = sum(1 for _ in it)
    lines = [json.loads(x) for x in truth.read_text().splitlines()]
    assert len(lines) == n and [x["frame"] for x in lines] == list(range(n))
    for x in lines:
        assert set(x) == {"frame", "t", "visible", "leader_cam_m"}
        assert (x["leader_cam_m"] is None) == (not x["visible"])
        if x["visible"]:
            assert 1.0 <= x["leader_cam_m"][2] <= 4.0
    vis = [x["visible"] for x in lines]
    assert any(vis) and not all(vis)


def test_simulated_airframe_has_its_physical_area() -> None:
    """The camera must show the leader at its physical size, or range from area is biased:
    the simulator's silhouette (2x supersampled, half-pixel inset) matches a 16x finer render
    to within 2 %, where cv2's plain fill at 320 x 240 is about 25 % too large."""
    import cv2

    from followerml import render as fml_render
    from followerml.camera import Camera
    from followersim.scene import ProceduralLeader

    sc = _flat_scene()
    work = Camera(320, 240)
    z = 2.5
    pl = ProceduralLeader(sc, work)
    li = pl.draw(np.array([0.0, 0.0, z]), (0.0, 0.0, 0.1), 0)
    cam = Camera()
    small = cv2.resize(li.mask, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    sim_m2 = float(small.sum()) * (z / cam.fx) * (z / cam.fy)
    fine = Camera(1280, 960)
    ref = fml_render.render(fml_render.Pose((0.0, 0.0, z), yaw=0.1), fine, pl.af, supersample=4, edge_inset_px=0.5)
    ref_m2 = float(ref.mask.sum()) * (z / fine.fx) * (z / fine.fy)
    assert sim_m2 == pytest.approx(ref_m2, rel=0.02)
    plain = fml_render.render(fml_render.Pose((0.0, 0.0, z), yaw=0.1), work, pl.af, supersample=1)
    plain_m2 = float(plain.mask.sum()) * (z / work.fx) * (z / work.fy)
    assert plain_m2 > 1.1 * ref_m2, "cv2's inclusive fill no longer inflates: revisit EDGE_INSET_PX"


def test_inset_convex_removes_cv2_fill_bias() -> None:
    import cv2

    from followerml.render import inset_convex

    sq = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [10.0, 20.0]], np.float32)
    q = inset_convex(sq, 0.5)
    assert np.allclose(sorted(map(tuple, q)), [(10.5, 10.5), (10.5, 19.5), (19.5, 10.5), (19.5, 19.5)])
    img = np.zeros((40, 40), np.uint8)
    cv2.fillConvexPoly(img, np.round((q - 0.5) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    assert img.sum() == 100  # the square's exact area
    assert inset_convex(np.array([[0, 0], [10, 0], [10, 0.6], [0, 0.6]], np.float32), 0.5) is None
    # A 24-gon (short edges collapse first) keeps its shape, shrunk.
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    poly = np.stack([30 + 8 * np.cos(a), 30 + 0.8 * np.sin(a)], 1).astype(np.float32)
    q = inset_convex(poly, 0.3)
    assert q is not None and q[:, 0].max() < 38 and q[:, 1].max() < 30.8


def test_greenscreen_leader_configures_the_binary_for_the_real_quadcopter(tmp_path: Path) -> None:
    """With the authors' cut-outs as the leader, the binary gets that quadcopter's frontal
    area (what the simulator draws: each cut-out WIDTH_M wide), no growth off the axis (flat
    cut-outs), and the model's greenscreen gain."""
    from followerml import calibrate
    from followerml.camera import Camera
    from followersim import scene

    if not scene.data_present():
        pytest.skip("the authors' greenscreen video is not under ../shared/data")
    gl = scene.GreenscreenLeader(Camera(320, 240), np.random.default_rng(0))
    model = Path(__file__).resolve().parents[2] / "models" / "follower_siamese_96x72.onnx"
    cfg = gl.leader_config(model)
    # Drawn at 3 m straight ahead, a cut-out covers the area the config gives it.
    li = gl.draw(np.array([0.0, 0.0, 3.0]), (0.0, 0.0, 0.0), 0)
    cam = gl.cam
    drawn_m2 = float(li.mask.sum()) * (3.0 / cam.fx) ** 2 * (cam.fx / cam.fy)
    idx = gl.good[gl.start]
    expected = gl.mask[idx].sum() * (gl.WIDTH_M / gl.boxes[idx][2]) ** 2
    assert drawn_m2 == pytest.approx(expected, rel=0.05)
    fill = cfg["leader"]["silhouette_fill"]
    assert fill == pytest.approx(gl.front_area_m2 / 0.075) and 0.2 < fill < 0.8
    assert cfg["leader"]["side_area_m2"] == 0.0 and cfg["leader"]["top_area_m2"] == 0.0
    assert cfg["leader"]["bottom_area_m2"] == 0.0 and cfg["leader"]["elevation_gain"] == [1.0] * 9
    if model.is_file():
        assert cfg["inference"]["blob_area_gain"] == calibrate.read_gain(model, calibrate.GREENSCREEN_KEY)
    assert "inference" not in gl.leader_config(None)


def test_oracle_applies_the_binarys_control_law_and_gains() -> None:
    """The ground-truth controller reads [control] and has control.rs's open dead zone."""
    from followersim.oracle import Oracle

    o = Oracle.from_config(np.array([-2.0, 0.0, 0.0]), {"gain_per_s": 0.25, "dead_zone_diameter_m": 0.2,
                                                         "max_speed_mps": 0.1})
    assert (o.gain_per_s, o.dead_zone_diameter_m, o.max_speed_mps) == (0.25, 0.2, 0.1)
    assert np.allclose(o.command(np.array([2.0, 0.0, 0.0]) + [0.099, 0, 0], True), 0.0)  # inside: zero
    assert np.allclose(o.command(np.array([2.1, 0.0, 0.0]), True), [0.025, 0, 0])  # exactly on the radius: moves
    assert np.allclose(np.linalg.norm(o.command(np.array([4.0, 3.0, 0.0]), True)), 0.1)  # saturated
    assert np.allclose(o.command(np.array([np.nan, 0.0, 0.0]), True), 0.0)
    assert np.allclose(o.command(np.array([3.0, 0.0, 0.0]), False), 0.0)
    d = Oracle.from_config(np.zeros(3))  # the project config: the binary's defaults
    assert (d.gain_per_s, d.dead_zone_diameter_m, d.max_speed_mps) == (0.5, 0.16, 0.2)


def test_bench_sim_set_takes_toml_values_into_config_tables() -> None:
    """`scripts/bench_sim --set SECTION.KEY=VALUE`: config values for every run of the binary."""
    from followersim.bench import parse_set

    assert parse_set(["measure.track_join_gap_px=2", "measure.blob=\"largest\"", "track.gate_mahalanobis_sq = 9.5"]) == {
        "measure": {"track_join_gap_px": 2, "blob": "largest"}, "track": {"gate_mahalanobis_sq": 9.5}}
    assert parse_set([]) == {}
    for bad in ("measure.blob=largest", "track_join_gap_px=2", "measure.=1", "measure.x"):
        with pytest.raises(ValueError, match="--set"):
            parse_set([bad])


def test_fix_errors_report_the_blob_over_the_silhouette_on_the_leader_only(tmp_path) -> None:
    import json

    from followersim.range_study import fix_errors

    frames, tel = [], []
    for k in range(4):
        frames.append({"k": k, "visible": True, "leader_cam_true": [0.0, 0.0, 2.0], "mask_px": 100.0})
    # Fixes 0-2 on the leader (blob 150, 150, 90 px over 100); fix 3 on a blob 0.5 m aside.
    for k, (x, area) in enumerate([(0.01, 150), (0.02, 150), (0.0, 90), (0.5, 400)]):
        tel.append({"frame": k, "leader_cam_m": [x, 0.0, 1.6], "blob_features": {"area_px": area}})
    tel.append({"frame": 9, "leader_cam_m": [0.0, 0.0, 2.0]})  # no truth for it: skipped
    (tmp_path / "frames.jsonl").write_text("".join(json.dumps(f) + "\n" for f in frames))
    (tmp_path / "telemetry.jsonl").write_text("".join(json.dumps(t) + "\n" for t in tel))
    e = fix_errors(tmp_path)
    assert e["blob_silhouette_median"] == pytest.approx(1.5)
    assert e["range_ratio_median"] == pytest.approx(0.8)
    assert e["lateral_median_m"] == pytest.approx(0.015)


def test_bench_rescore_adds_the_raw_fix_columns_from_the_run_folders(tmp_path) -> None:
    from followersim import bench

    def run_dir(name: str, blob: float) -> None:
        d = tmp_path / "s1" / name
        d.mkdir(parents=True)
        (d / "frames.jsonl").write_text(json.dumps({"k": 0, "visible": True, "leader_cam_true": [0.0, 0.0, 2.0],
                                                    "mask_px": 100.0}) + "\n")
        (d / "telemetry.jsonl").write_text(json.dumps({"frame": 0, "leader_cam_m": [0.0, 0.0, 2.2],
                                                       "blob_features": {"area_px": blob}}) + "\n")

    run_dir("siamese", 150.0)
    run_dir("siamese_fitted", 120.0)
    rows = [{"scenario": "s1", "model": "siamese", "track_error_mean_m": 0.2, "range_m": [2.0, 2.0]},
            {"scenario": "s1", "model": "siamese:fitted", "track_error_mean_m": 0.3, "range_m": [2.0, 2.0]},
            {"scenario": "s1", "model": "floor", "track_error_mean_m": 0.1, "range_m": [2.0, 2.0]}]
    meta = {"models": {"siamese": {}}, "estimators": ["area", "fitted"]}
    (tmp_path / "bench.json").write_text(json.dumps({"meta": meta, "rows": rows}))
    (tmp_path / "bench.md").write_text("| old table |\n\nThe note under it.\n")
    assert bench.main(["--out", str(tmp_path), "--rescore"]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    got = {r["model"]: r for r in doc["rows"]}
    assert got["siamese"]["blob_silhouette_median"] == pytest.approx(1.5)
    assert got["siamese:fitted"]["blob_silhouette_median"] == pytest.approx(1.2)
    assert got["siamese"]["range_ratio_median"] == pytest.approx(1.1)
    assert "blob_silhouette_median" not in got["floor"] and "rescored" in doc["meta"]
    md = (tmp_path / "bench.md").read_text()
    assert "| s1 | 2.0-2.0 | 20.0 / 30.0 / 10.0 |" in md and "1.50 / 1.20" in md
    assert md.endswith("The note under it.\n") and "old table" not in md
    # A bench whose run folders are gone is refused, and nothing is rewritten.
    (tmp_path / "s1" / "siamese" / "frames.jsonl").unlink()
    assert bench.main(["--out", str(tmp_path), "--rescore"]) == 2
