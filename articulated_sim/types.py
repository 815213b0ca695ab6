"""Pytrees shared across the simulator: what a rollout returns and what a renderer consumes.

These are the contracts between ``rollout`` (physics), ``render`` (cameras), the world
(agents, LiDAR, GNSS-IMU) and the nuScenes exporter. Fields may be added; existing fields keep
their name, shape and meaning. All poses follow :mod:`dcap_jax.stt4at.geometry` (``T_a_b`` maps b -> a,
vehicle frames x forward / y left / z up, cameras OpenCV).

Leading dimensions: a single rollout has ``(T, ...)``; a batched rollout ``(N, T, ...)``.
"""

from __future__ import annotations

import enum

import jax
from flax import struct

# The rig's names are the benchmark's contract with the model, defined once in the shared leaf.
from dcap_jax.stt4at.rig import (  # noqa: F401
    CAMERA_NAMES,
    FRAME_RATE_HZ,
    FRONT_CAM,
    PAPER_RIG,
    REAR_CAM,
    RIGS,
    TRACTOR_CAMS,
    TRAILER_CAMS,
    Rig,
    get_rig,
)


@struct.dataclass
class Trajectory:
    """Ground truth of one rollout, sampled at 10 Hz. Shapes for one scenario with T frames.

    Frames:
      * ``tractor``: origin at the tractor rear-axle center on the ground (nuScenes ego convention).
      * ``trailer``: origin at the trailer axle center on the ground.
    """

    time: jax.Array  # (T,) seconds since the start of the scenario
    T_world_tractor: jax.Array  # (T, 4, 4)
    T_world_trailer: jax.Array  # (T, 4, 4)
    articulation: jax.Array  # (T,) rad, tractor yaw minus trailer yaw, wrapped to [-pi, pi)
    hitch_rpy: jax.Array  # (T, 3) rad, trailer relative to tractor (roll, pitch, yaw) at the kingpin
    tractor_velocity: jax.Array  # (T, 3) m/s, tractor-frame linear velocity
    tractor_angular_velocity: jax.Array  # (T, 3) rad/s, tractor-frame angular velocity
    trailer_velocity: jax.Array  # (T, 3) m/s, trailer-frame linear velocity
    trailer_angular_velocity: jax.Array  # (T, 3) rad/s, trailer-frame angular velocity
    T_world_cam: jax.Array  # (T, S, 4, 4) OpenCV camera poses in the world (S cameras of the rig)
    T_tractor_cam: jax.Array  # (T, S, 4, 4) OpenCV camera poses in the tractor frame
    T_front_rear: jax.Array  # (T, 4, 4) CAM_BACK in the CAM_FRONT frame: the dCAP target
    maneuver: jax.Array  # (T,) int32 index into scenarios.MANEUVERS
    jackknife: jax.Array  # (T,) bool, articulation beyond the model's jackknife threshold
    # Added by the physics core (defaults keep hand-built Trajectories valid):
    qpos: jax.Array | None = None  # (T, nq) MJX joint positions; pose geoms with mjx.kinematics
    reference_xy: jax.Array | None = None  # (T, 2) the tractor's reference rear-axle position


@struct.dataclass
class CameraRig:
    """Intrinsics and the fixed mounts of the S cameras of the rig preset ``layout`` (``RIGS``).

    ``T_tractor_cam[layout.tractor_cams]`` are the cab cameras (fixed in the tractor frame; 0-2 in
    the paper's rig); ``T_trailer_cam[layout.trailer_cams]`` the trailer-rear cameras (fixed in the
    trailer frame; 3-5). The other entries of each array are unused and hold identity.
    """

    K: jax.Array  # (S, 3, 3) pinhole intrinsics at (height, width)
    T_tractor_cam: jax.Array  # (S, 4, 4)
    T_trailer_cam: jax.Array  # (S, 4, 4)
    width: int = struct.field(pytree_node=False, default=112)
    height: int = struct.field(pytree_node=False, default=64)
    layout: str = struct.field(pytree_node=False, default="paper")  # name of the rig preset (dcap_jax.stt4at.rig)


SEG_CLASSES: tuple[str, ...] = (
    "void",  # sky / nothing hit
    "ground",
    "road",
    "lane_marking",
    "road_divider",
    "sidewalk",
    "crosswalk",
    "building",
    "pole",
    "vegetation",
    "tractor",
    "trailer",
    "car",
    "truck",
    "bus",
    "pedestrian",
    "cyclist",
)
"""Semantic classes of the segmentation images and of every geom (index = class id)."""

SEG_ID = {name: i for i, name in enumerate(SEG_CLASSES)}


class GeomType(enum.IntEnum):
    """Primitive geom types of :class:`Geoms`: MuJoCo's ``mjtGeom`` values (the codes MJX models use)."""

    PLANE = 0
    SPHERE = 2
    CAPSULE = 3
    ELLIPSOID = 4
    CYLINDER = 5
    BOX = 6


class Texture(enum.IntEnum):
    """Procedural texture ids of :class:`Geoms` (``render.py`` describes each look)."""

    PLAIN = 0  # base color only: texture-poor surfaces
    ASPHALT = 1
    DASHED_MARKING = 2  # paint dashes along the geom's local x; gaps show asphalt
    FACADE = 3
    GRASS = 4
    TILES = 5  # paving tiles (sidewalks)
    ZEBRA = 6  # crosswalk stripes along the geom's local x; gaps show asphalt
    CHECKER = 7  # 1 m 3D checker (debugging, calibration targets)


@struct.dataclass
class Geoms:
    """A flat list of primitive geoms in world coordinates: what the renderer and the LiDAR see.

    ``type`` holds :class:`GeomType` codes (MuJoCo's ``mjtGeom``) and ``size`` MuJoCo's meaning of
    size for that type (half-extents for boxes; planes: half-extents in x/y, 0 meaning infinite).
    Shapes for G geoms; static town geoms, the truck's geoms at one instant and agent boxes at one
    instant are concatenated along G.
    """

    type: jax.Array  # (G,) int32 GeomType
    size: jax.Array  # (G, 3)
    pos: jax.Array  # (G, 3)
    mat: jax.Array  # (G, 3, 3) geom-to-world rotation
    rgba: jax.Array  # (G, 4) base color; alpha 0 = invisible to cameras and LiDAR
    seg: jax.Array  # (G,) int32 index into SEG_CLASSES
    instance: jax.Array  # (G,) int32 agent instance id, -1 for static stuff and the truck
    texture: jax.Array  # (G,) int32 Texture id (0 = plain color)
