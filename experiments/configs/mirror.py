"""The default config on the mirror rig: the paper's six cameras plus two cab-mounted
mirror-replacement cameras (CAM_MIRROR_LEFT / CAM_MIRROR_RIGHT, docs/dataset.md), S = 8.

Run:
    python -m articulated_sim.dataset --rig mirror --out data/default_mirror --workers 2
    python -m experiments.train --config mirror

Everything but the camera layout is experiments/configs/default.py (same scenes, seeds, towns and
splits: the generator draws nothing from the rig), so its rows sit beside the default's in
docs/results.md ("Second rig"); the figures are there.
"""

import dataclasses

from experiments.configs import default


def get_config():
    cfg = default.get_config()
    return dataclasses.replace(
        cfg, name="mirror", model={**cfg.model, "num_cams": 8},
        data=dataclasses.replace(cfg.data, root="data/default_mirror", generate_args=("--rig", "mirror")))
