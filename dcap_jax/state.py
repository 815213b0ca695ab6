"""What training carries from step to step: the static ``StepSpec``, the ``TrainState`` pytree,
the optimizer and the fresh state. Shared by :mod:`dcap_jax.train` (the steps and the loop) and
:mod:`dcap_jax.checkpoint` (which rebuilds a state's shapes to restore it).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dcap_jax.augment import AugmentConfig
from dcap_jax.configs import LossConfig, OptimConfig
from dcap_jax.models import dcap


@dataclasses.dataclass(frozen=True)
class StepSpec:
    """The static (hashable) part of a TrainState: what the step functions are compiled for."""

    model: Any  # DCAPConfig (frozen dataclass)
    optim: OptimConfig
    loss: LossConfig
    total_steps: int  # decay horizon of a cosine schedule; 0 for a constant one
    augment: AugmentConfig = AugmentConfig()


@struct.dataclass
class TrainState:
    """Everything that changes during training. Only the pytree fields are checkpointed.

    ``rng`` is the run's base key (never split in place); the key of step ``s`` is
    ``fold_in(rng, s)``, which keeps a resumed run on the same random stream.
    """

    params: Any
    opt_state: Any
    step: jax.Array  # () int32, number of updates applied
    rng: jax.Array  # (2,) uint32
    spec: StepSpec = struct.field(pytree_node=False)


def learning_rate_schedule(optim: OptimConfig, total_steps: int) -> optax.Schedule:
    if optim.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0 if optim.warmup_steps else optim.learning_rate,
            peak_value=optim.learning_rate,
            warmup_steps=optim.warmup_steps,
            decay_steps=max(total_steps, optim.warmup_steps + 1),
            end_value=optim.learning_rate * optim.end_lr_fraction,
        )
    if optim.warmup_steps:
        return optax.join_schedules(
            [optax.linear_schedule(0.0, optim.learning_rate, optim.warmup_steps),
             optax.constant_schedule(optim.learning_rate)],
            [optim.warmup_steps],
        )
    return optax.constant_schedule(optim.learning_rate)


def trainable_tree(params: Any, spec: StepSpec) -> Any:
    """Pytree of bools like ``params``: True where the optimizer updates the leaf."""
    return dcap.trainable_mask(params, spec.model)


def make_optimizer(spec: StepSpec) -> optax.GradientTransformation:
    """Adam on the trainable leaves; frozen leaves get zero updates and no Adam moments."""
    adam = optax.adam(learning_rate_schedule(spec.optim, spec.total_steps), b1=spec.optim.b1, b2=spec.optim.b2)
    if spec.optim.grad_clip_norm > 0:
        adam = optax.chain(optax.clip_by_global_norm(spec.optim.grad_clip_norm), adam)
    labels = lambda params: jax.tree.map(  # noqa: E731
        lambda m: "train" if m else "frozen", trainable_tree(params, spec)
    )
    return optax.multi_transform({"train": adam, "frozen": optax.set_to_zero()}, labels)


def model_inputs(batch: dict) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``images`` uint8 (B, Q, S, H, W, 3) -> float32 in [0, 1]; ego motion (B, Q, 3); valid (B, Q)."""
    images = batch["images"]
    if images.dtype == jnp.uint8:
        images = images.astype(jnp.float32) / 255.0
    return images, batch["ego_motion"].astype(jnp.float32), batch["history_valid"].astype(bool)


EXTRA_KEYS = ("arms", "kin", "camera_mask")
"""Optional batch fields passed to the model by keyword (see ``DCAP.__call__``)."""


def extra_inputs(batch: dict) -> dict:
    """The model's keyword inputs that ``batch`` carries: ``arms (B, 2, 4, 4)``, ``kin (B, 2)``,
    ``camera_mask (B, S)``."""
    return {k: batch[k] for k in EXTRA_KEYS if k in batch}


def init_params(model_cfg: Any, example_batch: dict, init_key: jax.Array) -> Any:
    """The model's fresh parameters (Flax ``init``) from ``init_key``; ``example_batch`` as in
    :func:`create_train_state`."""
    images, ego, valid = model_inputs(example_batch)
    return dcap.DCAP(model_cfg).init(init_key, images, ego, valid, **extra_inputs(example_batch))


def init_optimizer(spec: StepSpec, params: Any) -> Any:
    """The optimizer state of :func:`make_optimizer` for ``params``."""
    return make_optimizer(spec).init(params)


def create_train_state(spec: StepSpec, example_batch: dict, seed: int, init: Callable = init_params,
                       init_opt: Callable = init_optimizer) -> TrainState:
    """Fresh state: model params from ``seed`` and an optimizer state.

    ``example_batch`` needs the shapes of one batch (a batch of size 1 is enough). ``init`` and
    ``init_opt`` stand in for :func:`init_params` and :func:`init_optimizer` (e.g. their jitted
    programs, ``train.init_state_jit``).
    """
    init_key, run_key = jax.random.split(jax.random.PRNGKey(seed))
    params = init(spec.model, example_batch, init_key)
    return TrainState(
        params=params,
        opt_state=init_opt(spec, params),
        step=jnp.zeros((), jnp.int32),
        rng=run_key,
        spec=spec,
    )

