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
from functools import cached_property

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

    @cached_property
    def _table(self) -> np.ndarray:
        """Per point: x, y, the unit left normal ``(-sin h, cos h)`` and the heading ``h`` (M, 5)."""
        h = self.headings
        return np.column_stack([self.points, -np.sin(h), np.cos(h), h])

    def nearest(self, xy, start: int, count: int) -> int:
        """Index of the nearest of ``count`` points from ``start`` to one position ``xy`` (2,): exact
        (float64, the first of ties), for the controller's progress along the path."""
        win = self.window(start, count)
        d = self.points[win] - np.asarray(xy, dtype=np.float64)  # (W, 2)
        return int(win[np.argmin(np.einsum("ij,ij->i", d, d))])

    def locate(self, xy: Tensor, start: int, count: int) -> tuple[Tensor, Tensor, Tensor]:
        """Nearest of ``count`` points from ``start`` to each position ``xy`` (..., 2):
        ``(index (...,) into the path, cross-track error (...,) m, left positive, path heading (...,))``.

        The controller's hot spot (16,384 positions × 51 points a step): the squared distances come
        from one matrix product, and the nearest point from one integer minimum over them with each
        point's window position in the low bits of its distance (:func:`nearest_column`). Of two
        points whose squared distances differ by less than ``2^-(mantissa - bits)`` of them (float32,
        51 points: 8e-6) it takes the first, as ``argmin`` takes the first of exact ties.
        """
        win = self.window(start, count)
        table = torch.as_tensor(self._table[win], dtype=xy.dtype)  # (W, 5): x, y, left normal, heading
        flat = xy.reshape(-1, 2)  # (Q, 2)
        c = table[0, :2]
        x, q = flat - c, table[:, :2] - c  # (Q, 2), (W, 2): relative to the window's first point
        # |x - q|² = |x|² - 2 x·q + |q|², one product: [x, |x|²] · [-2q, 1]ᵀ + |q|²
        xa = torch.cat([x, (x * x).sum(-1, keepdim=True)], dim=1)  # (Q, 3)
        qa = torch.cat([-2.0 * q, q.new_ones(len(q), 1)], dim=1)  # (W, 3)
        d2 = torch.addmm((q * q).sum(-1), xa, qa.T)  # (Q, W)
        nearest = nearest_column(d2)  # (Q,)
        near = table.index_select(0, nearest)  # (Q, 5)
        off = flat - near[:, :2]  # (Q, 2)
        cross = near[:, 2] * off[:, 0] + near[:, 3] * off[:, 1]  # along the left normal
        shape = xy.shape[:-1]
        return torch.as_tensor(win).index_select(0, nearest).view(shape), cross.view(shape), near[:, 4].view(shape)


def nearest_column(d2: Tensor) -> Tensor:
    """Column of the smallest of each row of squared distances ``d2`` (Q, W) -> (Q,) int64.

    Non-negative floats order as their bit patterns read as integers, so the column's index is
    written into the lowest ``bits`` bits of each distance and one integer minimum (vectorised, a
    tenth of a float ``min(-1)`` with indices on a (16384, 51) matrix) gives both. A distance
    rounded just below zero (the position on a path point) reads as a negative integer and is
    still the row's minimum. ``d2`` is overwritten.
    """
    if d2.dtype not in (torch.float32, torch.float64):
        raise KinofleetError(f"path search needs float32 or float64 positions, got {d2.dtype}")
    ints = d2.view(torch.int32 if d2.dtype == torch.float32 else torch.int64)
    bits = max(1, (d2.shape[1] - 1).bit_length())
    mask = (1 << bits) - 1
    ints.bitwise_and_(~mask).bitwise_or_(torch.arange(d2.shape[1], dtype=ints.dtype))
    return (ints.amin(dim=1) & mask).long()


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
