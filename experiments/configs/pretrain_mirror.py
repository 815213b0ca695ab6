"""The encoder of experiments/configs/mirror.py pretrained on the mirror rig's dense frames.

Run:
    python -m articulated_sim.dataset --rig mirror --dense --out data/default_mirror_dense --workers 2
    python -m experiments.pretrain --config pretrain_mirror --run-dir runs/pretrain_mirror_cb
    python -m experiments.train --config mirror --set pretrained_encoder=runs/pretrain_mirror_cb \
        [--set model.frozen_encoder=false] --run-dir RUN --no-eval
    python -m experiments.eval --run RUN --split val
    python -m experiments.mirror_cue --pretrained runs/pretrain_mirror_cb --split val

Everything but the data and the camera head's bias is experiments/configs/pretrain.py:
``model.num_cams=8`` and `data/default_mirror_dense` (the `default` preset on the mirror rig with
dense labels: the same scenes, splits and bytes as data/default_mirror, plus
``samples/<scene>/dense.npz``), training split only. In the two mirror views (CAM_MIRROR_LEFT /
CAM_MIRROR_RIGHT, looking back along the trailer's flanks) the trailer's own body is in view at
every articulation. ``heads.camera_bias``: the camera head learns a bias per camera index (without
it, the head regressed even the cab cameras' fixed poses 1.3-4.4 m off: views of the same street
look alike).

Expected on the 2-core CPU (2026-12-16, shared with other jobs, load 5-12): generating 13.2 min,
pretraining 1,000 steps 6.7 min (7.6 min in all); on val: depth abs-rel 0.160, segmentation mIoU
0.373, IoU tractor 0.991, trailer 0.884; CAM_BACK in CAM_FRONT from its camera token 2.379 m /
0.107 rad against 2.425 / 0.110 for the mean training pose (docs/results.json
``pretrain_default_mirror_dense_val``). dCAP (experiments/configs/mirror.py) on it, val:
frozen 0.205 m / 0.025 rad, fine-tuned 0.227 / 0.023, against 0.210 / 0.021 with the random frozen
encoder (without camera_bias, frozen: 0.261 / 0.025): no gain, so dCAP was not scored on test
(``pose_mirror_val_pretrained``). The camera tokens do not carry the articulation; the predicted
trailer mask does: experiments/mirror_cue.py reaches 0.074 m / 0.006 rad on val but 0.938 / 0.069
on the held-out towns, because the trailer segmentation degrades there (``mirror_cue_val``,
``mirror_cue_test``, docs/results.md). With colour jitter on the input images (``--set
augment.brightness=0.2 --set augment.contrast=0.2 --set augment.saturation=0.2``, run folder
runs/pretrain_mirror_aug, pretraining 3.7 min), val is worse: 0.143 m / 0.012 rad, mirror-view
trailer IoU 0.864 (``mirror_cue_aug_val``). On the held-out towns, scored once, it more than halves
the error: 0.422 m / 0.030 rad, IoU 0.841 (``mirror_cue_aug_test``). The jitter is not this
config's default, so its old run keeps its meaning.
"""

import dataclasses

from experiments.configs import pretrain


def get_config():
    cfg = pretrain.get_config()
    return dataclasses.replace(cfg, name="pretrain_mirror", model={**cfg.model, "num_cams": 8},
                               data_root="data/default_mirror_dense", generate_args=("--rig", "mirror"),
                               heads=dataclasses.replace(cfg.heads, camera_bias=True))
