"""An emulated PX4 autopilot: the offboard rules as a pure state machine, and its MAVLink side.

:class:`Px4Offboard` is pure (time is an argument; it reads no clock), so every rule is
unit-tested on its own. The rules are PX4's, as recorded in ``platform-facts.md``:

- a setpoint counts only if it is ``SET_POSITION_TARGET_LOCAL_NED`` to this system, in
  ``MAV_FRAME_BODY_NED`` (8) (PX4 multicopters also take frame 1; the issue asks that only 8 be
  accepted, so any other frame is refused and counted), with ``type_mask`` 3527 (velocity only)
  or 1479 (velocity and yaw rate) and finite values; its velocity is rotated by yaw only;
- the setpoint *stream* is alive while setpoints arrive faster than 2 Hz (gap < 0.5 s);
- OFFBOARD is accepted only after more than ``stream_min_s`` (1 s) of live stream, whether the
  pilot flips the switch or the companion sends ``MAV_CMD_DO_SET_MODE``; a refused switch leaves
  the mode as it was (the pilot has to flip again);
- in OFFBOARD, no setpoint for ``offboard_loss_s`` (``COM_OF_LOSS_T`` = 1 s) triggers the
  failsafe: the mode drops to ``loss_action`` (hold, land or position) and does not come back by
  itself;
- outside OFFBOARD the vehicle holds (zero velocity target); LAND descends at 0.5 m/s.

Time is the simulator's frame clock: a setpoint is received "at" the sim time of the frame that
produced it, so a run is repeatable and may run faster than real time.

:class:`MavlinkAutopilot` puts it on a UDP socket with pymavlink (MAVLink 2): it sends HEARTBEAT
(``MAV_TYPE_QUADROTOR``, ``MAV_AUTOPILOT_PX4``, armed flag, PX4 ``custom_mode`` with the main
mode in bits 16-23), answers ``COMMAND_LONG`` (set mode, arm, land, message intervals) with
``COMMAND_ACK``, streams ``ATTITUDE`` when asked, and collects every setpoint, STATUSTEXT and
heartbeat the companion sends.
"""

from __future__ import annotations

import math
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .geometry import rot_z
from .scenario import AutopilotSpec

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
MASK_VELOCITY = 3527  # 0x0DC7
MASK_VELOCITY_YAW_RATE = 1479  # 0x05C7
ACCEPTED_MASKS = (MASK_VELOCITY, MASK_VELOCITY_YAW_RATE)
STREAM_MAX_GAP_S = 0.5  # PX4 wants more than 2 Hz
LAND_SPEED_MPS = 0.5

# PX4 custom modes: main mode in bits 16-23, sub mode in bits 24-31.
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_LAND = 6

MODE_CUSTOM: dict[str, int] = {
    "position": PX4_MAIN_POSCTL << 16,
    "offboard": PX4_MAIN_OFFBOARD << 16,
    "hold": (PX4_MAIN_AUTO << 16) | (PX4_SUB_AUTO_LOITER << 24),
    "land": (PX4_MAIN_AUTO << 16) | (PX4_SUB_AUTO_LAND << 24),
}


def custom_mode_name(custom_mode: int) -> str:
    for k, v in MODE_CUSTOM.items():
        if v == custom_mode:
            return k
    return f"custom_{custom_mode:#x}"


@dataclass
class Setpoint:
    t: float  # sim time it was received at, s
    time_boot_ms: int
    frame: int
    type_mask: int
    v_body: np.ndarray  # as sent: forward, right, down, m/s
    yaw_rate: float
    accepted: bool
    reason: str = ""


@dataclass
class Event:
    t: float
    kind: str
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"t": round(self.t, 4), "kind": self.kind, "detail": self.detail}


@dataclass
class Px4Offboard:
    spec: AutopilotSpec
    mode: str = "position"
    armed: bool = True
    stream_start: float | None = None  # first setpoint of the current live stream
    last_setpoint: float | None = None
    v_body: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rate: float = 0.0
    use_yaw_rate: bool = False
    events: list[Event] = field(default_factory=list)
    refused: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.armed = self.spec.armed

    # -- inputs --------------------------------------------------------------------------------
    def stream_alive(self, t: float) -> bool:
        return self.last_setpoint is not None and t - self.last_setpoint < STREAM_MAX_GAP_S

    def stream_age(self, t: float) -> float:
        if not self.stream_alive(t) or self.stream_start is None:
            return 0.0
        return t - self.stream_start

    def check_setpoint(self, frame: int, type_mask: int, v: np.ndarray, yaw_rate: float,
                       target_system: int) -> str:
        """Empty string when PX4 (as emulated) takes this setpoint, else the reason it doesn't."""
        if target_system != self.spec.system_id:
            return f"target_system {target_system} is not {self.spec.system_id}"
        if frame != MAV_FRAME_BODY_NED:
            return f"coordinate_frame {frame} (only MAV_FRAME_BODY_NED = 8 is accepted)"
        if type_mask not in ACCEPTED_MASKS:
            return f"type_mask {type_mask} (only 3527 or 1479)"
        if not all(math.isfinite(x) for x in v) or (type_mask == MASK_VELOCITY_YAW_RATE
                                                     and not math.isfinite(yaw_rate)):
            return "non-finite velocity"
        return ""

    def on_setpoint(self, t: float, sp: Setpoint, apply: bool = True) -> None:
        """A setpoint received at sim time ``t``. ``apply=False`` (lockstep keepalives) keeps the
        stream alive without changing the velocity target."""
        if not sp.accepted:
            self.refused[sp.reason.split(" ")[0]] = self.refused.get(sp.reason.split(" ")[0], 0) + 1
            return
        if not self.stream_alive(t):
            self.stream_start = t
        self.last_setpoint = t
        if not apply:
            return
        self.v_body = sp.v_body.copy()
        self.use_yaw_rate = sp.type_mask == MASK_VELOCITY_YAW_RATE
        self.yaw_rate = sp.yaw_rate if self.use_yaw_rate else 0.0

    def request_mode(self, t: float, mode: str, by: str) -> bool:
        """A mode switch by the pilot (``by="pilot"``) or a command; returns acceptance."""
        if mode == "offboard":
            age = self.stream_age(t)
            if age <= self.spec.stream_min_s:
                self.events.append(Event(t, "offboard_refused",
                                         f"by {by}: setpoint stream {age:.2f} s <= {self.spec.stream_min_s} s"))
                return False
        if mode != self.mode:
            self.events.append(Event(t, "mode", f"{self.mode} -> {mode} by {by}"))
            self.mode = mode
        return True

    def set_armed(self, t: float, armed: bool, by: str) -> bool:
        if armed != self.armed:
            self.events.append(Event(t, "armed" if armed else "disarmed", f"by {by}"))
            self.armed = armed
        return True

    def update(self, t: float) -> None:
        """Timeouts: the offboard-loss failsafe."""
        if self.mode == "offboard":
            gap = math.inf if self.last_setpoint is None else t - self.last_setpoint
            if gap > self.spec.offboard_loss_s:
                self.events.append(Event(t, "offboard_loss",
                                         f"no setpoint for {gap:.2f} s > COM_OF_LOSS_T "
                                         f"{self.spec.offboard_loss_s} s: {self.spec.loss_action}"))
                self.mode = self.spec.loss_action

    # -- output --------------------------------------------------------------------------------
    def velocity_target(self, yaw: float) -> tuple[np.ndarray, float]:
        """World-frame velocity target and yaw-rate target for the vehicle, now."""
        if not self.armed:
            return np.zeros(3), 0.0
        if self.mode == "offboard":
            return rot_z(yaw) @ self.v_body, self.yaw_rate
        if self.mode == "land":
            return np.array([0.0, 0.0, LAND_SPEED_MPS]), 0.0
        return np.zeros(3), 0.0

    @property
    def custom_mode(self) -> int:
        return MODE_CUSTOM[self.mode]


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


class MavlinkAutopilot:
    """The emulated PX4 on a UDP socket (pymavlink, MAVLink 2).

    ``listen=True`` binds ``127.0.0.1:port`` (the binary connects with ``udpout:``); otherwise it
    sends to that port (the binary listens with ``udpin:``).
    """

    def __init__(self, core: Px4Offboard, port: int, listen: bool = True) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.core = core
        addr = f"udpin:127.0.0.1:{port}" if listen else f"udpout:127.0.0.1:{port}"
        self.conn = mavutil.mavlink_connection(addr, source_system=core.spec.system_id,
                                               source_component=1, dialect="common")
        self.mav = self.conn.mav
        self.setpoints: list[Setpoint] = []
        self.statustext: list[Event] = []
        self.companion_heartbeats = 0
        self.companion_bad_heartbeat: str = ""
        self.attitude_requested = False
        self.unknown_commands: dict[int, int] = {}
        self.last_hb_sim = -math.inf
        self.last_hb_wall = -math.inf
        self.rx_errors = 0

    # -- sending -------------------------------------------------------------------------------
    def send_heartbeat(self, t: float) -> None:
        m = self.mavutil.mavlink
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if self.core.armed else 0)
        state = m.MAV_STATE_ACTIVE if self.core.armed else m.MAV_STATE_STANDBY
        self.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base,
                                self.core.custom_mode, state)
        self.last_hb_sim = t
        self.last_hb_wall = time.monotonic()

    def maybe_heartbeat(self, t: float) -> None:
        """1 Hz on the sim clock, and at least every 0.5 s of wall time (so that a slow host does
        not make the binary declare the autopilot lost)."""
        if t - self.last_hb_sim >= 1.0 or time.monotonic() - self.last_hb_wall >= 0.5:
            self.send_heartbeat(t)

    def send_attitude(self, t: float, euler: tuple[float, float, float],
                      rates: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.mav.attitude_send(int(round(t * 1000)), *euler, *rates)

    # -- receiving -----------------------------------------------------------------------------
    def poll(self, t: float, timeout: float = 0.0) -> list[Any]:
        """Handle every message waiting; if none is, block up to ``timeout`` for the first."""
        got = []
        blocking = timeout > 0
        while True:
            try:
                msg = self.conn.recv_match(blocking=blocking, timeout=timeout if blocking else None)
            except (OSError, ValueError):
                self.rx_errors += 1
                msg = None
            if msg is None:
                return got
            self._handle(t, msg)
            got.append(msg)
            blocking = False  # drain what else is there, without waiting

    def drain(self, t: float, duration: float) -> None:
        """Handle messages for ``duration`` seconds of wall time (a deliberate pause)."""
        deadline = time.monotonic() + duration
        while (remaining := deadline - time.monotonic()) > 0:
            self.poll(t, timeout=remaining)

    def _handle(self, t: float, msg: Any) -> None:
        kind = msg.get_type()
        m = self.mavutil.mavlink
        if kind == "BAD_DATA":
            self.rx_errors += 1
        elif kind == "HEARTBEAT":
            self.companion_heartbeats += 1
            if msg.type != m.MAV_TYPE_ONBOARD_CONTROLLER or msg.get_srcComponent() != m.MAV_COMP_ID_ONBOARD_COMPUTER \
                    or msg.get_srcSystem() != self.core.spec.system_id:
                self.companion_bad_heartbeat = (f"type {msg.type} comp {msg.get_srcComponent()} "
                                                f"sys {msg.get_srcSystem()}")
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            v = np.array([msg.vx, msg.vy, msg.vz], float)
            reason = self.core.check_setpoint(msg.coordinate_frame, msg.type_mask, v, msg.yaw_rate,
                                              msg.target_system)
            sp = Setpoint(t, int(msg.time_boot_ms), int(msg.coordinate_frame), int(msg.type_mask), v,
                          float(msg.yaw_rate), reason == "", reason)
            self.setpoints.append(sp)
        elif kind == "STATUSTEXT":
            self.statustext.append(Event(t, "statustext", f"[{msg.severity}] {msg.text}"))
        elif kind == "COMMAND_LONG":
            self._command(t, msg)

    def _command(self, t: float, msg: Any) -> None:
        m = self.mavutil.mavlink
        cmd = int(msg.command)
        result = m.MAV_RESULT_ACCEPTED
        if cmd == m.MAV_CMD_DO_SET_MODE:
            main = int(round(msg.param2))
            sub = int(round(msg.param3))
            mode = {PX4_MAIN_OFFBOARD: "offboard", PX4_MAIN_POSCTL: "position"}.get(main)
            if main == PX4_MAIN_AUTO:
                mode = {PX4_SUB_AUTO_LOITER: "hold", PX4_SUB_AUTO_LAND: "land"}.get(sub)
            if int(round(msg.param1)) & 1 == 0 or mode is None:
                result = m.MAV_RESULT_UNSUPPORTED
            elif not self.core.request_mode(t, mode, "command"):
                result = m.MAV_RESULT_TEMPORARILY_REJECTED
        elif cmd == m.MAV_CMD_COMPONENT_ARM_DISARM:
            self.core.set_armed(t, msg.param1 > 0.5, "command")
        elif cmd == m.MAV_CMD_NAV_LAND:
            self.core.request_mode(t, "land", "command")
        elif cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            if int(msg.param1) == m.MAVLINK_MSG_ID_ATTITUDE:
                self.attitude_requested = msg.param2 >= 0
        elif cmd == m.MAV_CMD_REQUEST_MESSAGE:
            pass
        else:
            self.unknown_commands[cmd] = self.unknown_commands.get(cmd, 0) + 1
            result = m.MAV_RESULT_UNSUPPORTED
        self.core.events.append(Event(t, "command", f"{cmd} -> result {result}"))
        self.mav.command_ack_send(cmd, result)

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
