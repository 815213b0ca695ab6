"""Write simulated scenes as a nuScenes-format dataset that the official devkit loads.

Layout under ``root``::

    samples/<scene>/<CHANNEL>/<scene>__<CHANNEL>__<timestamp>.jpg|.pcd.bin
    samples/<scene>/tables.json     that scene's records (written last; the folder appears by rename)
    samples/<scene>/dense.npz       optional (``--dense``): per-pixel depth, class and instance of every
                                    camera image (:data:`DENSE_FIELDS`, docs/dataset.md)
    can_bus/<scene>_<message>.json  the tractor's CAN bus from the rollout's first frame through the clip's
                                    last (``schema.CAN_BUS_MESSAGES``), the layout of nuScenes' CAN bus expansion
    maps/<town>/<layer>.png         semantic layers at MAP_RESOLUTION m/px, origin at the bottom-left
    maps/<town>/meta.json
    <version>/<table>.json          the 13 nuScenes tables plus EXTRA_TABLES (built by ``finalize``)
    <version>/splits.json           train / val / test: held-out towns for test, the paper's 8:2 of the rest
    dataset.json                    manifest: version, scenes, maneuver names, generator config

Conventions: ``ego_pose`` is the tractor (rear-axle center on the ground). Tractor sensors have one
``calibrated_sensor`` record per scene; every trailer-camera ``sample_data`` has its own record, the
camera's pose in the tractor frame at that instant. All frames are key frames (10 Hz annotations).
Global poses are shifted by the scene's ``world_offset`` so that the town map's bottom-left corner
is the global origin, as the devkit's ``MapMask`` assumes. Quaternions are (w, x, y, z).

Resumable by construction: a scene is written into a temporary folder renamed into place when
complete, and ``finalize`` only reads scene folders that hold their ``tables.json``.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import logging
import os
import shutil
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from articulated_sim import types
from dcap_jax.stt4at import geometry, schema
from dcap_jax.stt4at.rig import LIDAR_CHANNEL, SPLIT_KEYS, get_rig

log = logging.getLogger(__name__)

MAP_RESOLUTION = 0.1
"""Meters per map pixel: the devkit's ``NuScenes(map_resolution=0.1)`` default."""
MAP_LAYERS: tuple[str, ...] = ("drivable_area", "lane_divider", "road_divider", "walkway", "ped_crossing")
"""splits.json keys. Not 'train'/'val': the devkit maps those to nuScenes' own hard-coded scenes."""
BASE_TIMESTAMP_US = 1_533_000_000_000_000
SCENE_TIMESTAMP_STRIDE_US = 10_000_000_000  # scenes ~2.8 h apart: no two scenes overlap in time

CATEGORIES: tuple[str, ...] = (
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair",
    "human.pedestrian.stroller", "human.pedestrian.personal_mobility", "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker", "animal", "vehicle.car", "vehicle.motorcycle",
    "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.truck", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.trailer", "movable_object.barrier",
    "movable_object.trafficcone", "movable_object.pushable_pullable", "movable_object.debris",
    "static_object.bicycle_rack",
)
"""The 23 nuScenes category names, so the devkit's detection mapping applies unchanged."""

ATTRIBUTES: tuple[str, ...] = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
    "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving",
)
VISIBILITY_LEVELS: tuple[tuple[str, str], ...] = (
    ("v0-40", "visibility of whole object is between 0 and 40%"),
    ("v40-60", "visibility of whole object is between 40 and 60%"),
    ("v60-80", "visibility of whole object is between 60 and 80%"),
    ("v80-100", "visibility of whole object is between 80 and 100%"),
)
MOVING_SPEED = 0.3  # m/s; below this an agent counts as stopped

DENSE_FILE = "dense.npz"
DENSE_FIELDS: dict[str, type] = {"depth": np.float16, "seg": np.uint8, "instance": np.int16}
"""Arrays of ``samples/<scene>/dense.npz``, each ``(T, S, H, W)`` like the scene's images (camera
order of ``CAMERA_NAMES``): ``depth`` meters along the optical axis (0 where nothing is hit;
float16 keeps 1e-3 relative precision), ``seg`` the ``types.SEG_CLASSES`` id (the truck's own
``tractor`` and ``trailer`` included), ``instance`` the agent instance (-1 for sky, static stuff
and the truck)."""


def token(*parts: Any) -> str:
    """Deterministic 32-hex token (same inputs, same dataset bytes)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class AgentTracks:
    """3D boxes of A agents over T frames, in the simulator's world frame.

    Box frames: x along the length, y along the width, z up, origin at the box center.
    """

    category: tuple[str, ...]  # (A,) nuScenes category names
    size: np.ndarray  # (A, 3) width, length, height (nuScenes 'wlh' order)
    T_world_box: np.ndarray  # (T, A, 4, 4)
    present: np.ndarray  # (T, A) bool: the agent exists in the world at that frame
    visibility: np.ndarray | None = None  # (T, A) int in 1..4 (VISIBILITY_LEVELS index + 1)


@dataclasses.dataclass(frozen=True)
class SceneInput:
    """Everything the exporter writes for one scene (numpy arrays, T frames, S cameras of ``rig``).

    ``T_world_cam`` is the ground truth the trailer-camera calibrations are derived from;
    ``T_tractor_cam_fixed[rig.tractor_cams]`` are the cab mounts (constant per scene). ``rig`` names
    the camera layout (``dcap_jax.stt4at.rig.RIGS``); the cameras follow its order.
    """

    name: str
    index: int
    town: str
    trailer_type: str
    description: str
    time: np.ndarray  # (T,) s
    T_world_tractor: np.ndarray  # (T, 4, 4)
    T_world_trailer: np.ndarray  # (T, 4, 4)
    T_world_cam: np.ndarray  # (T, S, 4, 4) OpenCV cameras
    T_tractor_cam_fixed: np.ndarray  # (S, 4, 4); the rows of rig.tractor_cams used
    articulation: np.ndarray  # (T,) rad
    hitch_rpy: np.ndarray  # (T, 3) rad
    maneuver: np.ndarray  # (T,) int index into maneuver_names
    maneuver_names: tuple[str, ...]
    K: np.ndarray  # (S, 3, 3) at (height, width)
    images: np.ndarray  # (T, S, H, W, 3) uint8
    T_tractor_lidar: np.ndarray  # (4, 4)
    lidar: Sequence[np.ndarray]  # T arrays (N, 4) x, y, z, intensity or (N, 5) with ring, LIDAR_TOP frame
    gnss: Mapping[str, Mapping[str, np.ndarray]]  # unit ('tractor'/'trailer') -> field -> (T, ...)
    agents: AgentTracks | None = None
    map_name: str = ""  # the TownMap this scene lies on; each procedural town instance is its own map
    world_offset: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))  # (3,) added to global positions
    dense: Mapping[str, np.ndarray] | None = None  # DENSE_FIELDS -> (T, S, H, W), written to dense.npz when given
    rig: str = "paper"
    can_bus: Mapping[str, np.ndarray] | None = None  # CAN_BUS_FIELDS, written to can_bus/ when given


@dataclasses.dataclass(frozen=True)
class TownMap:
    """Binary semantic layers of a town. ``origin`` is the world (x, y) of the bottom-left corner."""

    name: str  # the map's name (SceneInput.map_name)
    location: str  # the town preset it was built from
    layers: Mapping[str, np.ndarray]  # layer -> (H, W) bool, row 0 at the top (max y)
    origin: tuple[float, float]
    resolution: float = MAP_RESOLUTION


def scene_from_trajectory(
    *,
    name: str,
    index: int,
    town: str,
    trailer_type: str,
    traj: types.Trajectory,
    rig: types.CameraRig,
    images: np.ndarray,
    lidar: Sequence[np.ndarray],
    T_tractor_lidar: np.ndarray,
    gnss: Mapping[str, Mapping[str, np.ndarray]],
    maneuver_names: Sequence[str],
    agents: AgentTracks | None = None,
    description: str = "",
    map_name: str = "",
    world_offset: np.ndarray | None = None,
    dense: Mapping[str, np.ndarray] | None = None,
    can_bus: Mapping[str, np.ndarray] | None = None,
) -> SceneInput:
    """Adapt one rollout (:class:`types.Trajectory`, ``(T, ...)`` leaves) and its sensors to the exporter."""
    return SceneInput(
        name=name, index=index, town=town, trailer_type=trailer_type,
        description=description or f"{town}, {trailer_type} trailer",
        time=_f64(traj.time), T_world_tractor=_f64(traj.T_world_tractor), T_world_trailer=_f64(traj.T_world_trailer),
        T_world_cam=_f64(traj.T_world_cam), T_tractor_cam_fixed=_f64(rig.T_tractor_cam),
        articulation=_f64(traj.articulation), hitch_rpy=_f64(traj.hitch_rpy),
        maneuver=np.asarray(traj.maneuver, dtype=np.int64), maneuver_names=tuple(maneuver_names),
        K=_f64(rig.K), images=np.asarray(images), T_tractor_lidar=_f64(T_tractor_lidar), lidar=list(lidar),
        gnss=gnss, agents=agents, map_name=map_name,
        world_offset=np.zeros(3) if world_offset is None else _f64(world_offset), dense=dense,
        rig=rig.layout, can_bus=can_bus,
    )


def _f64(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of rotation matrices in float64 (the stored form must be exact to ~1e-15)."""
    with jax.enable_x64(True):
        return np.asarray(geometry.mat_to_quat(jnp.asarray(_f64(R))))


def _relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    with jax.enable_x64(True):
        return np.array(geometry.relative(jnp.asarray(_f64(T_w_a)), jnp.asarray(_f64(T_w_b))))


def _atomic_write_json(path: str, obj: Any) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, separators=(",", ":"))
    os.replace(tmp, path)


def _atomic_write_png(path: str, mask: np.ndarray) -> None:
    tmp = f"{path}.tmp{os.getpid()}.png"
    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8), mode="L").save(tmp, optimize=False)
    os.replace(tmp, path)


def scene_timestamps(index: int, time: np.ndarray) -> np.ndarray:
    """Microsecond timestamps of a scene's frames. ``(T,) s -> (T,) int64``."""
    return BASE_TIMESTAMP_US + index * SCENE_TIMESTAMP_STRIDE_US + np.round(_f64(time) * 1e6).astype(np.int64)


CAN_BUS_FIELDS = ("time", "wheel_speed", "gyro", "accel")
"""``SceneInput.can_bus``: ``time (M,)`` s on the clip's time axis (negative before it), ``wheel_speed
(M,)`` m/s, ``gyro (M, 3)`` rad/s and ``accel (M, 3)`` m/s^2 of the tractor unit."""


def _validate_can_bus(s: SceneInput) -> None:
    if set(s.can_bus) != set(CAN_BUS_FIELDS):
        raise ValueError(f"scene {s.name}: can_bus needs the fields {list(CAN_BUS_FIELDS)}, got {sorted(s.can_bus)}")
    t = _f64(s.can_bus["time"])
    M = t.shape[0] if t.ndim == 1 else -1
    for k, shape in (("wheel_speed", (M,)), ("gyro", (M, 3)), ("accel", (M, 3))):
        if np.shape(s.can_bus[k]) != shape:
            raise ValueError(f"scene {s.name}: can_bus {k} has shape {np.shape(s.can_bus[k])}, expected {shape}")
    if M < 1 or np.any(np.diff(t) <= 0):
        raise ValueError(f"scene {s.name}: can_bus time must be non-empty and strictly increasing")
    if not np.all(np.isin(np.round(_f64(s.time) * 1e6), np.round(t * 1e6))):
        raise ValueError(f"scene {s.name}: can_bus time must hold every frame of the clip")


def write_can_bus(root: str, scene: SceneInput) -> None:
    """Write ``scene.can_bus`` as ``schema.CAN_BUS_MESSAGES`` under ``root/can_bus`` (each file atomically)."""
    cb = scene.can_bus
    utime = [int(u) for u in scene_timestamps(scene.index, cb["time"])]
    speed_kmh, yaw_deg = _f64(cb["wheel_speed"]) * 3.6, np.degrees(_f64(cb["gyro"])[:, 2])
    gyro, accel = _f64(cb["gyro"]), _f64(cb["accel"])
    records = {
        "vehicle_monitor": [{"utime": u, "vehicle_speed": float(v), "yaw_rate": float(w)}
                            for u, v, w in zip(utime, speed_kmh, yaw_deg)],
        "ms_imu": [{"utime": u, "rotation_rate": g.tolist(), "linear_accel": a.tolist()}
                   for u, g, a in zip(utime, gyro, accel)],
    }
    os.makedirs(os.path.join(root, schema.CAN_BUS_DIR), exist_ok=True)
    for message, recs in records.items():
        _atomic_write_json(os.path.join(root, schema.CAN_BUS_DIR, f"{scene.name}_{message}.json"), recs)


def _validate_input(s: SceneInput) -> None:
    T = s.time.shape[0]
    try:
        S = get_rig(s.rig).num_cams
    except ValueError as e:
        raise ValueError(f"scene {s.name}: {e}") from None
    expect = {
        "T_world_tractor": (T, 4, 4), "T_world_trailer": (T, 4, 4), "T_world_cam": (T, S, 4, 4),
        "T_tractor_cam_fixed": (S, 4, 4), "articulation": (T,), "hitch_rpy": (T, 3), "maneuver": (T,),
        "K": (S, 3, 3), "T_tractor_lidar": (4, 4),
    }
    for field, shape in expect.items():
        got = np.shape(getattr(s, field))
        if got != shape:
            raise ValueError(f"scene {s.name}: {field} has shape {got}, expected {shape}")
    if s.images.ndim != 5 or s.images.shape[:2] != (T, S) or s.images.shape[-1] != 3 or s.images.dtype != np.uint8:
        raise ValueError(f"scene {s.name}: images must be (T={T}, {S}, H, W, 3) uint8 ({s.rig} rig), "
                         f"got {s.images.shape} {s.images.dtype}")
    if len(s.lidar) != T:
        raise ValueError(f"scene {s.name}: lidar has {len(s.lidar)} sweeps for {T} frames")
    for f, pts in enumerate(s.lidar):
        if np.ndim(pts) != 2 or np.shape(pts)[1] not in (4, 5):
            raise ValueError(f"scene {s.name}: lidar sweep {f} must be (N, 4) or (N, 5), got {np.shape(pts)}")
    if T < 1 or np.any(np.diff(s.time) <= 0):
        raise ValueError(f"scene {s.name}: time must be non-empty and strictly increasing")
    if np.any((s.maneuver < 0) | (s.maneuver >= len(s.maneuver_names))):
        raise ValueError(f"scene {s.name}: maneuver index outside maneuver_names")
    if s.can_bus is not None:
        _validate_can_bus(s)
    if s.dense is not None:
        if set(s.dense) != set(DENSE_FIELDS):
            raise ValueError(f"scene {s.name}: dense needs the fields {sorted(DENSE_FIELDS)}, got {sorted(s.dense)}")
        for k, v in s.dense.items():
            if np.shape(v) != s.images.shape[:4]:
                raise ValueError(f"scene {s.name}: dense {k} has shape {np.shape(v)}, expected {s.images.shape[:4]}")
    if s.agents is not None:
        A = len(s.agents.category)
        bad = [c for c in s.agents.category if c not in CATEGORIES]
        if bad:
            raise ValueError(f"scene {s.name}: categories {bad} are not nuScenes category names")
        if (s.agents.T_world_box.shape != (T, A, 4, 4) or s.agents.present.shape != (T, A)
                or s.agents.size.shape != (A, 3)):
            raise ValueError(f"scene {s.name}: agent arrays do not match T={T}, A={A}")


def count_points_in_boxes(points_world: np.ndarray, T_world_box: np.ndarray, size_wlh: np.ndarray) -> np.ndarray:
    """Number of points inside each box (closed boxes, as the devkit's ``points_in_box``).

    ``(N, 3), (A, 4, 4), (A, 3) -> (A,) int``.
    """
    if points_world.shape[0] == 0 or T_world_box.shape[0] == 0:
        return np.zeros(T_world_box.shape[0], dtype=np.int64)
    R = T_world_box[:, :3, :3]
    local = np.einsum("aji,anj->ani", R, points_world[None] - T_world_box[:, None, :3, 3])
    half = 0.5 * size_wlh[:, [1, 0, 2]]  # box x = length, y = width
    return np.all(np.abs(local) <= half[:, None, :], axis=-1).sum(axis=-1)


def _attribute(category: str, speed: float) -> str:
    moving = speed > MOVING_SPEED
    if category.startswith("human.pedestrian"):
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider"
    return "vehicle.moving" if moving else "vehicle.stopped"


def mark_incomplete(root: str) -> None:
    """Mark ``root`` as being written (``schema.INCOMPLETE_MARKER``); :func:`finalize` clears it."""
    os.makedirs(root, exist_ok=True)
    marker = os.path.join(root, schema.INCOMPLETE_MARKER)
    if not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write("written by articulated_sim: this export is not finalized\n")


def write_scene(root: str, scene: SceneInput, jpeg_quality: int = 92) -> str:
    """Write one scene's files and records; returns the scene folder. Idempotent per scene name."""
    _validate_input(scene)
    mark_incomplete(root)
    final = os.path.join(root, "samples", scene.name)
    tmp = os.path.join(root, "samples", f".{scene.name}.tmp")
    if os.path.isdir(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)

    T = scene.time.shape[0]
    H, W = scene.images.shape[2:4]
    ts = scene_timestamps(scene.index, scene.time)
    off = _f64(scene.world_offset)
    shift = np.eye(4)
    shift[:3, 3] = off
    T_g_tractor = shift @ _f64(scene.T_world_tractor)
    T_g_trailer = shift @ _f64(scene.T_world_trailer)
    # Trailer cameras: the exact instantaneous pose in the tractor frame, from the world poses.
    T_tractor_cam = _relative(_f64(scene.T_world_tractor)[:, None], _f64(scene.T_world_cam))
    layout = get_rig(scene.rig)
    cab = list(layout.tractor_cams)
    T_tractor_cam[:, cab] = _f64(scene.T_tractor_cam_fixed)[None, cab]
    q_tractor, q_trailer = _quat(T_g_tractor[:, :3, :3]), _quat(T_g_trailer[:, :3, :3])
    q_cam = _quat(T_tractor_cam[..., :3, :3])
    q_lidar = _quat(_f64(scene.T_tractor_lidar)[:3, :3])

    s_tok = token(scene.name, "scene")
    log_tok = token(scene.name, "log")
    sample_tok = [token(scene.name, "sample", t) for t in range(T)]
    ego_tok = [token(scene.name, "ego_pose", t) for t in range(T)]
    t: dict[str, list[dict]] = {name: [] for name in schema.ALL_TABLES}
    date = datetime.datetime.fromtimestamp(int(ts[0]) // 1_000_000, tz=datetime.timezone.utc).strftime("%Y-%m-%d")
    t["log"].append({
        "token": log_tok, "logfile": scene.name, "vehicle": f"semi-{scene.trailer_type}",
        "date_captured": date, "location": scene.town, "trailer_type": scene.trailer_type,
        "map_name": scene.map_name or scene.town,
    })
    t["scene"].append({
        "token": s_tok, "name": scene.name, "description": scene.description, "log_token": log_tok,
        "nbr_samples": T, "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
    })

    def cs_record(tok: str, channel: str, T_: np.ndarray, q: np.ndarray, K: np.ndarray | None) -> dict:
        return {
            "token": tok, "sensor_token": token("sensor", channel), "translation": T_[:3, 3].tolist(),
            "rotation": q.tolist(), "camera_intrinsic": [] if K is None else _f64(K).tolist(),
        }

    fixed_cs = {}
    for c in cab:
        fixed_cs[c] = token(scene.name, "calibrated_sensor", layout.cameras[c])
        t["calibrated_sensor"].append(cs_record(fixed_cs[c], layout.cameras[c], T_tractor_cam[0, c], q_cam[0, c],
                                                scene.K[c]))
    lidar_cs = token(scene.name, "calibrated_sensor", LIDAR_CHANNEL)
    t["calibrated_sensor"].append(cs_record(lidar_cs, LIDAR_CHANNEL, _f64(scene.T_tractor_lidar), q_lidar, None))

    for ch in layout.channels:
        os.makedirs(os.path.join(tmp, ch))
    sd_tok = {(f, ch): token(scene.name, "sample_data", ch, f) for f in range(T) for ch in layout.channels}
    T_world_lidar = _f64(scene.T_world_tractor) @ _f64(scene.T_tractor_lidar)
    lidar_world = []
    for f in range(T):
        t["sample"].append({
            "token": sample_tok[f], "timestamp": int(ts[f]), "scene_token": s_tok,
            "prev": sample_tok[f - 1] if f > 0 else "", "next": sample_tok[f + 1] if f + 1 < T else "",
        })
        t["ego_pose"].append({
            "token": ego_tok[f], "timestamp": int(ts[f]), "translation": T_g_tractor[f, :3, 3].tolist(),
            "rotation": q_tractor[f].tolist(),
        })
        for c, ch in enumerate(layout.channels):
            name = f"{scene.name}__{ch}__{int(ts[f])}"
            if ch == LIDAR_CHANNEL:
                pts = np.asarray(scene.lidar[f], dtype=np.float32)
                # nuScenes .pcd.bin: float32 (x, y, z, intensity, ring); ring 0 when not given.
                pcd = pts if pts.shape[-1] == 5 else np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)],
                                                                    axis=1)
                fname, fmt, cs, w, h = f"{name}.pcd.bin", "pcd", lidar_cs, 0, 0
                pcd.tofile(os.path.join(tmp, ch, fname))
                lidar_world.append(pts[:, :3].astype(np.float64) @ T_world_lidar[f, :3, :3].T + T_world_lidar[f, :3, 3])
            else:
                fname, fmt, w, h = f"{name}.jpg", "jpg", W, H
                Image.fromarray(scene.images[f, c]).save(os.path.join(tmp, ch, fname), quality=jpeg_quality)
                if c in fixed_cs:
                    cs = fixed_cs[c]
                else:
                    cs = token(scene.name, "calibrated_sensor", ch, f)
                    t["calibrated_sensor"].append(cs_record(cs, ch, T_tractor_cam[f, c], q_cam[f, c], scene.K[c]))
            t["sample_data"].append({
                "token": sd_tok[(f, ch)], "sample_token": sample_tok[f], "ego_pose_token": ego_tok[f],
                "calibrated_sensor_token": cs, "filename": f"samples/{scene.name}/{ch}/{fname}",
                "fileformat": fmt, "width": w, "height": h, "timestamp": int(ts[f]), "is_key_frame": True,
                "prev": sd_tok[(f - 1, ch)] if f > 0 else "", "next": sd_tok[(f + 1, ch)] if f + 1 < T else "",
            })
        t["trailer_pose"].append({
            "token": token(scene.name, "trailer_pose", f), "sample_token": sample_tok[f], "timestamp": int(ts[f]),
            "translation": T_g_trailer[f, :3, 3].tolist(), "rotation": q_trailer[f].tolist(),
            "articulation": float(scene.articulation[f]), "hitch_rpy": _f64(scene.hitch_rpy[f]).tolist(),
        })
        m = int(scene.maneuver[f])
        t["maneuver"].append({
            "token": token(scene.name, "maneuver", f), "sample_token": sample_tok[f],
            "name": scene.maneuver_names[m], "index": m,
        })
        for unit in sorted(scene.gnss):
            rec = {"token": token(scene.name, "gnss_imu", unit, f), "sample_token": sample_tok[f],
                   "timestamp": int(ts[f]), "unit": unit}
            for field in sorted(scene.gnss[unit]):
                v = _f64(scene.gnss[unit][field][f])
                # Antenna positions are global like ego_pose and trailer_pose: shift them with the scene.
                rec[field] = (v + off if field == "position" else v).tolist()
            t["gnss_imu"].append(rec)

    if scene.agents is not None:
        _write_agents(t, scene, sample_tok, shift, lidar_world)
    if scene.dense is not None:
        # Inside the scene's temporary folder: it appears with the scene, by the same rename.
        np.savez_compressed(os.path.join(tmp, DENSE_FILE),
                            **{k: np.asarray(scene.dense[k]).astype(dt) for k, dt in DENSE_FIELDS.items()})

    _atomic_write_json(os.path.join(tmp, "tables.json"), {
        "meta": {"name": scene.name, "index": scene.index, "town": scene.town, "frames": T, "rig": scene.rig},
        "tables": t,
    })
    if scene.can_bus is not None:
        # Before the scene's folder appears: a complete scene always has its CAN bus.
        write_can_bus(root, scene)
    if os.path.isdir(final):
        shutil.rmtree(final)
    os.rename(tmp, final)
    return final


def _write_agents(t: dict[str, list[dict]], scene: SceneInput, sample_tok: list[str], shift: np.ndarray,
                  lidar_world: list[np.ndarray]) -> None:
    ag = scene.agents
    T, A = ag.present.shape
    Tb = _f64(ag.T_world_box)
    Tg = shift @ Tb
    q = _quat(Tg[..., :3, :3])
    size = _f64(ag.size)
    vis = np.full((T, A), 4, dtype=np.int64) if ag.visibility is None else np.asarray(ag.visibility)
    n_pts = np.stack([count_points_in_boxes(lidar_world[f], Tb[f], size) for f in range(T)])
    dt = np.gradient(_f64(scene.time)) if T > 1 else np.ones(1)
    vel = np.gradient(Tb[:, :, :3, 3], axis=0) / dt[:, None, None] if T > 1 else np.zeros((T, A, 3))
    attr_tok = {a: token("attribute", a) for a in ATTRIBUTES}
    for a in range(A):
        frames = np.flatnonzero(ag.present[:, a])
        if frames.size == 0:
            continue
        inst = token(scene.name, "instance", a)
        ann = [token(scene.name, "sample_annotation", a, f) for f in frames]
        t["instance"].append({
            "token": inst, "category_token": token("category", ag.category[a]), "nbr_annotations": len(frames),
            "first_annotation_token": ann[0], "last_annotation_token": ann[-1],
        })
        for i, f in enumerate(frames):
            speed = float(np.linalg.norm(vel[f, a, :2]))
            t["sample_annotation"].append({
                "token": ann[i], "sample_token": sample_tok[f], "instance_token": inst,
                "attribute_tokens": [attr_tok[_attribute(ag.category[a], speed)]],
                "visibility_token": str(int(vis[f, a])), "translation": Tg[f, a, :3, 3].tolist(),
                "size": size[a].tolist(), "rotation": q[f, a].tolist(), "num_lidar_pts": int(n_pts[f, a]),
                "num_radar_pts": 0, "prev": ann[i - 1] if i > 0 else "",
                "next": ann[i + 1] if i + 1 < len(frames) else "",
            })


def write_town_map(root: str, town: TownMap) -> None:
    """Write a town's semantic layers (PNG, 255 = inside) and meta.json; skipped when already complete."""
    folder = os.path.join(root, "maps", town.name)
    meta_path = os.path.join(folder, "meta.json")
    if os.path.isfile(meta_path):
        return
    missing = [layer for layer in MAP_LAYERS if layer not in town.layers]
    if missing:
        raise ValueError(f"town {town.name}: map layers {missing} are missing")
    if town.resolution < 0.1:
        raise ValueError(f"town {town.name}: the devkit supports map resolutions >= 0.1 m, got {town.resolution}")
    os.makedirs(folder, exist_ok=True)
    for layer in MAP_LAYERS:
        _atomic_write_png(os.path.join(folder, f"{layer}.png"), town.layers[layer])
    # The devkit's single mask per log is nuScenes' "semantic prior": drivable surface and walkways.
    _atomic_write_png(os.path.join(folder, "semantic_prior.png"), town.layers["drivable_area"] | town.layers["walkway"])
    shape = next(iter(town.layers.values())).shape
    _atomic_write_json(meta_path, {
        "name": town.name, "location": town.location, "origin": list(map(float, town.origin)),
        "resolution": town.resolution,
        "shape": list(shape), "layers": list(MAP_LAYERS),
    })


def make_splits(scene_names: Sequence[str], seed: int, val_fraction: float = 0.2) -> dict[str, list[str]]:
    """The paper's random split at the sequence level (8:2 by default); at least one val scene if n > 1."""
    names = sorted(scene_names)
    order = np.random.default_rng(seed).permutation(len(names))
    n_val = int(round(val_fraction * len(names)))
    if len(names) > 1:
        n_val = min(max(n_val, 1), len(names) - 1)
    val = sorted(names[i] for i in order[:n_val])
    train = sorted(names[i] for i in order[n_val:])
    return {SPLIT_KEYS["train"]: train, SPLIT_KEYS["val"]: val}


def make_stratified_splits(strata: Mapping[str, str], seed: int, val_fraction: float = 0.2) -> dict[str, list[str]]:
    """A sequence-level split that keeps every stratum (e.g. a scene's maneuver) in both splits.

    ``strata`` maps scene name -> stratum. A stratum of k >= 2 scenes puts round(val_fraction * k)
    of them, but at least 1 and at most k - 1, into val (drawn with ``seed``); a stratum of one
    scene stays in train. Small benchmarks need this: a random split can put the only scene of a
    maneuver into val, so training never sees it.
    """
    rng = np.random.default_rng(seed)
    val = []
    for stratum in sorted(set(strata.values())):
        names = sorted(n for n, s in strata.items() if s == stratum)
        if len(names) < 2:
            continue
        n_val = min(max(int(round(val_fraction * len(names))), 1), len(names) - 1)
        val += [names[i] for i in rng.permutation(len(names))[:n_val]]
    train = sorted(n for n in strata if n not in val)
    return {SPLIT_KEYS["train"]: train, SPLIT_KEYS["val"]: sorted(val)}


def pick_test_towns(towns: Sequence[str], n: int, seed: int) -> tuple[str, ...]:
    """The ``n`` towns held out for the test split, drawn with ``seed`` (sorted names).

    Its own random stream (not the val split's), so changing ``n`` does not reshuffle val.
    """
    pool = sorted(set(towns))
    if not 0 <= n < len(pool):
        raise ValueError(f"can hold out 0 to {len(pool) - 1} of the towns {pool} for test, got {n}")
    rng = np.random.default_rng([seed, 0x7E57])
    return tuple(sorted(pool[i] for i in rng.permutation(len(pool))[:n]))


def make_benchmark_splits(town_of: Mapping[str, str], test_towns: Sequence[str], seed: int,
                          strata: Mapping[str, str] | None = None, val_fraction: float = 0.2) -> dict[str, list[str]]:
    """train / val / test of a benchmark: every scene of ``test_towns`` is test (towns that train
    and val never see); the other scenes get the paper's random 8:2 split (:func:`make_splits`) or,
    with ``strata`` (scene name -> stratum), :func:`make_stratified_splits`.

    ``town_of`` maps every scene name to its town. ``-> {SPLIT_KEYS[k]: sorted names}``.
    """
    test = sorted(n for n, t in town_of.items() if t in set(test_towns))
    rest = sorted(n for n in town_of if n not in set(test))
    if not rest:
        raise ValueError(f"every scene lies in the test towns {sorted(test_towns)}: nothing left to train on")
    if strata is None:
        splits = make_splits(rest, seed, val_fraction)
    else:
        missing = sorted(set(rest) - set(strata))
        if missing:
            raise ValueError(f"strata name no stratum for scenes {missing}")
        splits = make_stratified_splits({n: strata[n] for n in rest}, seed, val_fraction)
    return splits | {SPLIT_KEYS["test"]: test}


def complete_scenes(root: str) -> list[str]:
    """Names of the scene folders that were fully written (hold their tables.json)."""
    folder = os.path.join(root, "samples")
    if not os.path.isdir(folder):
        return []
    return sorted(
        n for n in os.listdir(folder)
        if not n.startswith(".") and os.path.isfile(os.path.join(folder, n, "tables.json"))
    )


def finalize(root: str, version: str, split_seed: int, manifest: Mapping[str, Any] | None = None,
             strata: Mapping[str, str] | None = None, test_towns: Sequence[str] = ()) -> dict[str, int]:
    """Merge the complete scenes into ``<root>/<version>/``, check the schema, write splits and manifest.

    Splits (:func:`make_benchmark_splits`): the scenes of ``test_towns`` are the test split, the
    rest get the paper's random 8:2 sequence split, or with ``strata`` (scene name -> stratum)
    :func:`make_stratified_splits` at the same fraction.

    Returns the number of records per table.
    """
    parts = []
    for name in complete_scenes(root):
        path = os.path.join(root, "samples", name, "tables.json")
        try:
            with open(path) as f:
                parts.append(json.load(f))
        except json.JSONDecodeError as e:
            raise ValueError(f"scene {name}: {path} is not valid JSON (truncated?): {e}; delete the scene's "
                             "folder and generate again") from None
    if not parts:
        raise ValueError(f"{root}: no complete scene to finalize")
    parts.sort(key=lambda p: p["meta"]["index"])
    tables: dict[str, list[dict]] = {name: [] for name in schema.ALL_TABLES}
    for p in parts:
        for name, recs in p["tables"].items():
            tables[name].extend(recs)

    tables["category"] = [{"token": token("category", c), "name": c, "description": c, "index": i}
                          for i, c in enumerate(CATEGORIES)]
    tables["attribute"] = [{"token": token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES]
    tables["visibility"] = [{"token": str(i + 1), "level": lv, "description": d}
                            for i, (lv, d) in enumerate(VISIBILITY_LEVELS)]
    # Scenes written before the rig was recorded hold the paper's.
    rigs = sorted({p["meta"].get("rig", "paper") for p in parts})
    if len(rigs) != 1:
        raise ValueError(f"{root}: its scenes were written with different camera rigs {rigs}; one export holds one rig")
    layout = get_rig(rigs[0])
    tables["sensor"] = [
        {"token": token("sensor", ch), "channel": ch, "modality": "lidar" if ch == LIDAR_CHANNEL else "camera",
         "mount": "trailer" if ch in layout.trailer_channels else "tractor"}
        for ch in layout.channels
    ]
    maps: dict[str, list[str]] = {}
    for rec in tables["log"]:
        maps.setdefault(rec["map_name"], []).append(rec["token"])
    for town, logs in sorted(maps.items()):
        meta_path = os.path.join(root, "maps", town, "meta.json")
        if not os.path.isfile(meta_path):
            raise ValueError(f"{root}: map '{town}' has scenes but was not written (write_town_map)")
        with open(meta_path) as f:
            meta = json.load(f)
        map_tok = token("map", town)
        tables["map"].append({
            "token": map_tok, "log_tokens": logs, "category": "semantic_prior",
            "filename": f"maps/{town}/semantic_prior.png", "location": meta["location"],
            "origin": meta["origin"], "resolution": meta["resolution"],
        })
        for layer in meta["layers"]:
            tables["map_layer"].append({
                "token": token("map_layer", town, layer), "map_token": map_tok, "layer": layer,
                "filename": f"maps/{town}/{layer}.png",
            })

    schema.validate(tables, root=root)

    final = os.path.join(root, version)
    tmp = os.path.join(root, f".{version}.tmp")
    if os.path.isdir(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    for name in schema.ALL_TABLES:
        with open(os.path.join(tmp, f"{name}.json"), "w") as f:
            json.dump(tables[name], f, indent=1)
    scene_names = [p["meta"]["name"] for p in parts]
    splits = make_benchmark_splits({p["meta"]["name"]: p["meta"]["town"] for p in parts}, test_towns, split_seed,
                                   strata=strata)
    with open(os.path.join(tmp, "splits.json"), "w") as f:
        json.dump(splits, f, indent=1)
    if os.path.isdir(final):
        old = os.path.join(root, f".{version}.old")
        if os.path.isdir(old):
            shutil.rmtree(old)
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old)
    else:
        os.rename(tmp, final)
    _atomic_write_json(os.path.join(root, "dataset.json"), {
        "version": version, "scenes": scene_names, "split_keys": SPLIT_KEYS, "test_towns": sorted(test_towns),
        **(manifest or {}),
    })
    # Last: until here a reader refuses the folder (reader.check_complete).
    marker = os.path.join(root, schema.INCOMPLETE_MARKER)
    if os.path.exists(marker):
        os.remove(marker)
    counts = {name: len(tables[name]) for name in schema.ALL_TABLES}
    log.info("finalized %s: %s", final, counts)
    return counts
