"""Every baseline on one split of an exported benchmark, as per-frame ``T_front_rear`` predictions.

:func:`load_split` reads the tables once into :class:`SceneData` (one per scene: ground truth,
GNSS-IMU readings of both units, the tractor's wheel odometry (``gnss_imu.wheel_speed``), the rigid geometry
a baseline may know); :func:`run_baselines` runs the image-free baselines on it and returns ``{row name: (N, 4, 4)}``
in the split's frame order, ready for :func:`dcap_jax.metrics.pose_errors`::

    split = load_split("data/default", "test")
    preds = run_baselines(split, T_static)           # T_static from the train split
    errors = {name: metrics.pose_errors(T, split.T_front_rear) for name, T in preds.items()}

Geometry: the export has no table of hitch / kingpin positions or GNSS mounts, so
:func:`hitch_geometry` recovers them the way a workshop would measure a truck once, on the training
scenes only: the fifth-wheel pivot is the point fixed in both bodies (a least-squares fit over the
training frames of that trailer type), the camera mounts come from ``calibrated_sensor`` and ``trailer_pose``,
each GNSS antenna's mount is its mean position in its body frame (the 2 cm noise averages out). These are constants of
the truck, not per-frame ground truth.

Normalized-scale methods (VGGT, DUSt3R, COLMAP) enter through a file format,
:func:`load_normalized_poses`: an ``.npz`` with

* ``T_world_cam``  ``(M, 6, 4, 4)`` float: camera-to-world poses of the six cameras (CAMERA_NAMES
  order, OpenCV axes) in the method's own frame and scale; NaN rows = no reconstruction;
* ``scene``  ``(M,)`` str and ``frame_index`` ``(M,)`` int: which exported frame each row is.

:func:`align_normalized` applies the paper's per-frame metric-scale alignment to it.
"""

from __future__ import annotations

import dataclasses
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from dcap_jax import metrics
from dcap_jax.baselines import hitch, kalman, static, trailer_vo
from dcap_jax.baselines.trailer_vo import TrailerVOFit, camera_range, increment_std
from dcap_jax.stt4at import geometry as geo

log = logging.getLogger(__name__)

NUM_CAMS = 6
FRONT, BACK = 0, 3  # CAM_FRONT and CAM_BACK rows of the six cameras
GNSS_UNITS = ("tractor", "trailer")

STATIC = "Static Calibration"
KF = "GNSS-IMU (Kalman Filter)"
GNSS_HITCH = "GNSS-IMU + hitch constraint"
KINEMATICS = "Hitch kinematics (odometry)"
KINEMATICS_GNSS = "Hitch kinematics + GNSS bearing"
KINEMATICS_IDEAL = "Hitch kinematics (noise-free odometry)"
KINEMATICS_NO_GNSS = "Hitch kinematics (odometry, no GNSS)"
KINEMATICS_LEAD_IN = "Hitch kinematics over the lead-in (odometry, no GNSS)"
"""Row of :func:`lead_in_kinematics`: the GNSS-free kinematics started before the clip, on exports
with a CAN bus lead-in (``run_baselines`` adds it where every scene has one)."""
KINEMATICS_VO = "Hitch kinematics + trailer-camera yaw (vision, no GNSS)"
"""Row of :func:`trailer_vo_baseline`: it reads images, so it is not one of :data:`BASELINES`."""
BASELINES = (STATIC, KF, GNSS_HITCH, KINEMATICS, KINEMATICS_NO_GNSS, KINEMATICS_GNSS)
"""Row names of :func:`image_free_baselines`, in table order."""
TABLE_ROWS = (STATIC, KF, GNSS_HITCH, KINEMATICS, KINEMATICS_NO_GNSS, KINEMATICS_IDEAL, KINEMATICS_GNSS)
"""Row names of :func:`run_baselines`: the baselines plus the noise-free odometry ablation."""


@dataclasses.dataclass(frozen=True)
class SceneData:
    """One scene of a split; T frames at a fixed rate ``dt``."""

    name: str
    trailer_type: str
    rows: np.ndarray  # (T,) global frame numbers in the export's FrameIndex
    dt: float  # s
    T_front_rear: np.ndarray  # (T, 4, 4) ground truth
    articulation: np.ndarray  # (T,) rad
    maneuver: np.ndarray  # (T,) object: maneuver name per frame
    speed: np.ndarray  # (T,) m/s, tractor wheel odometry as exported (noise and scale error)
    yaw_rate: np.ndarray  # (T,) rad/s, tractor gyro (bias and noise)
    speed_true: np.ndarray  # (T,) m/s, rear-axle speed from ego_pose (the noise-free ablation)
    yaw_rate_true: np.ndarray  # (T,) rad/s, yaw rate from ego_pose
    tractor: kalman.GnssImu | None
    trailer: kalman.GnssImu | None
    geometry: hitch.HitchGeometry
    num_cams: int
    # The tractor's odometry before the clip (the CAN bus lead-in), (L,) each; None where the export
    # has no CAN bus. L is 0 for a clip that starts at the rollout's first frame.
    lead_speed: np.ndarray | None = None  # m/s
    lead_yaw_rate: np.ndarray | None = None  # rad/s


@dataclasses.dataclass(frozen=True)
class Split:
    """The scenes of a split and the export's frame index; per-frame arrays over the N split frames."""

    root: str
    name: str
    scenes: tuple[SceneData, ...]
    index: object  # dcap_jax.stt4at.reader.FrameIndex

    @property
    def rows(self) -> np.ndarray:
        """(N,) global frame numbers, scenes in order."""
        return np.concatenate([s.rows for s in self.scenes])

    @property
    def T_front_rear(self) -> np.ndarray:
        """(N, 4, 4) ground truth."""
        return np.concatenate([s.T_front_rear for s in self.scenes])

    @property
    def articulation(self) -> np.ndarray:
        """(N,) rad."""
        return np.concatenate([s.articulation for s in self.scenes])

    @property
    def maneuver(self) -> np.ndarray:
        """(N,) maneuver names."""
        return np.concatenate([s.maneuver for s in self.scenes])

    @property
    def scene_name(self) -> np.ndarray:
        """(N,) scene name of every frame."""
        return np.concatenate([np.full(len(s.rows), s.name, dtype=object) for s in self.scenes])

    @property
    def frame_index(self) -> np.ndarray:
        """(N,) frame number within its scene."""
        return np.concatenate([np.arange(len(s.rows)) for s in self.scenes])


# ------------------------------------------------------------------------------------------------
# Reading the export


def _gnss_of(tables, sample_tokens: list[str]) -> dict[str, kalman.GnssImu | None]:
    """Both units' readings for the given samples; None for a unit with no record at some frame."""
    by = {(r["sample_token"], r["unit"]): r for r in tables["gnss_imu"]}
    out: dict[str, kalman.GnssImu | None] = {}
    for unit in GNSS_UNITS:
        recs = [by.get((tok, unit)) for tok in sample_tokens]
        if any(r is None or not {"position", "heading", "gyro"} <= set(r) for r in recs):
            out[unit] = None
            continue
        out[unit] = kalman.GnssImu(
            position=np.asarray([r["position"] for r in recs], np.float64),
            heading=np.asarray([r["heading"] for r in recs], np.float64),
            gyro=np.asarray([r["gyro"] for r in recs], np.float64),
        )
    return out


def fit_pivot(T_a_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point fixed in both frames of a jointed pair: ``T_a_b[f] @ p_b = p_a`` for every f.

    ``T_a_b (N, 4, 4)`` -> ``(p_a (3,), p_b (3,))`` by linear least squares on
    ``p_a - R_f p_b = t_f``. Directions the frames never rotate about stay at the minimum-norm
    solution (e.g. the height split between the two bodies when the joint only yaws and pitches
    a little); the relative pose they predict is still exact.
    """
    T_a_b = np.asarray(T_a_b, np.float64)
    if T_a_b.ndim != 3 or T_a_b.shape[1:] != (4, 4) or len(T_a_b) == 0:
        raise ValueError(f"fit_pivot needs (N, 4, 4) transforms, got {T_a_b.shape}")
    n = len(T_a_b)
    A = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -T_a_b[:, :3, :3]], axis=2).reshape(3 * n, 6)
    x, *_ = np.linalg.lstsq(A, T_a_b[:, :3, 3].reshape(3 * n), rcond=None)
    return x[:3], x[3:]


def _mount(T_world_body: np.ndarray, unit: kalman.GnssImu) -> np.ndarray:
    """A GNSS unit's mount in its body frame from its readings: mean body-frame antenna position
    and mean heading offset. ``-> (4, 4)``."""
    R = T_world_body[:, :3, :3]
    p = np.einsum("nji,nj->ni", R, np.asarray(unit.position) - T_world_body[:, :3, 3]).mean(0)
    yaw_body = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    off = np.asarray(unit.heading) - yaw_body
    yaw = float(np.arctan2(np.sin(off).mean(), np.cos(off).mean()))
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = p
    return T


def hitch_geometry(T_tractor_trailer: np.ndarray, T_tractor_front: np.ndarray, T_trailer_rear: np.ndarray,
                   T_tractor_gnss: np.ndarray, T_trailer_gnss: np.ndarray) -> hitch.HitchGeometry:
    """:class:`~dcap_jax.baselines.hitch.HitchGeometry` from measured rigid parts.

    ``T_tractor_trailer (N, 4, 4)``: trailer poses relative to the tractor over a drive with some
    articulation (the pivot is fitted with :func:`fit_pivot`); the four mounts ``(4, 4)``.
    """
    h, k = fit_pivot(T_tractor_trailer)
    as32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731 - the filters run in float32
    return hitch.HitchGeometry(hitch_in_tractor=as32(h), kingpin_in_trailer=as32(k),
                               T_tractor_front=as32(T_tractor_front), T_trailer_rear=as32(T_trailer_rear),
                               T_tractor_gnss=as32(T_tractor_gnss), T_trailer_gnss=as32(T_trailer_gnss))


def _read_export(root: str):
    """The export's frame index, tables and per-scene helpers shared by the readers below."""
    from dcap_jax.stt4at import reader

    index = reader.load_frame_index(root, check=False)
    tables = reader.load_tables(root, check=False)
    log_of = {r["token"]: r for r in tables["log"]}
    scene_recs = {r["name"]: r for r in tables["scene"]}
    samples = {r["token"]: r for r in tables["sample"]}

    def tokens_of(name: str) -> list[str]:
        tok, out = scene_recs[name]["first_sample_token"], []
        while tok:
            out.append(tok)
            tok = samples[tok]["next"]
        return out

    def trailer_type(name: str) -> str:
        return log_of[scene_recs[name]["log_token"]].get("trailer_type", "unknown")

    return index, tables, tokens_of, trailer_type


def _measure(index, tables, tokens_of, trailer_type, names,
             fit_names) -> tuple[dict[str, hitch.HitchGeometry], dict[str, tuple]]:
    """Truck constants per trailer type measured over the scenes ``fit_names``, and the raw poses of ``names``."""
    trailer_of = {r["sample_token"]: r for r in tables["trailer_pose"]}
    per_type: dict[str, dict[str, list]] = {}
    raw: dict[str, tuple] = {}
    for name in names:
        rows = np.flatnonzero(index.scene_index == index.scene_names.index(name))
        toks = tokens_of(name)
        T_g_tractor = index.T_global_tractor[rows]
        units = _gnss_of(tables, toks)
        raw[name] = (rows, toks, T_g_tractor, units)
        if name not in fit_names:
            continue
        T_g_trailer = _poses([trailer_of[t] for t in toks])
        T_tractor_trailer = np.linalg.solve(T_g_tractor, T_g_trailer)
        acc = per_type.setdefault(trailer_type(name),
                                  {"rel": [], "rear": [], "front": [], "gnss_tr": [], "gnss_tl": []})
        acc["rel"].append(T_tractor_trailer)
        acc["front"].append(index.T_tractor_cam[rows[0], FRONT])
        acc["rear"].append(np.linalg.solve(T_tractor_trailer[0], index.T_tractor_cam[rows[0], BACK]))
        if units["tractor"] is not None:
            acc["gnss_tr"].append(_mount(T_g_tractor, units["tractor"]))
        if units["trailer"] is not None:
            acc["gnss_tl"].append(_mount(T_g_trailer, units["trailer"]))
    geoms = {}
    for tt, acc in per_type.items():
        gnss_tr = np.mean(acc["gnss_tr"], 0) if acc["gnss_tr"] else np.eye(4)
        gnss_tl = np.mean(acc["gnss_tl"], 0) if acc["gnss_tl"] else np.eye(4)
        geoms[tt] = hitch_geometry(np.concatenate(acc["rel"]), acc["front"][0], acc["rear"][0], gnss_tr, gnss_tl)
    return geoms, raw


def workshop_geometry(root: str, split: str = "train") -> dict[str, hitch.HitchGeometry]:
    """``{trailer type: HitchGeometry}`` measured once on the scenes of ``split`` (for dCAP: 'train').

    The trailer types of a scene come from its log's ``trailer_type``; see :func:`scene_trailer_types`.
    """
    from dcap_jax import data

    index, tables, tokens_of, trailer_type = _read_export(root)
    names = data.split_scenes(root, split)
    if not names:
        raise ValueError(f"{root}: split {split!r} has no scenes to measure the truck on")
    return _measure(index, tables, tokens_of, trailer_type, names, set(names))[0]


def nearest_trailer_type(trailer_type: str, known) -> str:
    """The type of ``known`` whose nominal length is closest to ``trailer_type``'s: what stands in
    for a trailer type nothing was measured or calibrated on. Type names carry the length ("40ft")."""
    def feet(name: str) -> float:
        digits = "".join(ch for ch in name if ch.isdigit() or ch == ".")
        if not digits:
            raise ValueError(f"trailer type {name!r} carries no nominal length (like '48ft')")
        return float(digits)

    known = sorted(known)
    if not known:
        raise ValueError(f"no known trailer type to stand in for {trailer_type!r}")
    return trailer_type if trailer_type in known else min(known, key=lambda k: abs(feet(k) - feet(trailer_type)))


def scene_trailer_types(root: str) -> dict[str, str]:
    """``{scene name: trailer type}`` of every scene of the export."""
    index, _, _, trailer_type = _read_export(root)
    return {name: trailer_type(name) for name in index.scene_names}


def load_split(root: str, split: str = "val") -> Split:
    """Read ``split`` ('train', 'val', 'test', 'all') of the export at ``root`` into per-scene baseline inputs.

    The geometry of each trailer type is measured on the **training** scenes of that type only,
    whatever ``split`` is: like the static calibration, it is fitted, and nothing fitted may see
    the scenes it is scored on.
    """
    from dcap_jax import data

    index, tables, tokens_of, trailer_type = _read_export(root)
    wanted = data.split_scenes(root, split)
    if not wanted:
        raise ValueError(f"{root}: split {split!r} has no scenes")
    train_scenes = set(data.split_scenes(root, "train"))
    names = [n for n in index.scene_names if n in train_scenes or n in wanted]
    geoms, raw = _measure(index, tables, tokens_of, trailer_type, names, train_scenes)
    unseen = sorted({trailer_type(n) for n in wanted} - set(geoms))
    if unseen:
        raise ValueError(f"{root}: no training scene has trailer type(s) {unseen}: the baselines' truck geometry "
                         "is measured on training scenes only")

    from dcap_jax.stt4at import reader

    scenes = []
    wheel = _wheel_speed(tables)
    for name in wanted:
        rows, toks, T_g_tractor, units = raw[name]
        dt = float(np.median(np.diff(index.timestamp[rows]))) * 1e-6 if len(rows) > 1 else 0.1
        # The truth the noise-free ablation reads: the rear axle moves along the tractor's x axis.
        speed_true = index.prev_ego_motion[rows, 0] / dt
        speed_true[0] = speed_true[1] if len(rows) > 1 else 0.0
        yaw_rate_true = np.gradient(np.unwrap(np.asarray(geo.yaw_of(T_g_tractor[:, :3, :3]))), dt) if len(rows) > 1 \
            else np.zeros(len(rows))
        measured = [wheel.get(t) for t in toks]
        if any(v is None for v in measured):
            log.warning("scene %s: no wheel_speed in gnss_imu (an export older than generator v4); the odometry "
                        "baselines read the noise-free speed", name)
            speed = speed_true
        else:
            speed = np.asarray(measured, np.float64)
        tractor = units["tractor"]
        yaw_rate = np.asarray(tractor.gyro)[:, 2] if tractor is not None else yaw_rate_true
        can = reader.can_bus_odometry(root, name)
        before = None if can is None else can["utime"] < index.timestamp[rows[0]]
        scenes.append(SceneData(
            name=name, trailer_type=trailer_type(name), rows=rows, dt=dt,
            T_front_rear=index.T_front_rear[rows], articulation=index.articulation[rows],
            maneuver=np.asarray(index.maneuver_names, dtype=object)[index.maneuver[rows]],
            speed=speed, yaw_rate=yaw_rate, speed_true=speed_true, yaw_rate_true=yaw_rate_true,
            tractor=units["tractor"], trailer=units["trailer"],
            geometry=geoms[trailer_type(name)], num_cams=int(index.image_paths.shape[1]),
            lead_speed=None if can is None else can["speed"][before],
            lead_yaw_rate=None if can is None else can["yaw_rate"][before],
        ))
    return Split(root=root, name=split, scenes=tuple(scenes), index=index)


def _wheel_speed(tables) -> dict[str, float]:
    """sample token -> the tractor's exported wheel speed (m/s), where the gnss_imu record has one."""
    return {r["sample_token"]: float(r["wheel_speed"]) for r in tables["gnss_imu"]
            if r["unit"] == "tractor" and "wheel_speed" in r}


def _pose(rec: dict) -> np.ndarray:
    return _poses([rec])[0]


def _poses(recs: list[dict]) -> np.ndarray:
    """``(N, 4, 4)`` float64 of pose records (rotation, translation), in one call: one eager call
    per record cost 3 ms on the CPU and more on an accelerator, 5,760 of them per export."""
    with jax.enable_x64(True), jax.default_device(jax.devices("cpu")[0]):
        return np.asarray(geo.se3_from_quat(jnp.asarray([r["rotation"] for r in recs], jnp.float64),
                                            jnp.asarray([r["translation"] for r in recs], jnp.float64)))


def static_per_trailer_type(train: Split, trailer_types=()) -> dict[str, np.ndarray]:
    """Single-shot static calibration of each trailer type (of ``trailer_types`` only, when given)
    from the straightest train frame."""
    out = {}
    kept = [s.trailer_type for s in train.scenes if not trailer_types or s.trailer_type in trailer_types]
    for tt in dict.fromkeys(kept):
        sc = [s for s in train.scenes if s.trailer_type == tt]
        out[tt] = static.static_calibration(np.concatenate([s.T_front_rear for s in sc]),
                                            np.concatenate([s.articulation for s in sc]))
    return out


# ------------------------------------------------------------------------------------------------
# Baselines


def require_sensors(scene: SceneData, need_gnss: bool = False, need_cams: int = 0) -> None:
    """Raise a ValueError naming what ``scene`` lacks for a baseline."""
    if need_gnss:
        missing = [u for u in GNSS_UNITS if getattr(scene, u) is None]
        if missing:
            raise ValueError(f"scene {scene.name}: no GNSS-IMU readings of the {' and '.join(missing)} unit(s); "
                             "the GNSS baselines need both units")
    if need_cams and scene.num_cams < need_cams:
        raise ValueError(f"scene {scene.name} has {scene.num_cams} camera(s); this baseline needs all {need_cams}")
    if len(scene.rows) < 2:
        raise ValueError(f"scene {scene.name} has {len(scene.rows)} frame(s); the filters need at least 2")


def _units32(scene: SceneData) -> tuple[kalman.GnssImu, kalman.GnssImu]:
    # Shift to the scene's first antenna position: float32 keeps millimetres near the origin only.
    origin = np.asarray(scene.tractor.position[0])
    def cast(u):
        return kalman.GnssImu(position=jnp.asarray(np.asarray(u.position) - origin, jnp.float32),
                              heading=jnp.asarray(u.heading, jnp.float32), gyro=jnp.asarray(u.gyro, jnp.float32))
    return cast(scene.tractor), cast(scene.trailer)


def hitch_bearing_articulation(tractor: kalman.GnssImu, trailer: kalman.GnssImu, geom: hitch.HitchGeometry,
                               noise: kalman.KFNoise = kalman.KFNoise()) -> tuple[jax.Array, jax.Array]:
    """Raw articulation measurements from the two GNSS units: ``(beta (T,), std (T,))``.

    The tractor heading is its unit's (mount-corrected) heading; the trailer yaw is the bearing of
    the trailer antenna seen from the hitch point placed by the tractor antenna. The tractor's
    2 deg heading noise dominates the std; the kinematic filter smooths it. Pure jnp: vmaps.
    """
    yaw_tr = tractor.heading - geo.yaw_of(geom.T_tractor_gnss[:3, :3])
    c, s = jnp.cos(yaw_tr), jnp.sin(yaw_tr)
    lever = geom.hitch_in_tractor[:2] - geom.T_tractor_gnss[:2, 3]
    hitch_xy = tractor.position[:, :2] + jnp.stack([c * lever[0] - s * lever[1], s * lever[0] + c * lever[1]], -1)
    d = trailer.position[:, :2] - hitch_xy
    ant = geom.T_trailer_gnss[:2, 3] - geom.kingpin_in_trailer[:2]
    yaw_tl = jnp.arctan2(d[:, 1], d[:, 0]) - jnp.arctan2(ant[1], ant[0])
    baseline = jnp.maximum(jnp.linalg.norm(d, axis=-1), 1.0)
    std = jnp.sqrt(noise.gnss_heading**2 + 2.0 * (noise.gnss_pos / baseline) ** 2)
    return geo.wrap_angle(yaw_tr - yaw_tl), std


def image_free_baselines(tractor: kalman.GnssImu, trailer: kalman.GnssImu, geom: hitch.HitchGeometry,
                         speed: jax.Array, yaw_rate: jax.Array, T_static: jax.Array, dt: float = 0.1,
                         speed_true: jax.Array | None = None, yaw_rate_true: jax.Array | None = None,
                         start_shrink: float | jax.Array = 0.0) -> dict[str, jax.Array]:
    """Every baseline that needs no image, on one sequence: ``{row name: T_front_rear (T, 4, 4)}``.

    ``speed (T,)`` and ``yaw_rate (T,)`` are the tractor's measured odometry (wheel speed with its
    noise and scale error, biased gyro), ``T_static (4, 4)`` the static calibration. With
    ``speed_true`` and ``yaw_rate_true (T,)`` the noise-free ablation row ``KINEMATICS_IDEAL`` is
    added (same start, the odometry's errors removed). ``KINEMATICS_NO_GNSS`` is the same
    odometry with no GNSS at all, as a vision-only calibrator has it: it starts at
    ``start_shrink`` times the steady state of the first odometry sample
    (:func:`hitch.steady_state_start`; :func:`fit_start_shrink` on the training split; 0: from
    zero). Pure: jit it with ``dt`` static, vmap it over sequences (see experiments/sweep.py).
    """
    beta_meas, std = hitch_bearing_articulation(tractor, trailer, geom)
    # Odometry alone cannot know the articulation at the start: it starts from the first GNSS fix.
    beta_kin = hitch.hitch_kinematics(speed, yaw_rate, geom, dt=dt, beta0=beta_meas[0])
    beta_corr = hitch.hitch_kinematics_corrected(speed, yaw_rate, beta_meas, std, geom, dt=dt)
    beta_start = hitch.steady_state_start(speed[0], yaw_rate[0], geom, start_shrink)
    beta_free = hitch.hitch_kinematics(speed, yaw_rate, geom, dt=dt, beta0=beta_start)
    out = {
        STATIC: jnp.broadcast_to(T_static, (speed.shape[0], 4, 4)),
        KF: kalman.gnss_imu_kf(tractor, trailer, geom, dt=dt),
        GNSS_HITCH: kalman.gnss_hitch_estimator(tractor, trailer, geom, dt=dt),
        KINEMATICS: hitch.front_rear_from_articulation(beta_kin, geom),
        KINEMATICS_NO_GNSS: hitch.front_rear_from_articulation(beta_free, geom),
        KINEMATICS_GNSS: hitch.front_rear_from_articulation(beta_corr, geom),
    }
    if speed_true is not None and yaw_rate_true is not None:
        beta_ideal = hitch.hitch_kinematics(speed_true, yaw_rate_true, geom, dt=dt, beta0=beta_meas[0])
        out[KINEMATICS_IDEAL] = hitch.front_rear_from_articulation(beta_ideal, geom)
    return out


image_free_baselines_jit = jax.jit(image_free_baselines, static_argnames="dt")


def fit_start_shrink(train: Split) -> float:
    """:func:`hitch.fit_start_shrink` over the scenes of ``train`` (a training split): their first
    odometry sample's steady-state articulation against their true start."""
    ss = [float(hitch.steady_state_articulation(jnp.float32(s.speed[0]), jnp.float32(s.yaw_rate[0]), s.geometry))
          for s in train.scenes]
    return hitch.fit_start_shrink(np.asarray(ss), np.asarray([s.articulation[0] for s in train.scenes]))


def scene_baselines(scene: SceneData, T_static: np.ndarray, start_shrink: float = 0.0) -> dict[str, np.ndarray]:
    """:func:`image_free_baselines` on one exported scene (float64 numpy out)."""
    require_sensors(scene, need_gnss=True)
    tractor, trailer = _units32(scene)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    out = image_free_baselines_jit(tractor, trailer, scene.geometry, f32(scene.speed), f32(scene.yaw_rate),
                                   f32(T_static), dt=scene.dt, speed_true=f32(scene.speed_true),
                                   yaw_rate_true=f32(scene.yaw_rate_true), start_shrink=f32(start_shrink))
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def run_baselines(split: Split, T_static: dict[str, np.ndarray] | np.ndarray,
                  start_shrink: float = 0.0) -> dict[str, np.ndarray]:
    """:func:`scene_baselines` over every scene, concatenated: ``{row name (TABLE_ROWS): (N, 4, 4)}``,
    and :data:`KINEMATICS_LEAD_IN` where every scene has a CAN bus lead-in.

    ``T_static``: one ``(4, 4)`` or ``{trailer type: (4, 4)}`` (:func:`static_per_trailer_type`);
    ``start_shrink``: the GNSS-free rows' start (:func:`fit_start_shrink` on the training split).
    """
    per_scene = []
    lead = all(has_lead_in(s) for s in split.scenes)
    for s in split.scenes:
        Ts = T_static if isinstance(T_static, np.ndarray) else T_static.get(s.trailer_type)
        if Ts is None:
            raise ValueError(f"no static calibration for trailer type {s.trailer_type!r} (scene {s.name})")
        out = scene_baselines(s, Ts, start_shrink)
        if lead:
            out[KINEMATICS_LEAD_IN] = np.asarray(hitch.front_rear_from_articulation(
                jnp.asarray(lead_in_kinematics(s, start_shrink), jnp.float32), s.geometry), np.float64)
        per_scene.append(out)
    rows = TABLE_ROWS + ((KINEMATICS_LEAD_IN,) if lead else ())
    return {k: np.concatenate([p[k] for p in per_scene]) for k in rows}


def has_lead_in(s: SceneData) -> bool:
    """Whether the scene's export holds its odometry before the clip (a CAN bus lead-in)."""
    return s.lead_speed is not None and s.lead_yaw_rate is not None


def _require_lead_in(s: SceneData) -> None:
    if not has_lead_in(s):
        raise ValueError(f"scene {s.name}: the export has no CAN bus lead-in (can_bus/{s.name}_vehicle_monitor.json); "
                         "regenerate it with the current generator")


def lead_in_kinematics(s: SceneData, start_shrink: float) -> np.ndarray:
    """``(T,)`` rad: the GNSS-free hitch kinematics over the clip from the start its CAN bus lead-in
    gives (:func:`hitch.lead_in_start`, the lead-in's own start at ``start_shrink`` times the steady
    state). Vision-free and GNSS-free: the odometry a truck's bus has held since it set off.
    Raises ValueError for a scene without a lead-in."""
    _require_lead_in(s)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    v = f32(np.concatenate([s.lead_speed, s.speed[:1]]))
    w = f32(np.concatenate([s.lead_yaw_rate, s.yaw_rate[:1]]))
    beta0 = _lead_in_start_jit(v, w, s.geometry, f32(start_shrink), dt=s.dt)
    return np.asarray(_kinematics_jit(f32(s.speed), f32(s.yaw_rate), s.geometry, dt=s.dt, beta0=beta0), np.float64)


# ------------------------------------------------------------------------------------------------
# Normalized-scale methods (VGGT, DUSt3R, COLMAP)


def save_normalized_poses(path: str, T_world_cam: np.ndarray, scene: np.ndarray, frame_index: np.ndarray) -> None:
    """Write the normalized-pose file format (see the module docstring); temp file then rename."""
    T_world_cam = np.asarray(T_world_cam, np.float64)
    _check_normalized(T_world_cam, np.asarray(scene), np.asarray(frame_index), path)
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, T_world_cam=T_world_cam, scene=np.asarray(scene, dtype=str),
             frame_index=np.asarray(frame_index, np.int64))
    os.replace(tmp, path)


def _check_normalized(T, scene, frame_index, what) -> None:
    if T.ndim != 4 or T.shape[1:] != (NUM_CAMS, 4, 4):
        raise ValueError(f"{what}: T_world_cam must be (M, {NUM_CAMS}, 4, 4), got {T.shape}")
    if scene.shape != (T.shape[0],) or frame_index.shape != (T.shape[0],):
        raise ValueError(f"{what}: scene and frame_index must be ({T.shape[0]},), "
                         f"got {scene.shape} and {frame_index.shape}")


def load_normalized_poses(path: str) -> dict[str, np.ndarray]:
    """Read a normalized-pose ``.npz`` -> ``{"T_world_cam" (M, 6, 4, 4), "scene" (M,), "frame_index" (M,)}``."""
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("T_world_cam", "scene", "frame_index") if k not in z]
        if missing:
            raise ValueError(f"{path}: normalized-pose file lacks {missing} (see dcap_jax.baselines.runner)")
        out = {"T_world_cam": z["T_world_cam"].astype(np.float64), "scene": z["scene"].astype(str),
               "frame_index": z["frame_index"].astype(np.int64)}
    _check_normalized(out["T_world_cam"], out["scene"], out["frame_index"], path)
    return out


def align_normalized(poses: dict[str, np.ndarray], split: Split,
                     min_norm_sq: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """The appendix's per-frame metric-scale alignment of a normalized-scale method on ``split``.

    Frames absent from ``poses``, with NaN poses, or whose rear-camera baseline is below
    ``min_norm_sq`` are invalid. Returns ``(T_front_rear (N, 4, 4), valid (N,) bool)``; invalid
    rows hold the identity (exclude them with ``metrics.summarize(..., valid=valid)``).
    """
    key = {(str(s), int(f)): i for i, (s, f) in enumerate(zip(poses["scene"], poses["frame_index"]))}
    names, frames = split.scene_name, split.frame_index
    N = len(names)
    T_front_cams = np.broadcast_to(np.eye(4), (N, 3, 4, 4)).copy()
    have = np.zeros(N, bool)
    for n, (s, f) in enumerate(zip(names, frames)):
        i = key.get((str(s), int(f)))
        if i is None:
            continue
        Tw = poses["T_world_cam"][i]
        if not np.all(np.isfinite(Tw[[FRONT, 3, 4, 5]])):
            continue
        T_front_cams[n] = np.linalg.solve(Tw[FRONT], Tw[3:6])
        have[n] = True
    aligned, _, ok = metrics.scale_align(T_front_cams, split.T_front_rear, rear_index=0, min_norm_sq=min_norm_sq)
    valid = have & ok
    T_out = np.where(valid[:, None, None], aligned[:, 0], np.eye(4))
    return T_out, valid


# ------------------------------------------------------------------------------------------------
# Vision without learning: the trailer's cameras' yaw increments pin the clip's start articulation


SPREAD_FLOORS = np.geomspace(5e-5, 2e-3, 41)  # rad per frame
SPREAD_GAINS = np.linspace(0.0, 1.5, 31)


def fit_increment_noise(residuals: np.ndarray, ranges: np.ndarray, huber: float = 3.0) -> tuple[float, float]:
    """``(floor, gain)`` of :func:`increment_std` maximizing the likelihood of the training residuals
    ``(N,)`` (measured increments about those of the true start) under the start fit's Huber loss
    (``huber`` in units of the std, as :func:`hitch.start_from_trailer_yaw`), on a grid; ``ranges
    (N,)`` the cameras' range at each."""
    r, g = np.abs(np.asarray(residuals, np.float64)), np.asarray(ranges, np.float64)
    sig = np.sqrt(SPREAD_FLOORS[:, None, None] ** 2 + (SPREAD_GAINS[None, :, None] * g[None, None]) ** 2)
    z = r[None, None] / sig
    nll = np.log(sig).sum(-1) + np.where(z <= huber, 0.5 * z**2, huber * (z - 0.5 * huber)).sum(-1)
    i, j = np.unravel_index(np.argmin(nll), nll.shape)
    return float(SPREAD_FLOORS[i]), float(SPREAD_GAINS[j])


def trailer_camera_mounts(root: str, split: str = "train") -> dict[str, np.ndarray]:
    """``{trailer type: T_trailer_cam (3, 4, 4)}``: the mount of each trailer camera
    (``rig.TRAILER_CAMS`` order) in the trailer frame (origin the trailer axle's centre on the
    ground), measured on the first frame of the first scene of ``split`` of that type, as a
    workshop measures the mounts once."""
    from dcap_jax import data
    from dcap_jax.stt4at import rig

    index, tables, tokens_of, trailer_type = _read_export(root)
    trailer_of = {r["sample_token"]: r for r in tables["trailer_pose"]}
    out: dict[str, np.ndarray] = {}
    for name in data.split_scenes(root, split):
        tt = trailer_type(name)
        if tt in out:
            continue
        row = int(np.flatnonzero(index.scene_index == index.scene_names.index(name))[0])
        T_tractor_trailer = np.linalg.solve(index.T_global_tractor[row], _pose(trailer_of[tokens_of(name)[0]]))
        out[tt] = np.stack([np.linalg.solve(T_tractor_trailer, index.T_tractor_cam[row, c]) for c in rig.TRAILER_CAMS])
    if not out:
        raise ValueError(f"{root}: split {split!r} has no scenes to measure the trailer cameras on")
    return out


def axle_travel_along(s: SceneData, beta: np.ndarray) -> np.ndarray:
    """``(T - 1,)`` m the trailer axle covers from each frame to the next along the articulation
    ``beta (T,)`` (:func:`hitch.trailer_axle_speed` from the odometry, trapezoidal)."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    v2 = np.asarray(hitch.trailer_axle_speed(f32(beta), f32(s.speed), f32(s.yaw_rate), s.geometry), np.float64)
    return 0.5 * (v2[:-1] + v2[1:]) * s.dt


def trailer_axle_travel(s: SceneData, start_shrink: float) -> np.ndarray:
    """``(T - 1,)`` m the trailer axle covers from each frame to the next, from the odometry alone:
    :func:`hitch.trailer_axle_speed` along the articulation of the GNSS-free kinematics (started at
    ``start_shrink`` times the steady state, :func:`fit_start_shrink`), trapezoidal. On a U-turn the
    axle covers half the tractor's distance or less; the error of that articulation (tenths of a
    radian at worst) moves the travel by its sine."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    v, w = f32(s.speed), f32(s.yaw_rate)
    beta = _kinematics_jit(v, w, s.geometry, dt=s.dt,
                           beta0=hitch.steady_state_start(v[0], w[0], s.geometry, f32(start_shrink)))
    return axle_travel_along(s, np.asarray(beta))


def trailer_vo_increments(split: Split, mounts: dict[str, np.ndarray], cfg=None,
                          cache: str | None = None, start_shrink: float = 0.0,
                          travel_along: tuple[str, dict[str, np.ndarray]] | None = None) -> dict[str, np.ndarray]:
    """``{scene: (3, T - 1)}``: each trailer camera's yaw increments (:mod:`trailer_vo`) per scene.

    ``mounts``: :func:`trailer_camera_mounts` of the training split (the nearest trailer type
    stands in for one it lacks). The travel between frames that the "nonholonomic" method needs is
    :func:`trailer_axle_travel` with ``start_shrink``. ``cache``: an ``.npz`` that keeps the
    increments between runs (a few seconds of OpenCV per scene): scenes it holds, written with the
    same ``cfg``, are read back, the others measured, and the file rewritten with all of them
    (temporary file, then rename). ``travel_along``: ``(label, {scene: (T,)})``, the travel taken
    along that articulation instead (:func:`axle_travel_along`; ``label`` names it in the cache key).
    """
    from dcap_jax.stt4at import rig

    cfg = cfg or trailer_vo.VOConfig()
    # The share to 6 decimals: its last digits differ between XLA backends (the steady states it is
    # fitted on come from jax), and a GPU process must find a cache a CPU process wrote.
    key = repr(cfg) + (f", travel start_shrink={start_shrink:.6f}" if cfg.method == "nonholonomic" else "")
    if travel_along is not None and cfg.method == "nonholonomic":
        key += f", travel along {travel_along[0]}"
    have: dict[str, np.ndarray] = {}
    if cache and os.path.isfile(cache):
        with np.load(cache, allow_pickle=False) as z:
            if str(z["config"]) == key:
                have = {k: z[k] for k in z.files if k != "config"}
    out = {}
    todo = [s.name for s in split.scenes if s.name not in have]
    bar = tqdm(total=len(todo), desc=f"trailer-camera yaw, {split.name}", unit="scene", disable=not todo)
    for s in split.scenes:
        if s.name in have:
            out[s.name] = have[s.name]
            continue
        cams = list(rig.TRAILER_CAMS)
        T_mount = mounts.get(s.trailer_type)
        if T_mount is None:
            T_mount = mounts[nearest_trailer_type(s.trailer_type, mounts)]
        # Only the wheel constraint reads the travel (a hitch-kinematics run per scene).
        travel = None if cfg.method != "nonholonomic" else (
            trailer_axle_travel(s, start_shrink) if travel_along is None
            else axle_travel_along(s, travel_along[1][s.name]))
        out[s.name] = trailer_vo.scene_camera_increments(split.index.image_paths[s.rows][:, cams],
                                                         split.index.K[s.rows[0]][cams], T_mount, cfg, travel=travel)
        bar.update()
    bar.close()
    if cache and set(out) - set(have):
        os.makedirs(os.path.dirname(os.path.abspath(cache)), exist_ok=True)
        tmp = f"{cache}.tmp.npz"
        np.savez(tmp, config=np.asarray(key), **{**have, **out})
        os.replace(tmp, cache)
    return out


def true_trailer_yaw_increments(split: Split, scene: SceneData) -> np.ndarray:
    """The trailer's true yaw change from each frame of ``scene`` to the next, ``(T - 1,)`` rad:
    the export's tractor yaw minus the articulation, differenced (what the trailer cameras'
    increments measure; no odometry in it)."""
    T_g = split.index.T_global_tractor[scene.rows]
    return np.diff(np.unwrap(np.arctan2(T_g[:, 1, 0], T_g[:, 0, 0])) - np.asarray(scene.articulation))


_vo_jit = jax.jit(hitch.start_from_trailer_yaw, static_argnames=("dt", "grid"))
_kinematics_jit = jax.jit(hitch.hitch_kinematics, static_argnames="dt")
_lead_in_start_jit = jax.jit(hitch.lead_in_start, static_argnames="dt")


def _vo_inputs(s: SceneData, per_camera: np.ndarray, combined: np.ndarray | None = None):
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    dyaw = trailer_vo.trailer_yaw_increments(per_camera) if combined is None else combined
    return f32(s.speed), f32(s.yaw_rate), f32(dyaw)


MIN_PRIOR_STD = 0.01  # rad
MIN_MEAS_STD = 1e-4  # rad per frame


def fit_trailer_vo(train: Split, increments: dict[str, np.ndarray],
                   combined: dict[str, np.ndarray] | None = None) -> TrailerVOFit:
    """:class:`TrailerVOFit` from the training clips: the least-squares start share
    (:func:`fit_start_shrink`), the RMS of the true starts about it, a robust spread (1.4826 x the
    median absolute deviation) of the measured increments about those of the true start, each at
    least :data:`MIN_PRIOR_STD` / :data:`MIN_MEAS_STD`, and the per-frame noise model of
    :func:`increment_std` (:func:`fit_increment_noise` on the same residuals). On data/default
    (2026-12-24): 0.69 mrad; floor 0.46 mrad, gain 0.5 on the cameras' range, which took val from
    0.102 to 0.093 m (paired bootstrap over its 13 clips -0.009 m, 90 % interval [-0.018, -0.001]).
    ``combined``: ``{scene: (T - 1,)}`` the trailer's increments where another rule than the
    cameras' median gives them (:func:`trailer_vo.rig_nonholonomic_yaw`); the spread stays the
    cameras' range.
    """
    shrink = fit_start_shrink(train)
    prior_res, meas_res, ranges = [], [], []
    for s in train.scenes:
        v, w, dyaw = _vo_inputs(s, increments[s.name], None if combined is None else combined[s.name])
        prior_res.append(s.articulation[0] - float(hitch.steady_state_start(v[0], w[0], s.geometry, shrink)))
        beta = _kinematics_jit(v, w, s.geometry, dt=s.dt, beta0=jnp.float32(s.articulation[0]))
        meas_res.append(np.asarray(dyaw - hitch.trailer_yaw_change(w, beta, s.dt)))
        ranges.append(camera_range(increments[s.name]))
    r = np.concatenate(meas_res)
    ok = np.isfinite(r)
    r, ranges = r[ok], np.concatenate(ranges)[ok]
    if not len(r):
        raise ValueError(f"{train.root}: no trailer-camera yaw increment was measured on the training split")
    meas_std = float(1.4826 * np.median(np.abs(r - np.median(r))))
    # Floors: training clips whose starts the prior predicts exactly (or whose increments match the
    # model exactly) would otherwise make the prior, or the cameras, count infinitely.
    floor, gain = fit_increment_noise(r, ranges)
    return TrailerVOFit(shrink=shrink, prior_std=max(float(np.sqrt(np.mean(np.square(prior_res)))), MIN_PRIOR_STD),
                        meas_std=max(meas_std, MIN_MEAS_STD), spread_floor=max(floor, MIN_MEAS_STD), spread_gain=gain)


TRAILER_VO_CACHE = "runs/trailer_vo"
"""Where :func:`trailer_vo_articulation` and ``experiments.pose_table --trailer-vo`` keep the increments."""


TRAVELS = ("kinematics", "cue")
"""Where :func:`measure_trailer_vo` takes the trailer axle's travel between frames from."""


def measure_trailer_vo(train: Split, others: tuple[Split, ...] = (), cache: str = TRAILER_VO_CACHE, cfg=None,
                       travel: str = "kinematics") -> tuple[dict[str, np.ndarray], TrailerVOFit]:
    """The trailer cameras' increments of the scenes of ``train`` (a training split) and ``others``
    (:func:`trailer_vo_increments` with ``cfg``, kept under ``cache`` as ``<export
    name>_<split>.npz``, the export being each split's own, with ``_<method>`` appended for another
    method than the default's), and the :class:`TrailerVOFit` of ``train``: what
    :func:`trailer_vo_baseline` needs. ``others`` may come from other exports than ``train`` (a
    faulted copy's val split, its mounts measured on the clean training split).

    ``travel``: ``"kinematics"`` takes the axle's travel along the GNSS-free kinematics from the
    fitted share of the steady state (:func:`trailer_axle_travel`); ``"cue"`` measures every
    increment again with the travel along the articulation that the first measurement's cue gives
    (:func:`trailer_vo_baseline`'s, online, so causal) and fits anew on those (files ``..._cue.npz``).
    Why: where a clip starts deep in a turn the kinematics from the steady state put the trailer
    nearly straight, so its axle seems to cover the tractor's distance; on a U-turn of the Town02
    val split that overstated the travel by 40 % and the yaw by 23 % (5.7 mrad RMS against 1.3 with
    the true travel). Chosen on four val splits (``docs/results.md``, ``trailer_vo_travel_val``).
    """
    if travel not in TRAVELS:
        raise ValueError(f"measure_trailer_vo: travel must be one of {TRAVELS}, got {travel!r}")
    mounts = trailer_camera_mounts(train.root, "train")
    shrink = fit_start_shrink(train)
    # Each method its own file: one file rewritten by turns would be measured again every time.
    tag = "" if cfg is None or cfg == trailer_vo.VOConfig() else f"_{cfg.method}" + (
        "" if cfg.above_horizon_px is None else f"_sky{cfg.above_horizon_px:g}")

    def cache_file(sp: Split, suffix: str = "") -> str:
        # Named after the split's own export: a faulted copy's images (a blacked-out camera) must
        # never be read from the clean export's cache, which holds the same scene names.
        return os.path.join(cache, f"{os.path.basename(os.path.abspath(sp.root))}_{sp.name}{tag}{suffix}.npz")

    increments: dict[str, np.ndarray] = {}
    for sp in (train, *others):
        increments.update(trailer_vo_increments(sp, mounts, cfg, cache=cache_file(sp), start_shrink=shrink))
    fit = fit_trailer_vo(train, increments)
    if travel == "kinematics":
        return increments, fit
    # The first measurement's cue, fitted on the training split; its fit is in the key, since the
    # articulation the travel follows depends on it.
    # Rounded: the last digits differ between XLA backends, as with the start share above.
    along = (f"the cue of shrink={fit.shrink:.6f} prior_std={fit.prior_std:.6f} meas_std={fit.meas_std:.4e} "
             f"floor={fit.spread_floor:.4e} gain={fit.spread_gain:.4f}",
             {s.name: _trailer_vo_beta(s, increments[s.name], fit) for sp in (train, *others) for s in sp.scenes})
    again: dict[str, np.ndarray] = {}
    for sp in (train, *others):
        again.update(trailer_vo_increments(sp, mounts, cfg, cache=cache_file(sp, "_cue"), start_shrink=shrink,
                                           travel_along=along))
    return again, fit_trailer_vo(train, again)


def trailer_vo_articulation(root: str, cache: str = TRAILER_VO_CACHE, travel: str = "kinematics"
                            ) -> dict[str, np.ndarray]:
    """``{scene: (T,)}``: the online articulation of :func:`trailer_vo_baseline` for every scene of
    the export at ``root`` (train, val and test), fitted on its training split
    (:func:`measure_trailer_vo`). Kept per process while neither the export's splits nor a cache
    file of it changes: ``make train`` builds four sources of one export (train, val and the two
    evaluations), about 15 s of fitting each on 2 cores. ``travel``: :func:`measure_trailer_vo`'s."""
    key = (os.path.abspath(root), os.path.abspath(cache), travel)
    held = _ARTICULATIONS.get(key)
    if held is None or held[0] != _vo_stamp(root, cache):
        from dcap_jax import data

        # Per clip a scan of a few dozen tiny steps over 3,001 candidate starts: on a GPU backend its
        # launches and per-length compiles took 260-360 s a call (one H200, 2026-12-24), on the CPU 18 s.
        with jax.default_device(jax.devices("cpu")[0]):
            train = load_split(root, "train")
            others = tuple(load_split(root, s) for s in ("val", "test") if data.split_scenes(root, s))
            increments, fit = measure_trailer_vo(train, others, cache, travel=travel)
            beta = {s.name: _trailer_vo_beta(s, increments[s.name], fit) for sp in (train, *others) for s in sp.scenes}
        held = _ARTICULATIONS[key] = (_vo_stamp(root, cache), beta)
    return {name: b.copy() for name, b in held[1].items()}


_ARTICULATIONS: dict[tuple[str, str, str], tuple[tuple, dict[str, np.ndarray]]] = {}


def lead_in_before(s: SceneData, start_shrink: float) -> float:
    """rad: the articulation at the lead-in's last record, one frame before the clip's first (the
    prior :func:`dcap_jax.baselines.fusion.fuse` steps frame 0 from, its ``beta_start``); for a clip
    without a lead-in, the steady-state start of its first sample, as the filter's cold prior."""
    _require_lead_in(s)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    if len(s.lead_speed) == 0:
        return float(hitch.steady_state_start(f32(s.speed[0]), f32(s.yaw_rate[0]), s.geometry, f32(start_shrink)))
    return float(_lead_in_start_jit(f32(s.lead_speed), f32(s.lead_yaw_rate), s.geometry, f32(start_shrink), dt=s.dt))


def lead_in_articulation(root: str) -> dict[str, np.ndarray]:
    """``{scene: (T,)}``: :func:`lead_in_kinematics` of every scene of the export at ``root`` (train,
    val and test), its lead-in's start at the training split's :func:`fit_start_shrink`. Raises
    ValueError, naming the file, for an export without a CAN bus lead-in. Kept per process while
    neither the export's splits nor its CAN bus files change, as :func:`trailer_vo_articulation`:
    ``make train`` builds four sources of one export and evaluates twice, 14-24 s a call on 2 cores
    (reading the three splits), so all but the first are free."""
    from dcap_jax import data
    from dcap_jax.stt4at import schema

    key = os.path.abspath(root)
    stamp = _articulation_stamp(root, os.path.join(root, schema.CAN_BUS_DIR))
    held = _LEAD_IN.get(key)
    if held is None or held[0] != stamp:
        with jax.default_device(jax.devices("cpu")[0]):
            train = load_split(root, "train")
            others = tuple(load_split(root, s) for s in ("val", "test") if data.split_scenes(root, s))
            shrink = fit_start_shrink(train)
            beta = {s.name: lead_in_kinematics(s, shrink) for sp in (train, *others) for s in sp.scenes}
        held = _LEAD_IN[key] = (stamp, beta)
    return {name: b.copy() for name, b in held[1].items()}


_LEAD_IN: dict[str, tuple[tuple, dict[str, np.ndarray]]] = {}


def _articulation_stamp(root: str, folder: str, prefix: str = "") -> tuple:
    """What an articulation kept per process reads that may change: the export's splits file and the
    files of ``folder`` whose names start with ``prefix`` (name, size, modification time): the
    increments' cache files of :func:`trailer_vo_articulation`, the CAN bus files of
    :func:`lead_in_articulation`."""
    from dcap_jax.stt4at import reader

    files = [os.path.join(root, reader.find_version(root), "splits.json")]
    if os.path.isdir(folder):
        files += sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.startswith(prefix))
    return tuple((f, st.st_size, st.st_mtime_ns) for f in files for st in (os.stat(f),))


def _vo_stamp(root: str, cache: str) -> tuple:
    return _articulation_stamp(root, cache, os.path.basename(os.path.abspath(root)) + "_")


def trailer_yaw_cue(root: str, trailer_type: str, cache: str = TRAILER_VO_CACHE, K: np.ndarray | None = None
                    ) -> trailer_vo.TrailerYawCue:
    """The online :class:`~dcap_jax.baselines.trailer_vo.TrailerYawCue` of :func:`trailer_vo_articulation`
    for a truck of ``trailer_type`` (the nearest known type stands in for one training lacks): its
    mounts, geometry and :class:`TrailerVOFit` from the training split of the export at ``root``
    (its increments read from, or measured into, ``cache``); ``K (3, 3, 3)`` the trailer cameras'
    intrinsics (default: the export's, on its first frame)."""
    from dcap_jax.stt4at import rig

    train = load_split(root, "train")
    _, fit = measure_trailer_vo(train, (), cache)
    mounts = trailer_camera_mounts(root, "train")
    geoms = {s.trailer_type: s.geometry for s in train.scenes}
    known = trailer_type if trailer_type in mounts else nearest_trailer_type(trailer_type, mounts)
    K = train.index.K[0][list(rig.TRAILER_CAMS)] if K is None else K
    return trailer_vo.TrailerYawCue(K, mounts[known], geoms[known], fit, dt=train.scenes[0].dt)


def lead_in_cue(root: str, trailer_type: str) -> hitch.OdometryCue:
    """The online :class:`~dcap_jax.baselines.hitch.OdometryCue` of :func:`lead_in_articulation` for
    a truck of ``trailer_type`` (the nearest known type stands in for one training lacks): its
    geometry and start shrink from the training split of the export at ``root``."""
    train = load_split(root, "train")
    geoms = {s.trailer_type: s.geometry for s in train.scenes}
    known = trailer_type if trailer_type in geoms else nearest_trailer_type(trailer_type, geoms)
    return hitch.OdometryCue(geoms[known], fit_start_shrink(train), dt=train.scenes[0].dt)


def _trailer_vo_beta(s: SceneData, per_camera: np.ndarray, fit: TrailerVOFit,
                     combined: np.ndarray | None = None) -> np.ndarray:
    v, w, dyaw = _vo_inputs(s, per_camera, combined)
    prior = hitch.steady_state_start(v[0], w[0], s.geometry, fit.shrink)
    beta, _ = _vo_jit(v, w, dyaw, s.geometry, prior, jnp.float32(fit.prior_std),
                      jnp.asarray(increment_std(per_camera, fit), jnp.float32), dt=s.dt)
    return np.asarray(beta, np.float64)


def trailer_vo_baseline(split: Split, increments: dict[str, np.ndarray], fit: TrailerVOFit) -> np.ndarray:
    """``KINEMATICS_VO`` on every scene of ``split``: ``(N, 4, 4)`` in the split's frame order.

    GNSS-free: the hitch model integrated from the odometry, online from the start that best
    explains the trailer cameras' yaw increments so far (:func:`hitch.start_from_trailer_yaw`,
    the prior and noise of ``fit`` from the training clips).
    """
    return np.concatenate([np.asarray(hitch.front_rear_from_articulation(
        jnp.asarray(_trailer_vo_beta(s, increments[s.name], fit), jnp.float32), s.geometry), np.float64)
        for s in split.scenes])
