"""The MJX semi-trailer truck: dimensions, trailer types, camera mounts, the model (built with
``mujoco.MjSpec``) and its pytree.

Usage::

    from articulated_sim.truck import TruckConfig, make_model
    model = make_model(TruckConfig(trailer_type="48ft"))
    model.mjx_model, model.mj_model, model.rig, model.dims

Body tree (all joints hinge/slide, so ``nq == nv``)::

    world
      tractor_base   slide x, slide y, hinge yaw   -- driven along the reference (huge armature)
        tractor      slide z, hinge pitch, hinge roll (sprung suspension); frame = rear-axle
                     center on the ground, carries the cab geoms and cameras 0-2
          trailer    hinge yaw (+-hitch_yaw_range), stiff sprung pitch and roll at the kingpin;
                     body frame at the kingpin, carries the box geoms and cameras 3-5
            trailer_axle   slide z, hinge roll (sprung axle)
              wheel_l, wheel_r   hinge y: rolling spheres, the only geoms that touch the floor

The trailer is never driven: it is pulled through the hinge at the kingpin and steered by the
lateral friction of its rolling wheels, so its yaw comes out of ``mjx.step``. Visible geoms are
boxes, capsules and spheres only (``mjx.ray`` ignores cylinders); the collision spheres have
alpha 0 so that cameras and LiDAR see the capsule wheels instead.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from articulated_sim import sensors, types


@dataclasses.dataclass(frozen=True)
class TrailerType:
    """A dry-van trailer: overall length, kingpin setback from the front wall, kingpin to axle."""

    length: float
    kingpin_setback: float
    kingpin_to_axle: float
    empty_mass: float


TRAILER_TYPES: dict[str, TrailerType] = {
    # Kingpin-to-axle distances as set by the common US length rules (53 ft: 40-41 ft limit).
    "40ft": TrailerType(length=12.19, kingpin_setback=0.91, kingpin_to_axle=9.2, empty_mass=5500.0),
    "48ft": TrailerType(length=14.63, kingpin_setback=0.91, kingpin_to_axle=11.0, empty_mass=6300.0),
    "53ft": TrailerType(length=16.15, kingpin_setback=0.91, kingpin_to_axle=12.3, empty_mass=7000.0),
}
TRAILER_TYPE_NAMES: tuple[str, ...] = tuple(TRAILER_TYPES)


@dataclasses.dataclass(frozen=True)
class TruckConfig:
    """Dimensions, masses, suspension and simulation settings of one tractor-trailer.

    Lengths in meters along the tractor (x forward from the rear-axle center), masses in kg,
    suspension as natural frequency (Hz) and damping ratio of the supported mass.
    """

    trailer_type: str = "53ft"
    payload: float = 8000.0  # cargo mass spread over the trailer floor
    # Tractor (AASHTO WB-67 class conventional cab).
    wheelbase: float = 5.0
    fifth_wheel_offset: float = 0.3  # ahead of the rear axle, so the off-axle hitch M = -offset
    fifth_wheel_height: float = 1.22
    max_steer_deg: float = 40.0
    cab_front: float = 4.2
    cab_width: float = 2.5
    tractor_mass: float = 8000.0
    wheel_radius: float = 0.5
    trailer_width: float = 2.59
    trailer_height: float = 4.11  # roof above the ground
    trailer_track: float = 1.9  # lateral distance of the two effective trailer wheels
    # Suspension and hitch.
    suspension_hz: float = 1.8
    suspension_damping_ratio: float = 0.4
    hitch_yaw_range_deg: float = 100.0
    hitch_pitch_stiffness: float = 2.0e6  # N m / rad
    hitch_roll_stiffness: float = 2.0e7  # N m / rad
    jackknife_deg: float = 75.0
    max_lateral_accel: float = 4.0  # m/s^2, above this a trailer this tall is near rollover
    # Simulation.
    timestep: float = 0.01
    substeps: int = 10
    solver_iterations: int = 4
    ls_iterations: int = 6
    road_roughness: float = 0.004  # m, amplitude of the random road profile driving the suspension
    camera: sensors.CameraConfig = sensors.CameraConfig()

    @property
    def trailer(self) -> TrailerType:
        return TRAILER_TYPES[self.trailer_type]

    @property
    def trailer_length(self) -> float:
        return self.trailer.length

    @property
    def kingpin_to_axle(self) -> float:
        return self.trailer.kingpin_to_axle

    @property
    def trailer_rear_overhang(self) -> float:
        t = self.trailer
        return t.length - t.kingpin_setback - t.kingpin_to_axle

    @property
    def hitch_offset(self) -> float:
        """M of the off-axle-hitch model: hitch behind the tractor rear axle (negative = ahead)."""
        return -self.fifth_wheel_offset

    @property
    def min_turn_radius(self) -> float:
        """Smallest radius of the tractor rear-axle path at full steering lock."""
        return self.wheelbase / math.tan(math.radians(self.max_steer_deg))

    def validate(self) -> None:
        if self.trailer_type not in TRAILER_TYPES:
            raise ValueError(f"unknown trailer_type {self.trailer_type!r}; choose one of {TRAILER_TYPE_NAMES}")
        positive = ("wheelbase", "fifth_wheel_height", "tractor_mass", "wheel_radius", "trailer_width",
                    "trailer_height", "trailer_track", "suspension_hz", "timestep", "hitch_pitch_stiffness",
                    "hitch_roll_stiffness", "max_lateral_accel")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"TruckConfig.{name} must be positive, got {getattr(self, name)}")
        if self.payload < 0 or self.road_roughness < 0:
            raise ValueError("TruckConfig.payload and road_roughness must be non-negative")
        if not 0 < self.max_steer_deg < 80:
            raise ValueError(f"max_steer_deg={self.max_steer_deg} must be in (0, 80)")
        if not 0 < self.jackknife_deg < self.hitch_yaw_range_deg <= 170:
            raise ValueError("need 0 < jackknife_deg < hitch_yaw_range_deg <= 170")
        if self.substeps < 1 or abs(self.timestep * self.substeps - 1.0 / types.FRAME_RATE_HZ) > 1e-9:
            raise ValueError(
                f"timestep*substeps must equal one {types.FRAME_RATE_HZ:g} Hz frame, got "
                f"{self.timestep}*{self.substeps}"
            )
        if self.timestep > 0.01 + 1e-12:
            raise ValueError(f"timestep={self.timestep} > 0.01 s lets the trailer wheels lift (unstable)")
        if self.trailer_rear_overhang <= 0:
            raise ValueError("trailer kingpin_to_axle leaves no rear overhang")
        self.camera.validate()


@struct.dataclass
class TruckDims:
    """The dimensions the kinematic model and the labels need, as arrays so they can be vmapped."""

    wheelbase: jax.Array  # ()
    hitch_offset: jax.Array  # () M, negative when the fifth wheel is ahead of the rear axle
    kingpin_to_axle: jax.Array  # () L2
    fifth_wheel_height: jax.Array  # ()
    trailer_length: jax.Array  # ()
    trailer_mass: jax.Array  # () empty mass + payload
    jackknife: jax.Array  # () rad
    wheel_radius: jax.Array  # ()


@dataclasses.dataclass(frozen=True)
class TruckIndex:
    """Static addresses into qpos/qvel and ids of bodies/sites (same for every trailer type)."""

    base: tuple[int, int, int]  # x, y, yaw of the driven tractor base
    suspension: tuple[int, int, int]  # tractor z, pitch, roll
    hitch: tuple[int, int, int]  # yaw, pitch, roll of the trailer at the kingpin
    axle: tuple[int, int]  # trailer axle z, roll
    wheels: tuple[int, int]
    tractor_body: int
    trailer_body: int
    tractor_site: int
    trailer_site: int
    wheel_geoms: tuple[int, int]
    truck_geoms: tuple[int, ...]  # visible geoms of the truck (floor and collision spheres excluded)


@struct.dataclass
class TruckModel:
    """Everything a rollout needs; a pytree, so its array fields can be vmapped (domain randomization)."""

    mjx_model: mjx.Model
    rig: types.CameraRig
    dims: TruckDims
    geom_seg: jax.Array  # (ngeom,) int32 segmentation class of every geom (types.SEG_CLASSES)
    cfg: TruckConfig = struct.field(pytree_node=False)
    mj_model: mujoco.MjModel = struct.field(pytree_node=False)
    index: TruckIndex = struct.field(pytree_node=False)


# Colors: red cab, white box, black tires, dark chassis.
_MATERIALS = {
    "cab": (0.72, 0.08, 0.07, 1.0),
    "trailer": (0.92, 0.92, 0.90, 1.0),
    "tire": (0.06, 0.06, 0.06, 1.0),
    "chassis": (0.18, 0.18, 0.2, 1.0),
    "chrome": (0.7, 0.72, 0.75, 1.0),
    "glass": (0.1, 0.15, 0.22, 1.0),
    "stripe": (0.85, 0.25, 0.05, 1.0),
    "ground": (0.35, 0.35, 0.33, 1.0),
}
_INVISIBLE = (0.0, 0.0, 0.0, 0.0)
_FRICTION = (1.0, 0.005, 0.0001)
_WHEEL_CONTACT = 2  # contype of the wheel spheres, conaffinity of the floor: the only colliding pair
_SITE_SIZE = (0.05, 0.005, 0.005)  # invisible 5 cm markers (the rest: MuJoCo's default site size)


def camera_mounts(cfg: TruckConfig) -> tuple[np.ndarray, np.ndarray]:
    """Fixed mounts of the cab cameras in the tractor frame and of the rear cameras in the trailer frame.

    Returns ``(T_tractor_cam (C, 4, 4), T_trailer_cam (3, 4, 4))`` in the order of the rig's
    ``tractor_cams`` (front, front-left, front-right, then for the mirror rig mirror-left,
    mirror-right: C = 3 or 5) and (back, back-left, back-right). The tractor frame sits at the
    rear-axle center on the ground, the trailer frame at the trailer-axle center on the ground.
    """
    c = cfg.camera
    x_front = cfg.cab_front - 0.1
    # Side cameras sit on mirror arms 15 cm proud of the cab walls: a camera on (or inside) a
    # cab face would see that face fill half its image.
    half_cab = 0.5 * cfg.cab_width
    cab = [
        sensors.mount_pose([x_front, 0.0, c.cab_height], 0.0, math.radians(c.cab_pitch_deg)),
        sensors.mount_pose([x_front - 0.1, half_cab + 0.15, c.cab_height - 0.05], math.radians(c.side_yaw_deg),
                           math.radians(c.cab_pitch_deg)),
        sensors.mount_pose([x_front - 0.1, -half_cab - 0.15, c.cab_height - 0.05], -math.radians(c.side_yaw_deg),
                           math.radians(c.cab_pitch_deg)),
    ]
    if "CAM_MIRROR_LEFT" in types.get_rig(c.rig).cameras:
        x_m, y_m = cfg.cab_front - c.mirror_setback, half_cab + c.mirror_arm
        back = math.pi - math.radians(c.mirror_yaw_out_deg)  # heading: backwards, turned outwards
        cab += [sensors.mount_pose([x_m, y_m, c.mirror_height], back, math.radians(c.mirror_pitch_deg)),
                sensors.mount_pose([x_m, -y_m, c.mirror_height], -back, math.radians(c.mirror_pitch_deg))]
    # The rear face of the box, behind the trailer axle; side cameras stand slightly proud of the
    # walls so that the box never occludes them.
    x_rear = -cfg.trailer_rear_overhang
    half_w = 0.5 * cfg.trailer_width
    rear = [
        sensors.mount_pose([x_rear - 0.05, 0.0, c.rear_height], math.pi, math.radians(c.rear_pitch_deg)),
        sensors.mount_pose([x_rear + 0.3, half_w + 0.08, c.rear_height - 0.1], math.radians(c.rear_side_yaw_deg),
                           math.radians(c.rear_pitch_deg)),
        sensors.mount_pose([x_rear + 0.3, -half_w - 0.08, c.rear_height - 0.1], -math.radians(c.rear_side_yaw_deg),
                           math.radians(c.rear_pitch_deg)),
    ]
    return np.stack(cab), np.stack(rear)


def _body(parent: mujoco.MjsBody, name: str, pos, mass: float, ipos, inertia) -> mujoco.MjsBody:
    """A child body with an explicit inertial (its geoms carry no mass)."""
    return parent.add_body(name=name, pos=list(pos), mass=mass, ipos=list(ipos), inertia=list(inertia),
                           explicitinertial=True)


def _box(body: mujoco.MjsBody, name: str, mat: str, lo, hi) -> None:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, material=mat, rgba=_MATERIALS[mat],
                  pos=0.5 * (lo + hi), size=0.5 * (hi - lo))


def _capsule(body: mujoco.MjsBody, name: str, mat: str, start, end, radius: float) -> None:
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, material=mat, rgba=_MATERIALS[mat],
                  fromto=[*start, *end], size=[radius, 0.0, 0.0])


def _tire(body: mujoco.MjsBody, name: str, x: float, y: float, z: float, radius: float, half_width: float) -> None:
    # A capsule along y: a tire with rounded shoulders, visible to mjx.ray (cylinders are not).
    _capsule(body, name, "tire", (x, y - half_width, z), (x, y + half_width, z), radius)


def _camera(body: mujoco.MjsBody, name: str, T_body_cam: np.ndarray) -> None:
    # MuJoCo cameras look along -z with +y up: R_mj = R_cv @ MJ_TO_CV.
    R_mj = T_body_cam[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R_mj.reshape(-1))  # host-side, no jit compile while building the model
    body.add_camera(name=name, mode=mujoco.mjtCamLight.mjCAMLIGHT_FIXED, pos=T_body_cam[:3, 3], quat=q)


def _spring(mass: float, hz: float, zeta: float) -> tuple[float, float]:
    """Stiffness and damping of a spring-damper with natural frequency ``hz`` on ``mass``."""
    w = 2.0 * math.pi * hz
    return mass * w * w, 2.0 * zeta * mass * w


def _slide(body: mujoco.MjsBody, name: str, axis, **kw) -> None:
    body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis), **kw)


def _hinge(body: mujoco.MjsBody, name: str, axis, **kw) -> None:
    body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis), **kw)


_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class _Loads:
    """How the loaded trailer's weight splits between the kingpin and its axle."""

    trailer_mass: float  # empty mass + payload
    com: tuple[float, float, float]  # trailer center of mass in the kingpin frame
    kingpin: float  # mass carried by the fifth wheel
    axle: float  # mass carried by the trailer axle

    @classmethod
    def of(cls, cfg: TruckConfig) -> "_Loads":
        t = cfg.trailer
        m = t.empty_mass + cfg.payload
        # Center of mass mid-box, 1 m above the floor.
        com_x = t.kingpin_setback - 0.5 * t.length
        axle_share = -com_x / t.kingpin_to_axle
        return cls(trailer_mass=m, com=(com_x, 0.0, 1.0), kingpin=m * (1.0 - axle_share), axle=m * axle_share)


def _add_tractor(base: mujoco.MjsBody, cfg: TruckConfig, loads: _Loads, mounts: np.ndarray) -> mujoco.MjsBody:
    """The sprung tractor: suspension joints, cab geoms, tires, cab cameras."""
    wb, r, h5, tm = cfg.wheelbase, cfg.wheel_radius, cfg.fifth_wheel_height, cfg.tractor_mass
    hz, zeta, g = cfg.suspension_hz, cfg.suspension_damping_ratio, 9.81
    tractor = _body(base, "tractor", (0.0, 0.0, 0.0), tm, (0.45 * wb, 0.0, 1.2), (tm * 0.9, tm * 4.5, tm * 4.5))
    sprung = tm + loads.kingpin
    k_z, c_z = _spring(sprung, hz, zeta)
    k_pitch, c_pitch = _spring(tm * (0.25 * wb) ** 2 + loads.kingpin * (0.5 * wb) ** 2, hz, zeta)
    k_roll, c_roll = _spring(sprung * 1.0**2, hz, zeta)
    # Pre-load the spring so that the static equilibrium sits near qpos = 0.
    _slide(tractor, "susp_z", _Z, stiffness=k_z, damping=c_z, springref=sprung * g / k_z)
    pivot = [0.5 * wb, 0.0, 0.3]
    _hinge(tractor, "susp_pitch", _Y, pos=pivot, stiffness=k_pitch, damping=c_pitch)
    _hinge(tractor, "susp_roll", _X, pos=pivot, stiffness=k_roll, damping=c_roll)
    tractor.add_site(name="tractor_frame", size=_SITE_SIZE, rgba=_INVISIBLE)

    front, hw = cfg.cab_front, 0.5 * cfg.cab_width
    cab_rear = front - 2.2
    fw = cfg.fifth_wheel_offset
    _box(tractor, "tractor_chassis", "chassis", [-1.2, -0.5, 0.75], [wb + 0.9, 0.5, 1.05])
    _box(tractor, "tractor_bumper", "chrome", [wb + 0.95, -1.25, 0.45], [wb + 1.3, 1.25, 0.95])
    _box(tractor, "tractor_hood", "cab", [front - 0.05, -1.0, 0.95], [wb + 1.1, 1.0, 2.1])
    _box(tractor, "tractor_grille", "chrome", [wb + 1.1, -0.7, 1.0], [wb + 1.15, 0.7, 2.0])
    _box(tractor, "tractor_cab", "cab", [cab_rear, -hw, 1.0], [front, hw, 3.2])
    _box(tractor, "tractor_sleeper_roof", "cab", [cab_rear, -hw + 0.05, 3.2], [front - 0.5, hw - 0.05, 3.75])
    _box(tractor, "tractor_windshield", "glass", [front - 0.02, -hw + 0.15, 2.2], [front + 0.02, hw - 0.15, 3.0])
    _box(tractor, "tractor_window_l", "glass", [front - 1.0, hw - 0.02, 2.2], [front - 0.2, hw + 0.02, 2.9])
    _box(tractor, "tractor_window_r", "glass", [front - 1.0, -hw - 0.02, 2.2], [front - 0.2, -hw + 0.02, 2.9])
    _box(tractor, "tractor_fifth_wheel", "chassis", [fw - 0.7, -0.9, 1.05], [fw + 0.7, 0.9, h5 - 0.02])
    for side, y in (("l", 1.0), ("r", -1.0)):
        _capsule(tractor, f"tractor_tank_{side}", "chrome", (cab_rear + 0.3, y, 0.75), (cab_rear + 1.9, y, 0.75), 0.3)
    _tire(tractor, "tractor_tire_fl", wb, 1.05, r, r, 0.13)
    _tire(tractor, "tractor_tire_fr", wb, -1.05, r, r, 0.13)
    for i, x in enumerate((-0.65, 0.65)):
        _tire(tractor, f"tractor_tire_r{i}l", x, 0.95, r, r, 0.27)
        _tire(tractor, f"tractor_tire_r{i}r", x, -0.95, r, r, 0.27)
    layout = types.get_rig(cfg.camera.rig)
    for i, cam in enumerate(layout.tractor_cams):
        _camera(tractor, layout.cameras[cam], mounts[i])
    return tractor


def _add_trailer(tractor: mujoco.MjsBody, cfg: TruckConfig, loads: _Loads, mounts: np.ndarray) -> mujoco.MjsBody:
    """The trailer, hinged at the kingpin (body frame): stiff sprung pitch and roll, box geoms, rear cameras."""
    t, h5 = cfg.trailer, cfg.fifth_wheel_height
    L, L2, kp, m = t.length, t.kingpin_to_axle, t.kingpin_setback, loads.trailer_mass
    W = cfg.trailer_width
    inertia = (m / 12 * (W**2 + 2.9**2), m / 12 * (L**2 + 2.9**2), m / 12 * (L**2 + W**2))
    trailer = _body(tractor, "trailer", (cfg.fifth_wheel_offset, 0.0, h5), m, loads.com, inertia)
    yaw_range = math.radians(cfg.hitch_yaw_range_deg)
    i_hitch = m * (0.3 * L) ** 2
    _hinge(trailer, "hitch_yaw", _Z, range=[-yaw_range, yaw_range], damping=2000.0)
    _hinge(trailer, "hitch_pitch", _Y, stiffness=cfg.hitch_pitch_stiffness,
           damping=2.0 * 0.5 * math.sqrt(cfg.hitch_pitch_stiffness * i_hitch))
    _hinge(trailer, "hitch_roll", _X, stiffness=cfg.hitch_roll_stiffness,
           damping=2.0 * 0.5 * math.sqrt(cfg.hitch_roll_stiffness * m * 1.5**2))
    trailer.add_site(name="kingpin", size=_SITE_SIZE, rgba=_INVISIBLE)
    trailer.add_site(name="trailer_frame", pos=[-L2, 0.0, -h5], size=_SITE_SIZE, rgba=_INVISIBLE)

    box_top, tw = cfg.trailer_height - h5, 0.5 * cfg.trailer_width
    ax, az = -L2, cfg.wheel_radius - h5  # the axle in the kingpin frame
    _box(trailer, "trailer_box", "trailer", [kp - L, -tw, 0.02], [kp, tw, box_top])
    _box(trailer, "trailer_stripe_l", "stripe", [kp - L + 0.3, tw, 0.05], [kp - 0.3, tw + 0.01, 0.12])
    _box(trailer, "trailer_stripe_r", "stripe", [kp - L + 0.3, -tw - 0.01, 0.05], [kp - 0.3, -tw, 0.12])
    _box(trailer, "trailer_rear_door", "chrome", [kp - L - 0.02, -tw + 0.08, 0.1], [kp - L, tw - 0.08, box_top - 0.1])
    _box(trailer, "trailer_landing_gear", "chassis", [-1.4, -0.95, -(h5 - 0.35)], [-1.2, 0.95, 0.02])
    _box(trailer, "trailer_rear_bumper", "chassis", [kp - L + 0.15, -1.2, -0.75], [kp - L + 0.3, 1.2, -0.6])
    _box(trailer, "trailer_bogie", "chassis", [ax - 1.2, -0.6, az + 0.3], [ax + 1.2, 0.6, 0.02])
    # The rear mounts are given in the trailer frame (axle center on the ground).
    T_body_trailer = np.eye(4)
    T_body_trailer[:3, 3] = [-L2, 0.0, -h5]
    layout = types.get_rig(cfg.camera.rig)
    for i, cam in enumerate(layout.trailer_cams):
        _camera(trailer, layout.cameras[cam], T_body_trailer @ mounts[i])
    return trailer


def _add_trailer_axle(trailer: mujoco.MjsBody, cfg: TruckConfig, loads: _Loads) -> None:
    """The sprung trailer axle and its two rolling wheel spheres, the only geoms that touch the floor."""
    r, hz, zeta = cfg.wheel_radius, cfg.suspension_hz, cfg.suspension_damping_ratio
    axle = _body(trailer, "trailer_axle", (-cfg.kingpin_to_axle, 0.0, r - cfg.fifth_wheel_height), 1200.0,
                 (0.0, 0.0, 0.0), (400.0, 200.0, 400.0))
    k_z, c_z = _spring(loads.axle, hz, zeta)
    k_roll, c_roll = _spring(loads.trailer_mass * 1.2**2, hz, zeta)
    # Pre-load the spring so that the static equilibrium sits near qpos = 0.
    _slide(axle, "axle_z", _Z, stiffness=k_z, damping=c_z, springref=-loads.axle * 9.81 / k_z)
    _hinge(axle, "axle_roll", _X, stiffness=k_roll, damping=c_roll)
    half_track = 0.5 * cfg.trailer_track
    for i, x in enumerate((-0.62, 0.62)):
        _tire(axle, f"trailer_tire_{i}l", x, half_track, 0.0, r, 0.27)
        _tire(axle, f"trailer_tire_{i}r", x, -half_track, 0.0, r, 0.27)
    for side, y in (("l", half_track), ("r", -half_track)):
        wheel = _body(axle, f"wheel_{side}", (0.0, y, 0.0), 200.0, (0.0, 0.0, 0.0), (30.0, 50.0, 30.0))
        _hinge(wheel, f"wheel_{side}", _Y, damping=5.0)
        wheel.add_geom(name=f"contact_{side}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0.0, 0.0], rgba=_INVISIBLE,
                       contype=_WHEEL_CONTACT, conaffinity=0, friction=_FRICTION)


def truck_spec(cfg: TruckConfig) -> mujoco.MjSpec:
    """The truck's model for ``cfg`` (validated) as an editable ``mujoco.MjSpec``. Pure function of the config.

    ``truck_spec(cfg).compile()`` is the ``MjModel`` (before :func:`make_model` levels its springs);
    ``.to_xml()`` its MJCF.
    """
    cfg.validate()
    spec = mujoco.MjSpec()
    spec.modelname = f"semi_trailer_{cfg.trailer_type}"
    spec.compiler.degree = False
    spec.option.timestep = cfg.timestep
    spec.option.iterations = cfg.solver_iterations
    spec.option.ls_iterations = cfg.ls_iterations
    for name, rgba in _MATERIALS.items():
        spec.add_material(name=name, rgba=rgba)
    # Geoms are for the cameras and the LiDAR unless they say otherwise: only the wheel spheres
    # touch the floor.
    spec.default.geom.contype = 0
    spec.default.geom.conaffinity = 0
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 1.0], material="ground",
                            rgba=_MATERIALS["ground"], conaffinity=_WHEEL_CONTACT, friction=_FRICTION)
    # The driven base follows the reference; its huge armature makes the pull of the trailer negligible.
    base = _body(spec.worldbody, "tractor_base", (0.0, 0.0, 0.0), 100.0, (0.0, 0.0, 0.0), (10.0, 10.0, 10.0))
    _slide(base, "base_x", _X, armature=1e6)
    _slide(base, "base_y", _Y, armature=1e6)
    _hinge(base, "base_yaw", _Z, armature=1e7)
    loads = _Loads.of(cfg)
    cab_mounts, rear_mounts = camera_mounts(cfg)
    tractor = _add_tractor(base, cfg, loads, cab_mounts)
    _add_trailer_axle(_add_trailer(tractor, cfg, loads, rear_mounts), cfg, loads)
    return spec


def _joint_adr(m: mujoco.MjModel, name: str) -> int:
    return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)])


def _index(m: mujoco.MjModel) -> TruckIndex:
    adr = functools.partial(_joint_adr, m)
    bid = functools.partial(mujoco.mj_name2id, m, mujoco.mjtObj.mjOBJ_BODY)
    sid = functools.partial(mujoco.mj_name2id, m, mujoco.mjtObj.mjOBJ_SITE)
    gid = functools.partial(mujoco.mj_name2id, m, mujoco.mjtObj.mjOBJ_GEOM)
    truck_geoms = tuple(i for i in range(m.ngeom) if m.geom_bodyid[i] != 0 and m.geom_rgba[i, 3] > 0)
    return TruckIndex(
        base=(adr("base_x"), adr("base_y"), adr("base_yaw")),
        suspension=(adr("susp_z"), adr("susp_pitch"), adr("susp_roll")),
        hitch=(adr("hitch_yaw"), adr("hitch_pitch"), adr("hitch_roll")),
        axle=(adr("axle_z"), adr("axle_roll")),
        wheels=(adr("wheel_l"), adr("wheel_r")),
        tractor_body=bid("tractor"),
        trailer_body=bid("trailer"),
        tractor_site=sid("tractor_frame"),
        trailer_site=sid("trailer_frame"),
        wheel_geoms=(gid("contact_l"), gid("contact_r")),
        truck_geoms=truck_geoms,
    )


def _geom_seg(m: mujoco.MjModel) -> np.ndarray:
    seg = np.zeros(m.ngeom, np.int32)
    for i in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
        if m.geom_bodyid[i] == 0:
            seg[i] = types.SEG_ID["ground"]
        elif name.startswith("tractor"):
            seg[i] = types.SEG_ID["tractor"]
        else:
            seg[i] = types.SEG_ID["trailer"]
    return seg


def _level(m: mujoco.MjModel, ix: TruckIndex, iterations: int = 3) -> None:
    """Shift the spring rest positions so that the truck at rest sits at qpos = 0 (level, nominal height).

    Statics are solved by simulating the truck standing still in C MuJoCo; for linear springs,
    moving each rest position by the equilibrium offset moves the equilibrium to zero (repeated
    for the small geometric coupling). In place on ``m.qpos_spring``.
    """
    sprung = np.array(ix.suspension + ix.hitch[1:] + ix.axle)
    d = mujoco.MjData(m)
    for _ in range(iterations):
        mujoco.mj_resetData(m, d)
        for _ in range(400):
            mujoco.mj_step(m, d)
        m.qpos_spring[sprung] -= d.qpos[sprung]


@functools.lru_cache(maxsize=16)
def make_model(cfg: TruckConfig = TruckConfig()) -> TruckModel:
    """Build (and cache: the same config returns the same object, so jit caches hit) a truck model.

    Raises ValueError for an invalid configuration before anything is compiled.
    """
    cfg.validate()
    mj_model = truck_spec(cfg).compile()
    if not np.array_equal(mj_model.jnt_qposadr, np.arange(mj_model.njnt)):
        raise AssertionError("truck joints must be 1-DoF and in qpos order")
    _level(mj_model, _index(mj_model))
    t = cfg.trailer
    dims = TruckDims(
        wheelbase=jnp.float32(cfg.wheelbase),
        hitch_offset=jnp.float32(cfg.hitch_offset),
        kingpin_to_axle=jnp.float32(t.kingpin_to_axle),
        fifth_wheel_height=jnp.float32(cfg.fifth_wheel_height),
        trailer_length=jnp.float32(t.length),
        trailer_mass=jnp.float32(t.empty_mass + cfg.payload),
        jackknife=jnp.float32(math.radians(cfg.jackknife_deg)),
        wheel_radius=jnp.float32(cfg.wheel_radius),
    )
    return TruckModel(
        mjx_model=mjx.put_model(mj_model, impl="jax"),
        rig=sensors.make_camera_rig(cfg.camera, *camera_mounts(cfg)),
        dims=dims,
        geom_seg=jnp.asarray(_geom_seg(mj_model)),
        cfg=cfg,
        mj_model=mj_model,
        index=_index(mj_model),
    )


def truck_geoms(model: TruckModel, qpos: jax.Array) -> types.Geoms:
    """World-frame primitives of the visible truck geoms at one configuration ``qpos (nq,)``.

    ``Geoms`` with G = ``len(model.index.truck_geoms)``; vmap over qpos for a trajectory.
    """
    m = model.mjx_model
    d = mjx.make_data(m).replace(qpos=qpos)
    d = mjx.kinematics(m, d)
    ids = np.array(model.index.truck_geoms)  # numpy: geom_type is a static numpy field
    n = len(model.index.truck_geoms)
    return types.Geoms(
        type=jnp.asarray(m.geom_type[ids], jnp.int32),
        size=m.geom_size[ids],
        pos=d.geom_xpos[ids],
        mat=d.geom_xmat[ids].reshape(n, 3, 3),
        rgba=m.geom_rgba[ids],
        seg=model.geom_seg[ids],
        instance=jnp.full((n,), -1, jnp.int32),
        texture=jnp.full((n,), types.Texture.PLAIN, jnp.int32),
    )


_GEOMS_COMPILED: dict[int, tuple[TruckModel, object]] = {}


def truck_geoms_batch(model: TruckModel, qpos: jax.Array) -> types.Geoms:
    """:func:`truck_geoms` over a trajectory, ``qpos (T, nq)`` -> Geoms with leading T.

    Compiled once per model with the model as a constant (MJX kinematics is much slower with
    traced model arrays, and op-by-op vmap recompiles its pieces on every new shape).
    """
    hit = _GEOMS_COMPILED.get(id(model))
    if hit is None or hit[0] is not model:
        hit = (model, jax.jit(jax.vmap(functools.partial(truck_geoms, model))))
        _GEOMS_COMPILED[id(model)] = hit
    return hit[1](qpos)
