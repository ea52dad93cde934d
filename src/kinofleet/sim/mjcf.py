"""MJCF builder: a VehicleSpec becomes a MuJoCo model (docs/protocol.md §2).

The vehicle is a 1/10-scale four-wheel-drive off-road car in the spirit of the Verti-4-Wheeler:
a rigid chassis (free joint), four corners each with a sprung vertical slide joint, front
steering hinges on position servos, ellipsoid tires with contact priority over the ground, and
one DC-motor-like drive actuator per wheel (torque = k·u − (k/ω₀)·ω, clamped to ±k).

The configuration enters in exactly three places:

- ``alpha_m`` scales the chassis mass **and** its rotational inertia;
- ``mu_f`` is the sliding friction of every tire (tires have contact priority, so it is the
  coefficient in force at the tire–ground contact);
- ``alpha_s`` scales every suspension spring.

Names are stable across all generated models so that one extractor serves every vehicle:
bodies ``chassis``, ``corner_{fl,fr,rl,rr}``, ``steer_{fl,fr}``, ``wheel_{fl,fr,rl,rr}``;
joints ``root``, ``susp_*``, ``steer_*``, ``spin_*``; actuators ``steer_*`` and ``drive_*``;
site ``imu``; sensors ``imu_velocimeter``, ``imu_gyro``, ``imu_accel``.

    >>> from kinofleet.data.vehicle import VehicleSpec
    >>> model = build_model(VehicleSpec.create("nominal", [1.0, 0.75, 1.0]))
    >>> model.nu
    6
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from kinofleet.data.vehicle import NOMINAL_CONFIGURATION, VehicleSpec
from kinofleet.errors import KinofleetError

CORNERS: tuple[str, ...] = ("fl", "fr", "rl", "rr")
STEERED: tuple[str, ...] = ("fl", "fr")


@dataclass(frozen=True)
class VehicleGeometry:
    """Nominal physical parameters of the simulated vehicle (before the configuration scales)."""

    chassis_mass: float = 3.5  # kg, nominal sprung mass (scaled by alpha_m)
    chassis_half_size: tuple[float, float, float] = (0.21, 0.08, 0.03)  # m, box half-extents
    wheelbase: float = 0.34  # m
    track: float = 0.28  # m, centre-to-centre of the tires
    mount_drop: float = 0.01  # m, suspension mount below the chassis CG
    travel: float = 0.04  # m, suspension travel either side of the mid position
    spring: float = 900.0  # N/m per corner (scaled by alpha_s), neutral at full droop
    damper: float = 25.0  # N·s/m per corner
    corner_mass: float = 0.08  # kg, unsprung upright
    wheel_mass: float = 0.15  # kg
    wheel_radius: float = 0.06  # m
    wheel_half_width: float = 0.025  # m
    tire_solref: float = 0.02  # s, contact time constant of the tire
    steer_lock: float = 0.45  # rad, full steering lock (normalised command 1.0)
    steer_kp: float = 30.0  # N·m/rad, steering servo gain
    steer_force: float = 2.0  # N·m, steering servo torque limit
    steer_armature: float = 0.005  # kg·m², reflected servo inertia (keeps the servo stiff but stable)
    steer_damping: float = 0.8  # N·m·s/rad
    motor_torque: float = 0.6  # N·m per wheel, stall torque and torque limit
    motor_free_speed: float = 16.0  # m/s, ground speed at which the motor torque reaches zero
    wheel_armature: float = 2e-4  # kg·m², reflected motor inertia
    ground_friction: float = 0.5  # lower than any tire; priority makes the tire value win
    timestep: float = 0.002  # s

    @property
    def free_wheel_speed(self) -> float:
        """ω₀, the wheel speed (rad/s) at which the drive torque reaches zero."""
        return self.motor_free_speed / self.wheel_radius

    def static_compression(self, alpha_m: float, alpha_s: float) -> float:
        """Spring compression (m) from full droop under the static chassis weight."""
        return self.chassis_mass * alpha_m * 9.81 / 4.0 / (self.spring * alpha_s)


DEFAULT_GEOMETRY = VehicleGeometry()


def _box_inertia(mass: float, half: tuple[float, float, float]) -> tuple[float, float, float]:
    a, b, c = (2 * h for h in half)
    return (mass * (b * b + c * c) / 12, mass * (a * a + c * c) / 12, mass * (a * a + b * b) / 12)


def _f(x: float) -> str:
    return f"{x:.6g}"


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def build_mjcf(spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY) -> str:
    """Return the MJCF XML of ``spec`` (a vehicle with an unknown configuration uses nominal).

    Only the nominal ``four_wheel`` body plan; :mod:`kinofleet.sim.embodiments` builds the others as
    ``MjSpec`` edits of this one.
    """
    if spec.embodiment != "four_wheel":
        raise KinofleetError(
            f"vehicle {spec.name!r}: embodiment {spec.embodiment!r} is built by kinofleet.sim.embodiments, not as MJCF"
        )
    g = geometry
    alpha_m, mu_f, alpha_s = spec.configuration or NOMINAL_CONFIGURATION
    mass = g.chassis_mass * alpha_m
    inertia = tuple(alpha_m * i for i in _box_inertia(g.chassis_mass, g.chassis_half_size))
    spring = g.spring * alpha_s
    # Start with the springs at their static compression, so settling is short and gentle.
    q0 = initial_suspension(spec, g)
    z0 = g.wheel_radius + g.mount_drop - q0 + 0.002
    omega0 = g.free_wheel_speed
    wheel_izz = g.wheel_mass * (3 * g.wheel_radius**2 + (2 * g.wheel_half_width) ** 2) / 12
    wheel_iyy = g.wheel_mass * g.wheel_radius**2 / 2

    def wheel(corner: str, indent: str) -> str:
        return (
            f'{indent}<body name="wheel_{corner}">\n'
            f'{indent}  <joint name="spin_{corner}" type="hinge" axis="0 1 0" '
            f'armature="{_f(g.wheel_armature)}"/>\n'
            f'{indent}  <inertial pos="0 0 0" mass="{_f(g.wheel_mass)}" '
            f'diaginertia="{_v(wheel_izz, wheel_iyy, wheel_izz)}"/>\n'
            f'{indent}  <geom name="tire_{corner}" class="tire"/>\n'
            f"{indent}</body>\n"
        )

    corners = []
    for c in CORNERS:
        x = g.wheelbase / 2 * (1 if c[0] == "f" else -1)
        y = g.track / 2 * (1 if c[1] == "l" else -1)
        body = [
            f'      <body name="corner_{c}" pos="{_v(x, y, -g.mount_drop)}">\n',
            f'        <joint name="susp_{c}" class="suspension"/>\n',
            f'        <inertial pos="0 0 0" mass="{_f(g.corner_mass)}" diaginertia="2e-5 2e-5 2e-5"/>\n',
            f'        <site name="corner_{c}" size="0.005"/>\n',
        ]
        if c in STEERED:
            body += [
                f'        <body name="steer_{c}">\n',
                f'          <joint name="steer_{c}" class="steering"/>\n',
                '          <inertial pos="0 0 0" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>\n',
                wheel(c, "          "),
                "        </body>\n",
            ]
        else:
            body.append(wheel(c, "        "))
        body.append("      </body>\n")
        corners.append("".join(body))

    actuators = [
        f'    <position name="steer_{c}" joint="steer_{c}" kp="{_f(g.steer_kp)}" '
        f'ctrlrange="{_v(-g.steer_lock, g.steer_lock)}" forcerange="{_v(-g.steer_force, g.steer_force)}"/>\n'
        for c in STEERED
    ] + [
        f'    <general name="drive_{c}" joint="spin_{c}" ctrlrange="-1 1" gainprm="{_f(g.motor_torque)}" '
        f'biastype="affine" biasprm="0 0 {_f(-g.motor_torque / omega0)}" '
        f'forcerange="{_v(-g.motor_torque, g.motor_torque)}"/>\n'
        for c in CORNERS
    ]
    hx, hy, hz = g.chassis_half_size
    return f"""<mujoco model="kinofleet-{spec.name}">
  <!-- generated by kinofleet.sim.mjcf from configuration alpha_m={alpha_m:g} mu_f={mu_f:g} alpha_s={alpha_s:g} -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(g.timestep)}" integrator="implicitfast" cone="elliptic" solver="Newton"/>
  <size memory="2M"/>
  <default>
    <default class="suspension">
      <joint type="slide" axis="0 0 1" range="{_v(-g.travel, g.travel)}" stiffness="{_f(spring)}"
             springref="{_f(-g.travel)}" damping="{_f(g.damper)}"/>
    </default>
    <default class="steering">
      <joint type="hinge" axis="0 0 1" range="{_v(-g.steer_lock - 0.05, g.steer_lock + 0.05)}"
             armature="{_f(g.steer_armature)}" damping="{_f(g.steer_damping)}"/>
    </default>
    <default class="tire">
      <geom type="ellipsoid" size="{_v(g.wheel_radius, g.wheel_half_width, g.wheel_radius)}"
            friction="{_f(mu_f)} 0.005 0.0001" condim="3" priority="1" solref="{_f(g.tire_solref)} 1"
            contype="2" conaffinity="1" rgba="0.1 0.1 0.1 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <geom name="ground" type="plane" size="0 0 1" friction="{_f(g.ground_friction)} 0.005 0.0001"
          contype="1" conaffinity="1" rgba="0.6 0.6 0.55 1"/>
    <body name="chassis" pos="0 0 {_f(z0)}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{_f(mass)}" diaginertia="{_v(*inertia)}"/>
      <geom name="chassis" type="box" size="{_v(hx, hy, hz)}" contype="2" conaffinity="1"
            mass="0" rgba="0.2 0.4 0.8 1"/>
      <site name="imu" size="0.01"/>
{"".join(corners)}    </body>
  </worldbody>
  <actuator>
{"".join(actuators)}  </actuator>
  <sensor>
    <velocimeter name="imu_velocimeter" site="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_accel" site="imu"/>
  </sensor>
</mujoco>
"""


def build_model(spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY):
    """Compile ``spec`` into a ``mujoco.MjModel``."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(spec, geometry))


def initial_suspension(spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY) -> float:
    """Static suspension position (m) used as the initial state of every corner."""
    alpha_m, _, alpha_s = spec.configuration or NOMINAL_CONFIGURATION
    g = geometry
    return min(-g.travel + g.static_compression(alpha_m, alpha_s), 0.9 * g.travel)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about the world z axis."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
