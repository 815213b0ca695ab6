"""The default config on the mirror rig: the paper's six cameras plus two cab-mounted
mirror-replacement cameras (CAM_MIRROR_LEFT / CAM_MIRROR_RIGHT, docs/dataset.md), S = 8.

Run:
    python -m articulated_sim.dataset --rig mirror --out data/default_mirror --workers 2
    python -m experiments.train --config mirror

Everything but the camera layout is experiments/configs/default.py (same scenes, seeds, towns and
splits: the generator draws nothing from the rig), so its rows sit beside the default's in
docs/results.md ("Second rig").

Expected on the 2-core CPU (2026-12-16, shared with other jobs, load 10-17): generating 25 min 11 s,
training 1,728 steps and evaluating 11.5 min; then

    split 'val' (312 frames): Static Calibration 1.260 m / 0.103 rad, dCAP 0.210 m / 0.021 rad
    split 'test' (552 frames): Static Calibration 1.475 m / 0.106 rad, dCAP 0.520 m / 0.044 rad

(six cameras, experiments/configs/default.py: val 0.245 / 0.024, test 0.538 / 0.046).
"""

import dataclasses

from experiments.configs import zero_start


def get_config():
    cfg = zero_start.get_config()
    return dataclasses.replace(
        cfg, name="mirror", model={**cfg.model, "num_cams": 8},
        data=dataclasses.replace(cfg.data, root="data/default_mirror", generate_args=("--rig", "mirror")))
