"""Typed training configs: what a run needs, saved as JSON beside its checkpoints.

Experiment files (``experiments/configs/*.py``) return a :class:`TrainConfig` from ``get_config()``;
``override`` applies ``key.sub=value`` strings from the command line on top of one.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Iterable

import jax.numpy as jnp
import numpy as np

from dcap_jax.augment import AugmentConfig
from dcap_jax.models import dcap
from dcap_jax.stt4at import geometry as geo
from dcap_jax.stt4at.reader import EGO_MOTION_SOURCES
from dcap_jax.truck_inputs import KINEMATIC_STARTS


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Adam with an optional warmup and cosine decay (the paper uses a constant 1e-4)."""

    learning_rate: float = 1e-4
    schedule: str = "constant"  # "constant" or "cosine"
    warmup_steps: int = 0
    end_lr_fraction: float = 0.0  # cosine: final lr = learning_rate * end_lr_fraction
    b1: float = 0.9
    b2: float = 0.999
    grad_clip_norm: float = 0.0  # 0 disables clipping


@dataclasses.dataclass(frozen=True)
class LossConfig:
    w_trans: float = 1.0
    w_rot: float = 1.0
    # Laplace NLL of the predicted error scales (model.uncertainty=True needs w_nll > 0; 0 is the paper);
    # whether it also trains the pose is model.uncertainty_joint.
    w_nll: float = 0.0


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the exported benchmark lives and how it is read."""

    root: str = "data/default"
    train_split: str = "train"
    val_split: str = "val"
    worker_count: int = 0
    generate_preset: str = "default"  # what `make train` generates when root is missing
    # CTA's ego motion and the kinematic prior: "poses" (the export's true ego poses) or "odometry"
    # (the tractor's noisy wheel speed and gyro, the hitch-kinematics baseline's own input).
    ego_motion: str = "poses"
    generate_args: tuple[str, ...] = ()  # extra generator flags then, e.g. ("--rig", "mirror")
    # Train only on the scenes of these trailer types (empty: all) and measure only their truck
    # geometry; a scene of another type (validation, test) gets the nearest known type's geometry
    # and static calibration: a trailer type held out of training.
    trailer_types: tuple[str, ...] = ()
    # Where the kinematic prior starts each clip: "zero" (what a vision-only calibrator knows) or
    # "trailer_vo" (the trailer cameras' yaw, online: runner.trailer_vo_articulation; the streaming
    # calibrator computes it with a trailer_vo.TrailerYawCue) or "trailer_vo_cue" (the same, the
    # axle's travel along the cue's own articulation: runner.measure_trailer_vo travel="cue"; batch only).
    kinematic_start: str = "zero"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs; saved as JSON beside its checkpoints.

    ``model`` is a dict of overrides applied on top of the ``model_preset`` of
    :func:`dcap_jax.models.dcap.get_config` (e.g. ``use_cca``, ``use_cta``, ``frozen_encoder``:
    the paper freezes its pretrained VGGT, a randomly initialised stub may be trained); the
    resolved model config is saved too, and its ``image_size`` is what the data is resized to.
    """

    name: str = "default"
    model_preset: str = "tiny"
    model: dict = dataclasses.field(default_factory=dict)
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    data: DataConfig = DataConfig()
    batch_size: int = 4  # global, over all devices and processes
    num_epochs: int = 24
    seed: int = 0
    log_every: int = 10
    eval_every_epochs: int = 1
    ckpt_every_steps: int = 0  # extra saves between epochs; 0 = only at epoch ends
    keep_last: int = 3
    keep_best: int = 1
    max_eval_batches: int = 0  # 0 = the whole validation split
    augment: AugmentConfig = AugmentConfig()  # training-time image augmentation (off by default)
    static_pose_prior: bool = True  # experiments.train starts the pose head at the static calibration
    # A pretraining run folder (`make pretrain`: runs/pretrain) whose encoder replaces the random one
    # at the start of a fresh run; frozen or fine-tuned as model.frozen_encoder says. "": random.
    pretrained_encoder: str = ""
    distributed: bool = False  # call jax.distributed.initialize (multi-host)

    def validate(self) -> None:
        """Raise ValueError naming the first bad field; called before anything compiles."""
        checks = [
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.num_epochs >= 1, f"num_epochs must be >= 1, got {self.num_epochs}"),
            (self.log_every >= 1, f"log_every must be >= 1, got {self.log_every}"),
            (self.eval_every_epochs >= 1, f"eval_every_epochs must be >= 1, got {self.eval_every_epochs}"),
            (self.ckpt_every_steps >= 0, f"ckpt_every_steps must be >= 0, got {self.ckpt_every_steps}"),
            (self.keep_last >= 1, f"keep_last must be >= 1, got {self.keep_last}"),
            (self.keep_best >= 0, f"keep_best must be >= 0, got {self.keep_best}"),
            (self.max_eval_batches >= 0, f"max_eval_batches must be >= 0, got {self.max_eval_batches}"),
            (self.optim.learning_rate > 0, f"optim.learning_rate must be > 0, got {self.optim.learning_rate}"),
            (self.optim.schedule in ("constant", "cosine"),
             f"optim.schedule must be 'constant' or 'cosine', got {self.optim.schedule!r}"),
            (self.optim.warmup_steps >= 0, f"optim.warmup_steps must be >= 0, got {self.optim.warmup_steps}"),
            (self.optim.grad_clip_norm >= 0, f"optim.grad_clip_norm must be >= 0, got {self.optim.grad_clip_norm}"),
            (self.loss.w_trans >= 0 and self.loss.w_rot >= 0 and self.loss.w_trans + self.loss.w_rot > 0,
             f"loss weights must be >= 0 and not both 0, got {self.loss}"),
            (self.data.ego_motion in EGO_MOTION_SOURCES,
             f"data.ego_motion must be one of {EGO_MOTION_SOURCES}, got {self.data.ego_motion!r}"),
            (self.data.kinematic_start in KINEMATIC_STARTS,
             f"data.kinematic_start must be one of {KINEMATIC_STARTS}, got {self.data.kinematic_start!r}"),
            (self.loss.w_nll >= 0, f"loss.w_nll must be >= 0, got {self.loss.w_nll}"),
            ((self.loss.w_nll > 0) == bool(self.model.get("uncertainty", False)),
             "model.uncertainty=true and loss.w_nll > 0 go together (an untrained scale head, or an NLL "
             f"without scales); got model.uncertainty={self.model.get('uncertainty', False)}, "
             f"loss.w_nll={self.loss.w_nll}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        self.augment.validate()

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def model_config(self) -> dcap.DCAPConfig:
        """The model's ``DCAPConfig``: the preset plus the ``model`` overrides."""
        return dcap.get_config(self.model_preset, **self.model)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError (a typo must not pass silently)."""
        return _dataclass_from_dict(cls, d)


def _dataclass_from_dict(cls, d: dict):
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}; known: {sorted(names)}")
    kwargs = {}
    for key, value in d.items():
        default = getattr(cls(), key) if key in names else None
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = _dataclass_from_dict(type(default), value)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def override(cfg, assignments: Iterable[str]):
    """Apply ``key.sub=value`` strings (values parsed as JSON, else kept as strings) to a TrainConfig
    (or any config dataclass with ``to_dict`` / ``from_dict``, e.g. ``PretrainConfig``)."""
    d = cfg.to_dict()
    for item in assignments:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key=value (e.g. optim.learning_rate=3e-4)")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = d
        parts = key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"override {key!r}: {part!r} is not a config section")
            node = node[part]
        if parts[-1] not in node and node is not d.get("model"):
            raise ValueError(f"override {key!r}: unknown field {parts[-1]!r}")
        node[parts[-1]] = value
    return type(cfg).from_dict(d)


def with_pose_prior(cfg: TrainConfig, T_front_rear: np.ndarray) -> TrainConfig:
    """``cfg`` whose model starts from the pose ``T_front_rear`` (4, 4), e.g. the static calibration.

    The refinement then learns the articulation-dependent correction instead of crawling ~15 m of
    translation from the origin at lr 1e-4.
    """
    enc = np.asarray(geo.pose_to_encoding(jnp.asarray(T_front_rear, jnp.float32)), np.float64)
    return dataclasses.replace(cfg, model={**cfg.model, "pose_prior": [round(float(v), 6) for v in enc]})

