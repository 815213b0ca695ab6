"""Physics throughput: scenario-frames per second of ``rollout_batch`` for N parallel scenarios.

Run::

    .venv/bin/python -m benchmarks.bench_physics                 # N = 1, 16, 128; 20 s scenarios
    .venv/bin/python -m benchmarks.bench_physics --sizes 16 --duration 10 --randomized

Each size compiles once (reported separately), then runs ``--repeats`` times on fresh keys; the
best run counts. A scenario-frame is one 10 Hz frame of one scenario (10 MJX substeps plus the
recorded ground truth). Expect on the 2-core CPU machine: about 4,400 scenario-frames/s at N = 16
(the prototype's figure), compile 10-30 s per size.
"""

from __future__ import annotations

import argparse
import logging
import time

import jax

from articulated_sim import randomize, rollout, scenarios, truck

log = logging.getLogger("bench_physics")


def bench(n: int, duration: float, repeats: int, randomized: bool) -> dict[str, float]:
    """Compile time and best throughput for one batch size."""
    model = truck.make_model()
    shares = scenarios.FRAME_SHARES
    if duration < 20.0:  # the longest maneuvers need about 20 s; keep the short benchmark well-defined
        shares = {"straight": 0.5, "single_turn": 0.25, "lane_change": 0.25}
    sc = scenarios.sample_scenarios(jax.random.key(0), n, duration=duration, shares=shares)
    keys = jax.random.split(jax.random.key(1), n)
    if randomized:
        model_v, axes = randomize.domain_randomize(model, keys)

        def run(keys):
            return rollout.rollout_randomized(model_v, axes, sc, keys)
    else:

        def run(keys):
            return rollout.rollout_batch(model, sc, keys)

    t0 = time.perf_counter()
    jax.block_until_ready(run(keys))
    first = time.perf_counter() - t0
    best = float("inf")
    for r in range(repeats):
        keys = jax.random.split(jax.random.key(2 + r), n)
        t0 = time.perf_counter()
        jax.block_until_ready(run(keys))
        best = min(best, time.perf_counter() - t0)
    frames = n * sc.num_frames
    return {"n": n, "frames": frames, "compile_s": first - best, "run_s": best, "frames_per_s": frames / best}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 16, 128])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--randomized", action="store_true", help="per-sample randomized trucks")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log.info("backend %s, devices %s", jax.default_backend(), jax.devices())
    log.info("%6s %8s %10s %9s %16s", "N", "frames", "compile_s", "run_s", "scen-frames/s")
    for n in args.sizes:
        r = bench(n, args.duration, args.repeats, args.randomized)
        log.info("%6d %8d %10.1f %9.2f %16.0f", r["n"], r["frames"], r["compile_s"], r["run_s"], r["frames_per_s"])


if __name__ == "__main__":
    main()
