"""Resampling of real pose and command streams to fleet-dataset rows (docs/protocol.md §3, docs/import.md).

Real logs arrive at their own rates (mocap at 100-360 Hz, odometry at 30-100 Hz, commands at
10-50 Hz) with jitter and gaps. :func:`resample` puts them on the dataset's 20 Hz grid:

- positions and velocities are interpolated linearly, orientation by slerp of the quaternions;
- commands are held (zero-order hold): the command logged at step t is the latest one sent at or
  before t, matching the simulator's convention that ``u_t`` acts from t to t+dt (docs/protocol.md §2);
- the pose stream is split wherever two poses are more than ``max_gap_s`` apart, and a grid step
  is dropped when no command is younger than ``max_gap_s``;
- each continuous stretch is cut into trajectories of ``trajectory_length_s``; a remainder is
  kept when it holds at least one evaluation window (16 transitions = 18 logged steps, docs/protocol.md §8).

The grid of each stretch starts at its first pose, in integer nanoseconds, so a log that already
has poses on a 20 Hz sub-grid (for instance a 100 Hz export of a simulated vehicle) is sampled
exactly at its own poses.

    >>> import numpy as np
    >>> t = np.arange(201) * 10_000_000                       # 2 s of poses at 100 Hz, ns
    >>> pos = np.stack([t * 1e-9, 0 * t, 0 * t], axis=1)      # 1 m/s along x
    >>> quat = np.tile([1.0, 0, 0, 0], (201, 1))
    >>> cmd = CommandStream(t[::5], np.tile([0.0, 1.0], (41, 1)))
    >>> out = resample(PoseStream(t, pos, quat), cmd)
    >>> out.steps_per_traj, float(out.rows[-1, 1])           # 41 steps on the 20 Hz grid
    ((41,), 2.0)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinofleet.data.frames import quat_to_rpy
from kinofleet.data.schema import FLOAT_COLUMNS, RATE_HZ

# One evaluation window (docs/protocol.md §8, H = 16 transitions) needs H + 2 logged steps: a trajectory of
# T steps gives T - 2 transitions (kinofleet.data.transitions).
WINDOW_TRANSITIONS = 16
WINDOW_STEPS = WINDOW_TRANSITIONS + 2
NS = 1_000_000_000


@dataclass(frozen=True)
class PoseStream:
    """Poses of one log in time order.

    ``t_ns`` (P,) int64 nanoseconds, non-decreasing; ``position`` (P, 3) world metres;
    ``quat`` (P, 4) unit quaternions (w, x, y, z); ``velocity`` (P, 6) world-frame linear and
    body angular velocity (the dataset's vx..wz), or ``None`` when the log has none.
    """

    t_ns: np.ndarray
    position: np.ndarray
    quat: np.ndarray
    velocity: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class CommandStream:
    """Commands of one log in time order: ``t_ns`` (C,) int64, ``values`` (C, 2) = steer_cmd, speed_cmd."""

    t_ns: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class ResampleOptions:
    """How a log is put on the dataset grid (``kinofleet import --rate/--max-gap/--trajectory-length``)."""

    rate_hz: float = RATE_HZ  # output rate; fleet datasets are 20 Hz (docs/protocol.md §2)
    max_gap_s: float = 0.2  # split where poses are further apart, or the last command is older
    trajectory_length_s: float = 20.0  # length of the trajectories the log is cut into (docs/protocol.md §2)
    min_steps: int = WINDOW_STEPS  # shortest piece kept: one 16-transition window

    @property
    def dt_ns(self) -> int:
        return round(NS / self.rate_hz)

    @property
    def trajectory_steps(self) -> int:
        return max(1, round(self.trajectory_length_s * self.rate_hz))


@dataclass(frozen=True)
class Resampled:
    """Rows on the grid, cut into trajectories, and what was dropped on the way.

    ``rows`` (sum T_i, 15) in FLOAT_COLUMNS order, ``t`` counting from 0 in each trajectory;
    ``start_ns`` the log time of each trajectory's first step.
    """

    rows: np.ndarray
    steps_per_traj: tuple[int, ...]
    start_ns: tuple[int, ...]
    stretches: int  # continuous stretches found (pose gaps and command gaps split them)
    discarded: int  # stretches or remainders shorter than min_steps, dropped
    discarded_steps: int
    longest_stretch_steps: int
    grid_steps: int  # grid steps inside pose coverage, kept or not


# --- quaternion maths ---------------------------------------------------------------------------
def quat_rotate(q: np.ndarray, v: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Rotate vectors ``v`` (N, 3) by unit quaternions ``q`` (N, 4, w first); ``inverse`` applies q⁻¹.

    With ``q`` a body orientation this maps body-frame vectors to the world frame (``R v``), or
    world to body with ``inverse=True`` (``Rᵀ v``).
    """
    from scipy.spatial.transform import Rotation  # lazy, as in kinofleet.data.frames

    return Rotation.from_quat(q, scalar_first=True).apply(v, inverse=inverse)


def normalize_quats(quat: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions scaled to unit norm (callers reject zero norms first)."""
    return quat / np.linalg.norm(quat, axis=1, keepdims=True)


# --- sampling -----------------------------------------------------------------------------------
def _last_of_equal(t: np.ndarray) -> np.ndarray:
    """Indices that keep the last sample of every run of equal timestamps (t non-decreasing)."""
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.append(t[1:] != t[:-1], True))


def sample_poses(pose: PoseStream, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interpolate ``pose`` at times ``t_ns`` (G,) inside its span.

    Returns position (G, 3), quaternion (G, 4) and velocity (G, 6) (NaN without velocities).
    Orientation is ``scipy.spatial.transform.Slerp`` of the pose quaternions: the shortest arc
    between the two poses around each time. Assumes strictly increasing ``pose.t_ns`` with at
    least one sample.
    """
    from scipy.spatial.transform import Rotation, Slerp  # lazy, as in kinofleet.data.frames

    t = pose.t_ns
    if len(t) == 1:
        i0 = np.zeros(len(t_ns), dtype=np.int64)
        i1, u = i0, np.zeros(len(t_ns))
        quat = np.repeat(pose.quat, len(t_ns), axis=0)
    else:
        i0 = np.clip(np.searchsorted(t, t_ns, side="right") - 1, 0, len(t) - 2)  # (G,)
        i1 = i0 + 1
        u = np.clip((t_ns - t[i0]).astype(np.float64) / (t[i1] - t[i0]), 0.0, 1.0)  # (G,)
        # Slerp over only the poses that bracket a sample (a long mocap log has far more poses than
        # grid steps), on nanoseconds from the first pose: exact in float64 for logs up to 104 days.
        keys = np.unique(np.concatenate([i0, i1]))  # (K,)
        key_t = (t[keys] - t[0]).astype(np.float64)  # (K,)
        at = np.clip(t_ns - t[0], 0, t[-1] - t[0]).astype(np.float64)  # (G,)
        rot = Rotation.from_quat(pose.quat[keys], scalar_first=True)
        quat = Slerp(key_t, rot)(at).as_quat(scalar_first=True)  # (G, 4)
        # the sign of the earlier pose's quaternion (scipy ends an interval at its later pose's sign or not)
        quat *= np.where(np.einsum("ij,ij->i", quat, pose.quat[i0]) < 0, -1.0, 1.0)[:, None]
    position = pose.position[i0] + u[:, None] * (pose.position[i1] - pose.position[i0])
    if pose.velocity is None:
        velocity = np.full((len(t_ns), 6), np.nan)
    else:
        velocity = pose.velocity[i0] + u[:, None] * (pose.velocity[i1] - pose.velocity[i0])
    return position, quat, velocity


def resample(pose: PoseStream, cmd: CommandStream, options: ResampleOptions = ResampleOptions()) -> Resampled:
    """Put a pose stream and a command stream on the dataset grid and cut it into trajectories.

    Both streams must be in non-decreasing time order (importers check and report it); of
    samples with equal timestamps the last one is used. See the module docstring for the rules.
    """
    dt = options.dt_ns
    max_gap = round(options.max_gap_s * NS)
    L, min_steps = options.trajectory_steps, options.min_steps
    keep = _last_of_equal(pose.t_ns)
    pose = PoseStream(
        pose.t_ns[keep], pose.position[keep], pose.quat[keep], None if pose.velocity is None else pose.velocity[keep]
    )
    ckeep = _last_of_equal(cmd.t_ns)
    ct, cvals = cmd.t_ns[ckeep], cmd.values[ckeep]
    t = pose.t_ns
    if len(t) == 0 or len(ct) == 0:
        return Resampled(_no_rows(), (), (), 0, 0, 0, 0, 0)

    # Continuous pose segments and the grid over each: seg s covers t[a_s] .. t[b_s - 1].
    breaks = np.flatnonzero(np.diff(t) > max_gap) + 1
    seg_a = np.concatenate([[0], breaks])
    seg_b = np.concatenate([breaks, [len(t)]])
    counts = (t[seg_b - 1] - t[seg_a]) // dt + 1  # (S,) grid steps per segment
    seg_id = np.repeat(np.arange(len(seg_a)), counts)  # (G,)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    grid = t[seg_a][seg_id] + (np.arange(len(seg_id)) - first) * dt  # (G,) int64 ns

    # Command held from its timestamp on, for at most max_gap.
    ci = np.searchsorted(ct, grid, side="right") - 1  # (G,)
    valid = ci >= 0
    valid &= grid - ct[np.maximum(ci, 0)] <= max_gap

    # Runs of valid grid steps within one segment.
    change = np.flatnonzero((np.diff(seg_id) != 0) | (np.diff(valid.astype(np.int8)) != 0)) + 1
    run_a = np.concatenate([[0], change])
    run_b = np.concatenate([change, [len(grid)]])
    good = valid[run_a]
    run_a, run_b = run_a[good], run_b[good]
    lengths = run_b - run_a
    pieces: list[tuple[int, int]] = []
    discarded = discarded_steps = 0
    for a, n in zip(run_a.tolist(), lengths.tolist()):
        full, rest = divmod(n, L)
        pieces += [(a + k * L, L) for k in range(full)]
        if rest >= min_steps:
            pieces.append((a + full * L, rest))
        elif rest:
            discarded += 1
            discarded_steps += rest
    longest = int(lengths.max()) if len(lengths) else 0
    if not pieces:
        return Resampled(_no_rows(), (), (), len(lengths), discarded, discarded_steps, longest, len(grid))

    # Sample only the kept grid steps.
    idx = np.concatenate([np.arange(a, a + n) for a, n in pieces])  # (N,)
    g = grid[idx]
    position, quat, velocity = sample_poses(pose, g)
    rows = np.empty((len(idx), len(FLOAT_COLUMNS)))
    step = np.concatenate([np.arange(n) for _, n in pieces])
    rows[:, 0] = step * (dt / NS)
    rows[:, 1:4] = position
    rows[:, 4:7] = quat_to_rpy(quat)
    rows[:, 7:13] = velocity
    rows[:, 13:15] = cvals[ci[idx]]
    return Resampled(
        rows=rows,
        steps_per_traj=tuple(n for _, n in pieces),
        start_ns=tuple(int(grid[a]) for a, _ in pieces),
        stretches=len(lengths),
        discarded=discarded,
        discarded_steps=discarded_steps,
        longest_stretch_steps=longest,
        grid_steps=len(grid),
    )


def _no_rows() -> np.ndarray:
    return np.zeros((0, len(FLOAT_COLUMNS)))


def concat_pose_streams(streams: list[PoseStream]) -> PoseStream:
    """Concatenate pose streams in order; velocities kept only when every stream has them."""
    has_vel = all(s.velocity is not None for s in streams)
    return PoseStream(
        np.concatenate([s.t_ns for s in streams]),
        np.concatenate([s.position for s in streams]),
        np.concatenate([s.quat for s in streams]),
        np.concatenate([s.velocity for s in streams]) if has_vel else None,
    )


def concat_command_streams(streams: list[CommandStream]) -> CommandStream:
    return CommandStream(np.concatenate([s.t_ns for s in streams]), np.concatenate([s.values for s in streams]))
