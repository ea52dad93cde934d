"""The paper's sinusoidal exploration driver and the speed controller (paper §IV-A, docs/protocol.md §2).

Steering ``u_steer(t) = sin(2π f_s t + φ_s)`` with ``f_s ~ U(0.1, 0.5)`` Hz; speed
``u_speed(t) = v_c + A sin(2π f_v t + φ_v)`` with ``f_v ~ U(0.1, 2.5)`` Hz, where ``v_c`` and ``A``
put the minimum speed at ``~U(3, 4)`` m/s and the maximum at ``~U(8, 10)`` m/s. Both commands are
sampled at the logging rate and held (zero-order hold), so the logged command is exactly what the
vehicle received until the next sample.

    >>> import numpy as np
    >>> driver = ExplorationDriver.sample(np.random.default_rng(0))
    >>> steer, speed = driver.commands(np.arange(400) * 0.05)
    >>> bool(steer.min() >= -1 and 3.0 <= speed.min())
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STEER_FREQ_HZ = (0.1, 0.5)
SPEED_FREQ_HZ = (0.1, 2.5)
MIN_SPEED = (3.0, 4.0)
MAX_SPEED = (8.0, 10.0)


@dataclass(frozen=True)
class ExplorationDriver:
    """Parameters of one trajectory's sinusoidal exploration commands."""

    steer_freq: float  # Hz
    steer_phase: float  # rad
    speed_freq: float  # Hz
    speed_phase: float  # rad
    min_speed: float  # m/s
    max_speed: float  # m/s

    @classmethod
    def sample(cls, rng: np.random.Generator) -> ExplorationDriver:
        """Draw the parameters from the paper's distributions (phases uniform on [0, 2π))."""
        return cls(
            steer_freq=float(rng.uniform(*STEER_FREQ_HZ)),
            steer_phase=float(rng.uniform(0.0, 2 * math.pi)),
            speed_freq=float(rng.uniform(*SPEED_FREQ_HZ)),
            speed_phase=float(rng.uniform(0.0, 2 * math.pi)),
            min_speed=float(rng.uniform(*MIN_SPEED)),
            max_speed=float(rng.uniform(*MAX_SPEED)),
        )

    def commands(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised steering in [-1, 1] and speed command (m/s) at times ``t`` (s)."""
        v_c = 0.5 * (self.max_speed + self.min_speed)
        amp = 0.5 * (self.max_speed - self.min_speed)
        steer = np.sin(2 * np.pi * self.steer_freq * t + self.steer_phase)
        speed = v_c + amp * np.sin(2 * np.pi * self.speed_freq * t + self.speed_phase)
        return steer, speed


@dataclass
class SpeedController:
    """PI speed controller with feed-forward, turning a speed command into a throttle in [-1, 1].

    Feed-forward is the throttle that holds ``v`` on flat ground for the DC-motor drive
    (``v / v_free``); the integrator is frozen while the output saturates (anti-windup).
    """

    free_speed: float  # m/s, ground speed of zero motor torque
    kp: float = 0.5  # throttle per m/s of speed error
    ki: float = 1.0  # throttle per (m/s · s)
    dt: float = 0.02  # s, controller period (50 Hz)
    integral: float = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def __call__(self, target: float, speed: float) -> float:
        err = target - speed
        u = target / self.free_speed + self.kp * err + self.ki * self.integral
        if -1.0 < u < 1.0:
            self.integral += err * self.dt
            return u
        return 1.0 if u > 0 else -1.0
