"""experiments/configs/gpu_pretrained.py with the kinematic prior over the CAN bus lead-in (issue 14's
GPU row, vision only: images and ego motion, no GNSS), as make train's default since session 14.

Run (one GPU):
    python -m experiments.pretrain --config gpu_pretrain          # writes runs/gpu_pretrain
    python -m experiments.train --config gpu_lead_in

The recipe is gpu_pretrained's (the ``base`` preset at 224 x 128, the sim-pretrained encoder of
runs/gpu_pretrain, frozen, hitch head, augmentation, 12 epochs of 288 steps at batch 4, seed 0, on
data/default_dense, generated with generator v5 so that it carries the CAN bus); only ``kin``'s
articulation differs: the hitch kinematics over the odometry since the rollout's first frame
(``data.kinematic_start="lead_in"``, ``runner.lead_in_articulation``; gpu_trailer_vo starts it
from the trailer cameras, gpu_pretrained from zero).

Expected (one NVIDIA H200 through the device tool, 2026-12-25, session 15: data/default_dense
generated on the device in 214 s, training 3,456 steps over two calls, each evaluation about 85 s;
docs/benchmarks.md), the network's own pose at the last step:

    split 'val' (312 frames): Static Calibration 1.261 m / 0.103 rad, dCAP 0.038 m / 0.0031 rad
    split 'test' (552 frames): Static Calibration 1.476 m / 0.106 rad, dCAP 0.041 m / 0.0030 rad

against the lead-in kinematics alone at 0.051 / 0.044 m (docs/results.md, ``pose_gpu_lead_in_test``;
session 14's run of the same config, val only: 0.036 m at its best step, 0.040 at the last).
"""

import dataclasses

from experiments.configs import gpu_pretrained


def get_config():
    cfg = gpu_pretrained.get_config()
    return dataclasses.replace(cfg, name="gpu_lead_in", data=dataclasses.replace(cfg.data, kinematic_start="lead_in"))
