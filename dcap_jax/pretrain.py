"""Pretraining the VGGT-shaped encoder on simulator supervision, and loading it into dCAP.

The paper freezes a pretrained VGGT. No such weights exist here, but the simulator gives every
pixel's depth and class and every camera's pose. :func:`pretrain` trains
:class:`dcap_jax.models.geometry_heads.GeometryNet` (the dCAP encoder plus a camera, a depth and a
segmentation head) the way VGGT is trained (facebookresearch/vggt, ``training/loss.py``):

* camera: L1 on the pose encoding of every view in CAM_FRONT's frame, translation (in
  ``pose_scale`` meters) plus quaternion (sign-invariant, :func:`dcap_jax.losses.quat_l1`), with
  VGGT's clamp of the translation term at 100; CAM_FRONT itself regresses the identity, as VGGT's
  first frame does;
* depth: VGGT's confidence-weighted regression ``gamma |d - d*| c - alpha log c`` plus the plain
  regression term plus its multi-scale gradient loss (``gradient_loss_fn="grad"``, L1 on the
  spatial differences of the error over 3 scales), on pixels with a surface (the sky has no
  depth); depths in units of ``pose_scale`` meters, VGGT's normalisation with a fixed scale;
* segmentation (not in VGGT): cross-entropy over ``SEG_CLASSES``, sky, the tractor and the
  trailer's own body included.

Augmentation: ``PretrainConfig.augment`` colour-jitters the input images only
(:func:`dcap_jax.augment.colour_jitter`, one draw per frame and camera; off by default), the
dense targets unchanged; crops and camera dropout are refused. ``PretrainConfig.recolour`` first
tints each class of each image by its own random gain (:func:`dcap_jax.augment.class_recolour`,
from the training frames' own labels at image resolution), so that no class can be told by its
colour alone.

Data: an export written with ``--dense`` (``samples/<scene>/dense.npz``, docs/dataset.md), the
frames of its *training* split only (``PretrainConfig.split``; val and the held-out test towns are
never read for training). All frames are decoded once into memory (the ``default`` preset's 1,152
training frames at 64 x 112: ~150 MB).

The checkpoint is an ordinary run folder of :class:`dcap_jax.checkpoint.RunCheckpointer`
(``runs/pretrain/checkpoints/<step>/``, the config inside). ``TrainConfig.pretrained_encoder``
names it; :func:`load_encoder_params` checks it against the dCAP config and returns
``params["encoder"]``, which :func:`dcap_jax.train.train` puts into a fresh state (frozen with
``model.frozen_encoder=true``, fine-tuned with ``false``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from PIL import Image

from dcap_jax import losses
from dcap_jax.augment import AugmentConfig, class_recolour, colour_jitter
from dcap_jax.checkpoint import RunCheckpointer, write_json_atomic
from dcap_jax.configs import _dataclass_from_dict
from dcap_jax.models import dcap
from dcap_jax.models.config import DCAPConfig
from dcap_jax.models.geometry_heads import GeometryNet, HeadsConfig, output_size
from dcap_jax.stt4at import geometry as geo
from dcap_jax.stt4at import reader, rig

log = logging.getLogger(__name__)

DENSE_FILE = "dense.npz"  # articulated_sim.nuscenes.export.DENSE_FILE (the leaf does not import the simulator)
ENCODER_FIELDS = ("image_size", "patch_size", "enc_width", "enc_depth", "enc_patch_depth", "enc_heads",
                  "enc_mlp_ratio", "enc_qk_norm", "num_register_tokens")
"""The DCAPConfig fields that shape the encoder's parameters."""
MAKE_HINT = "run `make pretrain` (it writes runs/pretrain) or set pretrained_encoder=''"


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Everything a pretraining run needs; saved inside its checkpoint.

    ``model_preset`` / ``model`` give the encoder exactly as the dCAP config that will load it
    (:func:`dcap_jax.models.dcap.get_config`); only the encoder fields matter.
    """

    name: str = "pretrain"
    model_preset: str = "tiny"
    model: dict = dataclasses.field(default_factory=dict)
    heads: HeadsConfig = HeadsConfig()
    data_root: str = "data/default_dense"
    generate_preset: str = "default"  # what `make pretrain` generates (with --dense) when data_root is missing
    generate_args: tuple[str, ...] = ()  # extra generator flags then, e.g. ("--rig", "mirror")
    split: str = "train"
    val_split: str = "val"
    batch_size: int = 8  # frames per step, each with all the rig's cameras (model.num_cams of them)
    num_steps: int = 2000
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    grad_clip_norm: float = 1.0
    pose_scale: float = 10.0  # meters per unit of the regressed translation and depth
    w_camera: float = 1.0
    w_depth: float = 1.0
    w_seg: float = 1.0
    depth_alpha: float = 0.2  # VGGT's weight of -log(conf)
    grad_scales: int = 3
    seed: int = 0
    log_every: int = 100
    max_val_frames: int = 0  # 0 = the whole validation split
    # Colour jitter of the input images only (brightness / contrast / saturation; off by default);
    # crops and camera dropout are refused, they would move or blank pixels under unchanged dense targets.
    augment: AugmentConfig = AugmentConfig()
    # Per-class random RGB gain in [1 - r, 1 + r] before the jitter (0: off); reads the labels.
    recolour: float = 0.0
    # Stop after the first step at which training has run this many seconds, the first step's compile
    # included (0: off), then score and save as usual: a guard for calls with a hard wall-clock
    # limit. The learning-rate schedule stays num_steps' (a stopped run ends before its decay does).
    max_seconds: float = 0.0

    def validate(self) -> None:
        checks = [
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.num_steps >= 1, f"num_steps must be >= 1, got {self.num_steps}"),
            (self.learning_rate > 0, f"learning_rate must be > 0, got {self.learning_rate}"),
            (self.pose_scale > 0, f"pose_scale must be > 0, got {self.pose_scale}"),
            (min(self.w_camera, self.w_depth, self.w_seg) >= 0, "loss weights must be >= 0"),
            (self.grad_scales >= 1, f"grad_scales must be >= 1, got {self.grad_scales}"),
            (0.0 <= self.recolour < 1.0, f"recolour must be in [0, 1), got {self.recolour}"),
            (self.max_seconds >= 0, f"max_seconds must be >= 0 (0: off), got {self.max_seconds}"),
            (self.split in ("train",), f"pretraining reads the training split only, got split={self.split!r}"),
            (self.augment.crop == 0 and self.augment.camera_dropout == 0,
             "pretraining takes colour jitter only (augment.brightness / contrast / saturation): augment.crop and "
             f"augment.camera_dropout would misalign the dense targets, got {self.augment}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        self.heads.validate()
        self.augment.validate()

    def model_config(self) -> DCAPConfig:
        return dcap.get_config(self.model_preset, **self.model)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> "PretrainConfig":
        return _dataclass_from_dict(cls, d)


@dataclasses.dataclass(frozen=True)
class PretrainSpec:
    """The static (hashable) part of a PretrainState: what the step is compiled for."""

    model: DCAPConfig
    heads: HeadsConfig
    learning_rate: float
    warmup_steps: int
    num_steps: int
    grad_clip_norm: float
    pose_scale: float
    w_camera: float
    w_depth: float
    w_seg: float
    depth_alpha: float
    grad_scales: int
    augment: AugmentConfig = AugmentConfig()
    recolour: float = 0.0

    @classmethod
    def of(cls, cfg: PretrainConfig) -> "PretrainSpec":
        names = [f.name for f in dataclasses.fields(cls) if f.name != "model"]
        return cls(model=cfg.model_config(), **{n: getattr(cfg, n) for n in names})


@struct.dataclass
class PretrainState:
    params: Any
    opt_state: Any
    step: jax.Array  # () int32
    rng: jax.Array  # (2,) uint32
    spec: PretrainSpec = struct.field(pytree_node=False)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------


def _centre_rows(n_in: int, n_out: int) -> np.ndarray:
    return ((np.arange(n_out) + 0.5) * n_in / n_out).astype(np.int64)


def load_frames(root: str, split: str, image_size: tuple[int, int], out_hw: tuple[int, int],
                max_frames: int = 0, scenes: list[str] | None = None, image_seg: bool = False) -> dict[str, np.ndarray]:
    """Every frame of ``split`` (of its ``scenes`` only, when given) with its dense labels, in memory.

    S is the export's rig (``FrameIndex.cameras``: 6 for the paper's, 8 for the mirror rig). Returns
    ``images (N, S, H, W, 3)`` uint8 at ``image_size`` (bilinear, as :mod:`dcap_jax.data`),
    ``depth (N, S, h', w')`` float32 m (0: no surface) and ``seg (N, S, h', w')`` int32 sampled at
    the ``out_hw`` pixel centres, ``pose_enc (N, S, 7)`` each camera in CAM_FRONT's frame, and
    ``T_front_cam (N, S, 4, 4)``; with ``image_seg`` also ``seg_image (N, S, H, W)`` uint8, the
    classes at the image's own pixel centres (what :func:`dcap_jax.augment.class_recolour` reads).
    """
    if not os.path.isdir(root):
        raise FileNotFoundError(f"dataset root {root} does not exist (generate it: python -m articulated_sim.dataset "
                                f"--out {root} --dense)")
    index = reader.load_frame_index(root, check=False)
    splits = reader.read_splits(root)
    key = rig.SPLIT_KEYS[split]
    if key not in splits:
        raise ValueError(f"{root}: splits.json has no '{key}' entry")
    names = list(splits[key])
    if scenes is not None:
        outside = sorted(set(scenes) - set(names))
        if outside:
            raise ValueError(f"scenes {outside} are not in split '{split}' of {root}")
        names = [n for n in names if n in set(scenes)]
    rows = index.frames_of(names)
    if max_frames:
        rows = rows[np.linspace(0, rows.size - 1, min(max_frames, rows.size)).astype(np.int64)]
    H, W = image_size
    h, w = out_hw
    s = len(index.cameras)
    images = np.empty((rows.size, s, H, W, 3), np.uint8)
    depth = np.empty((rows.size, s, h, w), np.float32)
    seg = np.empty((rows.size, s, h, w), np.int32)
    seg_image = np.empty((rows.size, s, H, W), np.uint8) if image_seg else None
    dense_of: dict[int, Any] = {}
    for k, g in enumerate(rows):
        si = int(index.scene_index[g])
        if si not in dense_of:
            path = os.path.join(root, "samples", index.scene_names[si], DENSE_FILE)
            if not os.path.isfile(path):
                raise FileNotFoundError(f"{path} is missing: {root} was exported without dense labels; generate it "
                                        f"with `python -m articulated_sim.dataset --out DIR --dense`")
            with np.load(path) as z:
                d0, s0 = z["depth"], z["seg"]
            rr, cc = _centre_rows(d0.shape[2], h), _centre_rows(d0.shape[3], w)
            dense_of = {si: (d0[:, :, rr][:, :, :, cc].astype(np.float32), s0[:, :, rr][:, :, :, cc].astype(np.int32),
                             s0[:, :, _centre_rows(s0.shape[2], H)][:, :, :, _centre_rows(s0.shape[3], W)]
                             if image_seg else None)}
        f = int(index.frame_index[g])
        depth[k], seg[k] = dense_of[si][0][f], dense_of[si][1][f]
        if image_seg:
            seg_image[k] = dense_of[si][2][f]

    def decode(kc: tuple[int, int]) -> None:
        k, c = kc
        with Image.open(index.image_paths[rows[k], c]) as im:
            im = im.convert("RGB")
            images[k, c] = np.asarray(im.resize((W, H), Image.BILINEAR) if im.size != (W, H) else im)

    # PIL decodes and resizes without the GIL: threads use every core.
    with concurrent.futures.ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        list(pool.map(decode, [(k, c) for k in range(rows.size) for c in range(s)]))
    T_tc = index.T_tractor_cam[rows]
    with jax.enable_x64(True):
        T_front_cam = np.asarray(geo.relative(jnp.asarray(T_tc[:, :1]), jnp.asarray(T_tc)))
    out = {"images": images, "depth": depth, "seg": seg, "T_front_cam": T_front_cam,
           "pose_enc": np.asarray(geo.pose_to_encoding(jnp.asarray(T_front_cam, jnp.float32)))}
    if image_seg:
        out["seg_image"] = seg_image
    return out


# --------------------------------------------------------------------------------------------
# Losses (VGGT's, see the module docstring)
# --------------------------------------------------------------------------------------------


def camera_loss(pose_enc: jax.Array, target: jax.Array, pose_scale: float) -> tuple[jax.Array, dict]:
    """``pose_enc (N, S, 7)`` (translation in scale units), ``target (N, S, 7)`` (meters)."""
    trans = jnp.minimum(jnp.abs(pose_enc[..., :3] - target[..., :3] / pose_scale), 100.0).mean()
    rot = losses.quat_l1(pose_enc[..., 3:], target[..., 3:]).mean()
    return trans + rot, {"loss_T": trans, "loss_R": rot}


def gradient_loss(diff: jax.Array, mask: jax.Array, scales: int) -> jax.Array:
    """VGGT's multi-scale gradient loss of the error map. ``diff, mask (M, h, w)``."""
    total = 0.0
    for s in range(scales):
        d, m = diff[:, :: 2**s, :: 2**s] * mask[:, :: 2**s, :: 2**s], mask[:, :: 2**s, :: 2**s]
        gx = jnp.minimum(jnp.abs(d[:, :, 1:] - d[:, :, :-1]), 100.0) * m[:, :, 1:] * m[:, :, :-1]
        gy = jnp.minimum(jnp.abs(d[:, 1:] - d[:, :-1]), 100.0) * m[:, 1:] * m[:, :-1]
        total = total + (gx.sum() + gy.sum()) / jnp.maximum(m.sum(), 1.0)
    return total / scales


def depth_loss(depth: jax.Array, conf: jax.Array, gt: jax.Array, cfg: PretrainSpec) -> tuple[jax.Array, dict]:
    """``depth, conf, gt (N, S, h, w)``; ``gt`` in meters, 0 where no surface."""
    mask = (gt > 0).astype(jnp.float32)
    gt = gt / cfg.pose_scale
    err = jnp.abs(depth - gt)
    n = jnp.maximum(mask.sum(), 1.0)
    reg = (err * mask).sum() / n
    conf_term = ((err * conf - cfg.depth_alpha * jnp.log(conf)) * mask).sum() / n
    grad = gradient_loss((depth - gt).reshape((-1,) + gt.shape[2:]), mask.reshape((-1,) + gt.shape[2:]),
                         cfg.grad_scales)
    return conf_term + reg + grad, {"loss_conf_depth": conf_term, "loss_reg_depth": reg, "loss_grad_depth": grad}


def total_loss(out: dict, batch: dict, cfg: PretrainSpec) -> tuple[jax.Array, dict]:
    cam, aux_c = camera_loss(out["pose_enc"], batch["pose_enc"], cfg.pose_scale)
    dep, aux_d = depth_loss(out["depth"], out["depth_conf"], batch["depth"], cfg)
    seg = optax.softmax_cross_entropy_with_integer_labels(out["seg_logits"], batch["seg"]).mean()
    loss = cfg.w_camera * cam + cfg.w_depth * dep + cfg.w_seg * seg
    return loss, {"loss": loss, "loss_camera": cam, "loss_depth": dep, "loss_seg": seg, **aux_c, **aux_d}


# --------------------------------------------------------------------------------------------
# State and step
# --------------------------------------------------------------------------------------------


def make_optimizer(cfg: PretrainSpec) -> optax.GradientTransformation:
    sched = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, cfg.warmup_steps,
                                               max(cfg.num_steps, cfg.warmup_steps + 1), cfg.learning_rate * 0.05)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip_norm), optax.adam(sched))


def create_state(spec: PretrainSpec, seed: int) -> PretrainState:
    init_key, run_key = jax.random.split(jax.random.PRNGKey(seed))
    h, w = spec.model.image_size
    net = GeometryNet(spec.model, spec.heads)
    params = net.init(init_key, jnp.zeros((1, spec.model.num_cams, h, w, 3), jnp.float32))
    return PretrainState(params=params, opt_state=make_optimizer(spec).init(params),
                         step=jnp.zeros((), jnp.int32), rng=run_key, spec=spec)


def input_images(state: PretrainState, images: jax.Array, seg_image: jax.Array | None = None) -> jax.Array:
    """The network's input for a training step: ``images (N, S, H, W, 3)`` uint8 -> float in [0, 1],
    recoloured per class (``spec.recolour``; needs ``seg_image (N, S, H, W)``) and colour-jittered
    per (frame, camera) when ``spec.augment`` is active. The key folds in the step, so every step
    draws anew and a run stays reproducible from its seed."""
    x = images.astype(jnp.float32) / 255.0
    spec = state.spec
    key = jax.random.fold_in(state.rng, state.step)
    if spec.recolour > 0:
        if seg_image is None:
            raise ValueError("recolour > 0 needs the batch's seg_image (load_frames(..., image_seg=True))")
        # A key of its own, so that the jitter of a run without recolouring draws what it always did.
        key, key_recolour = jax.random.split(key)
        x = class_recolour(key_recolour, x, seg_image.astype(jnp.int32), spec.recolour, spec.heads.num_classes)
    if not spec.augment.active:
        return x
    return colour_jitter(key, x[:, None], spec.augment)[:, 0]


def pretrain_step(state: PretrainState, batch: dict) -> tuple[PretrainState, dict]:
    """One Adam update. ``batch``: images (N, S, H, W, 3) uint8, depth / seg (N, S, h', w'),
    pose_enc (N, S, 7); only the images are augmented (:func:`input_images`), the targets are
    the batch's. Pure; meant for ``jax.jit(pretrain_step, donate_argnums=0)``."""
    spec = state.spec
    net = GeometryNet(spec.model, spec.heads)
    images = input_images(state, batch["images"], batch.get("seg_image"))

    def loss_fn(params):
        return total_loss(net.apply(params, images), batch, spec)

    (_, logs), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = make_optimizer(spec).update(grads, state.opt_state, state.params)
    logs["grad_norm"] = optax.tree.norm(grads)
    return state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state,
                         step=state.step + 1), logs


def predict(params: Any, images: jax.Array, spec: PretrainSpec) -> dict:
    """Head outputs in meters: ``T_front_cam (N, S, 4, 4)``, ``depth (N, S, h', w')``, ``seg`` ids
    and ``seg_conf (N, S, h', w')``, the softmax probability of the predicted class."""
    out = GeometryNet(spec.model, spec.heads).apply(params, images.astype(jnp.float32) / 255.0)
    enc = out["pose_enc"].at[..., :3].multiply(spec.pose_scale)
    return {"T_front_cam": geo.encoding_to_pose(enc), "depth": out["depth"] * spec.pose_scale,
            "seg": jnp.argmax(out["seg_logits"], -1), "seg_conf": jax.nn.softmax(out["seg_logits"], -1).max(-1)}


_step_jit = jax.jit(pretrain_step, donate_argnums=0)
_predict_jit = jax.jit(predict, static_argnames="spec")


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def rig_cameras(num_cams: int) -> tuple[str, ...]:
    """The camera names of the rig preset (``rig.RIGS``) with ``num_cams`` cameras."""
    found = [r.cameras for r in rig.RIGS.values() if r.num_cams == num_cams]
    if len(found) != 1:
        raise ValueError(f"{len(found)} rig presets have {num_cams} cameras "
                         f"({', '.join(f'{r.name}: {r.num_cams}' for r in rig.RIGS.values())}); pass cameras=")
    return found[0]


def dense_metrics(pred: dict, frames: dict, num_classes: int, baseline_T: np.ndarray | None = None,
                  cameras: tuple[str, ...] = rig.CAMERA_NAMES) -> dict:
    """Depth abs-rel and delta < 1.25 (pixels with a surface), seg mIoU (classes present in either)
    and IoU of the truck's classes, camera pose errors per camera in CAM_FRONT's frame.

    ``baseline_T (S, 4, 4)``: a constant pose per camera (e.g. the training mean) scored the same way.
    ``cameras``: the names of the S cameras (the keys of the per-camera figures).
    """
    from dcap_jax import metrics

    if len(cameras) != frames["T_front_cam"].shape[1]:
        raise ValueError(f"{len(cameras)} camera names {cameras} for {frames['T_front_cam'].shape[1]} cameras")
    d, g = pred["depth"], frames["depth"]
    m = g > 0
    rel = np.abs(d[m] - g[m]) / g[m]
    ratio = np.maximum(d[m] / g[m], g[m] / np.maximum(d[m], 1e-6))
    out = {"depth_abs_rel": float(rel.mean()), "depth_delta1": float((ratio < 1.25).mean())}
    p, t = pred["seg"].reshape(-1), frames["seg"].reshape(-1)
    conf = np.bincount(t * num_classes + p, minlength=num_classes**2).reshape(num_classes, num_classes)
    inter = np.diag(conf).astype(np.float64)
    union = conf.sum(0) + conf.sum(1) - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
    out["seg_miou"] = float(np.nanmean(iou))
    out["seg_pixel_acc"] = float(inter.sum() / conf.sum())
    out["seg_iou"] = [None if math.isnan(v) else float(v) for v in iou]
    for c, name in enumerate(cameras):
        e = metrics.pose_errors(pred["T_front_cam"][:, c], frames["T_front_cam"][:, c])
        out[f"{name}_dT"], out[f"{name}_rra_rad"] = float(e["dT"].mean()), float(e["rra_rad"].mean())
        if baseline_T is not None:
            b = metrics.pose_errors(np.broadcast_to(baseline_T[c], (len(e["dT"]), 4, 4)), frames["T_front_cam"][:, c])
            out[f"{name}_mean_pose_dT"] = float(b["dT"].mean())
            out[f"{name}_mean_pose_rra_rad"] = float(b["rra_rad"].mean())
    return out


def mean_pose(T: np.ndarray) -> np.ndarray:
    """Chordal mean of poses over the first axis. ``(N, S, 4, 4) -> (S, 4, 4)``."""
    u, _, vt = np.linalg.svd(T[..., :3, :3].mean(0))
    d = np.ones(u.shape[:-1])
    d[..., -1] = np.sign(np.linalg.det(u @ vt))
    out = np.tile(np.eye(4), (T.shape[1], 1, 1))
    out[:, :3, :3] = (u * d[..., None, :]) @ vt
    out[:, :3, 3] = T[..., :3, 3].mean(0)
    return out


def predict_frames(params: Any, spec: PretrainSpec, images: np.ndarray, batch: int = 16) -> dict:
    outs = [jax.device_get(_predict_jit(params, jnp.asarray(images[i : i + batch]), spec))
            for i in range(0, len(images), batch)]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


# --------------------------------------------------------------------------------------------
# The loop and the checkpoint
# --------------------------------------------------------------------------------------------


def pretrain(cfg: PretrainConfig, run_dir: str | os.PathLike, frames: dict | None = None,
             val_frames: dict | None = None, cameras: tuple[str, ...] | None = None) -> tuple[PretrainState, dict]:
    """Train ``cfg`` and save the final state to ``run_dir``; returns it and the val metrics.

    ``frames`` / ``val_frames``: :func:`load_frames` outputs (loaded from ``cfg.data_root`` when None;
    tests pass synthetic ones). ``val_frames`` may be empty (``{}``) to skip validation. ``cameras``:
    the names of their S cameras (default: those of the rig preset with S cameras, :func:`rig_cameras`).
    """
    cfg.validate()
    model_cfg = cfg.model_config()
    out_hw = output_size(model_cfg, cfg.heads)
    if frames is None:
        frames = load_frames(cfg.data_root, cfg.split, model_cfg.image_size, out_hw, image_seg=cfg.recolour > 0)
    if cfg.recolour > 0 and "seg_image" not in frames:
        raise ValueError("recolour > 0 needs the training frames' seg_image (load_frames(..., image_seg=True))")
    if val_frames is None:
        val_frames = load_frames(cfg.data_root, cfg.val_split, model_cfg.image_size, out_hw, cfg.max_val_frames)
    s = frames["images"].shape[1]
    cameras = rig_cameras(s) if cameras is None else cameras
    if s != model_cfg.num_cams:
        # The encoder would run, but the model that loads it would be trained on another rig.
        raise ValueError(f"the frames have {s} cameras, the model expects model.num_cams={model_cfg.num_cams}; "
                         f"set model.num_cams={s} (the mirror rig has 8)")
    n = len(frames["images"])
    if n < cfg.batch_size:
        raise ValueError(f"{n} training frames, fewer than batch_size {cfg.batch_size}")
    if frames["depth"].shape[2:] != out_hw:
        raise ValueError(f"dense labels are {frames['depth'].shape[2:]}, the heads output {out_hw}")
    spec = PretrainSpec.of(cfg)
    run_dir = Path(run_dir)
    state = jax.jit(create_state, static_argnums=(0, 1))(spec, cfg.seed)
    log.info("pretraining %s on %d frames x %d cameras for %d steps, run folder %s", cfg.name, n,
             frames["images"].shape[1], cfg.num_steps, run_dir)
    t0, history = time.perf_counter(), []
    keys = ("images", "depth", "seg", "pose_enc") + (("seg_image",) if cfg.recolour > 0 else ())
    for step in range(cfg.num_steps):
        idx = np.random.default_rng([cfg.seed, step]).choice(n, cfg.batch_size, replace=False)
        batch = {k: jnp.asarray(frames[k][idx]) for k in keys}
        state, logs = _step_jit(state, batch)
        out_of_time = bool(cfg.max_seconds) and time.perf_counter() - t0 >= cfg.max_seconds
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.num_steps or out_of_time:
            logs = {k: float(v) for k, v in jax.device_get(logs).items()}
            if not math.isfinite(logs["loss"]):
                raise FloatingPointError(f"pretraining loss became {logs['loss']} at step {step + 1}")
            history.append({"step": step + 1, "time_s": time.perf_counter() - t0, **logs})
            log.info("step %d: %s", step + 1, " ".join(f"{k}={v:.4f}" for k, v in logs.items()))
        if out_of_time:
            log.warning("max_seconds=%g reached: stopping after step %d of %d", cfg.max_seconds, step + 1,
                        cfg.num_steps)
            break
    train_s = time.perf_counter() - t0
    val = {}
    if val_frames:
        pred = predict_frames(state.params, spec, val_frames["images"])
        val = dense_metrics(pred, val_frames, cfg.heads.num_classes, mean_pose(frames["T_front_cam"]), tuple(cameras))
    val["train_seconds"] = train_s
    val["train_steps"] = int(jax.device_get(state.step))
    save(run_dir, state, cfg, val, history)
    return state, val


def _record(cfg: PretrainConfig) -> dict:
    return {"pretrain": cfg.to_dict(), "model": json.loads(json.dumps(dataclasses.asdict(cfg.model_config())))}


def save(run_dir: Path, state: PretrainState, cfg: PretrainConfig, val: dict, history: list[dict]) -> None:
    """The final state as an Orbax step of ``run_dir/checkpoints``, plus ``pretrain_metrics.json``."""
    ckpt = RunCheckpointer(run_dir, keep_last=1, keep_best=0, async_save=False)
    try:
        step = int(jax.device_get(state.step))
        for old in ckpt.all_steps():
            if old == step:
                raise FileExistsError(f"{run_dir} already holds a pretraining checkpoint at step {step}; "
                                      "use a new run folder")
        ckpt.save(step, state, _record(cfg))
    finally:
        ckpt.close()
    write_json_atomic(run_dir / "pretrain_metrics.json", {"val": val, "history": history, **_record(cfg)})


def restore(run_dir: str | os.PathLike) -> PretrainState:
    """The newest pretraining state of ``run_dir``, rebuilt from the config saved inside it."""
    path = Path(run_dir)
    if not (path / "checkpoints").is_dir():
        raise FileNotFoundError(f"pretrained encoder checkpoint {run_dir} not found (no {path / 'checkpoints'}): "
                                f"{MAKE_HINT}")
    ckpt = RunCheckpointer(path, read_only=True, async_save=False)
    try:
        step = ckpt.latest_step()
        if step is None:
            raise FileNotFoundError(f"{path / 'checkpoints'} holds no checkpoint: {MAKE_HINT}")
        record = ckpt.read_config(step)
        if "pretrain" not in record:
            raise ValueError(f"{run_dir} is not a pretraining run (its checkpoint config has {sorted(record)}); "
                             f"{MAKE_HINT}")
        cfg = PretrainConfig.from_dict(record["pretrain"])
        model_cfg = dcap.get_config(cfg.model_preset, **record["model"])
        spec = dataclasses.replace(PretrainSpec.of(cfg), model=model_cfg)
        abstract = jax.eval_shape(functools.partial(create_state, spec, cfg.seed))
        return ckpt.restore(step, abstract)
    finally:
        ckpt.close()


def _shapes(tree: Any) -> dict[str, tuple]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {"/".join(str(getattr(k, "key", k)) for k in path): tuple(np.shape(v)) for path, v in flat}


def encoder_shapes(model_cfg: DCAPConfig) -> dict[str, tuple]:
    """Parameter path -> shape of dCAP's encoder for ``model_cfg`` (nothing allocated)."""
    images, ego, valid, tokens = dcap.example_inputs(model_cfg, abstract=True)
    extra = dcap.example_hitch_inputs(model_cfg, abstract=True)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    shapes = jax.eval_shape(lambda k, im, e, v, x: dcap.DCAP(model_cfg).init(k, im, e, v, tokens=tokens, **x),
                            key, images, ego, valid, extra)
    return _shapes(shapes["params"]["encoder"])


def load_encoder_params(run_dir: str | os.PathLike, model_cfg: DCAPConfig) -> Any:
    """``params["encoder"]`` of a pretraining run, checked against ``model_cfg``'s encoder.

    Raises FileNotFoundError (naming ``make pretrain``) when there is no checkpoint, ValueError
    naming both shapes when the checkpoint's encoder does not fit the config.
    """
    if model_cfg.token_input or not model_cfg.use_images:
        raise ValueError("pretrained_encoder is set but this model has no encoder (token_input or use_images=False)")
    state = restore(run_dir)
    enc = state.params["params"]["encoder"]
    got, want = _shapes(enc), encoder_shapes(model_cfg)
    if got != want:
        diffs = [f"{k}: checkpoint {got.get(k, 'absent')}, config {want.get(k, 'absent')}"
                 for k in sorted(set(got) | set(want)) if got.get(k) != want.get(k)]
        fields = lambda c: ", ".join(f"{f}={getattr(c, f)}" for f in ENCODER_FIELDS)  # noqa: E731
        raise ValueError(
            f"the pretrained encoder in {run_dir} does not match this model's encoder ({len(diffs)} parameters "
            f"differ; first: {'; '.join(diffs[:3])}). Checkpoint encoder: {fields(state.spec.model)}; config "
            f"encoder: {fields(model_cfg)}. Pretrain with the same encoder fields (make pretrain) or change the "
            "model config."
        )
    return enc


def with_encoder(params: Any, encoder: Any) -> Any:
    """``params`` (a DCAP variables dict) with ``params["params"]["encoder"]`` replaced."""
    inner = dict(params["params"])
    inner["encoder"] = encoder
    return {**params, "params": inner}
