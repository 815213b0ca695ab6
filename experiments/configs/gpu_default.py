"""The default recipe at GPU scale (issue 14's GPU row): the ``base`` dCAP (a 192-wide VGGT-shaped
encoder of 2 per-image blocks and 4 frame/global pairs, frozen, at the export's 224 x 128) with the
hitch head, the kinematic prior and the default augmentation, twice the default's epochs, on the
same ``default`` benchmark.

Run (one GPU; generates data/default first if it is missing, with one worker per CPU core):
    python -m experiments.train --config gpu_default

Prints the same val and test pose tables as `make train`. Expected, as measured on one NVIDIA H100
80GB HBM3 through the device tool (2026-12-22; jax 0.11.2, flax 0.12.10, mujoco 4.2.0, Python 3.12,
16 CPU cores): 7 min 15 s in all (generating data/default with 16 workers 105 s, 3,456 training
steps 3.8 min, the rest start-up and the two evaluations); then

    split 'val' (312 frames): Static Calibration 1.261 m / 0.103 rad, dCAP 0.372 m / 0.032 rad
    split 'test' (552 frames): Static Calibration 1.476 m / 0.106 rad, dCAP 0.828 m / 0.062 rad

Worse than the CPU default of `make train` on both splits (val 0.237 m / 0.023 rad, test 0.550 /
0.048): one seed, but the bigger encoder and the doubled schedule did not help (docs/results.md,
pose_gpu_default; timings in docs/benchmarks.md).
"""

import dataclasses

from experiments.configs import zero_start


def get_config():
    cfg = zero_start.get_config()
    return dataclasses.replace(cfg, name="gpu_default", model_preset="base", num_epochs=12, log_every=50)
