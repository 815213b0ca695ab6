"""Training throughput: compile time and steady-state steps/s of `train_step` on synthetic batches.

    python -m benchmarks.bench_train                       # the default config's model
    python -m benchmarks.bench_train --config ablation_none --steps 30 --batch-size 8

Prints the machine header and a markdown row (config, devices, batch, image size, compile s,
steps/s, samples/s; median over repeats), then the same as one JSON line, with the host time to
build a batch. Batches are synthetic (no
disk), so this isolates the device; `make train` adds JPEG decoding on top. Parameters are random
(``random_state``), progress goes to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from dcap_jax import data
from dcap_jax import train as tr
from dcap_jax.models import dcap
from dcap_jax.state import StepSpec, TrainState, extra_inputs, make_optimizer, model_inputs
from experiments import configs

log = logging.getLogger("bench_train")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="default")
    parser.add_argument("--batch-size", type=int, default=None, help="global batch (default: the config's)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--attention", default=None, choices=["xla", "cudnn"],
                        help="override the model's attention implementation")
    args = parser.parse_args(argv)

    # Progress on stderr with the time since start, so a run cut off by a timeout shows how far it got.
    logging.basicConfig(level=logging.INFO, format="%(relativeCreated)8.0f ms %(name)s: %(message)s",
                        force=True)
    cfg = configs.load(args.config)
    if args.attention:
        cfg = dataclasses.replace(cfg, model={**cfg.model, "attention_impl": args.attention})
    batch_size = args.batch_size or cfg.batch_size
    model_cfg = cfg.model_config()
    spec = StepSpec(model=model_cfg, optim=cfg.optim, loss=cfg.loss, total_steps=1000, augment=cfg.augment)
    mesh = tr.make_mesh()
    source = data.SyntheticSource(batch_size * 4, batch_size, model_cfg.image_size, seed=0,
                                  truck=dcap.needs_arms(model_cfg))
    log.info("%s: building %d synthetic batches of %d at %s", args.config, 4, batch_size, model_cfg.image_size)
    t0 = time.perf_counter()
    host_batches = list(source.epoch(0))
    t_host = (time.perf_counter() - t0) / len(host_batches)
    batches = [tr.shard_batch(b, mesh) for b in host_batches]
    example = {k: v[:1] for k, v in host_batches[0].items() if k in tr.BATCH_KEYS + tr.OPTIONAL_KEYS}
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    log.info("batches on %d device(s); initialising the train state", jax.device_count())
    state = jax.block_until_ready(jax.device_put(random_state(spec, example, 0), replicated))

    log.info("state ready; compiling and running the first train step")
    t0 = time.perf_counter()
    state, m = tr.train_step_jit(state, batches[0], jax.random.PRNGKey(0))
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t0
    log.info("first step (compile included): %.1f s", t_compile)

    rates = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for i in range(args.steps):
            state, m = tr.train_step_jit(state, batches[i % len(batches)], jax.random.PRNGKey(i))
        jax.block_until_ready(m)
        rates.append(args.steps / (time.perf_counter() - t0))
        log.info("repeat %d: %.3f steps/s", len(rates), rates[-1])
    sps = statistics.median(rates)
    peak = common.peak_memory_bytes()
    print(common.header("train_step throughput"))
    print("| config | devices | batch | image | compile (s) | steps/s | samples/s |")
    print("|---|---:|---:|---|---:|---:|---:|")
    print(f"| {args.config} | {jax.device_count()} | {batch_size} "
          f"| {model_cfg.image_size[0]}x{model_cfg.image_size[1]} "
          f"| {t_compile:.1f} | {sps:.2f} | {sps * batch_size:.1f} |")
    print(json.dumps({
        "bench": "train_step",
        "config": args.config,
        "machine": common.machine(),
        "devices": jax.device_count(),
        "platform": jax.devices()[0].platform,
        "batch_size": batch_size,
        "image_size": list(model_cfg.image_size),
        "use_cca": model_cfg.use_cca,
        "use_cta": model_cfg.use_cta,
        "attention_impl": model_cfg.attention_impl,
        "frozen_encoder": model_cfg.frozen_encoder,
        "compile_s": round(t_compile, 2),
        "steps_per_s": round(sps, 3),
        "samples_per_s": round(sps * batch_size, 2),
        "host_batch_s": round(t_host, 4),
        "peak_mem_gb": None if peak is None else round(peak / 2**30, 2),
        "loss_finite": bool(np.isfinite(float(m["loss"]))),
    }))


def random_state(spec: StepSpec, example: dict, seed: int) -> TrainState:
    """``state.create_train_state``'s state with ``common.random_params`` for the model's init.

    ``train.init_state_jit`` compiles Flax's init of the whole model (the full model's did not
    finish within 235 s on an H100 in bench_model); only shapes matter for the step's time.
    """
    images, ego, valid = model_inputs(example)
    abstract = jax.eval_shape(dcap.DCAP(spec.model).init, jax.random.PRNGKey(seed), images, ego, valid,
                              **extra_inputs(example))
    params = common.random_params(abstract, seed)
    return TrainState(params=params, opt_state=jax.jit(make_optimizer(spec).init)(params),
                      step=jnp.zeros((), jnp.int32), rng=jax.random.PRNGKey(seed + 1), spec=spec)


if __name__ == "__main__":
    main()
