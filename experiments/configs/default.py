"""Default run of `make train`: tiny dCAP with the hitch head and the kinematic prior started where
the trailer's own cameras put it, augmented, on the `default` benchmark (84 scenes, 2,016 frames,
held-out-town test split).

Run:
    make train
    # or: python -m experiments.train --config default

This is experiments/configs/zero_start.py (the default of the fifth to ninth sessions; its
docstring says what each of its choices is and how it was chosen) with one change,
``data.kinematic_start="trailer_vo"``: the kinematic prior's articulation is the online estimate
of the row "Hitch kinematics + trailer-camera yaw (vision, no GNSS)", the hitch model integrated
from the wheel odometry from the start that best explains the trailer cameras' yaw increments so
far (:class:`dcap_jax.baselines.trailer_vo.TrailerYawCue`; two-view geometry under the trailer's
wheel constraint, fitted on the training split only). Vision only: no GNSS anywhere. The
increments are measured once per export (OpenCV, about 3 minutes for data/default on 2 cores) and
kept in runs/trailer_vo; the streaming calibrator computes the same cue frame by frame
(``load_calibrator(run, geometry=..., trailer_cue=runner.trailer_yaw_cue(export, trailer_type))``).
Chosen on val (0.066 m against 0.237 m for the prior from zero, session 9).

Expected on the 2-core CPU (session 9's run of this config, then named trailer_vo_prior, 2026-12-24,
on data/default as generated that day): 1,728 training steps, then

    split 'val' (312 frames)
    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 1.259 | 1.207 | 0.044 | 0.321 | 0.103 |
    | dCAP (..., hitch head, kinematic prior) | 0.066 | 0.058 | 0.014 | 0.013 | 0.006 |
    split 'test' (552 frames, Town04 and Town06, never seen in training)
    | Static Calibration | 1.475 | 1.424 | 0.043 | 0.339 | 0.106 |
    | dCAP (..., hitch head, kinematic prior) | 0.189 | 0.172 | 0.033 | 0.041 | 0.018 |

On test that is 7.8x better than static in ΔT and 5.9x in RRA (the vision issue asks 10x), under
the paper's 0.45 m / 0.04 rad; the cue alone is at 0.148 m / 0.011 rad there, and the prior from
zero (zero_start) at 0.550 m / 0.048 rad (docs/results.md, ``pose_default_test_vo``).
"""

import dataclasses

from experiments.configs import zero_start


def get_config():
    cfg = zero_start.get_config()
    return dataclasses.replace(cfg, name="default", data=dataclasses.replace(cfg.data, kinematic_start="trailer_vo"))
