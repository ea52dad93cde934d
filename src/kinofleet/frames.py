"""Rotations and frames.

Orientation is logged as roll, pitch, yaw in the intrinsic z-y'-x'' convention (yaw about the
world z axis, then pitch, then roll), i.e. ``R = Rz(yaw) · Ry(pitch) · Rx(roll)`` — the ROS
``tf`` RPY convention. Quaternions are ``(w, x, y, z)`` as in MuJoCo. The *gravity-aligned body
frame* at step t (docs/protocol.md §3) is the frame at the vehicle's position rotated by its yaw only.

    >>> import numpy as np
    >>> rpy = np.array([[0.1, -0.2, 3.0]])
    >>> bool(np.allclose(quat_to_rpy(rpy_to_quat(rpy)), rpy))
    True
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-π, π]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def quat_to_rpy(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions (w, x, y, z) to ``(..., 3)`` roll, pitch, yaw."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def rpy_to_quat(rpy: np.ndarray) -> np.ndarray:
    """``(..., 3)`` roll, pitch, yaw to ``(..., 4)`` unit quaternions (w, x, y, z), w >= 0."""
    hr, hp, hy = (rpy[..., i] / 2 for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return np.where(q[..., :1] < 0, -q, q)


def world_to_yaw_frame(dx: np.ndarray, dy: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate world-frame planar vectors into the frame rotated by ``yaw`` (gravity-aligned body frame)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return c * dx + s * dy, -s * dx + c * dy


def yaw_frame_to_world(bx: np.ndarray, by: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`world_to_yaw_frame`."""
    c, s = np.cos(yaw), np.sin(yaw)
    return c * bx - s * by, s * bx + c * by
