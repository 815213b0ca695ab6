"""Timing helpers shared by every benchmark: warm-up outside the clock, block_until_ready, medians.

Benchmarks print one markdown row per figure together with the machine and the JAX backend, so a
table in docs/benchmarks.md can be pasted from their output.
"""

from __future__ import annotations

import functools
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def machine() -> str:
    """A short description of where this runs, e.g. ``'NVIDIA H100 80GB HBM3 (gpu)'`` or ``'2-core CPU'``."""
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return f"{os.cpu_count()}-core CPU ({platform.processor() or platform.machine()})"
    return f"{dev.device_kind} ({dev.platform})"


def time_fn(fn: Callable[..., Any], *args: Any, warmup: int = 2, repeats: int = 10, min_time: float = 0.0) -> dict:
    """Median wall time of ``fn(*args)`` in seconds, compiled and warmed up outside the clock.

    Returns ``{"median": s, "min": s, "runs": n}``; repeats continue until both ``repeats`` runs
    and ``min_time`` seconds are reached so that fast functions get enough samples.
    """
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return {"median": statistics.median(times), "min": min(times), "runs": len(times)}


def random_params(abstract: Any, seed: int = 0, std: float = 0.02) -> Any:
    """Arrays of the shapes and dtypes in ``abstract`` (say ``jax.eval_shape(model.init, ...)``).

    Ones for norm scales, zeros for biases, N(0, std) elsewhere: only shapes matter for time and
    memory. Skips compiling Flax's ``init``, whose program holds the forward pass and one random
    draw per parameter: the full model's init did not compile within 235 s on an H100.
    """
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    out = []
    for (path, leaf), key in zip(leaves, keys, strict=True):
        name = str(getattr(path[-1], "key", path[-1])) if path else ""
        if name == "scale":
            out.append(jnp.ones(leaf.shape, leaf.dtype))
        elif name == "bias" or not jnp.issubdtype(leaf.dtype, jnp.floating):
            out.append(jnp.zeros(leaf.shape, leaf.dtype))
        else:
            out.append(_normal(key, leaf.shape, jnp.dtype(leaf.dtype), std))
    return jax.tree_util.tree_unflatten(treedef, out)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _normal(key: jax.Array, shape: tuple[int, ...], dtype: Any, std: float) -> jax.Array:
    """One compile per (shape, dtype): the full model has 1,620 leaves of 28 shapes."""
    return (std * jax.random.normal(key, shape, jnp.float32)).astype(dtype)


def peak_memory_bytes() -> int | None:
    """Peak device memory in bytes where the backend reports it (GPUs), else None."""
    stats = jax.devices()[0].memory_stats()
    if not stats:
        return None
    return stats.get("peak_bytes_in_use")


def header(title: str) -> str:
    return f"## {title}\nmachine: {machine()}; jax {jax.__version__}, backend {jax.default_backend()}\n"
