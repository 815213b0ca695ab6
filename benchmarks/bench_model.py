"""dCAP inference latency and memory: one streaming calibrator step (6 images in, pose out).

    python -m benchmarks.bench_model --preset tiny                    # CPU smoke run
    python -m benchmarks.bench_model --preset full --dtype bfloat16   # the paper's model, GPU

The paper reports 1.2 s per frame and 8.5-10 GB on an RTX A6000 (PyTorch, VGGT-1B + decoder).
Prints the machine header and a markdown row (preset, dtype, parameters, compile s, median step
ms, frames/s, peak device memory), then the same as one JSON line, and its progress on stderr.
Parameters are random (``common.random_params``, not the model's init): only shapes matter for
time and memory.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from dcap_jax.calibrator import calibrator_step, initial_state
from dcap_jax.models.dcap import DCAP, example_inputs, get_config, param_counts

log = logging.getLogger("bench_model")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="tiny", choices=["tiny", "base", "full"])
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--attention", default=None, choices=[None, "xla", "cudnn"], help="attention implementation")
    parser.add_argument("--no-cta", action="store_true")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--no-matmul-rate", action="store_true", help="skip measuring the matrix rate")
    args = parser.parse_args(argv)

    # Progress on stderr with the time since start, so a run cut off by a timeout shows how far it got.
    logging.basicConfig(level=logging.INFO, format="%(relativeCreated)8.0f ms %(name)s: %(message)s",
                        force=True)
    cfg = get_config(args.preset, dtype=args.dtype, attention_impl=args.attention, use_cta=not args.no_cta)
    counts = param_counts(cfg)
    images, ego, valid, _ = example_inputs(cfg, batch=1)
    log.info("%s %s, %.1f M parameters: initialising on %s", args.preset, args.dtype,
             sum(v for k, v in counts.items() if k != "trainable") / 1e6, jax.devices()[0])
    abstract = jax.eval_shape(DCAP(cfg).init, jax.random.key(0), images, ego, valid)
    params = jax.block_until_ready(common.random_params(abstract))
    state = initial_state(cfg)
    frame, ego_t = images[0, -1], ego[0, -1]
    mask = np.ones(cfg.num_cams, bool)

    # One compile serves the FLOP count and the timing (calling the jitted function afterwards
    # would compile the same step a second time: minutes for the full model).
    log.info("parameters ready; lowering the streaming step")
    t0 = time.perf_counter()
    lowered = calibrator_step.lower(cfg, params, state, frame, ego_t, mask)
    log.info("lowered in %.1f s; compiling", time.perf_counter() - t0)
    step = lowered.compile()
    jax.block_until_ready(step(params, state, frame, ego_t, mask))
    t_compile = time.perf_counter() - t0
    log.info("compiled and ran once: %.1f s", t_compile)
    flops = step_flops(lowered, step)
    rate = None
    if not args.no_matmul_rate:
        log.info("measuring the %s matmul rate", args.dtype)
        rate = matmul_rate(args.dtype)
    log.info("timing %d steps", args.repeats)
    timing = common.time_fn(step, params, state, frame, ego_t, mask, repeats=args.repeats)
    log.info("median step %.2f ms", 1e3 * timing["median"])
    peak = common.peak_memory_bytes()

    row = {
        "preset": args.preset,
        "dtype": args.dtype,
        "use_cta": cfg.use_cta,
        "image_size": list(cfg.image_size),
        "params_total": sum(v for k, v in counts.items() if k != "trainable"),
        "params_trainable": counts["trainable"],
        "compile_s": round(t_compile, 2),
        "step_ms": round(1e3 * timing["median"], 2),
        "frames_per_s": round(1.0 / timing["median"], 2),
        "peak_mem_gb": None if peak is None else round(peak / 2**30, 2),
        "gflop": None if flops is None else float(f"{flops / 1e9:.4g}"),
        "achieved_tflops": None if flops is None else float(f"{flops / timing['median'] / 1e12:.4g}"),
        "matmul_tflops": None if rate is None else float(f"{rate / 1e12:.4g}"),
        # The floor: the step's own FLOPs at the matrix rate measured in this process.
        "floor_ms": None if flops is None or rate is None else float(f"{1e3 * flops / rate:.4g}"),
    }
    print(common.header("dCAP streaming inference (one frame, 6 cameras)"))
    print("| preset | dtype | CTA | image | params (M) | compile (s) | step (ms) | frames/s | peak mem (GB) |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|")
    print(
        f"| {row['preset']} | {row['dtype']} | {row['use_cta']} | {cfg.image_size[0]}x{cfg.image_size[1]} "
        f"| {row['params_total'] / 1e6:.1f} | {row['compile_s']} | {row['step_ms']} | {row['frames_per_s']} "
        f"| {row['peak_mem_gb'] if row['peak_mem_gb'] is not None else 'n/a'} |"
    )
    if row["floor_ms"] is not None:
        print(f"FLOPs {row['gflop']} G; achieved {row['achieved_tflops']} TFLOP/s; measured {args.dtype} matmul "
              f"rate {row['matmul_tflops']} TFLOP/s; floor {row['floor_ms']} ms; step / floor = "
              f"{row['step_ms'] / row['floor_ms']:.2f}")
    print(json.dumps(row))


def step_flops(lowered, compiled) -> float | None:
    """FLOPs of one streaming step from XLA's cost analysis (None where unavailable).

    The lowered (unoptimized) program first: on the H100 the compiled full model counted 3,134
    GFLOP with XLA's attention and 121 with cuDNN's, against 11,568 in the lowered program (what
    the GPU compiler hands to libraries is apparently not counted). A fused cuDNN attention is a
    custom call in either, uncounted: take the FLOPs from an ``--attention xla`` run.
    """
    for stage in (lowered, compiled):
        try:
            cost = stage.cost_analysis()
        except Exception:  # a backend without a cost model
            continue
        if isinstance(cost, list):  # older jax returns one dict per computation
            cost = cost[0] if cost else {}
        if cost and "flops" in cost:
            return float(cost["flops"])
    return None


def matmul_rate(dtype: str, n: int = 8192, repeats: int = 10) -> float:
    """Dense matrix-multiply FLOP/s on random data in ``dtype`` (f32 accumulation), this device."""
    dt = jnp.bfloat16 if dtype == "bfloat16" else jnp.float32
    if jax.default_backend() == "cpu":
        n = 1024
    ka, kb = jax.random.split(jax.random.key(1))
    a = jax.random.normal(ka, (n, n), dt)
    b = jax.random.normal(kb, (n, n), dt)
    mm = jax.jit(lambda a, b: jnp.matmul(a, b, preferred_element_type=jnp.float32))
    t = common.time_fn(mm, a, b, repeats=repeats)["median"]
    return 2.0 * n**3 / t


if __name__ == "__main__":
    main()
