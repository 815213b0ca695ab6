"""Default run of `make train`: tiny dCAP with the hitch head and the kinematic prior started where
the trailer's own cameras put it, augmented, on the `default` benchmark (84 scenes, 2,016 frames,
held-out-town test split), and near straight road the prior's own pose.

Run:
    make train
    # or: python -m experiments.train --config default

This is experiments/configs/zero_start.py (the default of the fifth to ninth sessions; its
docstring says what each of its choices is and how it was chosen) with two changes:

* ``data.kinematic_start="trailer_vo"`` (session 10): the kinematic prior's articulation is the
  online estimate of the row "Hitch kinematics + trailer-camera yaw (vision, no GNSS)", the hitch
  model integrated from the wheel odometry from the start that best explains the trailer cameras'
  yaw increments so far (:class:`dcap_jax.baselines.trailer_vo.TrailerYawCue`; two-view geometry
  under the trailer's wheel constraint, fitted on the training split only). Vision only: no GNSS
  anywhere. The increments are measured once per export (OpenCV, about 3 minutes for data/default
  on 2 cores) and kept in runs/trailer_vo; the streaming calibrator computes the same cue frame by
  frame (``load_calibrator(run, geometry=..., trailer_cue=runner.trailer_yaw_cue(export,
  trailer_type))``). Chosen on val (0.066 m against 0.237 m for the prior from zero, session 9).
* ``data.root="data/default_colours"`` (session 12): the ``default`` preset generated with
  ``--randomize-appearance --keep-textures``: every training scene's ground, roads, sidewalks and
  facades get colours drawn from wide HSV ranges, their textures kept (towns.randomize_appearance);
  val and test are the same bytes as data/default. Chosen on the three val splits by a rule
  written before the runs: 0.0975 m on average against 0.1023, better on each, one seed
  (docs/results.md, ``pose_val_repaint``); a second seed ties on the default val (0.0627 against
  0.0629) and with Town01 held out (0.0588 against 0.0583, ``pose_val_colours_seeds``), so the
  gain is not established. Repainting the textures too
  (plain surfaces in training) lost, mostly in the U-turns: the textures carry what the network
  sees motion by.
* ``model.straight_prior=0.05`` (session 11): an inference rule (prediction and the streaming
  calibrator; the training loss is unchanged, so the network trains exactly as before). Where the
  cue puts the trailer within 0.05 rad of straight, the pose is the prior's own, the network's
  elsewhere. On unseen towns the image network's corrections on straight road cost more than they
  give. The tau was chosen on three val splits (the default val, Town01 held out, Town02 held
  out): 0.1023 m on average against 0.1091 without the rule, better on each
  (docs/results.md, ``pose_cuegate_val``; the rule was written before the runs, runs/cuegate/RULE.md).

Expected on the 2-core CPU (a fresh clone of 3d508b9, 2026-12-24, nothing else heavy running: 12
min 4 s in all with the venv build; data/default_colours 4.7 min, the trailer cameras' increments and
1,728 training steps 5.8 min, then the two evaluations; a clone of 3905eda, 2026-12-25, printed the
same rows in 15 min 17 s, the machine slower that day), next to static calibration and the cue
alone (the row the prior starts from, without the network):

    split 'val' (312 frames)
    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 1.259 | 1.207 | 0.044 | 0.321 | 0.103 |
    | Hitch kinematics + trailer-camera yaw (vision, no GNSS) | 0.093 | 0.076 | 0.022 | 0.032 | 0.008 |
    | dCAP (..., the prior's pose within 0.05 rad of straight) | 0.055 | 0.051 | 0.008 | 0.011 | 0.005 |
    split 'test' (552 frames, Town04 and Town06, never seen in training)
    | Static Calibration | 1.475 | 1.424 | 0.043 | 0.339 | 0.106 |
    | Hitch kinematics + trailer-camera yaw (vision, no GNSS) | 0.150 | 0.134 | 0.021 | 0.035 | 0.011 |
    | dCAP (..., the prior's pose within 0.05 rad of straight) | 0.166 | 0.150 | 0.022 | 0.042 | 0.013 |

On test dCAP is 8.9x better than static in ΔT and 8.4x in RRA (session 11's default on the towns
as built: 0.161 m / 0.013 rad; the vision issue asks 10x), under the paper's 0.45 m / 0.04 rad,
still behind the cue alone: in the test towns' turns the image network's corrections cost too,
which no val split shows (docs/results.md, ``pose_default_test_vo_no_images_diagnostic``,
``make_train_s12_test``). The prior from zero (zero_start) scores 0.550 m / 0.048 rad on test.
"""

import dataclasses

from experiments.configs import zero_start

# The default preset with every training scene's colours drawn afresh, its textures kept; val and
# test are the bytes of data/default (articulated_sim.dataset --randomize-appearance --keep-textures).
DATA_ROOT = "data/default_colours"
GENERATE_ARGS = ("--randomize-appearance", "--keep-textures")


def get_config():
    cfg = zero_start.get_config()
    return dataclasses.replace(cfg, name="default", model={**cfg.model, "straight_prior": 0.05},
                               data=dataclasses.replace(cfg.data, kinematic_start="trailer_vo", root=DATA_ROOT,
                                                        generate_args=GENERATE_ARGS))
