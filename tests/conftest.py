"""Shared test setup: small sizes, CPU-friendly XLA settings, a persistent compilation cache."""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# Compiled XLA programs persist across test processes and runs (the other pytest worker, a second
# `make test`); the folder is under the ignored runs/. Set in the environment, before JAX is
# imported, so that the processes tests spawn (dataset workers, the 4-device training run, the
# notebook's kernel) read and write the same cache.
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "runs", "jax-cache")
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("DCAP_JAX_CACHE", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")

import jax  # noqa: E402,F401

import articulated_sim  # noqa: E402,F401  (imports mujoco.mjx quietly before any test module does)
