"""How far a vehicle's few trajectories reach: the range of speed, yaw rate and lateral velocity
they cover, against the fleet's usual driving (issue 22).

A model fitted on a minute of driving is only known to be good where that minute went; a
held-out error estimate from the same minute cannot see states it never reached. The envelope is
the central 95 % of each quantity's values (2.5th to 97.5th percentile, robust to a single
spike); its *coverage* of the fleet's is the share of the fleet's range that the new data's
range overlaps, per quantity (1: the new data spans all of the fleet's usual driving).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import EXTENDED_STATE_NAMES, Transitions

QUANTITIES = ("v", "yaw_rate", "v_lat")  # columns of the extended state
PERCENTILES = (2.5, 97.5)


@dataclass(frozen=True)
class Envelope:
    """Per quantity, the (low, high) percentile range of the values in some trajectories."""

    ranges: dict[str, tuple[float, float]]

    def to_json(self) -> dict:
        return {k: [float(lo), float(hi)] for k, (lo, hi) in self.ranges.items()}

    @classmethod
    def from_json(cls, d: dict) -> Envelope:
        return cls({k: (float(v[0]), float(v[1])) for k, v in d.items()})


def envelope(trajectories: Sequence[Transitions]) -> Envelope:
    """The envelope of extended-state trajectories (their states carry ``v_lat``)."""
    states = np.concatenate([t.states for t in trajectories])  # (N, 5)
    if states.ndim != 2 or states.shape[1] != len(EXTENDED_STATE_NAMES):
        raise ValueError(f"an envelope needs extended states (N, {len(EXTENDED_STATE_NAMES)}), got {states.shape}")
    out = {}
    for q in QUANTITIES:
        lo, hi = np.percentile(states[:, EXTENDED_STATE_NAMES.index(q)], PERCENTILES)
        out[q] = (float(lo), float(hi))
    return Envelope(out)


def fleet_envelope(fleet: FleetDataset) -> Envelope:
    """The envelope of every trajectory of every vehicle of ``fleet`` (its usual driving)."""
    return envelope([t for name in fleet.names for t in fleet.transitions(name, extended=True)])


def coverage(new: Envelope, reference: Envelope) -> dict[str, float]:
    """Per quantity, the share of ``reference``'s range that ``new``'s range overlaps (0 to 1)."""
    out = {}
    for q, (lo, hi) in reference.ranges.items():
        n_lo, n_hi = new.ranges[q]
        width = hi - lo
        overlap = max(0.0, min(hi, n_hi) - max(lo, n_lo))
        out[q] = 1.0 if width <= 0 else float(min(1.0, overlap / width))
    return out
