"""`make train`: generate the benchmark if missing, train a config, evaluate, print the tables.

    make train                                             # experiments/configs/default.py
    python -m experiments.train --config ablation_cca      # a config by name (or a .py path)
    python -m experiments.train --set optim.learning_rate=3e-4 --set num_epochs=2
    python -m experiments.train --distributed ...          # multi-host: jax.distributed.initialize

A run lives in runs/<config name>/ (``--run-dir`` to change). Re-running the same command on a
folder that holds checkpoints resumes from the newest good one. At the end the pose tables (ΔT, Δx,
Δy, Δz, RRA) of the validation split (what chose the config) and of the held-out-town test split
(scored once) are printed for dCAP next to static calibration.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import subprocess
import sys
import time

import jax

from dcap_jax import data
from dcap_jax import train as tr
from dcap_jax.baselines import static
from dcap_jax.configs import override, with_pose_prior
from experiments import configs
from experiments.eval import evaluate_run

log = logging.getLogger("experiments.train")


def ensure_dataset(data: configs.DataConfig) -> None:
    """Generate ``data.root`` with the simulator when it is missing (process 0 only)."""
    if os.path.isdir(data.root):
        return
    if jax.process_index() != 0:
        raise ValueError(f"dataset {data.root} is missing; process 0 generates it, run that first")
    cmd = [sys.executable, "-m", "articulated_sim.dataset", "--preset", data.generate_preset, "--out", data.root,
           *data.generate_args]
    log.info("dataset %s not found; generating it: %s", data.root, " ".join(cmd))
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    log.info("dataset generated in %.0f s", time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="default", help="config name under experiments/configs or a .py path")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. optim.learning_rate=3e-4 or model.use_cta=false")
    parser.add_argument("--run-dir", default=None, help="run folder (default runs/<config name>)")
    parser.add_argument("--distributed", action="store_true", help="multi-host: call jax.distributed.initialize")
    parser.add_argument("--no-eval", action="store_true", help="skip the final evaluation table")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)

    t0 = time.perf_counter()
    cfg = override(configs.load(args.config), args.set)
    if args.distributed:
        cfg = dataclasses.replace(cfg, distributed=True)
    cfg.validate()
    tr.initialize_distributed(cfg)
    ensure_dataset(cfg.data)
    t_data = time.perf_counter() - t0
    if cfg.static_pose_prior and "pose_prior" not in cfg.model:
        cfg = with_pose_prior(cfg, static.static_calibration_from_export(cfg.data.root, cfg.data.train_split,
                                                                         cfg.data.trailer_types))
    run_dir = args.run_dir or os.path.join("runs", cfg.name)
    train_src, val_src = data.benchmark_sources(cfg, cfg.model_config())
    log.info("%s: %d training steps per epoch, %d epochs, %d device(s), run folder %s",
             cfg.name, train_src.steps_per_epoch, cfg.num_epochs, jax.device_count(), run_dir)
    try:
        tr.train(cfg, run_dir, train_source=train_src, val_source=val_src)
    except tr.NonFiniteLossError as err:
        log.error("%s", err)
        return 1
    t_train = time.perf_counter() - t0
    if args.no_eval or jax.process_index() != 0:
        return 0
    # Validation chose the checkpoint and the config; the held-out-town test split is scored once, here.
    splits = [cfg.data.val_split]
    try:
        splits += ["test"] if data.split_scenes(cfg.data.root, "test") else []
    except ValueError as err:
        log.warning("no test split to score: %s", err)
    for split in splits:
        report = evaluate_run(run_dir, step="latest", split=split)
        print(f"\n{cfg.name}: step {report['step']}, split '{report['split']}' ({report['num_frames']} frames)\n")
        print(report["table"])
        print(f"\n(per maneuver in {run_dir}/eval_{report['split']}_{report['step']}.md)")
    print(f"\ndataset {t_data / 60:.1f} min, training {(t_train - t_data) / 60:.1f} min, "
          f"total {(time.perf_counter() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
