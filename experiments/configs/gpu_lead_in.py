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

Expected: what the device measured is in docs/results.md (``pose_gpu_lead_in``) and
docs/benchmarks.md with the card and the date; the CPU recipe of the same prior (make train) prints
val 0.033 m / 0.003 rad and test 0.048 m / 0.004 rad.
"""

import dataclasses

from experiments.configs import gpu_pretrained


def get_config():
    cfg = gpu_pretrained.get_config()
    return dataclasses.replace(cfg, name="gpu_lead_in", data=dataclasses.replace(cfg.data, kinematic_start="lead_in"))
