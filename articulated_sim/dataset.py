"""The benchmark generator (STT4AT-sim): MJX rollouts, procedural towns, agents, sensors -> nuScenes format.

CLI::

    python -m articulated_sim.dataset --out data/default                   # make train's preset (48 scenes, 224x128)
    python -m articulated_sim.dataset --preset mini --out data/mini        # 18 short scenes, 112x64 (tests)
    python -m articulated_sim.dataset --preset paper --out data/stt4at     # the paper's 87 scenes at 1600x900
    python -m articulated_sim.dataset --preset mini --out data/m2 --scenes 4 --width 224 --height 128 --workers 2
    python -m articulated_sim.dataset --out data/default_dense --dense    # + depth/class/instance (make pretrain)
    python -m articulated_sim.dataset --rig mirror --out data/default_mirror  # 8 cameras: + 2 mirror cameras
    python -m articulated_sim.dataset --out data/default_ar --randomize-appearance  # training towns repainted
    python -m articulated_sim.dataset --out data/default_ar50 --randomize-appearance 0.5  # half of them
    python -m articulated_sim.dataset --out data/default_colours --randomize-appearance --keep-textures  # make train's
    python -m articulated_sim.dataset --out data/default_colours_sv --randomize-appearance --keep-textures --repaint-val
    python -m articulated_sim.dataset stats data/mini                      # stats.md + stats.png

Pipeline: the scenarios of every scene are sampled up front with the paper's maneuver shares
(:func:`scenarios.sample_scenarios`); rollouts run batched per trailer type in this process
(``vmap`` over scenarios, ``lax.scan`` over frames); each scene is then handed to one of
``--workers`` spawned processes, which lays out its agents on the lanes of its town (built here
around the maneuver's path), cuts the exported clip of ``frames`` frames around the maneuver,
renders the rig's camera images (six, or eight with ``--rig mirror``; batched over frames and
cameras), a LiDAR sweep and two GNSS-IMU units and the tractor's wheel odometry per frame, and
writes it with :mod:`articulated_sim.nuscenes.export`.

Splits (``splits.json``): every scene of ``test_towns`` towns (drawn from the seed) is the test
split, towns train and val never see; the rest gets the paper's random 8:2 sequence split, or
(``split="stratified"``: the default and mini presets) one stratified by maneuver and turn
direction, so that training sees every maneuver both ways (docs/dataset.md).

Determinism and resume: every random draw derives from ``seed`` and the scene index, rollouts
always run in the same fixed chunks, and every worker compiles the same fixed shapes, so the same
configuration gives the same bytes whatever the worker count, and a run interrupted at any point
and started again produces the same bytes. Finished scenes are skipped; a half-written scene lives
in a temporary folder and is redone; until ``finalize`` the folder holds ``.incomplete`` and every
reader refuses it.

LiDAR: :mod:`articulated_sim.lidar` (the paper's -20..+20 deg vertical field of view, 200 m range,
2 cm range noise) with ``lidar_channels`` x ``lidar_azimuths`` beams per sweep, ray-cast against the
same geoms the cameras see.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import json
import logging
import math
import multiprocessing
import os
import sys
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from articulated_sim import agents, gnss, lidar, raster, render, rollout, scenarios, towns, truck, types
from articulated_sim.nuscenes import export
from dcap_jax.stt4at import reader

log = logging.getLogger(__name__)

GENERATOR_VERSION = 5  # bump when the output of a config changes: old folders then refuse to resume
MAP_RESOLUTION = export.MAP_RESOLUTION
TURNING = tuple(m for m in scenarios.MANEUVERS if m != "straight")
RENDERERS = ("mujoco", "jit")  # camera backends: articulated_sim.raster (MuJoCo's OpenGL), render (jit ray caster)


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """What to generate. ``frames`` is the total number of exported (annotated) frames, spread evenly
    over the scenes; each scene simulates ``duration`` seconds and exports a clip around its maneuver.

    ``maneuver_plan`` (empty: the paper's frame shares, shuffled) fixes scene i's maneuver to
    ``maneuver_plan[i % len(maneuver_plan)]``, ``direction_plan`` (empty: drawn) its turn direction
    (+1 left, -1 right) to ``direction_plan[i % len(direction_plan)]``. ``split`` is ``"random"``
    (the paper's 8:2 sequence split) or ``"stratified"`` (by maneuver and direction: every such
    stratum with two or more scenes lands in train and in val, a single scene in train).
    """

    scenes: int = 87
    frames: int = 4533
    duration: float = 20.0
    width: int = 224
    height: int = 128
    towns: tuple[str, ...] = towns.TOWN_NAMES
    trailer_types: tuple[str, ...] = truck.TRAILER_TYPE_NAMES
    seed: int = 0
    num_vehicles: int = 10
    num_pedestrians: int = 6
    num_cyclists: int = 2
    lidar_channels: int = 32
    lidar_azimuths: int = 360
    jpeg_quality: int = 92
    version: str = "v1.0-trainval"
    rollout_chunk: int = 8  # scenarios per batched rollout call (fixed: part of determinism)
    maneuver_plan: tuple[str, ...] = ()
    direction_plan: tuple[int, ...] = ()
    split: str = "random"
    renderer: str = "mujoco"
    test_towns: int = 2  # towns held out for the test split (their scenes are test, never train/val)
    dense: bool = False  # also write per-pixel depth, class and instance (samples/<scene>/dense.npz)
    rig: str = "paper"  # camera layout (dcap_jax.stt4at.rig.RIGS): the paper's six, or "mirror" (eight)
    # The share of the train-split scenes whose town is repainted (towns.randomize_appearance;
    # repainted_scenes); val and test scenes keep their town's look, byte for byte the export without it.
    randomize_appearance: float = 0.0
    repaint_textures: bool = True  # False: repainted surfaces keep their textures, only colours are drawn
    # A stress validation split: every val scene's town repainted, textures drawn too (plain roads and
    # ground among them), whatever the training repaint. What a look no training town has does to a
    # method is then chosen on val, not found on test; train and test bytes stay those without it.
    repaint_val: bool = False

    def validate(self) -> None:
        if not isinstance(self.scenes, int) or self.scenes < 1:
            raise ValueError(f"scenes must be a positive int, got {self.scenes!r}")
        if not isinstance(self.frames, int) or self.frames < 3 * self.scenes:
            raise ValueError(f"frames={self.frames} must be at least 3 per scene ({self.scenes} scenes)")
        if self.frames / self.scenes > self.duration * types.FRAME_RATE_HZ:
            raise ValueError(f"{self.frames} frames over {self.scenes} scenes do not fit in {self.duration} s scenes")
        bad = [t for t in self.towns if t not in towns.TOWN_NAMES]
        if bad or not self.towns:
            raise ValueError(f"unknown towns {bad}; choose from {towns.TOWN_NAMES}")
        bad = [t for t in self.trailer_types if t not in truck.TRAILER_TYPE_NAMES]
        if bad or not self.trailer_types:
            raise ValueError(f"unknown trailer types {bad}; choose from {truck.TRAILER_TYPE_NAMES}")
        truck.TruckConfig(camera=self.camera_config()).validate()
        agents.AgentConfig(self.num_vehicles, self.num_pedestrians, self.num_cyclists).validate()
        if self.lidar_channels < 1 or self.lidar_azimuths < 1:
            raise ValueError("lidar_channels and lidar_azimuths must be >= 1")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if not self.version.startswith("v1.0-"):
            raise ValueError(f"version must look like v1.0-<name>, got {self.version!r}")
        if not 0 <= self.seed < 2**31:
            raise ValueError(f"seed must be in [0, 2**31), got {self.seed}")
        bad = [m for m in self.maneuver_plan if m not in scenarios.MANEUVERS]
        if bad:
            raise ValueError(f"unknown maneuvers {bad} in maneuver_plan; choose from {scenarios.MANEUVERS}")
        if set(self.direction_plan) - {-1, 1}:
            raise ValueError(f"direction_plan holds +1 (left) or -1 (right), got {self.direction_plan}")
        if self.split not in ("random", "stratified"):
            raise ValueError(f"split must be 'random' or 'stratified', got {self.split!r}")
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {self.renderer!r}")
        if not 0.0 <= self.randomize_appearance <= 1.0:
            raise ValueError(f"randomize_appearance is a share of the training scenes in [0, 1], "
                             f"got {self.randomize_appearance!r}")
        if not self.repaint_textures and not self.randomize_appearance:
            raise ValueError("repaint_textures=False (--keep-textures) only applies with randomize_appearance > 0")
        if not (isinstance(self.test_towns, int) and 0 <= self.test_towns < len(set(self.towns))):
            raise ValueError(f"test_towns={self.test_towns!r} must hold out fewer than the {len(set(self.towns))} "
                             "towns (0: no test split)")

    def camera_config(self):
        return dataclasses.replace(truck.TruckConfig().camera, width=self.width, height=self.height, rig=self.rig)

    def frames_per_scene(self) -> list[int]:
        base, extra = divmod(self.frames, self.scenes)
        return [base + (1 if i < extra else 0) for i in range(self.scenes)]


DEFAULT_RESOLUTION = (224, 128)
"""(width, height) of the ``default`` preset's images: the one place to change it (e.g. to the
model's 112 x 64)."""

PRESETS: dict[str, DatasetConfig] = {
    # The paper's scale: 87 scenes, 8 towns, 4,533 annotated 10 Hz frames (52-53 per scene), its
    # 1600 x 900 cameras. A GPU (or the rasterizer) job, not a 2-core CPU one.
    "paper": DatasetConfig(width=1600, height=900),
    # make train on a 2-core CPU: the paper's protocol at a CPU-sized resolution. The paper's
    # maneuver shares (scenarios.FRAME_SHARES) over 84 scenes of 24 frames (2,016 annotated
    # frames; so many scenes that the rarest maneuvers, U-turn and roundabout, get 2-3 each), all
    # three trailer types (round robin), all eight towns, turns alternating left and right. Two
    # towns are the test split (every maneuver of 2+ scenes has one there, _town_plan); val is a
    # split of the rest stratified by maneuver and direction. LiDAR thinned to 16 x 180 beams.
    "default": DatasetConfig(scenes=84, frames=2016, width=DEFAULT_RESOLUTION[0], height=DEFAULT_RESOLUTION[1],
                             lidar_channels=16, lidar_azimuths=180, direction_plan=(1, -1), split="stratified"),
    # For tests and a quick look (<= 2 min on 2 cores): four scenes of each high-articulation
    # maneuver (right, left, right, left), 4 frames each, 112 x 64, one trailer type. Per maneuver
    # the first (right-hand) scene lies in a test town; of the other three the stratified split puts
    # the second left-hand one into val, so train sees every maneuver both ways.
    "mini": DatasetConfig(scenes=24, frames=96, width=112, height=64, trailer_types=("53ft",),
                          num_vehicles=6, num_pedestrians=3, num_cyclists=1, lidar_channels=16,
                          lidar_azimuths=180, version="v1.0-mini",
                          maneuver_plan=("u_turn", "roundabout", "single_turn", "turn_sequence", "long_curve",
                                         "lane_change"),
                          direction_plan=(-1,) * 6 + (1,) * 6, split="stratified"),
}


def scene_name(i: int) -> str:
    return f"scene-{i:04d}"


def _scene_keys(seed: int, i: int) -> dict[str, jax.Array]:
    k = jax.random.fold_in(jax.random.key(seed), i + 1)
    names = ("rollout", "town", "agents", "gnss", "lidar")
    return dict(zip(names, jax.random.split(k, len(names))))


def _clip_start(scenario: scenarios.Scenario, length: int) -> int:
    """First exported frame: the clip is centered on the maneuver's curved span."""
    s = np.asarray(scenario.frame_s)
    lo, hi = np.asarray(scenario.span)
    active = np.flatnonzero((s >= lo) & (s <= hi))
    T = s.shape[0]
    center = int(active[len(active) // 2]) if active.size else T // 2
    return int(np.clip(center - length // 2, 0, T - length))


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


RENDER_FRAMES = 4  # frames per render call: a fixed batch shape, compiled once for every scene


def _render_clip(static: types.Geoms, dyn: types.Geoms, T_world_cam: np.ndarray, K: np.ndarray, width: int,
                 height: int, renderer: str = "mujoco") -> dict[str, np.ndarray]:
    """``rgb (T, S, H, W, 3)`` uint8, ``depth``, ``seg`` and ``instance`` ``(T, S, H, W)`` of a clip
    (the contract of :func:`render.render`; jit: in fixed-size frame chunks)."""
    if renderer == "mujoco":
        return raster.render_clip(static, dyn, T_world_cam, K, width, height)
    T = T_world_cam.shape[0]
    chunks: dict[str, list[np.ndarray]] = {k: [] for k in ("rgb", "depth", "seg", "instance")}
    for f0 in range(0, T, RENDER_FRAMES):
        frames = np.minimum(np.arange(f0, f0 + RENDER_FRAMES), T - 1)
        geoms = render.concat_geoms(
            jax.tree.map(lambda x: np.broadcast_to(x, (RENDER_FRAMES,) + x.shape), static),
            jax.tree.map(lambda x: x[frames], dyn),
        )
        out = render.render(geoms, jnp.asarray(T_world_cam[frames], jnp.float32), jnp.asarray(K, jnp.float32),
                            width, height)
        n = min(RENDER_FRAMES, T - f0)
        for k, v in chunks.items():
            v.append(np.asarray(out[k])[:n])
    return {k: np.concatenate(v) for k, v in chunks.items()}


def _lidar_sweeps(static: types.Geoms, dyn: types.Geoms, T_world_tractor: np.ndarray, config: lidar.LidarConfig,
                  key: jax.Array) -> list[np.ndarray]:
    """One sweep per frame (``lidar.lidar_scan``), the valid points ``(N, 5)`` in the LIDAR_TOP frame."""
    out = []
    for f, k in enumerate(jax.random.split(key, T_world_tractor.shape[0])):
        geoms_f = render.concat_geoms(static, jax.tree.map(lambda x: x[f], dyn))
        scan = lidar.lidar_scan(T_world_tractor[f], k, config, geoms=geoms_f)
        out.append(np.asarray(scan.points)[np.asarray(scan.valid)])
    return out


def _visibility(instance: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray, tracks: agents.AgentTracks,
                keep: np.ndarray) -> np.ndarray:
    """nuScenes visibility level (1..4) per frame and kept agent: the fraction of 27 points spread
    through the box that land, in some camera, on a pixel showing that agent. ``-> (T, A_kept)``."""
    g = (np.arange(3) - 1) * 0.4
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)  # in units of the box size
    center = np.asarray(tracks.center)[:, keep]
    yaw = np.asarray(tracks.yaw)[:, keep]
    size = np.asarray(tracks.size)[keep][:, [1, 0, 2]]  # box x = length
    inst = np.asarray(tracks.instance)[keep]
    T, A = yaw.shape
    H, W = instance.shape[-2:]
    c, s = np.cos(yaw), np.sin(yaw)
    local = grid[None, None] * size[None, :, None]  # (1, A, 27, 3)
    world = np.stack([c[..., None] * local[..., 0] - s[..., None] * local[..., 1],
                      s[..., None] * local[..., 0] + c[..., None] * local[..., 1],
                      np.broadcast_to(local[..., 2], (T, A, 27))], -1) + center[:, :, None]
    seen = np.zeros((T, A, 27), bool)
    for cam in range(T_world_cam.shape[1]):
        T_cw = np.linalg.inv(T_world_cam[:, cam])
        pc = np.einsum("tij,tapj->tapi", T_cw[:, :3, :3], world) + T_cw[:, None, None, :3, 3]
        z = pc[..., 2]
        uv = np.einsum("ij,tapj->tapi", K[cam], pc)
        u = np.floor(uv[..., 0] / np.maximum(z, 1e-6)).astype(np.int64)
        v = np.floor(uv[..., 1] / np.maximum(z, 1e-6)).astype(np.int64)
        ok = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        tt = np.broadcast_to(np.arange(T)[:, None, None], u.shape)
        pix = instance[tt, cam, np.clip(v, 0, H - 1), np.clip(u, 0, W - 1)]
        seen |= ok & (pix == inst[None, :, None])
    frac = seen.mean(-1)
    return np.digitize(frac, [0.4, 0.6, 0.8]) + 1


def _box_poses(tracks: agents.AgentTracks, keep: np.ndarray) -> np.ndarray:
    """World poses (T, A_kept, 4, 4) of the kept agents' boxes (yaw only: agents drive on the ground)."""
    yaw = np.asarray(tracks.yaw, np.float64)[:, keep]
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.zeros(yaw.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
    T[..., 2, 2] = T[..., 3, 3] = 1.0
    T[..., :3, 3] = np.asarray(tracks.center, np.float64)[:, keep]
    return T


GEOM_TYPES = (types.GeomType.PLANE, types.GeomType.SPHERE, types.GeomType.CAPSULE, types.GeomType.ELLIPSOID,
              types.GeomType.BOX)


def type_slots(town_list: Sequence[towns.Town]) -> dict[int, int]:
    """Per geom type, the most visible geoms any of the towns has: the fixed slot layout."""
    slots = {}
    for ty in GEOM_TYPES:
        slots[ty] = max(int(np.sum((np.asarray(t.geoms.type) == ty) & (np.asarray(t.geoms.rgba)[:, 3] > 0)))
                        for t in town_list)
    return slots


def pack_static(geoms: types.Geoms, slots: dict[int, int]) -> types.Geoms:
    """The visible geoms of a town regrouped into fixed per-type slots (padding: invisible, zero size).

    Every town then has the same ``type`` array, so one compiled renderer serves every scene (the
    renderer specializes on the geom-type layout, and an accelerator grid on the town's extent).
    """
    g = jax.tree.map(np.asarray, geoms)
    parts = []
    for ty in GEOM_TYPES:
        idx = np.flatnonzero((g.type == ty) & (g.rgba[:, 3] > 0))
        if idx.size > slots[ty]:
            raise ValueError(f"town has {idx.size} geoms of type {ty}, more than its {slots[ty]} slots")
        pad = slots[ty] - idx.size
        sel = jax.tree.map(lambda x: x[idx], g)
        filler = types.Geoms(
            type=np.full(pad, ty, np.int32), size=np.zeros((pad, 3), np.float32),
            pos=np.tile(np.array([0.0, 0.0, -1000.0], np.float32), (pad, 1)),
            mat=np.tile(np.eye(3, dtype=np.float32), (pad, 1, 1)),
            rgba=np.zeros((pad, 4), np.float32), seg=np.zeros(pad, np.int32), instance=np.full(pad, -1, np.int32),
            texture=np.zeros(pad, np.int32),
        )
        parts += [sel, filler]
    return render.concat_geoms(*parts)


@functools.lru_cache(maxsize=4)
def _model(trailer_type: str, width: int, height: int, rig: str = "paper") -> truck.TruckModel:
    cam = dataclasses.replace(truck.TruckConfig().camera, width=width, height=height, rig=rig)
    return truck.make_model(truck.TruckConfig(trailer_type=trailer_type, camera=cam))


def _plan(cfg: DatasetConfig) -> tuple[scenarios.Scenario, list[str], list[str], list[int]]:
    """Scenarios, towns, trailer types and clip lengths of every scene (deterministic in the config)."""
    plan = cfg.maneuver_plan
    names = [plan[i % len(plan)] for i in range(cfg.scenes)] if plan else None
    dirs = cfg.direction_plan
    directions = [dirs[i % len(dirs)] for i in range(cfg.scenes)] if dirs else None
    sc = scenarios.sample_scenarios(jax.random.fold_in(jax.random.key(cfg.seed), 0), cfg.scenes, duration=cfg.duration,
                                    names=names, directions=directions)
    town_of = _town_plan(cfg, np.asarray(sc.maneuver).tolist())
    trailer_of = [cfg.trailer_types[i % len(cfg.trailer_types)] for i in range(cfg.scenes)]
    return sc, town_of, trailer_of, cfg.frames_per_scene()


def _town_plan(cfg: DatasetConfig, maneuver: list[int]) -> list[str]:
    """The town of every scene. Without test towns: round robin. With them, per maneuver: its
    scenes go round a cycle of the towns in which the test towns are spread out, starting at a
    test town (a maneuver's lone scene starts at a train town), so a maneuver of two or more scenes
    has one in the test towns and the others in towns train and val see."""
    if cfg.test_towns == 0:
        return [cfg.towns[i % len(cfg.towns)] for i in range(cfg.scenes)]
    held = test_towns(cfg)
    rest = [t for t in sorted(set(cfg.towns)) if t not in held]
    every = len(rest) // len(held)  # train towns after each test town
    cycle = [t for k, h in enumerate(held) for t in [h] + rest[k * every : (k + 1) * every]] + rest[len(held) * every:]
    town_of = [""] * cfg.scenes
    for j, m in enumerate(sorted(set(maneuver))):
        idx = [i for i in range(cfg.scenes) if maneuver[i] == m]
        start = cycle.index(held[j % len(held)]) + (1 if len(idx) == 1 else 0)
        for k, i in enumerate(idx):
            town_of[i] = cycle[(start + k) % len(cycle)]
    return town_of


def test_towns(cfg: DatasetConfig) -> tuple[str, ...]:
    """The ``cfg.test_towns`` towns whose scenes form the test split (drawn with ``cfg.seed``)."""
    return export.pick_test_towns(cfg.towns, cfg.test_towns, cfg.seed)


def _rollout_chunks(cfg: DatasetConfig, trailer_of: list[str]) -> list[tuple[str, list[int]]]:
    """Fixed chunks of scenes per trailer type: the batch a scene is simulated in never changes."""
    chunks = []
    for tt in cfg.trailer_types:
        idx = [i for i in range(cfg.scenes) if trailer_of[i] == tt]
        chunks += [(tt, idx[k : k + cfg.rollout_chunk]) for k in range(0, len(idx), cfg.rollout_chunk)]
    return chunks


class _Lock:
    """``<out>/.lock`` holding our pid: two generators writing one folder would redo each other's scenes."""

    def __init__(self, out: str):
        self.path = os.path.join(out, ".lock")

    def __enter__(self):
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            with open(self.path) as f:
                pid = int(f.read().strip() or 0)
            if pid and _alive(pid):
                raise ValueError(f"another generator (pid {pid}) is writing {os.path.dirname(self.path)}") from None
            os.remove(self.path)  # left by a run that was killed
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return self

    def __exit__(self, *exc):
        os.remove(self.path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def generate(cfg: DatasetConfig, out: str, progress: bool = True, workers: int | None = None,
             compile_cache: str | None = None) -> dict[str, int]:
    """Generate (or resume) the dataset at ``out``; returns the record counts per table.

    ``workers`` scene-writing processes (default: the CPU count); the output does not depend on it.
    ``compile_cache``: a JAX persistent compilation cache folder the workers share (optional: it
    saves their compile time on later runs, not on the first).
    """
    cfg.validate()
    workers = (os.cpu_count() or 1) if workers is None else workers
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    os.makedirs(out, exist_ok=True)
    with _Lock(out):
        return _generate(cfg, out, progress, workers, compile_cache)


def _numpy(tree):
    return jax.tree.map(np.asarray, tree)


def _worker_init(compile_cache: str | None) -> None:
    if compile_cache:
        jax.config.update("jax_compilation_cache_dir", compile_cache)
        # Every worker compiles the same programs: the short compiles are cached too, so a later
        # worker loads all of them (measured: the 1-vs-2-worker test 95.6 -> 83.3 s of CPU).
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _build_town(name: str, seed: int, i: int, scenario: scenarios.Scenario, repaint: bool = False,
                textures: bool = True) -> towns.Town:
    """Scene ``i``'s town around its maneuver's path (in a worker), NumPy leaves; with ``repaint``
    its look drawn afresh (:func:`towns.randomize_appearance` with ``textures``)."""
    key = _scene_keys(seed, i)["town"]
    town = _numpy(towns.build_town(name, key, scenarios.reference_path(scenario)))
    # A key of its own (not a new _scene_keys name, which would reshuffle every scene's draws).
    return towns.randomize_appearance(town, jax.random.fold_in(key, 0xA99E), textures) if repaint else town


def _strata(cfg: DatasetConfig, sc: scenarios.Scenario) -> dict[str, str] | None:
    """Scene name -> stratum (maneuver and turn direction) of a stratified split, else None."""
    if cfg.split != "stratified":
        return None
    return {scene_name(i): f"{scenarios.MANEUVERS[int(m)]}/{int(d):+d}"
            for i, (m, d) in enumerate(zip(np.asarray(sc.maneuver), np.asarray(sc.direction)))}


def planned_splits(cfg: DatasetConfig) -> dict[str, list[str]]:
    """The ``splits.json`` that generating ``cfg`` writes (split key -> scene names), known before
    any scene is rendered: it depends on the plan alone (towns, maneuvers, directions, seed)."""
    sc, town_of, _, _ = _plan(cfg)
    return _splits(cfg, sc, town_of)


def _splits(cfg: DatasetConfig, sc: scenarios.Scenario, town_of: list[str]) -> dict[str, list[str]]:
    return export.make_benchmark_splits({scene_name(i): t for i, t in enumerate(town_of)}, test_towns(cfg),
                                        cfg.seed, strata=_strata(cfg, sc))


def repainted_scenes(cfg: DatasetConfig, splits: dict[str, list[str]] | None = None) -> list[str]:
    """The train-split scenes whose towns ``cfg.randomize_appearance`` repaints: that share of them
    (rounded), drawn with the seed (sorted names). ``splits``: :func:`planned_splits`, if at hand."""
    train = sorted((splits or planned_splits(cfg))[export.SPLIT_KEYS["train"]])
    n = int(round(cfg.randomize_appearance * len(train)))
    return sorted(train[i] for i in np.random.default_rng([cfg.seed, 0xA99E]).permutation(len(train))[:n])


def repaint_plan(cfg: DatasetConfig, splits: dict[str, list[str]] | None = None) -> dict[str, bool]:
    """Scene -> whether its textures are drawn too, for every scene whose town is repainted: the
    training share of :func:`repainted_scenes` (``cfg.repaint_textures``) and, with
    ``cfg.repaint_val``, every val scene (textures always: the stress split). ``splits``:
    :func:`planned_splits`, if at hand."""
    splits = splits or planned_splits(cfg)
    plan = dict.fromkeys(repainted_scenes(cfg, splits), cfg.repaint_textures)
    if cfg.repaint_val:
        plan |= dict.fromkeys(splits[export.SPLIT_KEYS["val"]], True)
    return plan


def _collect(future: concurrent.futures.Future, i: int, bar) -> None:
    try:
        future.result()
    except Exception as e:
        raise RuntimeError(f"generating {scene_name(i)} failed: {e}") from e
    bar.update(1)


def _generate(cfg: DatasetConfig, out: str, progress: bool, workers: int, compile_cache: str | None) -> dict[str, int]:
    config_path = os.path.join(out, "generator_config.json")
    cfg_json = dataclasses.asdict(cfg) | {"generator_version": GENERATOR_VERSION}
    for flag in ("dense", "randomize_appearance", "repaint_val"):
        if not getattr(cfg, flag):
            # Recorded only when on: exports made before the flag existed keep resuming.
            del cfg_json[flag]
    if cfg.repaint_textures:
        del cfg_json["repaint_textures"]  # likewise, recorded only when off
    if os.path.isfile(config_path):
        with open(config_path) as f:
            # Folders written before the rig field existed hold the paper's rig.
            old = {"rig": "paper"} | json.load(f)
        if old != json.loads(json.dumps(cfg_json)):
            raise ValueError(f"{out} was generated with another configuration ({config_path}); use a new --out")
    else:
        tmp = config_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(cfg_json, f, indent=1)
        os.replace(tmp, config_path)

    export.mark_incomplete(out)  # readers refuse the folder until finalize
    sc, town_of, trailer_of, lengths = _plan(cfg)
    # A scene counts as done only with its map: both are needed by finalize.
    done = {n for n in export.complete_scenes(out) if os.path.isfile(os.path.join(out, "maps", n, "meta.json"))}
    todo = [i for i in range(cfg.scenes) if scene_name(i) not in done]
    log.info("%d of %d scenes to generate in %s with %d worker(s)", len(todo), cfg.scenes, out, workers)
    bar = tqdm(total=cfg.scenes, initial=cfg.scenes - len(todo), desc="scenes", unit="scene", disable=not progress,
               dynamic_ncols=True)
    # Physics stays here (rollouts are batched, one compile); towns, and each scene's agents, images,
    # LiDAR and files, are made by worker processes. Spawned, not forked: JAX is not fork-safe. A
    # scene depends only on its own inputs and keys, and every process compiles the same fixed
    # shapes, so the bytes do not depend on the number of workers.
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max(1, min(workers, len(todo))), mp_context=ctx,
                                                initializer=_worker_init, initargs=(compile_cache,)) as pool:
        pending: dict[concurrent.futures.Future, int] = {}
        try:
            # Every town is needed for the slot layout; the workers build them while the first
            # rollout compiles here.
            repaint = repaint_plan(cfg, _splits(cfg, sc, town_of))
            town_jobs = [pool.submit(_build_town, town_of[i], cfg.seed, i, _numpy(_take(sc, i)),
                                     scene_name(i) in repaint, repaint.get(scene_name(i), True))
                         for i in (range(cfg.scenes) if todo else ())]
            town_list, slots = None, None
            for tt, idx in _rollout_chunks(cfg, trailer_of):
                if not any(i in todo for i in idx):
                    continue
                # Pad to a full chunk so every chunk has the same batch shape (one compile, same numerics).
                padded = idx + [idx[-1]] * (cfg.rollout_chunk - len(idx))
                batch = jax.tree.map(lambda x: x[np.asarray(padded)], sc)
                keys = jnp.stack([_scene_keys(cfg.seed, i)["rollout"] for i in padded])
                model = _model(tt, cfg.width, cfg.height, cfg.rig)
                trajs = jax.device_get(rollout.rollout_batch(model, batch, keys))
                if town_list is None:
                    town_list = [f.result() for f in town_jobs]
                    slots = type_slots(town_list)
                for j, i in enumerate(idx):
                    if i in todo:
                        scenario = _numpy(_take(sc, i))
                        start, traj, truck_geoms, upto = _clip(model, scenario, _take(trajs, j), lengths[i])
                        task = (cfg, out, i, scenario, start, traj, truck_geoms, _numpy(model.rig), town_list[i],
                                slots, tt, upto)
                        pending[pool.submit(_write_one, *task)] = i
                for f in [f for f in pending if f.done()]:
                    _collect(f, pending.pop(f), bar)
            for f in concurrent.futures.as_completed(list(pending)):
                _collect(f, pending.pop(f), bar)
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    bar.close()
    manifest = {"maneuvers": list(scenarios.MANEUVERS), "generator": cfg_json, "towns": list(cfg.towns),
                "trailer_types": list(cfg.trailer_types)}
    return export.finalize(out, cfg.version, split_seed=cfg.seed, manifest=manifest, strata=_strata(cfg, sc),
                           test_towns=test_towns(cfg))


def _clip(model: truck.TruckModel, scenario: scenarios.Scenario, traj_full: types.Trajectory, length: int
          ) -> tuple[int, types.Trajectory, types.Geoms, types.Trajectory]:
    """The exported clip of a rollout: its first frame, the trajectory (time from 0), the truck's
    geoms over it, and the rollout from frame 0 to the clip's end (whose frames before the clip
    give the odometry's lead-in), NumPy. Here, not in the workers: the truck's kinematics compiles
    once per trailer type with the model as a constant, so doing it in one process saves every
    worker that compile."""
    start = _clip_start(scenario, length)
    traj = jax.tree.map(lambda x: x[start : start + length], traj_full)
    traj = traj.replace(time=traj.time - traj.time[0])
    upto = jax.tree.map(lambda x: x[: start + length], traj_full)
    return start, _numpy(traj), _numpy(truck.truck_geoms_batch(model, jnp.asarray(traj.qpos))), _numpy(upto)


def _write_one(cfg: DatasetConfig, out: str, i: int, scenario: scenarios.Scenario, start: int, traj: types.Trajectory,
               truck_geoms: types.Geoms, rig: types.CameraRig, town: towns.Town, slots: dict[int, int],
               trailer_type: str, upto: types.Trajectory) -> None:
    """Everything of scene ``i`` after physics: agents, images, LiDAR, GNSS-IMU, CAN bus, files (in
    a worker).

    ``traj`` is the exported clip (``start`` its first rollout frame), ``truck_geoms`` the truck
    over it, ``upto`` the rollout from frame 0 to the clip's end (:func:`_clip`), ``rig`` the
    trailer type's cameras."""
    agent_cfg = agents.AgentConfig(cfg.num_vehicles, cfg.num_pedestrians, cfg.num_cyclists)
    lidar_cfg = lidar.LidarConfig(channels=cfg.lidar_channels, azimuth_steps=cfg.lidar_azimuths)
    keys = _scene_keys(cfg.seed, i)
    length = int(np.shape(traj.time)[0])
    town_name = town.name
    smap = towns.rasterize_map(town, resolution=MAP_RESOLUTION)
    name = scene_name(i)
    export.write_town_map(out, export.TownMap(
        name=name, location=town_name, layers=smap.layer_dict(), origin=smap.origin,
        resolution=smap.resolution,
    ))
    tracks = agents.simulate_agents(town.lanes, traj, keys["agents"], agent_cfg)
    dyn = render.concat_geoms(truck_geoms, agents.agent_geoms(tracks))
    static = pack_static(town.geoms, slots)
    K = np.asarray(rig.K)
    frames = _render_clip(static, dyn, np.asarray(traj.T_world_cam), K, cfg.width, cfg.height, cfg.renderer)
    rgb, instance = frames["rgb"], frames["instance"]
    sweeps = _lidar_sweeps(static, dyn, np.asarray(traj.T_world_tractor, np.float32), lidar_cfg, keys["lidar"])
    g = gnss.simulate_gnss_imu(traj, keys["gnss"])
    readings = {unit: {f: np.asarray(getattr(getattr(g, unit), f)) for f in ("position", "heading", "gyro", "accel")}
                for unit in ("tractor", "trailer")}
    readings["tractor"]["wheel_speed"] = np.asarray(g.wheel_speed)  # the tractor's odometry, next to its gyro
    # Its own stream of the scene's GNSS key: the clip's readings stay those of a key without it.
    lead = gnss.simulate_lead_in(upto, start, g, jax.random.fold_in(keys["gnss"], 3))
    can_bus = {"time": np.concatenate([(np.arange(start) - start) / types.FRAME_RATE_HZ, np.asarray(traj.time)]),
               "wheel_speed": np.concatenate([np.asarray(lead.wheel_speed), np.asarray(g.wheel_speed)]),
               "gyro": np.concatenate([np.asarray(lead.gyro), np.asarray(g.tractor.gyro)]),
               "accel": np.concatenate([np.asarray(lead.accel), np.asarray(g.tractor.accel)])}
    keep = np.flatnonzero(np.asarray(tracks.valid))
    T = length
    agent_tracks = export.AgentTracks(
        category=tuple(agents.CATEGORIES[int(c)] for c in np.asarray(tracks.category)[keep]),
        size=np.asarray(tracks.size, np.float64)[keep],
        T_world_box=_box_poses(tracks, keep),
        present=np.ones((T, keep.size), bool),
        visibility=_visibility(instance, np.asarray(traj.T_world_cam, np.float64), K, tracks, keep),
    )
    scene = export.scene_from_trajectory(
        name=name, index=i, town=town_name, trailer_type=trailer_type, traj=traj, rig=rig, images=rgb,
        lidar=sweeps, T_tractor_lidar=np.asarray(lidar.lidar_mount(lidar_cfg), np.float64), gnss=readings,
        maneuver_names=scenarios.MANEUVERS,
        agents=agent_tracks, map_name=name, world_offset=np.array([-smap.origin[0], -smap.origin[1], 0.0]),
        description=f"{town_name}, {scenarios.MANEUVERS[int(scenario.maneuver)]}, {trailer_type} trailer, "
                    f"frames {start}-{start + length - 1} of the rollout",
        dense={k: frames[k] for k in export.DENSE_FIELDS} if cfg.dense else None, can_bus=can_bus,
    )
    export.write_scene(out, scene, jpeg_quality=cfg.jpeg_quality)


# ------------------------------------------------------------------------------------------------
# stats


def frame_stats(root: str) -> dict:
    """Frame counts per maneuver, straight vs turning, and the articulation angles of an export."""
    fi = reader.load_frame_index(root, check=False)
    names = fi.maneuver_names
    counts = {n: int(np.sum(fi.maneuver == k)) for k, n in enumerate(names)}
    turning = sum(v for k, v in counts.items() if k != "straight")
    return {"frames": len(fi), "scenes": len(fi.scene_names), "counts": counts, "turning": turning,
            "straight": counts.get("straight", 0), "articulation_deg": np.degrees(fi.articulation),
            "towns": sorted(set(fi.town.tolist()))}


def plan_stats(cfg: DatasetConfig, progress: bool = True) -> dict:
    """:func:`frame_stats` of a configuration without rendering anything: the planned scenes are
    simulated (physics only) and their exported clips counted. Shows what a full run would hold."""
    cfg.validate()
    sc, town_of, trailer_of, lengths = _plan(cfg)
    maneuver, art = [], []
    chunks = _rollout_chunks(cfg, trailer_of)
    for tt, idx in tqdm(chunks, desc="rollouts", disable=not progress, dynamic_ncols=True):
        padded = idx + [idx[-1]] * (cfg.rollout_chunk - len(idx))
        batch = jax.tree.map(lambda x: x[np.asarray(padded)], sc)
        keys = jnp.stack([_scene_keys(cfg.seed, i)["rollout"] for i in padded])
        trajs = jax.device_get(rollout.rollout_batch(_model(tt, cfg.width, cfg.height, cfg.rig), batch, keys))
        for j, i in enumerate(idx):
            start = _clip_start(_take(sc, i), lengths[i])
            art.append(np.asarray(trajs.articulation[j, start : start + lengths[i]]))
            maneuver.append(np.full(lengths[i], int(np.asarray(sc.maneuver)[i])))
    m = np.concatenate(maneuver)
    counts = {n: int(np.sum(m == k)) for k, n in enumerate(scenarios.MANEUVERS)}
    turning = sum(v for k, v in counts.items() if k != "straight")
    return {"frames": int(m.size), "scenes": cfg.scenes, "counts": counts, "turning": turning,
            "straight": counts["straight"], "articulation_deg": np.degrees(np.concatenate(art)),
            "towns": sorted(set(town_of))}


def write_stats(root: str | None, out_dir: str | None = None, st: dict | None = None,
                title: str | None = None) -> tuple[str, str]:
    """``stats.md`` (markdown table next to the paper's shares) and ``stats.png`` (like the paper's
    distribution figure, plus a histogram of articulation angles) of the export at ``root`` (or of
    precomputed stats ``st``, e.g. :func:`plan_stats`). Returns both paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = out_dir or root
    if out_dir is None:
        raise ValueError("write_stats needs a dataset root or an out_dir")
    os.makedirs(out_dir, exist_ok=True)
    st = st if st is not None else frame_stats(root)
    title = title or os.path.basename(os.path.normpath(root))
    n, turning = st["frames"], st["turning"]
    lines = [
        f"# Frame distribution of {title}", "",
        f"{st['scenes']} scenes in {len(st['towns'])} towns, {n} annotated frames at 10 Hz.", "",
        "| maneuver | frames | share of all | share of turning | paper (share of turning) |",
        "|---|---:|---:|---:|---:|",
    ]
    paper_turn = {k: v / scenarios.TURNING_SHARE for k, v in scenarios.FRAME_SHARES.items() if k != "straight"}
    for k, v in st["counts"].items():
        of_turn = "" if k == "straight" or not turning else f"{100 * v / turning:.1f} %"
        paper = (f"{100 * (1 - scenarios.TURNING_SHARE):.1f} % of all" if k == "straight"
                 else f"{100 * paper_turn.get(k, 0.0):.1f} %")
        lines.append(f"| {k} | {v} | {100 * v / max(n, 1):.1f} % | {of_turn} | {paper} |")
    lines += [f"| **turning** | {turning} | {100 * turning / max(n, 1):.1f} % | "
              f"| {100 * scenarios.TURNING_SHARE:.1f} % of all |", "",
              "The paper's Turn Sequence share (19.0 %) is split between turn_sequence and multi_turn (its "
              "low-articulation Multi-Turn scenario).", ""]
    art = np.abs(st["articulation_deg"])
    lines += [f"|articulation| (deg): median {np.median(art):.1f}, 95th percentile {np.percentile(art, 95):.1f}, "
              f"max {art.max():.1f}.", ""]
    md = os.path.join(out_dir, "stats.md")
    with open(md + ".tmp", "w") as f:
        f.write("\n".join(lines))
    os.replace(md + ".tmp", md)

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    axes[0].pie([st["straight"], turning], labels=["straight", "turning"], autopct="%1.1f%%",
                colors=["#9db4c0", "#e07a5f"], startangle=90)
    axes[0].set_title(f"All frames (n={n})")
    turn = {k: v for k, v in st["counts"].items() if k != "straight" and v > 0}
    if turn:
        axes[1].pie(list(turn.values()), labels=list(turn), autopct="%1.1f%%", startangle=90)
    axes[1].set_title(f"Turning frames (n={turning})")
    lim = max(10.0, 5.0 * math.ceil(float(np.max(np.abs(st["articulation_deg"]), initial=0.0)) / 5.0))
    axes[2].hist(st["articulation_deg"], bins=np.linspace(-lim, lim, 41), color="#3d5a80")
    axes[2].set_xlabel("articulation angle (deg)")
    axes[2].set_ylabel("frames")
    axes[2].set_title("Articulation")
    fig.tight_layout()
    png = os.path.join(out_dir, "stats.png")
    fig.savefig(png + ".tmp.png", dpi=110)
    plt.close(fig)
    os.replace(png + ".tmp.png", png)
    return md, png


# ------------------------------------------------------------------------------------------------
# CLI


def _config_from_args(args: argparse.Namespace) -> DatasetConfig:
    cfg = PRESETS[args.preset]
    over = {}
    for field in ("scenes", "frames", "width", "height", "seed", "duration", "renderer", "rig"):
        if getattr(args, field, None) is not None:
            over[field] = getattr(args, field)
    if args.scenes is not None and args.frames is None:
        over["frames"] = args.scenes * (cfg.frames // cfg.scenes)
    if args.towns:
        over["towns"] = tuple(args.towns.split(","))
        # Fewer towns than the preset's: keep at least one town for train and val.
        over["test_towns"] = min(cfg.test_towns, len(set(over["towns"])) - 1)
    if getattr(args, "test_towns", None) is not None:
        over["test_towns"] = args.test_towns
    if args.trailer_types:
        over["trailer_types"] = tuple(args.trailer_types.split(","))
    if getattr(args, "dense", False):
        over["dense"] = True
    if getattr(args, "randomize_appearance", None) is not None:
        over["randomize_appearance"] = args.randomize_appearance
    if getattr(args, "keep_textures", False):
        over["repaint_textures"] = False
    if getattr(args, "repaint_val", False):
        over["repaint_val"] = True
    return dataclasses.replace(cfg, **over)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if argv and argv[0] == "stats":
        p = argparse.ArgumentParser(prog="python -m articulated_sim.dataset stats")
        p.add_argument("root", nargs="?", help="an exported dataset")
        p.add_argument("--plan", choices=sorted(PRESETS), help="instead: simulate a preset's scenes (no rendering)")
        p.add_argument("--out", default=None, help="folder for stats.md / stats.png (default: the dataset root)")
        a = p.parse_args(argv[1:])
        if (a.root is None) == (a.plan is None):
            p.error("give a dataset root or --plan PRESET")
        if a.plan:
            md, png = write_stats(None, a.out or f"runs/stats_{a.plan}", st=plan_stats(PRESETS[a.plan]),
                                  title=f"the '{a.plan}' preset (planned, physics only)")
        else:
            md, png = write_stats(a.root, a.out)
        sys.stdout.write(open(md).read() + f"\nwrote {md} and {png}\n")
        return 0
    p = argparse.ArgumentParser(prog="python -m articulated_sim.dataset", description=__doc__.split("\n")[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="default")
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", type=int)
    p.add_argument("--frames", type=int, help="total annotated frames (default: the preset's per-scene count)")
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=float, help="simulated seconds per scene")
    p.add_argument("--renderer", choices=RENDERERS, help="camera backend (default mujoco: MuJoCo's rasterizer)")
    p.add_argument("--rig", choices=sorted(types.RIGS),
                   help="camera layout: paper (the paper's six, default) or mirror (plus two cab-mounted "
                        "mirror-replacement cameras looking back along the trailer; docs/dataset.md)")
    p.add_argument("--towns", help=f"comma-separated subset of {','.join(towns.TOWN_NAMES)}")
    p.add_argument("--trailer-types", dest="trailer_types",
                   help=f"comma-separated subset of {','.join(truck.TRAILER_TYPE_NAMES)}")
    p.add_argument("--test-towns", dest="test_towns", type=int,
                   help="towns held out for the test split (default: the preset's, 2; fewer with --towns)")
    p.add_argument("--dense", action="store_true",
                   help="also write per-pixel depth, class and instance per scene (samples/<scene>/dense.npz)")
    p.add_argument("--randomize-appearance", dest="randomize_appearance", type=float, nargs="?", const=1.0,
                   metavar="SHARE",
                   help="repaint the towns of this share of the train-split scenes (default 1: all; textures "
                        "and colours of ground, roads, sidewalks, facades; docs/dataset.md); val and test "
                        "scenes are unchanged")
    p.add_argument("--keep-textures", dest="keep_textures", action="store_true",
                   help="with --randomize-appearance: repainted surfaces keep their own textures, only their "
                        "colours are drawn")
    p.add_argument("--repaint-val", dest="repaint_val", action="store_true",
                   help="a stress val split: every val scene's town repainted, textures and colours drawn "
                        "(plain roads among them); train and test scenes as without it (docs/dataset.md)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="scene-writing worker processes (default: the CPU count; the output does not depend on it)")
    p.add_argument("--compile-cache", dest="compile_cache",
                   help="JAX persistent compilation cache folder for the workers")
    a = p.parse_args(argv)
    cfg = _config_from_args(a)
    t0 = time.time()
    counts = generate(cfg, a.out, workers=a.workers, compile_cache=a.compile_cache)
    log.info("dataset at %s: %s records, %.0f s", a.out, counts, time.time() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
