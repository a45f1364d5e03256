"""Figures like the paper's Fig. 9: track and localisation error against time, 3-D paths.

``fig9.png`` has the errors against time (with the metrics window, the mean, the paper's 30 cm
and 18 cm, and shading where the leader is out of view); ``positions_3d.png`` the 3-D positions
of the leader, the follower, the true desired position and the binary's setpoint;
``positions_t.png`` the same per axis against time, and the commands.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import PAPER, series  # noqa: E402
from .runner import RunResult  # noqa: E402


def _shade_hidden(ax, t: np.ndarray, visible: np.ndarray) -> None:
    inv = ~visible
    if not inv.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inv.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", lw=0, zorder=0)


def plot(res: RunResult, metrics: dict, out_dir: Path) -> list[Path]:
    s = series(res)
    sc = res.scenario
    t = s["t"]
    t0 = sc.metrics_start_s()
    title = f"{sc.name} ({res.info.get('airframe')}, model {Path(res.info.get('model') or 'oracle').stem})"
    written = []

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax = axes[0]
    _shade_hidden(ax, t, s["visible"])
    ax.plot(t, s["track_error"] * 100, lw=1, label="track error")
    ax.axhline(PAPER["track_error_mean_m"] * 100, color="r", ls="--", lw=0.8, label="paper mean (30 cm)")
    if metrics.get("track_error_mean_m") is not None:
        ax.axhline(metrics["track_error_mean_m"] * 100, color="k", ls=":", lw=0.8,
                   label=f"mean {metrics['track_error_mean_m'] * 100:.1f} cm")
    ax.axvline(t0, color="g", lw=0.8, label="metrics window")
    ax.set_ylabel("track error (cm)")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(title, fontsize=9)
    ax = axes[1]
    _shade_hidden(ax, t, s["visible"])
    if np.isfinite(s["loc_error"]).any():
        ax.plot(t, s["loc_error"] * 100, lw=1, color="tab:orange", label="localisation error")
        ax.axhline(PAPER["localization_error_mean_m"] * 100, color="r", ls="--", lw=0.8, label="paper mean (18 cm)")
        if metrics.get("localization_error_mean_m") is not None:
            ax.axhline(metrics["localization_error_mean_m"] * 100, color="k", ls=":", lw=0.8,
                       label=f"mean {metrics['localization_error_mean_m'] * 100:.1f} cm")
        ax.set_ylim(0, max(60, np.nanpercentile(s["loc_error"] * 100, 99) * 1.1))
    else:
        ax.text(0.5, 0.5, "no estimate (oracle run)", transform=ax.transAxes, ha="center")
    ax.axvline(t0, color="g", lw=0.8)
    ax.set_ylabel("localisation error (cm)")
    ax.set_xlabel("time (s); gray: leader out of view")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    p = out_dir / "fig9.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)

    # 3-D positions; plotted as (east, north, up) so "up" is up.
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")

    def enu(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return a[:, 1], a[:, 0], -a[:, 2]

    ax.plot(*enu(s["leader"]), lw=1.2, label="leader")
    ax.plot(*enu(s["follower"]), lw=1.2, label="follower")
    ax.plot(*enu(s["desired"]), lw=0.8, ls="--", label="desired (truth + offset)")
    if np.isfinite(s["setpoint_world"]).any():
        ax.plot(*enu(s["setpoint_world"]), lw=0.6, ls=":", label="binary's setpoint")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    p = out_dir / "positions_3d.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)

    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    for i, name in enumerate(("north", "east", "down")):
        ax = axes[i]
        _shade_hidden(ax, t, s["visible"])
        ax.plot(t, s["leader"][:, i], lw=1, label="leader")
        ax.plot(t, s["follower"][:, i], lw=1, label="follower")
        ax.plot(t, s["desired"][:, i], lw=0.8, ls="--", label="desired")
        if np.isfinite(s["setpoint_world"][:, i]).any():
            ax.plot(t, s["setpoint_world"][:, i], lw=0.6, ls=":", label="setpoint")
        ax.set_ylabel(f"{name} (m)")
    axes[0].legend(fontsize=7, ncol=4)
    ax = axes[3]
    for i, name in enumerate(("vx fwd", "vy right", "vz down")):
        ax.plot(t, s["cmd"][:, i], lw=0.8, label=name)
    ax.axhline(0.2, color="r", lw=0.6, ls="--")
    ax.axhline(-0.2, color="r", lw=0.6, ls="--")
    ax.set_ylabel("command (m/s)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    p = out_dir / "positions_t.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written
