"""The ``base`` encoder of experiments/configs/gpu_default.py pretrained on simulator supervision
(issue 14's GPU row, "sim-pretrained frozen encoder at GPU scale").

Run (one GPU; generates data/default_dense first if it is missing, with one worker per CPU core):
    python -m experiments.pretrain --config gpu_pretrain          # -> runs/gpu_pretrain
    python -m experiments.train --config gpu_pretrained           # dCAP on it, frozen (gpu_pretrained.py)

Everything but the encoder, the step count and the camera head's bias is
experiments/configs/pretrain.py (batch 8 frames x 6 cameras, Adam 1e-3, 100 warmup steps, cosine
decay, VGGT's losses; the training split of data/default_dense only). The encoder is the ``base``
preset's (192 wide, 2 per-image blocks and 4 frame/global pairs, 4.62 M parameters) at the
export's own 224 x 128, so the DPT heads predict 32 x 56 depth and class maps. ``heads.camera_bias``
as in pretrain_mirror.py: the camera head learns a bias per camera index, so that the trailer
cameras' tokens, not the head, must carry what varies (the articulation).

Expected, as measured on one NVIDIA H200 through the device tool (2026-12-24; jax 0.11.2, flax
0.12.10, mujoco 4.2.0, Python 3.12, 16 CPU cores): generating data/default_dense with 16 workers
151 s, then the pretraining process 141 s (3,000 steps in 74.6 s: the first 100, compile included,
33.0 s, then 14.3 ms a step); on the 312 validation frames

    depth abs-rel 0.109, delta<1.25 0.926; segmentation mIoU 0.509 (pixel accuracy 0.950); IoU tractor 0.996
    | CAM_BACK | 2.539 m | 0.1302 rad | mean training pose 2.425 m | 0.1103 rad |

(the trailer appears in no validation pixel; CAM_BACK_LEFT 2.757 / 0.140, CAM_BACK_RIGHT 2.838 /
0.166 against the mean pose's 2.37-2.43 / 0.110; the cab cameras' fixed poses 0.47-0.53 m off). The
tiny encoder of pretrain.py on the CPU: abs-rel 0.154, mIoU 0.352, CAM_BACK 3.018 m / 0.537 rad.
dCAP on it (gpu_pretrained.py): docs/results.md, pose_gpu_pretrained; timings docs/benchmarks.md.
"""

import dataclasses

from experiments.configs import pretrain


def get_config():
    cfg = pretrain.get_config()
    return dataclasses.replace(cfg, name="gpu_pretrain", model_preset="base", num_steps=3000,
                               heads=dataclasses.replace(cfg.heads, camera_bias=True))
