"""experiments/configs/gpu_default.py with the sim-pretrained ``base`` encoder, frozen (issue 14's
GPU row, "sim-pretrained frozen encoder at GPU scale").

Run (one GPU):
    python -m experiments.pretrain --config gpu_pretrain          # writes runs/gpu_pretrain
    python -m experiments.train --config gpu_pretrained

The recipe is gpu_default's (the ``base`` preset at 224 x 128, hitch head, kinematic prior from
zero, augmentation, 12 epochs of 288 steps at batch 4, seed 0); the encoder's weights come from
runs/gpu_pretrain (experiments/configs/gpu_pretrain.py) instead of a random draw, and stay frozen.
Data: data/default_dense, the pretraining's export (the ``default`` preset with ``--dense``: the same
scenes, images and splits as data/default, plus samples/<scene>/dense.npz, which training does not
read), so one export serves both steps.

Expected, as measured on one NVIDIA H200 through the device tool (2026-12-24; jax 0.11.2, flax
0.12.10, mujoco 4.2.0, Python 3.12, 16 CPU cores; runs/gpu_pretrain from gpu_pretrain.py on the same
machine just before): 7.2 min in all (training 5.2 min, 3,456 steps, the first with its compile
27.5 s; the rest start-up and the two evaluations); then

    split 'val' (312 frames): Static Calibration 1.261 m / 0.103 rad, dCAP 0.310 m / 0.027 rad
    split 'test' (552 frames): Static Calibration 1.476 m / 0.106 rad, dCAP 0.519 m / 0.038 rad

gpu_default (random frozen encoder) rerun on the same machine and export: val 0.377 / 0.033, test
0.592 / 0.043 (its H100 run of 2026-12-22: val 0.372, test 0.828). Chosen on val, this beats it by
0.067 m, less than the 0.05-0.1 m its validation curve moves from epoch to epoch; one seed each.
The CPU default (make train, tiny): val 0.237, test 0.550 (docs/results.md, pose_gpu_pretrained).
"""

import dataclasses

from experiments.configs import gpu_default


def get_config():
    cfg = gpu_default.get_config()
    return dataclasses.replace(cfg, name="gpu_pretrained", pretrained_encoder="runs/gpu_pretrain",
                               model={**cfg.model, "frozen_encoder": True},
                               data=dataclasses.replace(cfg.data, root="data/default_dense",
                                                        generate_args=("--dense",)))
