"""The MJX semi-trailer truck: dimensions, trailer types, MJCF generation and the model pytree.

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
    "cab": "0.72 0.08 0.07 1",
    "trailer": "0.92 0.92 0.90 1",
    "tire": "0.06 0.06 0.06 1",
    "chassis": "0.18 0.18 0.2 1",
    "chrome": "0.7 0.72 0.75 1",
    "glass": "0.1 0.15 0.22 1",
    "stripe": "0.85 0.25 0.05 1",
    "ground": "0.35 0.35 0.33 1",
}


def _box(name: str, mat: str, lo, hi) -> str:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return (f'<geom name="{name}" type="box" material="{mat}" rgba="{_MATERIALS[mat]}" '
            f'pos="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}" size="{h[0]:.4f} {h[1]:.4f} {h[2]:.4f}"/>')


def _tire(name: str, x: float, y: float, z: float, radius: float, half_width: float) -> str:
    # A capsule along y: a tire with rounded shoulders, visible to mjx.ray (cylinders are not).
    return (f'<geom name="{name}" type="capsule" material="tire" rgba="{_MATERIALS["tire"]}" '
            f'fromto="{x:.4f} {y - half_width:.4f} {z:.4f} {x:.4f} {y + half_width:.4f} {z:.4f}" '
            f'size="{radius:.4f}"/>')


def _camera(name: str, T_body_cam: np.ndarray) -> str:
    # MuJoCo cameras look along -z with +y up: R_mj = R_cv @ MJ_TO_CV.
    R_mj = T_body_cam[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R_mj.reshape(-1))  # host-side, no jit compile while building the XML
    p = T_body_cam[:3, 3]
    return (f'<camera name="{name}" mode="fixed" pos="{p[0]:.4f} {p[1]:.4f} {p[2]:.4f}" '
            f'quat="{q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}"/>')


def _spring(mass: float, hz: float, zeta: float) -> tuple[float, float]:
    """Stiffness and damping of a spring-damper with natural frequency ``hz`` on ``mass``."""
    w = 2.0 * math.pi * hz
    return mass * w * w, 2.0 * zeta * mass * w


def truck_xml(cfg: TruckConfig) -> str:
    """MJCF of the truck for ``cfg`` (validated). Pure function of the config."""
    cfg.validate()
    t = cfg.trailer
    g = 9.81
    r = cfg.wheel_radius
    h5 = cfg.fifth_wheel_height
    wb = cfg.wheelbase
    L, L2, kp = t.length, t.kingpin_to_axle, t.kingpin_setback
    m_trailer = t.empty_mass + cfg.payload
    # Trailer center of mass: mid-box, 1 m above the floor; it splits the weight between kingpin and axle.
    com_x = kp - 0.5 * L
    com_z = 1.0
    axle_share = -com_x / L2
    kingpin_load = m_trailer * (1.0 - axle_share)
    axle_load = m_trailer * axle_share

    k_tz, c_tz = _spring(cfg.tractor_mass + kingpin_load, cfg.suspension_hz, cfg.suspension_damping_ratio)
    i_pitch = cfg.tractor_mass * (0.25 * wb) ** 2 + kingpin_load * (0.5 * wb) ** 2
    k_tp, c_tp = _spring(i_pitch, cfg.suspension_hz, cfg.suspension_damping_ratio)
    i_roll = (cfg.tractor_mass + kingpin_load) * 1.0**2
    k_tr, c_tr = _spring(i_roll, cfg.suspension_hz, cfg.suspension_damping_ratio)
    k_az, c_az = _spring(axle_load, cfg.suspension_hz, cfg.suspension_damping_ratio)
    k_ar, c_ar = _spring(m_trailer * 1.2**2, cfg.suspension_hz, cfg.suspension_damping_ratio)
    # Pre-load the springs so that the static equilibrium sits near qpos = 0.
    ref_tz = (cfg.tractor_mass + kingpin_load) * g / k_tz
    ref_az = axle_load * g / k_az
    i_hitch = m_trailer * (0.3 * L) ** 2
    c_hp = 2.0 * 0.5 * math.sqrt(cfg.hitch_pitch_stiffness * i_hitch)
    c_hr = 2.0 * 0.5 * math.sqrt(cfg.hitch_roll_stiffness * m_trailer * 1.5**2)

    ixx = m_trailer / 12 * (cfg.trailer_width**2 + 2.9**2)
    iyy = m_trailer / 12 * (L**2 + 2.9**2)
    izz = m_trailer / 12 * (L**2 + cfg.trailer_width**2)
    tm = cfg.tractor_mass
    cab_rear = cfg.cab_front - 2.2
    hw = 0.5 * cfg.cab_width
    box_top = cfg.trailer_height - h5
    tw = 0.5 * cfg.trailer_width
    ax = -L2  # trailer axle, kingpin frame
    az = r - h5
    cam_cab, cam_rear = sensors.camera_mounts(cfg)
    # Trailer-frame (axle center on the ground) mounts expressed in the kingpin body frame.
    T_body_trailer = np.eye(4)
    T_body_trailer[:3, 3] = [-L2, 0.0, -h5]

    tractor_geoms = [
        _box("tractor_chassis", "chassis", [-1.2, -0.5, 0.75], [wb + 0.9, 0.5, 1.05]),
        _box("tractor_bumper", "chrome", [wb + 0.95, -1.25, 0.45], [wb + 1.3, 1.25, 0.95]),
        _box("tractor_hood", "cab", [cfg.cab_front - 0.05, -1.0, 0.95], [wb + 1.1, 1.0, 2.1]),
        _box("tractor_grille", "chrome", [wb + 1.1, -0.7, 1.0], [wb + 1.15, 0.7, 2.0]),
        _box("tractor_cab", "cab", [cab_rear, -hw, 1.0], [cfg.cab_front, hw, 3.2]),
        _box("tractor_sleeper_roof", "cab", [cab_rear, -hw + 0.05, 3.2], [cfg.cab_front - 0.5, hw - 0.05, 3.75]),
        _box("tractor_windshield", "glass", [cfg.cab_front - 0.02, -hw + 0.15, 2.2], [cfg.cab_front + 0.02, hw - 0.15, 3.0]),
        _box("tractor_window_l", "glass", [cfg.cab_front - 1.0, hw - 0.02, 2.2], [cfg.cab_front - 0.2, hw + 0.02, 2.9]),
        _box("tractor_window_r", "glass", [cfg.cab_front - 1.0, -hw - 0.02, 2.2], [cfg.cab_front - 0.2, -hw + 0.02, 2.9]),
        _box("tractor_fifth_wheel", "chassis", [cfg.fifth_wheel_offset - 0.7, -0.9, 1.05],
             [cfg.fifth_wheel_offset + 0.7, 0.9, h5 - 0.02]),
        (f'<geom name="tractor_tank_l" type="capsule" material="chrome" rgba="{_MATERIALS["chrome"]}" '
         f'fromto="{cab_rear + 0.3:.3f} 1.0 0.75 {cab_rear + 1.9:.3f} 1.0 0.75" size="0.3"/>'),
        (f'<geom name="tractor_tank_r" type="capsule" material="chrome" rgba="{_MATERIALS["chrome"]}" '
         f'fromto="{cab_rear + 0.3:.3f} -1.0 0.75 {cab_rear + 1.9:.3f} -1.0 0.75" size="0.3"/>'),
        _tire("tractor_tire_fl", wb, 1.05, r, r, 0.13),
        _tire("tractor_tire_fr", wb, -1.05, r, r, 0.13),
    ]
    for i, x in enumerate((-0.65, 0.65)):
        tractor_geoms += [_tire(f"tractor_tire_r{i}l", x, 0.95, r, r, 0.27),
                          _tire(f"tractor_tire_r{i}r", x, -0.95, r, r, 0.27)]
    trailer_geoms = [
        _box("trailer_box", "trailer", [kp - L, -tw, 0.02], [kp, tw, box_top]),
        _box("trailer_stripe_l", "stripe", [kp - L + 0.3, tw, 0.05], [kp - 0.3, tw + 0.01, 0.12]),
        _box("trailer_stripe_r", "stripe", [kp - L + 0.3, -tw - 0.01, 0.05], [kp - 0.3, -tw, 0.12]),
        _box("trailer_rear_door", "chrome", [kp - L - 0.02, -tw + 0.08, 0.1], [kp - L, tw - 0.08, box_top - 0.1]),
        _box("trailer_landing_gear", "chassis", [-1.4, -0.95, -(h5 - 0.35)], [-1.2, 0.95, 0.02]),
        _box("trailer_rear_bumper", "chassis", [kp - L + 0.15, -1.2, -0.75], [kp - L + 0.3, 1.2, -0.6]),
        _box("trailer_bogie", "chassis", [ax - 1.2, -0.6, az + 0.3], [ax + 1.2, 0.6, 0.02]),
    ]
    axle_geoms = []
    for i, x in enumerate((-0.62, 0.62)):
        axle_geoms += [_tire(f"trailer_tire_{i}l", x, 0.5 * cfg.trailer_track, 0.0, r, 0.27),
                       _tire(f"trailer_tire_{i}r", x, -0.5 * cfg.trailer_track, 0.0, r, 0.27)]
    half_track = 0.5 * cfg.trailer_track
    yaw_range = math.radians(cfg.hitch_yaw_range_deg)
    materials = "\n    ".join(f'<material name="{k}" rgba="{v}"/>' for k, v in _MATERIALS.items())
    nl = "\n          "
    return f"""<mujoco model="semi_trailer_{cfg.trailer_type}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" iterations="{cfg.solver_iterations}" ls_iterations="{cfg.ls_iterations}"/>
  <asset>
    {materials}
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" material="ground" rgba="{_MATERIALS['ground']}"
          contype="0" conaffinity="2" friction="1.0 0.005 0.0001"/>
    <body name="tractor_base">
      <inertial pos="0 0 0" mass="100" diaginertia="10 10 10"/>
      <joint name="base_x" type="slide" axis="1 0 0" armature="1e6"/>
      <joint name="base_y" type="slide" axis="0 1 0" armature="1e6"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" armature="1e7"/>
      <body name="tractor">
        <inertial pos="{0.45 * wb:.3f} 0 1.2" mass="{tm}" diaginertia="{tm * 0.9:.1f} {tm * 4.5:.1f} {tm * 4.5:.1f}"/>
        <joint name="susp_z" type="slide" axis="0 0 1" stiffness="{k_tz:.1f}" damping="{c_tz:.1f}" springref="{ref_tz:.5f}"/>
        <joint name="susp_pitch" type="hinge" axis="0 1 0" pos="{0.5 * wb:.3f} 0 0.3" stiffness="{k_tp:.2f}" damping="{c_tp:.2f}"/>
        <joint name="susp_roll" type="hinge" axis="1 0 0" pos="{0.5 * wb:.3f} 0 0.3" stiffness="{k_tr:.2f}" damping="{c_tr:.2f}"/>
        <site name="tractor_frame" pos="0 0 0" size="0.05" rgba="0 0 0 0"/>
        {nl.join(tractor_geoms)}
        {nl.join(_camera(types.CAMERA_NAMES[i], cam_cab[i]) for i in range(3))}
        <body name="trailer" pos="{cfg.fifth_wheel_offset} 0 {h5}">
          <inertial pos="{com_x:.4f} 0 {com_z}" mass="{m_trailer:.1f}" diaginertia="{ixx:.1f} {iyy:.1f} {izz:.1f}"/>
          <joint name="hitch_yaw" type="hinge" axis="0 0 1" range="{-yaw_range:.5f} {yaw_range:.5f}" damping="2000"/>
          <joint name="hitch_pitch" type="hinge" axis="0 1 0" stiffness="{cfg.hitch_pitch_stiffness:.2f}" damping="{c_hp:.2f}"/>
          <joint name="hitch_roll" type="hinge" axis="1 0 0" stiffness="{cfg.hitch_roll_stiffness:.2f}" damping="{c_hr:.2f}"/>
          <site name="kingpin" pos="0 0 0" size="0.05" rgba="0 0 0 0"/>
          <site name="trailer_frame" pos="{-L2} 0 {-h5}" size="0.05" rgba="0 0 0 0"/>
          {nl.join(trailer_geoms)}
          {nl.join(_camera(types.CAMERA_NAMES[i + 3], T_body_trailer @ cam_rear[i]) for i in range(3))}
          <body name="trailer_axle" pos="{ax} 0 {az}">
            <inertial pos="0 0 0" mass="1200" diaginertia="400 200 400"/>
            <joint name="axle_z" type="slide" axis="0 0 1" stiffness="{k_az:.1f}" damping="{c_az:.1f}" springref="{-ref_az:.5f}"/>
            <joint name="axle_roll" type="hinge" axis="1 0 0" stiffness="{k_ar:.2f}" damping="{c_ar:.2f}"/>
            {nl.join(axle_geoms)}
            <body name="wheel_l" pos="0 {half_track} 0">
              <inertial pos="0 0 0" mass="200" diaginertia="30 50 30"/>
              <joint name="wheel_l" type="hinge" axis="0 1 0" damping="5"/>
              <geom name="contact_l" type="sphere" size="{r}" rgba="0 0 0 0" contype="2" conaffinity="0" friction="1.0 0.005 0.0001"/>
            </body>
            <body name="wheel_r" pos="0 {-half_track} 0">
              <inertial pos="0 0 0" mass="200" diaginertia="30 50 30"/>
              <joint name="wheel_r" type="hinge" axis="0 1 0" damping="5"/>
              <geom name="contact_r" type="sphere" size="{r}" rgba="0 0 0 0" contype="2" conaffinity="0" friction="1.0 0.005 0.0001"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
""".replace('type="box" material', 'type="box" contype="0" conaffinity="0" material').replace(
        'type="capsule" material', 'type="capsule" contype="0" conaffinity="0" material')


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
    mj_model = mujoco.MjModel.from_xml_string(truck_xml(cfg))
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
        rig=sensors.make_camera_rig(cfg),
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
        texture=jnp.zeros((n,), jnp.int32),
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
