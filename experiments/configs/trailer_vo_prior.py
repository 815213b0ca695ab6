"""The default config with the kinematic prior started where the trailer cameras put it: dCAP that
carries state over seconds and also sees, through classical two-view geometry.

Run:
    python -m experiments.train --config trailer_vo_prior --no-eval
    python -m experiments.eval --run runs/trailer_vo_prior --split val

The prior input ``kin`` of every frame holds the online articulation of the row "Hitch kinematics
+ trailer-camera yaw (vision, no GNSS)" (``runner.trailer_vo_articulation``: the trailer cameras'
yaw under the trailer's wheel constraint, the start it implies, the odometry integrated from it)
in place of the prior from zero. The rest is ``default``. Its increments are measured once per
export into runs/trailer_vo (about 4 minutes for data/default on 2 cores); the streaming calibrator
refuses such a run (its prior starts at zero), ``experiments.eval`` scores it.

Expected on the 2-core CPU (2026-12-24, shared with other jobs): 1,728 training steps in about 5
min, then on val (`python -m experiments.eval --run runs/trailer_vo_prior --split val`) static
1.259 m / 0.103 rad, dCAP 0.066 m / 0.006 rad, the best val row (the cue alone 0.093 m, dCAP from
zero 0.237). On test, scored once: 0.189 m / 0.018 rad, against 0.148 m for the cue alone and
0.550 m for dCAP from zero (docs/results.md, ``pose_default_val_vo`` and ``pose_default_test_vo``).
With session 7's essential-matrix cue the same config gave val 0.241 m.
"""

import dataclasses

from experiments.configs import default


def get_config():
    cfg = default.get_config()
    return dataclasses.replace(cfg, name="trailer_vo_prior",
                               data=dataclasses.replace(cfg.data, kinematic_start="trailer_vo"))
