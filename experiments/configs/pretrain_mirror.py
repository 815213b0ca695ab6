"""The encoder of experiments/configs/mirror.py pretrained on the mirror rig's dense frames.

Run:
    python -m articulated_sim.dataset --rig mirror --dense --out data/default_mirror_dense --workers 2
    python -m experiments.pretrain --config pretrain_mirror     # -> runs/pretrain_mirror

Everything but the data is experiments/configs/pretrain.py: ``model.num_cams=8`` and
`data/default_mirror_dense` (the `default` preset on the mirror rig with dense labels: the same
scenes, splits and bytes as data/default_mirror, plus ``samples/<scene>/dense.npz``), training
split only. In the two mirror views (CAM_MIRROR_LEFT / CAM_MIRROR_RIGHT, looking back along the
trailer's flanks) the trailer's own body is in view at every articulation, so segmenting it and
regressing the trailer cameras' poses from the camera tokens are both articulation cues.

Expected: see "Expect" below (filled in from the committed run).
"""

import dataclasses

from experiments.configs import pretrain


def get_config():
    cfg = pretrain.get_config()
    return dataclasses.replace(cfg, name="pretrain_mirror", model={**cfg.model, "num_cams": 8},
                               data_root="data/default_mirror_dense", generate_args=("--rig", "mirror"),
                               heads=dataclasses.replace(cfg.heads, camera_bias=True))
