"""The default config with the kinematic prior started where the trailer cameras put it: dCAP that
carries state over seconds and also sees, through classical two-view geometry.

Run:
    python -m experiments.train --config trailer_vo_prior --no-eval
    python -m experiments.eval --run runs/trailer_vo_prior --split val

The prior input ``kin`` of every frame holds the online articulation of the row "Hitch kinematics
+ trailer-camera yaw (vision, no GNSS)" (``runner.trailer_vo_articulation``: OpenCV's essential
matrix on the three trailer cameras, the start it implies, the odometry integrated from it) in
place of the prior from zero. The rest is ``default``. Its increments are measured once per
export into runs/trailer_vo (about 4 minutes for data/default on 2 cores); the streaming calibrator
refuses such a run (its prior starts at zero), ``experiments.eval`` scores it.

Expected on the 2-core CPU (2026-12-22): 1,728 training steps in about 2.7 min, then on val
(`python -m experiments.eval --run runs/trailer_vo_prior --split val`) static 1.259 m / 0.103 rad,
dCAP 0.241 m / 0.022 rad: no better than the default's 0.248 and far behind the 0.087 m of the
trailer-camera row it is given (its U-turn 2.30 m). Not adopted; the test split was not scored
(docs/results.md, ``pose_default_val_vo_prior``).
"""

import dataclasses

from experiments.configs import default


def get_config():
    cfg = default.get_config()
    return dataclasses.replace(cfg, name="trailer_vo_prior",
                               data=dataclasses.replace(cfg.data, kinematic_start="trailer_vo"))
