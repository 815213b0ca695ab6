"""Grain input pipeline over the exported benchmark (the nuScenes-format folder on disk).

Training reads what users download, never the simulator's memory::

    from dcap_jax.data import GrainSource
    source = GrainSource("data/mini", "train", batch_size=4, image_size=(64, 112))
    for batch in source.epoch(0):
        batch["images"]            # (B, Q=3, S=6, H, W, 3) uint8

This module is the one input pipeline (the flax examples' ``input_pipeline.py``): the
random-access :class:`BenchmarkSource` of one split, :class:`GrainSource` (what training,
evaluation and ``benchmarks/bench_data.py`` iterate) and :class:`SyntheticSource` for tests and
benchmarks without an export, both behind the :class:`BatchSource` protocol of the training loop.

One sample is the paper's temporal queue of Q = 3 consecutive frames of one scene, oldest first,
ending at the current frame. Where the scene has fewer than Q frames of history, the missing slots
repeat the current frame (the paper's fallback) and ``history_valid`` is False there.

Sample contract (numpy arrays)::

    images         (Q, S, H, W, 3) uint8    decoded JPEGs resized to image_size (bilinear)
    intrinsics     (S, 3, 3)       float32  current frame, scaled to image_size
    T_tractor_cam  (Q, S, 4, 4)    float32  calibrated_sensor of each frame (OpenCV cameras)
    ego_motion     (Q, 3)          float32  (dx, dy, dyaw) of the tractor from slot q-1 to q in the
                                            slot-(q-1) tractor frame; zeros where q-1 is not a real frame
    history_valid  (Q,)            bool     last entry True
    T_front_rear   (Q, 4, 4)       float32  CAM_BACK in CAM_FRONT, from ego_pose + calibrated_sensor
    articulation   (Q,)            float32  rad (trailer_pose table)
    maneuver       ()              int32    index into articulated_sim.scenarios.MANEUVERS
    scene_index    ()              int32    position of the scene in the dataset's scene list
    frame_index    ()              int32    frame number within the scene

With ``truck=True`` (models with the hitch head or the kinematic prior) two more fields, see
:mod:`dcap_jax.truck_inputs` (lever arms measured on the training scenes; prior integrated from
the export's ego motion since the clip's first frame)::

    arms           (2, 4, 4)       float32  [T_front_kingpin, T_kingpin_rear] of the scene's truck
    kin            (2,)            float32  (beta_kin, sensitivity) of the current frame

The dataset is schema-checked when a source is built, so a corrupted export fails there with the
table, record and field named.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Iterator, Protocol, Sequence

import grain
import jax
import numpy as np
from absl import flags
from PIL import Image

from dcap_jax.configs import TrainConfig
from dcap_jax.models.config import DCAPConfig
from dcap_jax.models.dcap import needs_arms
from dcap_jax.stt4at import reader, rig

QUEUE = 3
"""Temporal queue length (the paper's CTA setting)."""

SPLITS = ("train", "val", "test", "all")


def _check_image_size(image_size: Any) -> tuple[int, int]:
    if (not isinstance(image_size, (tuple, list)) or len(image_size) != 2
            or not all(isinstance(v, (int, np.integer)) and v > 0 for v in image_size)):
        raise ValueError(f"image_size must be (height, width) positive ints, got {image_size!r}")
    return int(image_size[0]), int(image_size[1])


def split_scenes(root: str, split: str) -> list[str]:
    """Scene names of ``split`` ('train', 'val', 'test' from splits.json, or 'all').

    'test' is the held-out towns: score it once per reported run, never select anything on it."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if split == "all":
        return list(reader.load_frame_index(root, check=False).scene_names)
    splits = reader.read_splits(root)
    key = rig.SPLIT_KEYS[split]
    if key not in splits:
        raise ValueError(f"{root}: splits.json has no '{key}' entry")
    return list(splits[key])


class BenchmarkSource:
    """Random-access source of temporal-queue samples (``len`` / ``__getitem__``), picklable for workers."""

    def __init__(self, index: reader.FrameIndex, rows: np.ndarray, image_size: tuple[int, int],
                 truck: dict[str, np.ndarray] | None = None):
        """``truck``: ``{"arms": (N, 2, 4, 4), "kin": (N, 2)}`` over every frame of ``index``, or None."""
        self.image_size = _check_image_size(image_size)
        self._truck = truck
        self._rows = np.asarray(rows, dtype=np.int64)
        self._frame_index = index.frame_index
        self._scene_index = index.scene_index
        self._paths = index.image_paths
        self._stored = index.image_size
        self._K = index.K
        self._T_tractor_cam = index.T_tractor_cam.astype(np.float32)
        self._T_front_rear = index.T_front_rear.astype(np.float32)
        self._motion = index.prev_ego_motion.astype(np.float32)
        self._articulation = index.articulation.astype(np.float32)
        self._maneuver = index.maneuver
        self.scene_names = index.scene_names
        self.maneuver_names = index.maneuver_names
        self.cameras = index.cameras  # (S,) the export's camera channels, the camera axis's order

    def __len__(self) -> int:
        return int(self._rows.shape[0])

    def __repr__(self) -> str:
        return f"BenchmarkSource({len(self)} samples, image_size={self.image_size})"

    def queue_rows(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Global frame rows of sample i's queue (oldest first) and which slots are real history."""
        g = int(self._rows[i])
        back = np.arange(QUEUE - 1, -1, -1)  # 2, 1, 0 frames back
        valid = back <= self._frame_index[g]
        return np.where(valid, g - back, g), valid

    def _load(self, path: str, row: int) -> np.ndarray:
        H, W = self.image_size
        try:
            with Image.open(path) as im:
                im = im.convert("RGB")
                if im.size != (W, H):
                    im = im.resize((W, H), Image.BILINEAR)
                return np.asarray(im, dtype=np.uint8)
        except OSError as e:  # missing, truncated ("Truncated File Read") or not an image
            scene = self.scene_names[self._scene_index[row]]
            raise ValueError(f"scene {scene}, frame {self._frame_index[row]}: cannot read {path}: {e}") from e

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        i = int(i) % len(self)
        rows, valid = self.queue_rows(i)
        g = rows[-1]
        # Padded slots repeat the current frame: decode each distinct frame once.
        uniq, inv = np.unique(rows, return_inverse=True)
        decoded = [np.stack([self._load(p, r) for p in self._paths[r]]) for r in uniq]
        images = np.stack([decoded[k] for k in inv.reshape(-1)])
        H, W = self.image_size
        h, w = self._stored[g, :, 0], self._stored[g, :, 1]
        # Pixel-corner convention (cx = W/2 for a centered camera): resizing scales K's rows exactly.
        scale = np.stack([W / w, H / h, np.ones(len(w))], axis=-1)
        intrinsics = (self._K[g] * scale[:, :, None]).astype(np.float32)
        # Slot q's motion is that of its own frame from the frame before, real only when slot q-1 is.
        motion_ok = valid & np.concatenate([[False], valid[:-1]])
        ego_motion = np.where(motion_ok[:, None], self._motion[rows], 0.0).astype(np.float32)
        truck = {} if self._truck is None else {k: v[g] for k, v in self._truck.items()}
        return {
            **truck,
            "images": images,
            "intrinsics": intrinsics,
            "T_tractor_cam": self._T_tractor_cam[rows],
            "ego_motion": ego_motion,
            "history_valid": valid,
            "T_front_rear": self._T_front_rear[rows],
            "articulation": self._articulation[rows],
            "maneuver": np.int32(self._maneuver[g]),
            "scene_index": np.int32(self._scene_index[g]),
            "frame_index": np.int32(self._frame_index[g]),
        }


def make_source(root: str, split: str, image_size: tuple[int, int], truck: bool = False,
                ego_motion: str = "poses", trailer_types: Sequence[str] = (),
                known_types: Sequence[str] = (), kinematic_start: str = "zero") -> BenchmarkSource:
    """The random-access source of ``split`` of the export at ``root`` (schema-checked on load).

    ``truck``: add the ``arms`` and ``kin`` fields (:func:`dcap_jax.truck_inputs.truck_inputs`), with
    the truck geometry measured on the training scenes of ``known_types`` (empty: every type; a
    scene of another type gets the nearest known type's). ``trailer_types``: keep only the scenes
    of these trailer types (empty: all), e.g. to train without one type and score it held out.
    ``ego_motion``: what CTA's ego motion and the kinematic prior are computed from, ``"poses"``
    (the export's true ego poses) or ``"odometry"`` (the tractor's noisy wheel speed and gyro, as
    the hitch-kinematics baseline uses: :func:`reader.odometry_ego_motion`). ``kinematic_start``:
    where the prior in ``kin`` starts each clip (:func:`dcap_jax.truck_inputs.truck_inputs`).
    """
    image_size = _check_image_size(image_size)
    if ego_motion not in reader.EGO_MOTION_SOURCES:
        raise ValueError(f"ego_motion must be one of {reader.EGO_MOTION_SOURCES}, got {ego_motion!r}")
    if not os.path.isdir(root):
        raise ValueError(f"dataset root {root} does not exist (generate it: python -m articulated_sim.dataset)")
    index = reader.load_frame_index(root, check=True)
    if ego_motion == "odometry":
        index = dataclasses.replace(index, prev_ego_motion=reader.odometry_ego_motion(root, index))
    scenes = list(index.scene_names) if split == "all" else split_scenes(root, split)
    if trailer_types:
        from dcap_jax.baselines import runner

        type_of = runner.scene_trailer_types(root)
        unknown = sorted(set(trailer_types) - set(type_of.values()))
        if unknown:
            raise ValueError(f"{root}: no scene has trailer type(s) {unknown}; it has {sorted(set(type_of.values()))}")
        scenes = [n for n in scenes if type_of[n] in trailer_types]
    rows = index.frames_of(scenes)
    if rows.size == 0:
        only = f" of trailer types {list(trailer_types)}" if trailer_types else ""
        raise ValueError(f"{root}: split '{split}' has no frames{only}")
    extra = None
    if truck:
        from dcap_jax.truck_inputs import truck_inputs

        extra = truck_inputs(root, index, known_types=known_types, kinematic_start=kinematic_start)
    return BenchmarkSource(index, rows, image_size, extra)


class BatchSource(Protocol):
    """Batches in an order fixed by ``(seed, epoch)``; each process yields its own rows."""

    @property
    def steps_per_epoch(self) -> int: ...

    def epoch(self, epoch: int, start: int = 0) -> Iterator[dict]:
        """The batches of ``epoch``, beginning at batch index ``start``."""
        ...


# Columns: the vehicle axes (x forward, y left, z up) in CAM_FRONT's OpenCV axes, and CAM_BACK's
# axes (looking backwards) in the trailer's vehicle axes.
_R_CAM_VEHICLE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], np.float32)
_R_VEHICLE_BACKCAM = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], np.float32)


def _synthetic_truck() -> dict[str, np.ndarray]:
    front, rear = np.eye(4, dtype=np.float32), np.eye(4, dtype=np.float32)
    front[:3, :3], front[:3, 3] = _R_CAM_VEHICLE, (0.0, 0.0, -6.0)
    rear[:3, :3], rear[:3, 3] = _R_VEHICLE_BACKCAM, (-12.0, 0.0, 0.0)
    return {"arms": np.stack([front, rear]), "kin": np.array([0.0, 1.0], np.float32)}


_SYNTHETIC_TRUCK = _synthetic_truck()


@dataclasses.dataclass
class SyntheticSource:
    """Deterministic synthetic batches with the benchmark's fields (tests and benchmarks).

    The rear cameras' images carry a horizontal brightness ramp whose slope follows the
    articulation, so the pose is learnable from pixels. Shapes follow the dataset contract:
    images (B, Q, S, H, W, 3) uint8, T_front_rear (B, Q, 4, 4), and so on. With ``truck=True``
    also ``arms`` (the hitch 6 m behind CAM_FRONT, CAM_BACK 12 m behind it, looking back) and
    ``kin`` (zero articulation, sensitivity 1): shape-compatible inputs for the hitch head and
    the kinematic prior, not a consistent truck.
    """

    num_samples: int
    batch_size: int
    image_size: tuple[int, int] = (16, 16)
    seed: int = 0
    shuffle: bool = True
    queue: int = 3
    num_cams: int = 6
    shard_index: int = 0
    shard_count: int = 1
    truck: bool = False

    def __post_init__(self):
        if self.batch_size % self.shard_count:
            raise ValueError(f"batch_size {self.batch_size} is not divisible by shard_count {self.shard_count}")
        if self.num_samples < self.batch_size:
            raise ValueError(f"num_samples {self.num_samples} < batch_size {self.batch_size}: no full batch")

    @property
    def steps_per_epoch(self) -> int:
        return self.num_samples // self.batch_size

    def sample(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, index])
        H, W = self.image_size
        art = rng.uniform(-0.6, 0.6, size=self.queue).astype(np.float32)
        c, s = np.cos(art), np.sin(art)
        # CAM_BACK behind a 12 m trailer that swings about a hitch 6 m behind CAM_FRONT.
        T = np.tile(np.eye(4, dtype=np.float32), (self.queue, 1, 1))
        T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = -c, s, -s, -c
        T[:, 0, 3], T[:, 2, 3] = -12.0 * s, -6.0 - 12.0 * c
        ramp = np.linspace(-1.0, 1.0, W, dtype=np.float32)
        base = rng.uniform(0.3, 0.7, size=(self.queue, self.num_cams, 1, 1, 1)).astype(np.float32)
        images = np.broadcast_to(base, (self.queue, self.num_cams, H, W, 3)).copy()
        images[:, 3:] += 0.4 * art[:, None, None, None, None] * ramp[None, None, None, :, None]
        images += rng.normal(0.0, 0.02, size=images.shape).astype(np.float32)
        return {
            "images": (np.clip(images, 0.0, 1.0) * 255).astype(np.uint8),
            "ego_motion": rng.normal(0.0, 0.1, size=(self.queue, 3)).astype(np.float32),
            "history_valid": np.ones(self.queue, bool),
            "T_front_rear": T,
            "articulation": art,
            "maneuver": np.int32(index % 4),
            "scene_index": np.int32(index // 8),
            "frame_index": np.int32(index % 8),
            **(_SYNTHETIC_TRUCK if self.truck else {}),
        }

    def epoch(self, epoch: int, start: int = 0) -> Iterator[dict]:
        order = np.arange(self.num_samples)
        if self.shuffle:
            order = np.random.default_rng([self.seed, 1_000_003, epoch]).permutation(self.num_samples)
        local = self.batch_size // self.shard_count
        for b in range(start, self.steps_per_epoch):
            rows = order[b * self.batch_size : (b + 1) * self.batch_size]
            rows = rows[self.shard_index * local : (self.shard_index + 1) * local]
            samples = [self.sample(int(i)) for i in rows]
            yield {k: np.stack([s[k] for s in samples]) for k in samples[0]}


class GrainSource:
    """Batches of the exported benchmark (:func:`make_source`) through Grain.

    Training: one seeded global shuffle, reshuffled every epoch, this process's slice of it
    (``shard_index`` of ``shard_count``), repeated and batched; the batch of global step ``k`` is
    element ``k`` of that random-access dataset, so resuming at any step costs nothing.
    Evaluation (``train=False``): dataset order, the last partial batch kept.

    ``batch_size`` is global; each process yields ``batch_size // shard_count`` rows. ``truck``:
    samples carry ``arms`` and ``kin`` (see the module docstring). ``ego_motion``, ``trailer_types``
    and ``known_types``: see :func:`make_source`.
    """

    def __init__(
        self,
        root: str,
        split: str,
        batch_size: int,
        image_size: tuple[int, int],
        *,
        train: bool = True,
        seed: int = 0,
        shard_index: int = 0,
        shard_count: int = 1,
        worker_count: int = 0,
        truck: bool = False,
        ego_motion: str = "poses",
        trailer_types: Sequence[str] = (),
        known_types: Sequence[str] = (),
        kinematic_start: str = "zero",
    ):
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if not (isinstance(shard_count, int) and shard_count >= 1 and 0 <= shard_index < shard_count):
            raise ValueError(f"need 0 <= shard_index < shard_count, got {shard_index} of {shard_count}")
        if not isinstance(worker_count, int) or worker_count < 0:
            raise ValueError(f"worker_count must be a non-negative int, got {worker_count!r}")
        if not 0 <= seed < 2**32:
            raise ValueError(f"seed must be in [0, 2**32), got {seed}")
        if batch_size % shard_count:
            raise ValueError(f"batch_size {batch_size} is not divisible by the {shard_count} processes")
        local = batch_size // shard_count
        self.source = make_source(root, split, tuple(image_size), truck, ego_motion, tuple(trailer_types),
                                  tuple(known_types), kinematic_start)
        ds = grain.MapDataset.source(self.source)
        if train:
            ds = ds.shuffle(seed=seed)
        ds = ds[shard_index::shard_count]
        if train:
            self._steps = len(ds) // local
            if self._steps < 1:
                raise ValueError(f"{root} '{split}' shard {shard_index}/{shard_count} has {len(ds)} samples, "
                                 f"fewer than its {local} rows of a batch")
            ds = ds.repeat(None).batch(local, drop_remainder=True)
        else:
            self._steps = -(-len(ds) // local)
            ds = ds.batch(local, drop_remainder=False)
        self._ds, self._train, self._workers = ds, train, worker_count

    @property
    def steps_per_epoch(self) -> int:
        return self._steps

    def epoch(self, epoch: int, start: int = 0) -> Iterator[dict]:
        begin = epoch * self._steps if self._train else 0
        it = self._ds[begin + start : begin + self._steps].to_iter_dataset()
        if self._workers:
            # Grain's workers read absl flags, which nothing parses outside an absl app.
            if not flags.FLAGS.is_parsed():
                flags.FLAGS.mark_as_parsed()
            it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=self._workers))
        return iter(it)


def benchmark_sources(cfg: TrainConfig, model_cfg: DCAPConfig) -> tuple[GrainSource, GrainSource]:
    """Train and validation sources of ``cfg.data`` at the model's image size.

    Training is sharded by process; every process reads the whole validation split (see
    :func:`predict_source`). ``cfg.data.trailer_types`` (if set) filters the training scenes, and
    only their truck geometry is measured; validation keeps every type. Raises ValueError when the
    export's cameras are not the model's ``num_cams``.
    """
    known = tuple(cfg.data.trailer_types)
    common = dict(image_size=model_cfg.image_size, worker_count=cfg.data.worker_count,
                  truck=needs_arms(model_cfg), ego_motion=cfg.data.ego_motion, known_types=known,
                  kinematic_start=cfg.data.kinematic_start)
    train_src = GrainSource(cfg.data.root, cfg.data.train_split, cfg.batch_size, train=True, seed=cfg.seed,
                            shard_index=jax.process_index(), shard_count=jax.process_count(), trailer_types=known,
                            **common)
    check_cameras(train_src.source, model_cfg, cfg.data.root)
    val_src = GrainSource(cfg.data.root, cfg.data.val_split, cfg.batch_size, train=False, **common)
    return train_src, val_src


def check_cameras(source: BenchmarkSource, model_cfg: DCAPConfig, root: str) -> None:
    """ValueError unless the export's camera count is the model's ``num_cams`` (a rig mismatch)."""
    if len(source.cameras) != model_cfg.num_cams:
        raise ValueError(f"{root} has {len(source.cameras)} cameras ({', '.join(source.cameras)}) but the model "
                         f"expects num_cams={model_cfg.num_cams}; set model.num_cams={len(source.cameras)} "
                         "(e.g. experiments/configs/mirror.py for the mirror rig)")

