"""Default run of `make train`: tiny dCAP with the hitch head and the kinematic prior integrated over
the odometry since the truck set off (the CAN bus lead-in), augmented, 12 epochs, on the `default`
benchmark (84 scenes, 2,016 frames, held-out-town test split); its output is the prior's
articulation with the network's hitch pitch and roll (``model.prior_yaw``, chosen on val), the
network's own pose printed beside it.

Run:
    make train
    # or: python -m experiments.train --config default

This is experiments/configs/zero_start.py (the default of the fifth to ninth sessions; its
docstring says what each of its choices is and how it was chosen) with these changes:

* ``data.kinematic_start="lead_in"`` (session 14): the kinematic prior's articulation is the row
  "Hitch kinematics over the lead-in (odometry, no GNSS)": the hitch model integrated from the
  tractor's wheel odometry and gyro since the rollout's first frame, through the CAN bus records
  before the clip (generator v5 exports them, docs/dataset.md) into the clip
  (:func:`dcap_jax.baselines.runner.lead_in_articulation`). A truck's calibrator has run since it
  set off; a clip that starts inside a turn no longer starts cold. Vision only in the sense of the
  issue: images and ego motion, no GNSS anywhere. The streaming calibrator takes the same state
  (``load_calibrator(run, geometry=..., trailer_cue=runner.lead_in_cue(export, trailer_type))``,
  fed the odometry before the first frame). Chosen on val by a rule written before the runs
  (runs/leadin/RULE.md, docs/results.md ``pose_val_lead_in``): the three val splits' average
  0.0975 -> 0.0554 m, RRA 0.0072 -> 0.0044 rad against the prior from the trailer cameras (session
  10's ``"trailer_vo"``, 0.093 m alone on the default val), better on the default val and with
  Town01 held out, worse with Town02 held out (0.190 -> 0.102 m, there above the lead-in
  kinematics alone, 0.048).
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
* ``model.prior_yaw=True`` and ``num_epochs=12`` (session 15), where sessions 11-14 had the
  straight-road rule ``model.straight_prior`` (the prior's whole pose within tau rad of straight;
  session 14 chose tau 1000, the prior's pose everywhere, on the three val splits: 0.0489 m on
  average, ``pose_val_lead_in_tau``). ``prior_yaw`` is an inference rule (prediction and the
  streaming calibrator; the loss is unchanged): the pose takes the prior's articulation and keeps
  the network's hitch pitch and roll, which odometry cannot see (``dcap.with_prior_yaw``). At 6
  epochs it lost on its own rule (translation 0.0463 m, RRA up 0.0038 -> 0.0044,
  ``pose_val_prior_yaw``); make train had 7 of its 15 minutes to spare, and at 12 epochs, chosen
  on the three val splits by a rule written before the runs (runs/leadin/RULE_epochs.md,
  ``pose_val_epochs12``), it is at 0.0433 m on average (-11 %), RRA 0.00379 against 0.00378 (a
  tie, inside the rule's bound). The network's own pose at 12 epochs: 0.0528 m on average
  (Town02 held out 0.089).

Expected on the 2-core CPU (a fresh clone of e2ea39f, 2026-12-25, nothing else heavy running: 12 min 4 s in
all with the venv build; data/default_colours 4.7 min, 3,456 training steps and the two
evaluations 6.0 min), next to static calibration and the lead-in kinematics alone (the prior,
without the network):

    split 'val' (312 frames)
    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 1.259 | 1.207 | 0.044 | 0.321 | 0.103 |
    | Hitch kinematics over the lead-in (odometry, no GNSS) | 0.049 | 0.038 | 0.019 | 0.014 | 0.004 |
    | dCAP (..., the prior's articulation) | 0.045 | 0.039 | 0.006 | 0.014 | 0.004 |
    | dCAP (...), the network's pose everywhere | 0.038 | 0.034 | 0.006 | 0.010 | 0.004 |
    split 'test' (552 frames, Town04 and Town06, never seen in training)
    | Static Calibration | 1.475 | 1.424 | 0.043 | 0.339 | 0.106 |
    | Hitch kinematics over the lead-in (odometry, no GNSS) | 0.044 | 0.030 | 0.021 | 0.006 | 0.003 |
    | dCAP (..., the prior's articulation) | 0.040 | 0.035 | 0.011 | 0.006 | 0.005 |
    | dCAP (...), the network's pose everywhere | 0.044 | 0.039 | 0.011 | 0.005 | 0.005 |

On test make train is 37x better than static in ΔT and 20x in RRA (the vision issue asks 10x and
the paper's 0.45 m / 0.04 rad): 9 % better in translation than its prior alone, through the hitch's
pitch the images see (Δy 0.021 -> 0.011 m), and worse in rotation (0.0031 -> 0.0052 rad: the
network's pitch and roll add rotation error on the unseen towns). docs/results.md
``make_train_s15_test``, per maneuver. Session 14's output (the prior's pose everywhere) was 0.044
m / 0.003 rad; with the trailer cameras' prior (session 13) 0.166 m / 0.013 rad.
"""

import dataclasses

from experiments.configs import zero_start

# The default preset with every training scene's colours drawn afresh, its textures kept; val and
# test are the bytes of data/default (articulated_sim.dataset --randomize-appearance --keep-textures).
DATA_ROOT = "data/default_colours"
GENERATE_ARGS = ("--randomize-appearance", "--keep-textures")


def get_config():
    cfg = zero_start.get_config()
    # The prior's articulation with the network's hitch pitch and roll (session 15), twice
    # zero_start's 6 epochs.
    return dataclasses.replace(cfg, name="default", model={**cfg.model, "prior_yaw": True}, num_epochs=12,
                               data=dataclasses.replace(cfg.data, kinematic_start="lead_in", root=DATA_ROOT,
                                                        generate_args=GENERATE_ARGS))
