"""Frames and rotations used throughout the simulator.

- **World**: NED (x north, y east, z down), metres. The scenario's world is aligned with the
  follower's initial heading (yaw 0 looks north), so "x forward, y right, z down" at the start.
- **Body** (follower and leader): FRD (x forward, y right, z down), ZYX Euler angles
  (yaw, then pitch, then roll), the aerospace and PX4 convention: ``R_wb = Rz(yaw) Ry(pitch)
  Rx(roll)`` maps body vectors to world vectors.
- **Camera**: the contract's frame, x right, y down, z forward along the optical axis. A
  forward-looking camera has camera z = body x, camera x = body y, camera y = body z
  (``BODY_TO_CAM`` below), and the binary's ``[camera]`` mount angles rotate it from there.
  Both come from ``followerml.forward`` (the one Python copy of the binary's forward model,
  src/localise.rs and src/config.rs ``mount_rotation``).
- ``MAV_FRAME_BODY_NED`` (8) velocity setpoints are rotated by yaw only (PX4's rule): world
  velocity = ``Rz(yaw) @ v_body``.
"""

from __future__ import annotations

import math

import numpy as np

from followerml import forward

G = 9.80665  # m/s^2

# Camera-from-body for a forward-looking camera with zero mount angles: camera (x right, y down,
# z forward) = (body y, body z, body x). Same permutation as followerml.render.R_LEVEL.
BODY_TO_CAM = forward.CAMERA_FROM_BODY_FORWARD


# The rotations are followerml.forward's (one copy for the renderer, the simulator and the
# binary's formulas).
rot_x, rot_y, rot_z = forward.rot_x, forward.rot_y, forward.rot_z


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-to-world rotation, ZYX convention: R_z(yaw) R_y(pitch) R_x(roll)."""
    return forward.euler_zyx(roll, pitch, yaw)


def matrix_to_euler(r: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`euler_to_matrix`: (roll, pitch, yaw), radians."""
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return roll, pitch, yaw


def camera_from_body(mount_roll_deg: float = 0.0, mount_pitch_deg: float = 0.0,
                     mount_yaw_deg: float = 0.0) -> np.ndarray:
    """Rotation taking body FRD vectors to camera vectors, for the binary's mount angles.

    The mount angles rotate the camera's "forward-looking" frame relative to the body, ZYX;
    positive pitch tilts the camera up (as in the binary's ``[camera]`` section), which in FRD is
    a positive rotation about body y, since FRD pitch-up is positive.
    """
    # The transpose of the binary's body_from_camera (forward.mount_rotation).
    return forward.mount_rotation(math.radians(mount_roll_deg), math.radians(mount_pitch_deg),
                                  math.radians(mount_yaw_deg)).T


def tilt_from_accel(acc_world: np.ndarray, yaw: float) -> tuple[float, float]:
    """Roll and pitch a multicopter holds to produce a horizontal acceleration (small-angle
    exact form: thrust vector = g up + a). Returns (roll, pitch) in radians."""
    a_body = rot_z(-yaw) @ np.asarray(acc_world, dtype=float)
    pitch = -math.atan2(float(a_body[0]), G - float(a_body[2]))
    roll = math.atan2(float(a_body[1]), G - float(a_body[2]))
    return roll, pitch
