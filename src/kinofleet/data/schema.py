"""Row schema of a logged trajectory (docs/protocol.md §3), shared by the simulator, the dataset and importers.

One row per logged step: world-frame pose (metres, radians; roll/pitch/yaw as in
:mod:`kinofleet.data.frames`), world-frame linear velocity, body angular velocity, and the commands
applied from this step to the next (normalised steering in [-1, 1], speed in m/s).
"""

from __future__ import annotations

RATE_HZ = 20.0  # logging rate of every fleet dataset
DT = 1.0 / RATE_HZ
# H: steps of a training/scoring window, the rollout of the loss (paper: T_pred = 16; kinofleet.data.windows)
HORIZON = 16

INDEX_COLUMNS: tuple[str, ...] = ("traj", "step")
POSE_COLUMNS: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")
VELOCITY_COLUMNS: tuple[str, ...] = ("vx", "vy", "vz", "wx", "wy", "wz")
COMMAND_COLUMNS: tuple[str, ...] = ("steer_cmd", "speed_cmd")
# The float block, in this order, is what the simulator returns as (T, 15) arrays.
FLOAT_COLUMNS: tuple[str, ...] = ("t",) + POSE_COLUMNS + VELOCITY_COLUMNS + COMMAND_COLUMNS
COLUMNS: tuple[str, ...] = INDEX_COLUMNS + FLOAT_COLUMNS
# Velocities may be NaN (imported logs without them); nothing else may.
NAN_ALLOWED: frozenset[str] = frozenset(VELOCITY_COLUMNS)
COL = {name: i for i, name in enumerate(FLOAT_COLUMNS)}
