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

Expected: not yet measured (the first run of it is in flight on 2026-12-22).
"""

import dataclasses

from experiments.configs import default


def get_config():
    cfg = default.get_config()
    return dataclasses.replace(cfg, name="trailer_vo_prior",
                               data=dataclasses.replace(cfg.data, kinematic_start="trailer_vo"))
