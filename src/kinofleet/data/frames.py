"""Rotations and frames: roll/pitch/yaw, quaternions and the gravity-aligned body frame (paper §IV-A).

Orientation is logged as roll, pitch, yaw in the intrinsic z-y'-x'' convention (yaw about the
world z axis, then pitch, then roll), i.e. ``R = Rz(yaw) · Ry(pitch) · Rx(roll)`` — the ROS
``tf`` RPY convention and scipy's intrinsic ``"ZYX"`` Euler sequence. Quaternions are
``(w, x, y, z)`` as in MuJoCo. The *gravity-aligned body frame* at step t (docs/protocol.md §3) is
the frame at the vehicle's position rotated by its yaw only; the planar rotations into and out of
it stay hand-written (two multiply-adds per vector on the transition hot path; docs/decisions.md,
'Kept libraries and test tiers (issue 12)').

    >>> import numpy as np
    >>> rpy = np.array([[0.1, -0.2, 3.0]])
    >>> bool(np.allclose(quat_to_rpy(rpy_to_quat(rpy)), rpy))
    True
"""

from __future__ import annotations

import warnings

import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-π, π]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def quat_to_rpy(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions (w, x, y, z), any norm > 0, to ``(..., 3)`` roll, pitch, yaw.

    ``scipy.spatial.transform.Rotation`` (intrinsic ``"ZYX"`` = yaw, pitch, roll). At gimbal lock
    (pitch = ±π/2, a vehicle standing on its nose or tail) roll is set to 0 and yaw carries the
    rotation about the vertical; scipy's warning about it is silenced (the library never prints).
    """
    from scipy.spatial.transform import Rotation  # lazy: scipy.spatial adds ~0.1-0.3 s to every process start

    q = np.asarray(q, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected", category=UserWarning)
        ypr = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_euler("ZYX")  # (N, 3) yaw, pitch, roll
    return ypr[:, ::-1].reshape(q.shape[:-1] + (3,))


def rpy_to_quat(rpy: np.ndarray) -> np.ndarray:
    """``(..., 3)`` roll, pitch, yaw to ``(..., 4)`` unit quaternions (w, x, y, z), w >= 0 (scipy)."""
    from scipy.spatial.transform import Rotation  # lazy: scipy.spatial adds ~0.1-0.3 s to every process start

    rpy = np.asarray(rpy, dtype=np.float64)
    q = Rotation.from_euler("ZYX", rpy.reshape(-1, 3)[:, ::-1]).as_quat(canonical=True, scalar_first=True)  # (N, 4)
    return q.reshape(rpy.shape[:-1] + (4,))


def world_to_yaw_frame(dx: np.ndarray, dy: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate world-frame planar vectors into the frame rotated by ``yaw`` (gravity-aligned body frame)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return c * dx + s * dy, -s * dx + c * dy


def yaw_frame_to_world(bx: np.ndarray, by: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`world_to_yaw_frame`."""
    c, s = np.cos(yaw), np.sin(yaw)
    return c * bx - s * by, s * bx + c * by
