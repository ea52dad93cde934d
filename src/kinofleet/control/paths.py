"""Reference paths for closed-loop driving (``kinofleet drive``, docs/deployment.md): figure8, oval, slalom.

Every path starts at the origin heading along +x (where :class:`kinofleet.sim.simulator.VehicleSimulator`
puts a vehicle at rest) and is a polyline of points ``spacing`` metres apart with the heading and
arc length at each point. ``figure8`` (two circles of radius ``size`` touching at the origin) and
``oval`` (a stadium: straights of ``2·size`` joined by half circles of radius ``size``) are closed;
``slalom`` (``y = A (1 - cos 2πx/λ)`` over four periods, A = ``size``/4, λ = 2.5·``size``) is open
and ends where it stops.

:meth:`ReferencePath.locate` finds the nearest point of a stretch of the path ahead of a known
index (the controller's cost and the tracking error both use it): the cross-track error is the
signed offset along the path normal at that point (left positive), exact on straights and within
``spacing²/8R`` on arcs of radius R.

    >>> p = make_path("oval", size=6.0)
    >>> round(p.length, 1)  # 4·6 + 2π·6
    61.7
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from kinofleet.control.config import PATHS  # the names live there (re-exported)
from kinofleet.errors import KinofleetError


@dataclass(frozen=True)
class ReferencePath:
    """A polyline ``points`` (M, 2) with unit ``headings`` (M,) and ``arclength`` (M,) from the start."""

    name: str
    points: np.ndarray
    headings: np.ndarray
    arclength: np.ndarray
    closed: bool
    spacing: float

    @property
    def length(self) -> float:
        """Arc length of one lap (closed: back to the start) or of the whole path (open)."""
        back = float(np.linalg.norm(self.points[0] - self.points[-1])) if self.closed else 0.0
        return float(self.arclength[-1]) + back

    def __len__(self) -> int:
        return len(self.points)

    def window(self, start: int, count: int) -> np.ndarray:
        """Indices of ``count`` points from ``start`` on (wrapping round a closed path, clipped on an open one)."""
        idx = start + np.arange(count)
        return idx % len(self) if self.closed else np.clip(idx, 0, len(self) - 1)

    def locate(self, xy: Tensor, start: int, count: int) -> tuple[Tensor, Tensor, Tensor]:
        """Nearest of ``count`` points from ``start`` to each position ``xy`` (..., 2):
        ``(index (...,) into the path, cross-track error (...,) m, left positive, path heading (...,))``."""
        win = self.window(start, count)
        idx = torch.as_tensor(win)
        pts = torch.as_tensor(self.points[win], dtype=xy.dtype)  # (W, 2)
        head = torch.as_tensor(self.headings[win], dtype=xy.dtype)  # (W,)
        # squared distances less the query's own |x - c|² (the same for every point of its row, so the
        # nearest is the same): |p - c|² - 2 (x - c)·(p - c), c the window's first point, in one fused
        # matmul-add instead of an (..., W, 2) difference tensor (the controller's hot spot)
        c = pts[0]
        x, q = xy - c, pts - c  # (..., 2), (W, 2)
        d2 = torch.addmm((q * q).sum(-1), x.reshape(-1, 2), q.T, alpha=-2.0)  # (N, W), N = the query count
        nearest = d2.min(-1).indices.view(xy.shape[:-1])  # (...,): the first of ties, as argmin (twice as fast)
        off = xy - pts[nearest]  # (..., 2)
        h = head[nearest]
        cross = -torch.sin(h) * off[..., 0] + torch.cos(h) * off[..., 1]  # along the left normal
        return idx[nearest], cross, h


def polyline(name: str, xy: np.ndarray, closed: bool, spacing: float) -> ReferencePath:
    """Resample a dense curve ``xy`` (N, 2) to points ``spacing`` apart, with headings and arc length."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    n = int(total // spacing) if closed else int(total // spacing) + 1
    si = np.arange(n) * spacing
    pts = np.stack([np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])], axis=1)
    d = np.roll(pts, -1, axis=0) - np.roll(pts, 1, axis=0) if closed else np.gradient(pts, axis=0)  # tangents
    return ReferencePath(name, pts, np.arctan2(d[:, 1], d[:, 0]), si, closed, spacing)


def make_path(name: str, *, size: float = 6.0, spacing: float = 0.25) -> ReferencePath:
    """The reference path ``name`` (one of :data:`PATHS`) of scale ``size`` m (see the module docstring)."""
    if name not in PATHS:
        raise KinofleetError(f"--path {name!r}: expected one of {', '.join(PATHS)}")
    if not (size > 0 and math.isfinite(size)) or not (0 < spacing < size):
        raise KinofleetError(f"path size {size!r} m and spacing {spacing!r} m: expected 0 < spacing < size")
    r = size
    t = np.linspace(0.0, 2 * np.pi, 4001)
    if name == "figure8":  # left circle round (0, r), then right circle round (0, -r); both through the origin
        left = np.stack([r * np.sin(t), r - r * np.cos(t)], axis=1)
        right = np.stack([r * np.sin(t), -r + r * np.cos(t)], axis=1)
        return polyline(name, np.vstack([left, right[1:]]), True, spacing)
    if name == "oval":  # bottom straight, left-hand half circle, top straight, half circle back
        a = 2 * r
        u = np.linspace(0.0, 1.0, 1001)
        half = np.linspace(-np.pi / 2, np.pi / 2, 2001)
        parts = [
            np.stack([a * u, 0 * u], 1),
            np.stack([a + r * np.cos(half), r + r * np.sin(half)], 1)[1:],
            np.stack([a - a * u, 2 * r + 0 * u], 1)[1:],
            np.stack([-r * np.cos(half), r - r * np.sin(half)], 1)[1:],
        ]
        return polyline(name, np.vstack(parts), True, spacing)
    amp, lam = r / 4, 2.5 * r  # slalom
    x = np.linspace(0.0, 4 * lam, 8001)
    return polyline(name, np.stack([x, amp * (1 - np.cos(2 * np.pi * x / lam))], 1), False, spacing)
