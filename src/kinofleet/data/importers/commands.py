"""Command normalisation: a logged steering value and speed -> the dataset's ``steer_cmd``, ``speed_cmd``.

The dataset's action (docs/protocol.md §2, §3) is the normalised steering command in [-1, 1] (1 = full lock,
``max_steer`` radians at the front wheels) and the speed command in m/s. Real logs carry one of:

- ``angle``: a steering angle in radians (``ackermann_msgs`` ``steering_angle``), divided by
  ``max_steer``;
- ``normalized``: a value already in [-1, 1] (many RC-car drivers, CSV exports of kinofleet);
- ``yaw-rate``: a commanded yaw rate in rad/s (``geometry_msgs/Twist`` ``angular.z``), turned into
  the kinematic-bicycle steering angle ``atan(wheelbase * yaw_rate / speed)`` and then divided by
  ``max_steer``; below ``MIN_SPEED`` the speed is taken as ``MIN_SPEED`` (with its sign), since a
  yaw rate at standstill has no steering angle.

Values beyond full lock are clipped to [-1, 1] and counted.

    >>> import numpy as np
    >>> steer, clipped = steer_command(np.array([0.225, -0.9]), np.array([2.0, 2.0]), SteerOptions())
    >>> steer.tolist(), clipped
    ([0.5, -1.0], 1)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinofleet.errors import KinofleetError

STEER_UNITS: tuple[str, ...] = ("angle", "normalized", "yaw-rate")
MIN_SPEED = 0.1  # m/s: below it a yaw-rate command is converted as if at this speed
DEFAULT_MAX_STEER = 0.45  # rad: the steering lock of the simulated vehicles (docs/protocol.md §2)
DEFAULT_WHEELBASE = 0.34  # m: the simulated vehicles' wheelbase (docs/protocol.md §2)


@dataclass(frozen=True)
class SteerOptions:
    """How a logged steering value becomes ``steer_cmd``."""

    unit: str = "angle"  # one of STEER_UNITS
    max_steer: float = DEFAULT_MAX_STEER  # rad at full lock (steer_cmd = 1)
    wheelbase: float = DEFAULT_WHEELBASE  # m, only for unit "yaw-rate"

    def __post_init__(self) -> None:
        if self.unit not in STEER_UNITS:
            raise KinofleetError(f"--steer-unit {self.unit!r}: expected one of {', '.join(STEER_UNITS)}")
        if not (np.isfinite(self.max_steer) and self.max_steer > 0):
            raise KinofleetError(
                f"--max-steer {self.max_steer!r}: expected a positive angle in radians (full steering lock)"
            )
        if not (np.isfinite(self.wheelbase) and self.wheelbase > 0):
            raise KinofleetError(f"--wheelbase {self.wheelbase!r}: expected a positive length in metres")


def steer_command(steer: np.ndarray, speed: np.ndarray, options: SteerOptions) -> tuple[np.ndarray, int]:
    """Logged steering values (C,) and speed commands (C,) -> ``steer_cmd`` (C,) in [-1, 1], clipped count."""
    steer = np.asarray(steer, dtype=np.float64)
    if options.unit == "normalized":
        cmd = steer
    elif options.unit == "angle":
        cmd = steer / options.max_steer
    else:  # yaw-rate: kinematic bicycle, yaw_rate = v tan(delta) / wheelbase
        v = np.asarray(speed, dtype=np.float64)
        v_eff = np.where(v < 0, np.minimum(v, -MIN_SPEED), np.maximum(v, MIN_SPEED))
        cmd = np.arctan(options.wheelbase * steer / v_eff) / options.max_steer
    clipped = int(np.count_nonzero(np.abs(cmd) > 1.0))
    return np.clip(cmd, -1.0, 1.0), clipped
