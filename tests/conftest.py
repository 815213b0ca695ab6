"""Shared test setup: small sizes, CPU-friendly XLA settings, a persistent compilation cache."""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# Compiled XLA programs persist across test processes and runs (the other pytest worker, a second
# `make test`); the folder is under the ignored runs/. Set in the environment, before JAX is
# imported, so that the processes tests spawn (dataset workers, the 4-device training run, the
# notebook's kernel) read and write the same cache.
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "runs", "jax-cache")
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("DCAP_JAX_CACHE", _CACHE)
# Every program, however short its compile: the other worker and the spawned processes compile the
# same small eager ops (4,670 of them under 0.3 s each, 180 s in all, in a profile of 2026-12-20).
# Threshold 0 against JAX's 1 s, one run each on an empty cache (2-core CPU, 2026-12-22): 9 min 53 s
# of pytest against 10 min 32 s, 1,159 s of CPU against 1,233 s; the fresh clone that followed
# took 10 min 30 s, so the gain is within the run-to-run spread. Kept: a second run loads more.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# XLA:CPU's legacy elemental emitters instead of its fusion emitters: the MJX rollout compiles in
# 18 s instead of 28-35 s and runs 10x faster (0.07-0.10 s against 0.8-1.3 s, benchmarks.md).
# LLVM's optimization level 0 for the test processes (the library keeps XLA's default): nearly all
# of the suite is compiling small programs once. Two empty-cache runs of the whole suite back to
# back on the quiet 2-core CPU (2026-12-24): 381 s wall / 727 s CPU against 455 s / 871 s (on
# 2026-12-16, before the legacy emitters above, the long rollouts had lost more than it saved).
# Numerics change by float32 rounding only (two tests compare separate programs within a few
# ulps). `DCAP_TEST_OPT_LEVEL=` (empty) keeps XLA's default.
_OPT = os.environ.get("DCAP_TEST_OPT_LEVEL", "0")
for _flag in ("--xla_cpu_use_fusion_emitters=false", f"--xla_backend_optimization_level={_OPT}" if _OPT else ""):
    if _flag and _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

import jax  # noqa: E402,F401
from fast_compile import unroll_cpu_threefry  # noqa: E402

import articulated_sim  # noqa: E402,F401  (imports mujoco.mjx quietly before any test module does)

unroll_cpu_threefry()

# The costliest test files, longest first (seconds of a fresh-cache run on the 2-core CPU). With
# `-n 2 --dist loadfile` a worker takes the next file whenever it is free, so starting the long
# files first leaves the short ones (every file not named here, in collection order) to fill the
# gaps, and both workers finish together. xdist's own order (files with the most tests first) sent
# long files of few tests (the notebook, test_randomize, test_hitch_head) last: one worker then ran
# on alone for over a minute.
_COSTLIEST_FIRST = (
    "dcap_jax/test_pretrain.py",
    "articulated_sim/test_dataset.py",
    "dcap_jax/test_train.py",
    "dcap_jax/test_models.py",
    "dcap_jax/test_uncertainty.py",
    "dcap_jax/test_fusion.py",
    "articulated_sim/test_randomize.py",
    "dcap_jax/test_hitch_head.py",
    "articulated_sim/test_render.py",
    "articulated_sim/test_rollout.py",
    "test_notebook.py",
    "dcap_jax/test_experiments.py",
)
_TESTS = os.path.dirname(os.path.abspath(__file__))


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order set below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_COSTLIEST_FIRST)}
    # Stable: tests keep their order within a file, the other files theirs.
    items.sort(key=lambda item: rank.get(os.path.relpath(item.path, _TESTS), len(rank)))
