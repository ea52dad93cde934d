"""Embodiments: the simulated vehicle's body plans, as ``mujoco.MjSpec`` edits (docs/protocol.md §11).

The paper's physical experiment (§V-D) runs a fleet of Four-Wheeled, Rear-Right-Wheel-Removed and
Four-Tracked Verti-4-Wheelers and a new Heavy-Payload vehicle. Each embodiment here starts from
the nominal four-wheel model of :mod:`kinofleet.sim.mjcf` (same chassis, springs, tires, motors and
the same configuration parameters) and edits its spec:

- ``four_wheel``: no edit (the nominal vehicle);
- ``rear_right_wheel_removed``: the rear-right corner (wheel, suspension, motor) is deleted and a
  small low-friction sphere, ``skid_rr``, sits where the hub was, so the corner drags on the ground;
- ``tracked``: the four corners and the steering are replaced by ``track_wheels`` small sprung,
  driven wheels per side whose spins are tied together by joint equalities (a belt); the vehicle
  turns by skid steering, the steering command becoming a left/right throttle differential
  (:class:`SkidMixer`);
- ``heavy_payload``: a ``payload`` box of ``payload_mass`` behind the rear axle, on top of the
  chassis (added mass, inertia, a higher and rearward centre of mass).

``alpha_m`` scales the chassis (not the payload), ``mu_f`` every tire (not the skid), ``alpha_s``
every suspension spring, in every embodiment. Body, site and sensor names the simulator reads
(``chassis``, ``imu``, ``imu_*``) are kept; actuators are ``steer_*`` (none when tracked) and
``drive_*`` (contiguous), suspension joints ``susp_*``.

    >>> from kinofleet.data.vehicle import VehicleSpec
    >>> model = build_model(VehicleSpec.create("limp", None, "rear_right_wheel_removed"))
    >>> model.nu  # two steering servos, three drives
    5
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np

from kinofleet.data.vehicle import EMBODIMENTS, NOMINAL_CONFIGURATION, VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.sim.mjcf import DEFAULT_GEOMETRY, VehicleGeometry, build_mjcf
from kinofleet.sim.mjcf import initial_suspension as nominal_suspension


@dataclass(frozen=True)
class EmbodimentGeometry:
    """The parameters of the embodiment edits (docs/simulator.md, "Embodiments")."""

    skid_radius: float = 0.02  # m, the sphere where the removed wheel's hub was
    skid_friction: float = 0.3  # sliding friction of the hub on the ground (plastic on dirt)
    track_wheels: int = 4  # driven wheels per side of the tracked vehicle
    track_wheel_radius: float = 0.04  # m
    track_wheel_half_width: float = 0.03  # m
    track_length: float = 0.27  # m, first to last wheel centre of a side
    skid_speed: float = 1.5  # m/s, right minus left track speed at full steering (tracked)
    skid_kp: float = 3.0  # throttle per m/s of track-speed-difference error (tracked)
    payload_mass: float = 1.5  # kg, not scaled by alpha_m
    payload_half_size: tuple[float, float, float] = (0.05, 0.07, 0.05)  # m
    payload_behind_axle: float = 0.05  # m, payload centre behind the rear axle


DEFAULT_EMBODIMENT = EmbodimentGeometry()


def build_spec(
    spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY, emb: EmbodimentGeometry = DEFAULT_EMBODIMENT
) -> mujoco.MjSpec:
    """The ``mujoco.MjSpec`` of ``spec``: the nominal model of :mod:`kinofleet.sim.mjcf`, edited."""
    if spec.embodiment not in EMBODIMENTS:
        raise KinofleetError(f"vehicle {spec.name!r}: embodiment {spec.embodiment!r} has no model")
    mj_spec = mujoco.MjSpec.from_string(build_mjcf(replace(spec, embodiment="four_wheel"), geometry))
    edit = _EDITS.get(spec.embodiment)
    if edit is not None:
        edit(mj_spec, spec, geometry, emb)
    return mj_spec


def build_model(
    spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY, emb: EmbodimentGeometry = DEFAULT_EMBODIMENT
) -> mujoco.MjModel:
    """Compile ``spec`` (any embodiment) into a ``mujoco.MjModel``."""
    return build_spec(spec, geometry, emb).compile()


def initial_suspension(
    spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY, emb: EmbodimentGeometry = DEFAULT_EMBODIMENT
) -> float:
    """Static suspension position (m) of every corner at the start (the payload included)."""
    if spec.embodiment != "heavy_payload":
        return nominal_suspension(spec, geometry)  # tracked: 2n corners, each 4/(2n) of the load and stiffness
    alpha_m, _, alpha_s = spec.configuration or NOMINAL_CONFIGURATION
    g = geometry
    load = (g.chassis_mass * alpha_m + emb.payload_mass) * 9.81 / 4.0
    return min(-g.travel + load / (g.spring * alpha_s), 0.9 * g.travel)


@dataclass(frozen=True)
class SkidMixer:
    """The tracked vehicle's steering: the command sets a left/right track-speed difference.

    ``steer`` in [-1, 1] asks for ``steer · diff_speed`` m/s more track speed on the right than on
    the left (positive: a left turn); a P controller on the measured difference (the first wheel of
    each side; the belt ties the others to it) adds ``±du / 2`` to the forward throttle:
    ``du = Δv* / v_free + kp · (Δv* − Δv)``, each side clipped to [-1, 1].
    """

    sides: np.ndarray  # (n_drive,) +1 for a right-side drive, -1 for a left-side one
    left_dof: int  # qvel address of the left belt's first wheel
    right_dof: int
    radius: float  # m, wheel radius
    free_speed: float  # m/s, ground speed of zero motor torque
    diff_speed: float  # m/s, right minus left track speed at full steering
    kp: float  # throttle per m/s of track-speed-difference error

    def __call__(self, throttle: float, steer: float, qvel: np.ndarray) -> np.ndarray:
        target = steer * self.diff_speed
        measured = (qvel[self.right_dof] - qvel[self.left_dof]) * self.radius
        du = target / self.free_speed + self.kp * (target - measured)
        return np.clip(throttle + 0.5 * du * self.sides, -1.0, 1.0)


def skid_mixer(
    model: mujoco.MjModel, spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY,
    emb: EmbodimentGeometry = DEFAULT_EMBODIMENT,
) -> SkidMixer | None:  # fmt: skip
    """The :class:`SkidMixer` of a tracked vehicle's ``model``; ``None`` for a steered embodiment."""
    if spec.embodiment != "tracked":
        return None
    obj = mujoco.mjtObj
    names = [mujoco.mj_id2name(model, obj.mjOBJ_ACTUATOR, i) for i in range(model.nu)]
    sides = np.array([1.0 if n.startswith("drive_r") else -1.0 for n in names if n.startswith("drive_")])

    def dof(side: str) -> int:
        return int(model.jnt_dofadr[mujoco.mj_name2id(model, obj.mjOBJ_JOINT, f"spin_{side}0")])

    return SkidMixer(
        sides, dof("l"), dof("r"), emb.track_wheel_radius, geometry.motor_free_speed, emb.skid_speed, emb.skid_kp
    )


# --- the edits ---------------------------------------------------------------------------------
def _remove_rear_right(s: mujoco.MjSpec, spec: VehicleSpec, g: VehicleGeometry, emb: EmbodimentGeometry) -> None:
    hub = s.body("corner_rr").pos.copy()  # the hub is at the corner's origin (the wheel centre)
    s.delete(s.actuator("drive_rr"))
    s.delete(s.body("corner_rr"))  # with its suspension, wheel and spin joint
    s.body("chassis").add_geom(
        name="skid_rr", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[emb.skid_radius, 0, 0], pos=hub,
        friction=[emb.skid_friction, 0.005, 0.0001], condim=3, priority=1, solref=[g.tire_solref, 1],
        contype=2, conaffinity=1, mass=0, rgba=[0.8, 0.3, 0.1, 1],
    )  # fmt: skip


def _make_tracked(s: mujoco.MjSpec, spec: VehicleSpec, g: VehicleGeometry, emb: EmbodimentGeometry) -> None:
    for a in list(s.actuators):
        s.delete(a)
    for c in ("fl", "fr", "rl", "rr"):
        s.delete(s.body(f"corner_{c}"))
    n, r, hw = emb.track_wheels, emb.track_wheel_radius, emb.track_wheel_half_width
    share = 4.0 / (2 * n)  # each small corner carries this share of a nominal corner
    _, mu_f, alpha_s = spec.configuration or NOMINAL_CONFIGURATION
    mass = g.wheel_mass * share
    ixx = mass * (3 * r * r + (2 * hw) ** 2) / 12
    torque = g.motor_torque * share * r / g.wheel_radius  # same total stall force as four wheels
    omega0 = g.motor_free_speed / r  # same ground speed of zero torque
    armature = g.wheel_armature * share * (r / g.wheel_radius) ** 2  # same reflected translational inertia
    chassis = s.body("chassis")
    xs = np.linspace(-emb.track_length / 2, emb.track_length / 2, n)[::-1]
    for side, y in (("l", g.track / 2), ("r", -g.track / 2)):
        for i, x in enumerate(xs):
            tag = f"{side}{i}"
            # lower mount: the small wheel touches the ground at the nominal ride height
            corner = chassis.add_body(name=f"corner_{tag}", pos=[x, y, -g.mount_drop - (g.wheel_radius - r)])
            corner.add_joint(
                name=f"susp_{tag}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-g.travel, g.travel],
                stiffness=[g.spring * alpha_s * share, 0, 0], springref=-g.travel, damping=[g.damper * share, 0, 0],
            )  # fmt: skip
            corner.mass, corner.inertia, corner.explicitinertial = g.corner_mass * share, [2e-5] * 3, True
            corner.add_site(name=f"corner_{tag}", size=[0.005, 0, 0])
            wheel = corner.add_body(name=f"wheel_{tag}")
            wheel.add_joint(name=f"spin_{tag}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0], armature=armature)
            wheel.mass, wheel.inertia, wheel.explicitinertial = mass, [ixx, mass * r * r / 2, ixx], True
            wheel.add_geom(
                name=f"tire_{tag}", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=[r, hw, r],
                friction=[mu_f, 0.005, 0.0001], condim=3, priority=1, solref=[g.tire_solref, 1],
                contype=2, conaffinity=1, rgba=[0.1, 0.1, 0.1, 1],
            )  # fmt: skip
            if i > 0:  # the belt: every wheel of a side spins with the side's first
                s.add_equality(
                    type=mujoco.mjtEq.mjEQ_JOINT, name1=f"spin_{tag}", name2=f"spin_{side}0",
                    objtype=mujoco.mjtObj.mjOBJ_JOINT,
                )  # fmt: skip
    for side in ("l", "r"):
        for i in range(n):
            s.add_actuator(
                name=f"drive_{side}{i}", target=f"spin_{side}{i}", trntype=mujoco.mjtTrn.mjTRN_JOINT,
                ctrlrange=[-1, 1], gainprm=[torque] + [0] * 9, biastype=mujoco.mjtBias.mjBIAS_AFFINE,
                biasprm=[0, 0, -torque / omega0] + [0] * 7, forcerange=[-torque, torque],
            )  # fmt: skip


def _add_payload(s: mujoco.MjSpec, spec: VehicleSpec, g: VehicleGeometry, emb: EmbodimentGeometry) -> None:
    half = emb.payload_half_size
    x = -g.wheelbase / 2 - emb.payload_behind_axle
    z = g.chassis_half_size[2] + half[2]  # resting on the chassis
    payload = s.body("chassis").add_body(name="payload", pos=[x, 0, z])  # no joint: rigidly attached
    payload.add_geom(
        name="payload", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), mass=emb.payload_mass,
        contype=2, conaffinity=1, rgba=[0.7, 0.6, 0.2, 1],
    )  # fmt: skip


_EDITS = {
    "rear_right_wheel_removed": _remove_rear_right,
    "tracked": _make_tracked,
    "heavy_payload": _add_payload,
}
