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

Expected on the 2-core CPU (a fresh clone, 2026-12-24, the CPU shared with two helpers' jobs): 12 min
3 s in all with the venv build (data/default 4.4 min, the trailer cameras' increments 3.3 min,
1,728 training steps 2.1 min, then the two evaluations); then, next to static calibration and the
cue alone (the row the prior starts from, without the network),

    split 'val' (312 frames)
    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 1.259 | 1.207 | 0.044 | 0.321 | 0.103 |
    | Hitch kinematics + trailer-camera yaw (vision, no GNSS) | 0.093 | 0.076 | 0.022 | 0.032 | 0.008 |
    | dCAP (..., hitch head, kinematic prior) | 0.066 | 0.058 | 0.014 | 0.013 | 0.006 |
    split 'test' (552 frames, Town04 and Town06, never seen in training)
    | Static Calibration | 1.475 | 1.424 | 0.043 | 0.339 | 0.106 |
    | Hitch kinematics + trailer-camera yaw (vision, no GNSS) | 0.148 | 0.132 | 0.020 | 0.033 | 0.011 |
    | dCAP (..., hitch head, kinematic prior) | 0.189 | 0.172 | 0.033 | 0.041 | 0.018 |

(session 9's run of this config, then named trailer_vo_prior, on another generation of data/default,
printed the same dCAP rows.)

On test dCAP is 7.8x better than static in ΔT and 5.9x in RRA (the vision issue asks 10x), under
the paper's 0.45 m / 0.04 rad, but behind the cue alone: on unseen towns the network's corrections
cost more than they give (most of it on near-straight road), on val they help. The prior from zero
(zero_start) scores 0.550 m / 0.048 rad on test (docs/results.md, ``make_train_default_test``,
``pose_default_test_vo_by_articulation``).
"""

import dataclasses

from experiments.configs import zero_start


def get_config():
    cfg = zero_start.get_config()
    return dataclasses.replace(cfg, name="default", data=dataclasses.replace(cfg.data, kinematic_start="trailer_vo"))
