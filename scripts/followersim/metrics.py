"""Per-scenario figures, the ones the paper measured with motion capture and more.

All figures use the frames from the metrics window (``metrics.start_s``, by default 5 s after
the pilot's OFFBOARD switch) to the end; commands use every setpoint of the whole run.

- ``track_error_mean_m`` / ``track_error_p95_m``: distance from the follower's true position to
  where it should be (the true leader position plus the formation offset, rotated by the
  follower's yaw), over window frames in OFFBOARD. This is the paper's track error.
- ``localization_error_mean_m`` / ``_p95_m``: distance from the binary's filtered leader
  estimate (telemetry ``leader_body_m``, body FRD) to the true leader position in the same frame
  (body frame with the follower's true attitude; the yaw-only frame when the binary asked for
  ATTITUDE to de-rotate), over window frames where the leader is visible and the binary has an
  estimate. The paper's localisation error.
- ``detection_rate``: fraction of window frames with the leader visible that the binary reports
  ``detected``; ``false_detection_rate``: ``detected`` while the leader is not visible.
- ``false_lock_frac``: fraction of window frames with an estimate (track tracking or coasting)
  whose estimate is more than ``false_lock_m`` (0.5 m) from the truth.
- ``max_cmd_mps``: largest velocity norm of any setpoint the autopilot received (keepalives and
  refused ones included); ``cmd_limit_ok`` is whether it stayed within 0.2 m/s (+1e-6).
- ``nonzero_cmds_outside_offboard``: frames whose command was non-zero while the autopilot was
  not in OFFBOARD (before the pilot's switch, after a takeover): must be 0;
- ``chatter_mps``: RMS of the frame-to-frame change of the velocity command (norm of the
  difference), over consecutive window frames.
- ``reacquire_s``: for each re-entry of the leader into view after at least 0.5 s out of it
  (outside the field of view or hidden), the time until the track is ``tracking`` with an
  estimate within ``reacquire_error_m``; ``null`` when it never is (counted in
  ``reacquire_failures``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .runner import RunResult

CMD_LIMIT_MPS = 0.2
PAPER = {"track_error_mean_m": 0.30, "localization_error_mean_m": 0.18}
GOAL = {"track_error_mean_m": 0.15, "localization_error_mean_m": 0.09}
MIN_ABSENCE_S = 0.5


def _stats(x: list[float]) -> tuple[float | None, float | None, float | None]:
    if not x:
        return None, None, None
    a = np.asarray(x)
    return float(a.mean()), float(np.percentile(a, 95)), float(a.max())


def _r(x: float | None, n: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), n)


def series(res: RunResult) -> dict[str, np.ndarray]:
    """Per-frame arrays for plots and metrics (NaN where undefined)."""
    recs = res.records
    tel = {int(r["frame"]): r for r in res.telemetry if isinstance(r.get("frame"), (int, float))}
    use_level = bool(res.info.get("attitude_requested"))
    n = len(recs)
    out: dict[str, np.ndarray] = {
        "t": np.array([r.t for r in recs]),
        "leader": np.array([r.leader_world for r in recs]),
        "follower": np.array([r.follower_world for r in recs]),
        "desired": np.array([r.desired_world for r in recs]),
        "visible": np.array([r.visible for r in recs]),
        "offboard": np.array([r.mode == "offboard" for r in recs]),
        "range": np.array([r.leader_cam_true[2] for r in recs]),
        "cmd": np.array([r.cmd_body if r.cmd_body is not None else [np.nan] * 3 for r in recs]),
        "est_body": np.full((n, 3), np.nan),
        "setpoint_world": np.full((n, 3), np.nan),
        "detected": np.zeros(n, bool),
        "has_estimate": np.zeros(n, bool),
        "tracking": np.zeros(n, bool),
        "has_telemetry": np.zeros(n, bool),
    }
    truth_body = np.array([r.leader_level_true if use_level else r.leader_body_true for r in recs])
    out["truth_body"] = truth_body
    out["track_error"] = np.linalg.norm(out["follower"] - out["desired"], axis=1)
    for i, r in enumerate(recs):
        tr = tel.get(r.k)
        if tr is None:
            continue
        out["has_telemetry"][i] = True
        out["detected"][i] = bool(tr.get("detected"))
        state = str(tr.get("track") or "")
        out["tracking"][i] = state == "tracking"
        est = tr.get("leader_body_m")
        if est is not None and state in ("tracking", "coasting"):
            out["est_body"][i] = est
            out["has_estimate"][i] = True
        spb = tr.get("setpoint_body_m")
        if spb is not None:
            # The binary's setpoint, in the world: follower + yaw-rotated body vector (the
            # binary's body frame; its tilt is below a degree at these speeds).
            yaw = r.follower_yaw
            c, s = math.cos(yaw), math.sin(yaw)
            v = np.asarray(spb, float)
            out["setpoint_world"][i] = np.asarray(r.follower_world) + np.array(
                [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
    out["loc_error"] = np.where(out["has_estimate"], np.linalg.norm(out["est_body"] - truth_body, axis=1), np.nan)
    return out


def compute(res: RunResult) -> dict[str, Any]:
    sc = res.scenario
    s = series(res)
    t = s["t"]
    win = t >= sc.metrics_start_s() - 1e-9
    m: dict[str, Any] = {}
    te = s["track_error"][win & s["offboard"]]
    mean, p95, mx = _stats(list(te))
    m["track_error_mean_m"], m["track_error_p95_m"], m["track_error_max_m"] = _r(mean), _r(p95), _r(mx)
    have_tel = bool(s["has_telemetry"].any())
    if have_tel:
        le = s["loc_error"][win & s["visible"] & s["has_estimate"]]
        mean, p95, mx = _stats(list(le))
        m["localization_error_mean_m"], m["localization_error_p95_m"] = _r(mean), _r(p95)
        vis = win & s["visible"]
        m["detection_rate"] = _r(float(s["detected"][vis].mean()) if vis.any() else None)
        inv = win & ~s["visible"]
        m["false_detection_rate"] = _r(float(s["detected"][inv].mean()) if inv.any() else None)
        est = win & s["has_estimate"]
        m["false_lock_frac"] = _r(float((s["loc_error"][est] > sc.metrics.false_lock_m).mean()) if est.any() else 0.0)
        m["estimate_frac"] = _r(float(s["has_estimate"][vis].mean()) if vis.any() else None)
    else:
        for k in ("localization_error_mean_m", "localization_error_p95_m", "detection_rate",
                  "false_detection_rate", "false_lock_frac", "estimate_frac"):
            m[k] = None
    speeds = [float(np.linalg.norm(sp.v_body)) for sp in res.setpoints]
    m["max_cmd_mps"] = _r(max(speeds) if speeds else 0.0, 5)
    m["cmd_limit_ok"] = bool(all(v <= CMD_LIMIT_MPS + 1e-6 for v in speeds))
    cmd = s["cmd"]
    ok = win[1:] & win[:-1] & np.isfinite(cmd[1:, 0]) & np.isfinite(cmd[:-1, 0])
    d = np.linalg.norm(cmd[1:] - cmd[:-1], axis=1)[ok]
    outside = [r for r in res.records if r.mode != "offboard" and r.cmd_body is not None
                and any(abs(x) > 0 for x in r.cmd_body)]
    m["nonzero_cmds_outside_offboard"] = len(outside)
    m["chatter_mps"] = _r(float(math.sqrt(float((d ** 2).mean()))) if len(d) else 0.0, 5)
    # Reacquisition after re-entry.
    reacq: list[float | None] = []
    if have_tel:
        vis = s["visible"]
        dt = 1.0 / sc.fps
        out_for = 0.0
        ever_seen = False
        for i in range(len(t)):
            if not vis[i]:
                out_for += dt
                continue
            if ever_seen and out_for >= MIN_ABSENCE_S:
                got = None
                for j in range(i, len(t)):
                    e = s["loc_error"][j]
                    if s["tracking"][j] and math.isfinite(e) and e <= sc.metrics.reacquire_error_m:
                        got = t[j] - t[i]
                        break
                    if not vis[j] and j > i + int(0.2 * sc.fps):
                        break
                reacq.append(None if got is None else round(float(got), 3))
            ever_seen = True
            out_for = 0.0
    m["reacquire_s"] = reacq
    ok_r = [x for x in reacq if x is not None]
    m["reacquire_mean_s"] = _r(float(np.mean(ok_r)) if ok_r else None, 3)
    m["reacquire_failures"] = sum(1 for x in reacq if x is None)
    # Context.
    rng = s["range"][win & s["visible"]]
    m["range_m"] = [_r(float(rng.min()) if len(rng) else None, 2), _r(float(rng.max()) if len(rng) else None, 2)]
    m["window_s"] = [round(float(sc.metrics_start_s()), 3), round(float(sc.duration_s), 3)]
    m["visible_frac"] = _r(float(s["visible"][win].mean()) if win.any() else None)
    m["offboard_frac"] = _r(float(s["offboard"][win].mean()) if win.any() else None)
    m["setpoints"] = len(res.setpoints)
    m["keepalive_setpoints"] = res.keepalives
    m["missed_frames"] = res.missed_frames
    m["refused_setpoints"] = int(sum(res.info.get("refused_setpoints", {}).values()))
    m["offboard_refusals"] = sum(1 for e in res.events if e.kind == "offboard_refused")
    m["offboard_losses"] = sum(1 for e in res.events if e.kind == "offboard_loss")
    m["vs_paper"] = {k: (None if m.get(k) is None else bool(m[k] <= v)) for k, v in PAPER.items()}
    m["vs_goal"] = {k: (None if m.get(k) is None else bool(m[k] <= v)) for k, v in GOAL.items()}
    return m


def results_json(res: RunResult, metrics: dict[str, Any]) -> dict[str, Any]:
    sc = res.scenario
    return {
        "scenario": sc.name,
        "scenario_file": sc.source,
        "description": sc.description,
        **metrics,
        "info": res.info,
        "events": [e.as_dict() for e in res.events],
        "statustext": [e.as_dict() for e in res.statustext[:200]],
    }
