"""experiments/configs/gpu_pretrained.py with the kinematic prior started where the trailer cameras
put it (issue 14's GPU row, vision only: images and ego motion, no GNSS).

Run (one GPU):
    python -m experiments.pretrain --config gpu_pretrain          # writes runs/gpu_pretrain
    python -m experiments.train --config gpu_trailer_vo

The recipe is gpu_pretrained's (the ``base`` preset at 224 x 128, the sim-pretrained encoder of
runs/gpu_pretrain, frozen, hitch head, augmentation, 12 epochs of 288 steps at batch 4, seed 0, on
data/default_dense); only ``kin``'s articulation differs: the trailer cameras' online estimate
(``data.kinematic_start="trailer_vo"``, ``runner.trailer_vo_articulation``, as make train's default
since session 10) instead of the prior from zero. The increments are measured with OpenCV on first
use and kept in runs/trailer_vo/default_dense_<split>.npz.

Expected, as measured on one NVIDIA H200 through the device tool (2026-12-24, session 10; jax 0.11.2, flax
0.12.10, mujoco 4.2.0, OpenCV 5.0.0, Python 3.12, 16 CPU cores; data/default_dense generated on the
same machine just before, runs/gpu_pretrain rebuilt from session 9's pretrained encoder weights):
the increments took 100 s in the training process (one core: train 64 s, val 17 s, test 19 s); the
call's 560 s limit stopped it at step 592, and a second call resumed from the step-576 checkpoint
and trained the remaining 2,880 steps in 268 s (per-epoch validation included). Each of those
processes spent about 260 s before its first step (session 9's gpu_pretrained: about 30 s), most
likely building the sources' trailer-camera articulation on the GPU backend (the same function
under JAX_PLATFORMS=cpu: 18 s; since 441a4cd it runs on the CPU backend in any process, and the
increments' cache is read across backends), so the final evaluations did not run within the limit. The
validation at the last step (the same frames, predictions and metric as experiments.eval's val
row) printed

    split 'val' (312 frames): dCAP 0.081 m / 0.0066 rad

against 0.310 / 0.027 for gpu_pretrained (prior from zero) and 1.261 / 0.103 for static calibration
(both on session 9's generation of the export). Test: not scored (device time spent).
"""

import dataclasses

from experiments.configs import gpu_pretrained


def get_config():
    cfg = gpu_pretrained.get_config()
    return dataclasses.replace(cfg, name="gpu_trailer_vo",
                               data=dataclasses.replace(cfg.data, kinematic_start="trailer_vo"))
