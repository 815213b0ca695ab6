"""Read an exported benchmark back into flat per-frame arrays, without the devkit.

``load_frame_index`` is what training reads: it parses the tables, runs the schema check and
joins ``sample -> sample_data -> calibrated_sensor / ego_pose`` plus our extra tables into
arrays indexed by a global frame number (scenes in dataset order, frames in time order). The
camera poses come from the tables exactly as the devkit would compose them.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from dcap_jax.stt4at import geometry, rig, schema

CAMERA_CHANNELS = rig.CAMERA_NAMES
"""The paper rig's cameras; an export's own are ``FrameIndex.cameras`` (``schema.export_rig``)."""


def check_complete(root: str) -> None:
    """Raise a ValueError when ``root`` is an export still being written or left half-written."""
    marker = os.path.join(root, schema.INCOMPLETE_MARKER)
    if os.path.exists(marker):
        raise ValueError(f"{root} is an incomplete export ({marker} exists: a generator is writing it or was "
                         "interrupted); run the generator again with the same arguments to finish it")


def find_version(root: str) -> str:
    """The table folder of an export: from dataset.json, else the single ``v1.0-*`` folder.
    Refuses an incomplete export (:func:`check_complete`)."""
    check_complete(root)
    manifest = os.path.join(root, "dataset.json")
    if os.path.isfile(manifest):
        with open(manifest) as f:
            return json.load(f)["version"]
    if not os.path.isdir(root):
        raise ValueError(f"dataset root {root} does not exist")
    found = sorted(d for d in os.listdir(root) if d.startswith("v1.0-") and os.path.isdir(os.path.join(root, d)))
    if len(found) != 1:
        raise ValueError(f"{root}: expected one v1.0-* table folder (or dataset.json), found {found}")
    return found[0]


def load_tables(root: str, version: str | None = None, check: bool = True) -> schema.Tables:
    """All tables of an export; ``check`` runs the schema check (files included)."""
    version = version or find_version(root)
    tables = schema.read_tables(os.path.join(root, version))
    if check:
        schema.validate(tables, root=root)
    return tables


def read_splits(root: str, version: str | None = None) -> dict[str, list[str]]:
    """splits.json of an export: split key -> scene names."""
    version = version or find_version(root)
    path = os.path.join(root, version, "splits.json")
    if not os.path.isfile(path):
        raise ValueError(f"{path} is missing")
    with open(path) as f:
        return json.load(f)


def _poses(recs: list[dict]) -> np.ndarray:
    """4x4s of records' (w, x, y, z) rotations and translations, float64. ``-> (len(recs), 4, 4)``."""
    with jax.enable_x64(True):
        q = jnp.asarray([r["rotation"] for r in recs], dtype=jnp.float64).reshape(-1, 4)
        t = jnp.asarray([r["translation"] for r in recs], dtype=jnp.float64).reshape(-1, 3)
        return np.asarray(geometry.se3_from_quat(q, t))


@dataclasses.dataclass(frozen=True)
class FrameIndex:
    """Per-frame arrays of an export. N frames in total, S cameras (``cameras``: the export's rig
    preset, 6 for the paper's, 8 for the mirror rig), in rig order.

    ``prev_ego_motion[i]`` is the tractor's planar motion from frame i-1 to i in the frame-(i-1)
    tractor frame (zeros for a scene's first frame).
    """

    scene_names: tuple[str, ...]  # (num_scenes,)
    scene_index: np.ndarray  # (N,) int32 position of the frame's scene in scene_names
    frame_index: np.ndarray  # (N,) int32 frame number within its scene
    timestamp: np.ndarray  # (N,) int64 us
    image_paths: np.ndarray  # (N, S) object: absolute JPEG paths
    image_size: np.ndarray  # (N, S, 2) int32 (height, width) as stored
    K: np.ndarray  # (N, S, 3, 3) float64 at the stored resolution
    T_tractor_cam: np.ndarray  # (N, S, 4, 4) float64
    T_global_tractor: np.ndarray  # (N, 4, 4) float64 (ego_pose)
    T_front_rear: np.ndarray  # (N, 4, 4) float64 CAM_BACK in CAM_FRONT
    prev_ego_motion: np.ndarray  # (N, 3) float64 (dx, dy, dyaw)
    articulation: np.ndarray  # (N,) float64 rad
    maneuver: np.ndarray  # (N,) int32
    maneuver_names: tuple[str, ...]
    town: np.ndarray  # (N,) object
    cameras: tuple[str, ...] = CAMERA_CHANNELS  # (S,) camera channels of the camera axis

    def __len__(self) -> int:
        return int(self.scene_index.shape[0])

    def frames_of(self, scene_names: list[str]) -> np.ndarray:
        """Global frame numbers of the given scenes, in dataset order. ``-> (M,) int64``."""
        unknown = set(scene_names) - set(self.scene_names)
        if unknown:
            raise ValueError(f"scenes {sorted(unknown)} are not in the dataset")
        wanted = np.array([n in set(scene_names) for n in self.scene_names], dtype=bool)
        return np.flatnonzero(wanted[self.scene_index])


def load_frame_index(root: str, version: str | None = None, check: bool = True) -> FrameIndex:
    """Join the tables of an export into a :class:`FrameIndex` (schema-checked unless ``check=False``)."""
    tables = load_tables(root, version, check=check)
    cameras = schema.export_rig(tables).cameras
    S = len(cameras)
    by_tok = {name: {r["token"]: r for r in tables[name]}
              for name in ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")}
    channel_of_cs = {tok: by_tok["sensor"][cs["sensor_token"]]["channel"]
                     for tok, cs in by_tok["calibrated_sensor"].items()}
    data_of: dict[str, dict[str, dict]] = {}
    for sd in tables["sample_data"]:
        if sd["is_key_frame"]:
            data_of.setdefault(sd["sample_token"], {})[channel_of_cs[sd["calibrated_sensor_token"]]] = sd
    maneuver_of = {m["sample_token"]: m for m in tables["maneuver"]}
    trailer_of = {p["sample_token"]: p for p in tables["trailer_pose"]}
    names_by_index: dict[int, str] = {m["index"]: m["name"] for m in tables["maneuver"]}

    scene_idx, frame_idx, ts, paths, sizes, Ks, cams, egos, arts, mans, towns = ([] for _ in range(11))
    scene_names = []
    for si, scene in enumerate(tables["scene"]):
        scene_names.append(scene["name"])
        town = by_tok["log"][scene["log_token"]]["location"]
        tok, f = scene["first_sample_token"], 0
        while tok:
            sample = by_tok["sample"][tok]
            data = data_of.get(tok, {})
            missing = [c for c in cameras if c not in data]
            if missing:
                raise schema.SchemaError("sample", tok, "data", f"no key frame for {missing}")
            if tok not in maneuver_of or tok not in trailer_of:
                raise schema.SchemaError("sample", tok, "token", "no maneuver / trailer_pose record for this sample")
            sds = [data[c] for c in cameras]
            css = [by_tok["calibrated_sensor"][sd["calibrated_sensor_token"]] for sd in sds]
            scene_idx.append(si)
            frame_idx.append(f)
            ts.append(sample["timestamp"])
            paths.append([os.path.join(root, sd["filename"]) for sd in sds])
            sizes.append([[sd["height"], sd["width"]] for sd in sds])
            Ks.append([cs["camera_intrinsic"] for cs in css])
            cams.extend(css)
            egos.append(by_tok["ego_pose"][sds[0]["ego_pose_token"]])
            arts.append(trailer_of[tok]["articulation"])
            mans.append(maneuver_of[tok]["index"])
            towns.append(town)
            tok, f = sample["next"], f + 1

    scene_index = np.asarray(scene_idx, dtype=np.int32)
    frame_index = np.asarray(frame_idx, dtype=np.int32)
    T_tractor_cam = _poses(cams).reshape(-1, S, 4, 4)
    T_global_tractor = _poses(egos)
    with jax.enable_x64(True):
        # The devkit composition: camera in the global frame = ego_pose @ calibrated_sensor.
        T_global_cam = jnp.asarray(T_global_tractor)[:, None] @ jnp.asarray(T_tractor_cam)
        T_front_rear = np.asarray(geometry.relative(T_global_cam[:, rig.FRONT_CAM], T_global_cam[:, rig.REAR_CAM]))
        prev = np.concatenate([T_global_tractor[:1], T_global_tractor[:-1]], axis=0)
        motion = np.asarray(geometry.ego_motion(jnp.asarray(prev), jnp.asarray(T_global_tractor)))
    motion = np.where((frame_index > 0)[:, None], motion, 0.0)
    n_man = max(names_by_index) + 1 if names_by_index else 0
    maneuver_names = tuple(names_by_index.get(i, f"maneuver_{i}") for i in range(n_man))
    manifest = os.path.join(root, "dataset.json")
    if os.path.isfile(manifest):
        with open(manifest) as f:
            # The manifest lists every maneuver, including those no frame happens to use.
            maneuver_names = tuple(json.load(f).get("maneuvers", maneuver_names))
    return FrameIndex(
        scene_names=tuple(scene_names),
        scene_index=scene_index,
        frame_index=frame_index,
        timestamp=np.asarray(ts, dtype=np.int64),
        image_paths=np.asarray(paths, dtype=object).reshape(-1, S),
        image_size=np.asarray(sizes, dtype=np.int32).reshape(-1, S, 2),
        K=np.asarray(Ks, dtype=np.float64).reshape(-1, S, 3, 3),
        T_tractor_cam=T_tractor_cam,
        T_global_tractor=T_global_tractor,
        T_front_rear=T_front_rear,
        prev_ego_motion=motion,
        articulation=np.asarray(arts, dtype=np.float64),
        maneuver=np.asarray(mans, dtype=np.int32),
        maneuver_names=maneuver_names,
        town=np.asarray(towns, dtype=object),
        cameras=cameras,
    )


EGO_MOTION_SOURCES = ("poses", "odometry")


def odometry_ego_motion(root: str, index: FrameIndex, version: str | None = None) -> np.ndarray:
    """``(N, 3)`` float64 ``(dx, dy, dyaw)`` from frame i-1 to i, dead-reckoned from the tractor's
    wheel odometry and gyro (``gnss_imu`` records of unit ``tractor``: ``wheel_speed``, ``gyro[2]``).

    The noisy counterpart of :attr:`FrameIndex.prev_ego_motion` (differences of the export's true
    ``ego_pose``), and the same source the hitch-kinematics baseline integrates: speed and yaw rate
    are interpolated linearly between the two frames, the displacement taken along the interval's
    midpoint heading. Zeros for a scene's first frame. Raises ValueError naming the first sample
    without a tractor reading.
    """
    tables = load_tables(root, version, check=False)
    odo = {r["sample_token"]: r for r in tables.get("gnss_imu", [])
           if r["unit"] == "tractor" and "wheel_speed" in r and "gyro" in r}
    by_tok = {r["token"]: r for r in tables["sample"]}
    v, w = [], []
    for scene in tables["scene"]:
        tok = scene["first_sample_token"]
        while tok:
            if tok not in odo:
                raise ValueError(f"{root}: sample {tok} of {scene['name']} has no tractor gnss_imu record with "
                                 "wheel_speed and gyro (an export older than generator v4?); use ego poses instead")
            v.append(float(odo[tok]["wheel_speed"]))
            w.append(float(odo[tok]["gyro"][2]))
            tok = by_tok[tok]["next"]
    v, w = np.asarray(v), np.asarray(w)
    if v.shape[0] != len(index):
        raise ValueError(f"{root}: {v.shape[0]} samples with odometry for {len(index)} indexed frames")
    first = index.frame_index == 0
    prev = np.concatenate([[0], np.arange(len(index) - 1)])
    dt = np.where(first, 0.0, (index.timestamp - index.timestamp[prev]) * 1e-6)
    dist = 0.5 * (v + v[prev]) * dt
    dyaw = 0.5 * (w + w[prev]) * dt
    return np.stack([dist * np.cos(0.5 * dyaw), dist * np.sin(0.5 * dyaw), dyaw], -1)


def can_bus_odometry(root: str, scene_name: str) -> dict[str, np.ndarray] | None:
    """The tractor's odometry from the export's CAN bus (``schema.CAN_BUS_MESSAGES``: the
    ``vehicle_monitor`` records of ``can_bus/<scene>_vehicle_monitor.json``): ``{"utime": (M,) int64
    us, "speed": (M,) m/s, "yaw_rate": (M,) rad/s}`` from the rollout's first frame through the
    clip's last, in time order. None where the export has no CAN bus for the scene (one written
    before the lead-in was exported); raises ValueError naming the file if it cannot be read."""
    path = os.path.join(root, schema.CAN_BUS_DIR, f"{scene_name}_vehicle_monitor.json")
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            recs = json.load(f)
        utime = np.array([int(r["utime"]) for r in recs], np.int64)
        speed = np.array([float(r["vehicle_speed"]) for r in recs], np.float64) / 3.6  # km/h
        yaw_rate = np.radians(np.array([float(r["yaw_rate"]) for r in recs], np.float64))  # deg/s
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a list of vehicle_monitor records with utime, vehicle_speed and yaw_rate "
                         f"({type(e).__name__}: {e})") from None
    if utime.size == 0 or np.any(np.diff(utime) <= 0):
        raise ValueError(f"{path}: the records' utime must be non-empty and strictly increasing")
    return {"utime": utime, "speed": speed, "yaw_rate": yaw_rate}
