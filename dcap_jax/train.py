"""Training dCAP: the pure step functions, evaluation and the loop (configs: :mod:`dcap_jax.configs`,
state: :mod:`dcap_jax.state`, input pipeline: :mod:`dcap_jax.data`, checkpoints: :mod:`dcap_jax.checkpoint`).

The paper's recipe (Sec. 4.1): Adam, learning rate 1e-4, batch size 4, 24 epochs, L1 translation
plus L1 rotation loss with weight 1.0 each, three consecutive frames per sample, encoder frozen.

Data parallelism goes through ``jax.sharding``: one ``Mesh`` over every device of every process,
the batch axis sharded over it, parameters and optimizer state replicated. The same code runs on
one CPU, on forced host devices (``--xla_force_host_platform_device_count``), on one GPU or many
and, with ``TrainConfig.distributed``, on several hosts (``jax.distributed.initialize``; every
process then reads its own shard of the data).

Resuming is exact: the data order is a function of ``(seed, epoch)``, the step key is
``fold_in(state.rng, state.step)``, and the state (params, optimizer, step, rng) is checkpointed, so
a run killed and restarted from its folder ends with the parameters of an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tensorboardX import SummaryWriter
from tqdm import tqdm

from dcap_jax import augment, losses, metrics, pretrain
from dcap_jax.checkpoint import CONFIG_FILE, RunCheckpointer, write_json_atomic
from dcap_jax.configs import LossConfig, TrainConfig
from dcap_jax.data import BatchSource
from dcap_jax.models import dcap
from dcap_jax.state import (
    StepSpec,
    TrainState,
    create_train_state,
    extra_inputs,
    init_optimizer,
    init_params,
    learning_rate_schedule,
    make_optimizer,
    model_inputs,
    trainable_tree,
)
from dcap_jax.stt4at import geometry as geo

log = logging.getLogger(__name__)

DATA_AXIS = "data"
METRICS_FILE = "metrics.jsonl"
TB_DIR = "tb"
BATCH_KEYS = ("images", "ego_motion", "history_valid", "T_front_rear")
"""Batch fields the step functions read; other fields stay on the host."""
OPTIONAL_KEYS = ("arms", "kin", "camera_mask")
"""Batch fields the step functions read where the source provides them (hitch head, kinematic prior,
cameras a health check masked out)."""


def _device_keys(batch: dict) -> list[str]:
    return list(BATCH_KEYS) + [k for k in OPTIONAL_KEYS if k in batch]


# --------------------------------------------------------------------------------------------
# The pure step functions
# --------------------------------------------------------------------------------------------


def _pose_loss(out: dict, T_target: jax.Array, loss_cfg: LossConfig, model_cfg: dcap.DCAPConfig):
    return losses.pose_loss(out["pose_enc"], T_target, w_trans=loss_cfg.w_trans, w_rot=loss_cfg.w_rot,
                            log_scale=out.get("log_scale"), w_nll=loss_cfg.w_nll,
                            nll_pose_grad=model_cfg.uncertainty_joint)


def pose_batch_errors(T_pred: jax.Array, T_gt: jax.Array) -> dict[str, jax.Array]:
    """In-jit per-frame ΔT (m) and rotation error (rad) for training logs. ``(B, 4, 4) x2 -> {(B,)}``.

    Reported results use the float64 host metrics of :mod:`dcap_jax.metrics` instead.
    """
    return {
        "dT": jnp.linalg.norm(T_pred[..., :3, 3] - T_gt[..., :3, 3], axis=-1),
        "rra_rad": geo.rotation_angle(T_pred[..., :3, :3], T_gt[..., :3, :3]),
    }


def train_step(state: TrainState, batch: dict, key: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
    """One Adam update on a batch; pure, meant for ``jax.jit(train_step, donate_argnums=0)``.

    Args:
      state: the TrainState (its ``spec`` selects the model, optimizer and loss weights).
      batch: images (B, Q, S, H, W, 3) uint8 or float, ego_motion (B, Q, 3), history_valid (B, Q),
        T_front_rear (B, Q, 4, 4), and arms (B, 2, 4, 4) / kin (B, 2) where the model takes them;
        the target is the last frame.
      key: randomness of this step (dropout, ``spec.augment``), normally ``fold_in(state.rng, state.step)``.

    Returns:
      the new state and scalar metrics (loss terms, batch ΔT / RRA of the last refinement
      iteration, gradient norm, learning rate).
    """
    spec = state.spec
    model = dcap.DCAP(spec.model)
    tx = make_optimizer(spec)
    images, ego, valid = model_inputs(batch)
    extra = extra_inputs(batch)
    if spec.augment.active:
        images, camera_mask, _ = augment.augment_batch(
            jax.random.fold_in(key, 1), images, extra.get("camera_mask"), spec.augment
        )
        if camera_mask is not None:
            extra["camera_mask"] = camera_mask
    T_target = batch["T_front_rear"][:, -1].astype(jnp.float32)
    mask = trainable_tree(state.params, spec)

    def loss_fn(params):
        # stop_gradient on frozen leaves lets XLA drop their backward pass entirely.
        params = jax.tree.map(lambda p, m: p if m else jax.lax.stop_gradient(p), params, mask)
        out = model.apply(params, images, ego, valid, **extra, rngs={"dropout": key})
        loss, aux = _pose_loss(out, T_target, spec.loss, spec.model)
        return loss, (aux, out["pose_enc"])

    (loss, (aux, pose_enc)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    errors = pose_batch_errors(geo.encoding_to_pose(pose_enc[:, -1]), T_target)
    logs = {
        "loss": loss,
        "grad_norm": optax.tree.norm(jax.tree.map(lambda g, m: g if m else jnp.zeros_like(g), grads, mask)),
        "lr": learning_rate_schedule(spec.optim, spec.total_steps)(state.step),
        "dT": jnp.mean(errors["dT"]),
        "rra_rad": jnp.mean(errors["rra_rad"]),
        **{k: v for k, v in aux.items() if jnp.ndim(v) == 0},
    }
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), logs


def predict_step(params: Any, batch: dict, model_cfg: Any) -> dict[str, jax.Array]:
    """Predictions for the last frame of each sample: ``{"T_pred": (B, 4, 4)}``, plus
    ``"log_scale" (B, 6)`` (the predicted Laplace scales of the pose error) with ``model_cfg.uncertainty``."""
    images, ego, valid = model_inputs(batch)
    extra = extra_inputs(batch)
    out = dcap.DCAP(model_cfg).apply(params, images, ego, valid, **extra)
    pose_enc = dcap.apply_inference_rules(model_cfg, out["pose_enc"], extra.get("kin"), extra.get("arms"))
    return {"T_pred": geo.encoding_to_pose(pose_enc[:, -1]),
            **({"log_scale": out["log_scale"]} if "log_scale" in out else {})}


# --------------------------------------------------------------------------------------------
# Devices and data
# --------------------------------------------------------------------------------------------


def make_mesh() -> Mesh:
    """A 1-D mesh over every device of every process; the batch axis is split over it."""
    return Mesh(np.asarray(jax.devices()), (DATA_AXIS,))


def shard_batch(batch: dict, mesh: Mesh, whole: bool = False) -> dict:
    """Host batch -> global arrays sharded along the batch axis.

    ``whole=False``: the batch holds this process's rows of the global batch (training).
    ``whole=True``: every process holds the same, whole batch (evaluation) and keeps its slice.
    """
    sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
    return {
        k: jax.make_array_from_process_local_data(
            sharding, np.asarray(batch[k]), global_shape=np.shape(batch[k]) if whole else None
        )
        for k in _device_keys(batch)
    }


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------

_predict_jit = jax.jit(predict_step, static_argnames="model_cfg")


def predict_source(params: Any, model_cfg: Any, source: BatchSource, mesh: Mesh, max_batches: int = 0) -> dict:
    """Run the model over a source; returns host arrays over its N frames.

    ``{"T_pred": (N, 4, 4), "T_gt": (N, 4, 4), "articulation": (N,), "maneuver": (N,), ...}`` (and
    ``"log_scale" (N, 6)`` with ``model_cfg.uncertainty``); batches may carry ``camera_mask (B, S)``;
    the target is the last frame of each sample. Every process must read the whole source (the
    devices split each batch); batches whose size is not a multiple of the device count are
    padded and the padding dropped.
    """

    n_dev = mesh.devices.size
    out: dict[str, list] = {}
    for i, batch in enumerate(source.epoch(0)):
        if max_batches and i >= max_batches:
            break
        n = len(batch["images"])
        pad = (-n) % n_dev
        padded = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) if pad else v for k, v in batch.items()}
        pred = _predict_jit(params, shard_batch(padded, mesh, whole=True), model_cfg)
        for key, value in pred.items():
            out.setdefault(key, []).append(np.asarray(multihost_utils.process_allgather(value, tiled=True))[:n])
        out.setdefault("T_gt", []).append(np.asarray(batch["T_front_rear"])[:, -1])
        for key in ("articulation", "maneuver", "scene_index", "frame_index"):
            if key in batch:
                v = np.asarray(batch[key])
                out.setdefault(key, []).append(v[:, -1] if v.ndim > 1 else v)
    if not out:
        raise ValueError("the evaluation source yielded no batch")
    return {k: np.concatenate(v) for k, v in out.items()}


def pose_summary(T_pred: np.ndarray, T_gt: np.ndarray) -> dict[str, float]:
    """Mean ``dT``, ``dx``, ``dy``, ``dz`` (m), ``rra_rad``, ``rra_deg`` and ``n`` over frames."""
    return metrics.summarize(metrics.pose_errors(T_pred, T_gt))


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


class NonFiniteLossError(FloatingPointError):
    """Training hit a NaN or infinite loss."""


@dataclasses.dataclass
class TrainResult:
    state: TrainState
    run_dir: Path
    val_metrics: dict[str, float]  # of the final evaluation
    resumed_from: int | None  # the step restored at start, None for a fresh run


train_step_jit = jax.jit(train_step, donate_argnums=0)
"""``train_step`` compiled once per StepSpec and batch shape, the state's buffers donated."""
init_params_jit = jax.jit(init_params, static_argnums=0)
"""``state.init_params`` compiled (eager initialisation rounds differently in the last bits): one
program per model config and input shapes, whatever the optimizer, loss or seed (configs that differ
only in what is trained, ``frozen_encoder``, give the same program: a persistent cache shares it)."""
_init_opt_state_jit = jax.jit(init_optimizer, static_argnums=0)


def init_state_jit(spec: StepSpec, example_batch: dict, seed: int) -> TrainState:
    """``create_train_state``, compiled: the parameters and the optimizer state as two programs, so
    that runs of one model with other optimizers, losses or seeds share the costly first (Flax's
    init of the model). The same bits as the one jitted ``create_train_state``."""
    return create_train_state(spec, example_batch, seed, init=init_params_jit, init_opt=_init_opt_state_jit)


def initialize_distributed(cfg: TrainConfig) -> None:
    """Join the multi-host job (coordinator and ids from the environment, e.g. SLURM or TPU pods)."""
    if cfg.distributed:
        jax.distributed.initialize()


def _check_sources(cfg: TrainConfig, train_source: BatchSource, mesh: Mesh) -> None:
    n_dev = mesh.devices.size
    if cfg.batch_size % n_dev:
        raise ValueError(
            f"batch_size {cfg.batch_size} is not divisible by the {n_dev} devices of the mesh; "
            f"use a multiple of {n_dev}"
        )
    if train_source.steps_per_epoch < 1:
        raise ValueError("the training source has no full batch: fewer samples than batch_size")


def _json_safe(d: dict) -> dict:
    return {k: (float(v) if np.ndim(v) == 0 and not isinstance(v, (str, int)) else v) for k, v in d.items()}


def train(
    cfg: TrainConfig,
    run_dir: str | os.PathLike,
    *,
    train_source: BatchSource,
    val_source: BatchSource | None = None,
    on_step: Callable[[int, dict], None] | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume) the run in ``run_dir``; returns the final state and validation metrics.

    ``on_step(step, metrics)`` is called after every update with host scalars (for notebooks and
    tests); an exception it raises aborts the run like a crash would.
    """
    cfg.validate()
    run_dir = Path(run_dir)
    mesh = make_mesh()
    _check_sources(cfg, train_source, mesh)
    model_cfg = cfg.model_config()
    spe = train_source.steps_per_epoch
    total_steps = cfg.num_epochs * spe
    # The horizon only shapes a cosine schedule; leaving it out otherwise lets runs of different
    # lengths share one compiled step.
    horizon = total_steps if cfg.optim.schedule == "cosine" else 0
    spec = StepSpec(model=model_cfg, optim=cfg.optim, loss=cfg.loss, total_steps=horizon, augment=cfg.augment)
    config_record = json.loads(json.dumps({"train": cfg.to_dict(), "model": dataclasses.asdict(model_cfg)}))
    # Checked before the run folder is claimed: a missing or mismatched checkpoint leaves nothing behind.
    pretrained = pretrain.load_encoder_params(cfg.pretrained_encoder, model_cfg) if cfg.pretrained_encoder else None
    _claim_run_dir(run_dir, config_record)

    replicated = NamedSharding(mesh, PartitionSpec())
    first = next(iter(train_source.epoch(0)))
    example = {k: np.asarray(first[k][:1]) for k in _device_keys(first)}
    dcap.validate_inputs(model_cfg, *model_inputs(example), **extra_inputs(example))
    abstract = jax.eval_shape(functools.partial(create_train_state, spec, seed=cfg.seed), example)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated), abstract)

    ckpt = RunCheckpointer(run_dir, keep_last=cfg.keep_last, keep_best=cfg.keep_best)
    restored = ckpt.restore_latest(abstract)
    if restored is None:
        state = init_state_jit(spec, example, cfg.seed)
        if pretrained is not None:
            # Adam's moments start at zero whatever the values, so swapping parameters after init is exact.
            state = state.replace(params=pretrain.with_encoder(state.params, pretrained))
            log.info("encoder initialised from %s (%s)", cfg.pretrained_encoder,
                     "frozen" if model_cfg.frozen_encoder else "fine-tuned")
        state, resumed_from = jax.device_put(state, replicated), None
    else:
        state, resumed_from = restored
        log.info("resuming %s from step %d", run_dir, resumed_from)
    step = int(jax.device_get(state.step))

    is_main = jax.process_index() == 0
    writer = (SummaryWriter(str(run_dir / TB_DIR), purge_step=step if resumed_from is not None else None)
              if is_main else None)
    metrics_log = open(run_dir / METRICS_FILE, "a") if is_main else None
    bar = tqdm(total=total_steps, initial=step, disable=not (progress and is_main), desc=cfg.name, unit="step")

    def emit(record: dict) -> None:
        if metrics_log is not None:
            metrics_log.write(json.dumps(_json_safe(record)) + "\n")
            metrics_log.flush()

    if resumed_from is not None:
        emit({"event": "resume", "step": step, "time": time.time()})
    val_metrics: dict[str, float] = {}
    t_last, step_last = time.perf_counter(), step
    try:
        while step < total_steps:
            epoch, offset = divmod(step, spe)
            for batch in train_source.epoch(epoch, start=offset):
                key = jax.random.fold_in(state.rng, step)
                state, m = train_step_jit(state, shard_batch(batch, mesh), key)
                step += 1
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                if not math.isfinite(m["loss"]):
                    emit({"event": "nonfinite_loss", "step": step, "loss": m["loss"]})
                    raise NonFiniteLossError(
                        f"loss became {m['loss']} at step {step} (epoch {epoch}); stopping. The last "
                        f"checkpoint ({ckpt.latest_step()}) in {ckpt.directory} is untouched: lower "
                        f"optim.learning_rate or set optim.grad_clip_norm and resume."
                    )
                if on_step is not None:
                    on_step(step, m)
                bar.update(1)
                if step % cfg.log_every == 0 or step == total_steps:
                    now = time.perf_counter()
                    m["steps_per_s"] = (step - step_last) / max(now - t_last, 1e-9)
                    t_last, step_last = now, step
                    bar.set_postfix(loss=f"{m['loss']:.4f}", dT=f"{m['dT']:.3f}", rra=f"{m['rra_rad']:.4f}")
                    emit({"split": "train", "step": step, "epoch": epoch, **m})
                    if writer is not None:
                        for k, v in m.items():
                            writer.add_scalar(f"train/{k}", v, step)
                end_of_epoch = step % spe == 0
                if end_of_epoch and ((step // spe) % cfg.eval_every_epochs == 0 or step == total_steps):
                    val_metrics = _evaluate(state, model_cfg, val_source, mesh, cfg)
                    emit({"split": "val", "step": step, "epoch": epoch, **val_metrics})
                    if writer is not None:
                        for k, v in val_metrics.items():
                            writer.add_scalar(f"val/{k}", v, step)
                    ckpt.save(step, state, config_record, metrics=val_metrics or None)
                elif end_of_epoch or (cfg.ckpt_every_steps and step % cfg.ckpt_every_steps == 0):
                    ckpt.save(step, state, config_record)
                if step >= total_steps:
                    break
    finally:
        bar.close()
        ckpt.close()
        if writer is not None:
            writer.close()
        if metrics_log is not None:
            metrics_log.close()
    if not val_metrics and val_source is not None:
        val_metrics = _evaluate(state, model_cfg, val_source, mesh, cfg)
    return TrainResult(state=state, run_dir=run_dir, val_metrics=val_metrics, resumed_from=resumed_from)


def _evaluate(state: TrainState, model_cfg, source: BatchSource | None, mesh: Mesh, cfg: TrainConfig) -> dict:
    if source is None:
        return {}
    # The network's own pose: the inference rules may replace it by the prior's on every frame (make
    # train's straight-road tau in session 14), and "best" must still choose between networks.
    raw_cfg = dataclasses.replace(model_cfg, straight_prior=0.0, prior_yaw=False)
    pred = predict_source(state.params, raw_cfg, source, mesh, cfg.max_eval_batches)
    return {f"val_{k}": v for k, v in pose_summary(pred["T_pred"], pred["T_gt"]).items()}


def _claim_run_dir(run_dir: Path, config_record: dict) -> None:
    """Write config.json, or check that a resumed run folder was made by the same config."""
    path = run_dir / CONFIG_FILE
    if path.exists():
        with open(path) as f:
            previous = json.load(f)
        if previous != config_record:
            diff = sorted(
                f"{sec}.{k}" for sec in config_record for k in set(config_record[sec]) | set(previous.get(sec, {}))
                if config_record[sec].get(k) != previous.get(sec, {}).get(k)
            )
            raise ValueError(
                f"{run_dir} was started with a different config (differs in {diff}); "
                "resume with the same config or use a new run folder"
            )
    elif jax.process_index() == 0:
        write_json_atomic(path, config_record)
