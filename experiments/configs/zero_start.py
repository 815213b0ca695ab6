"""`make train`'s default of the fifth to ninth sessions, the reference row of the kinematic prior
from zero: tiny dCAP with the hitch head and the kinematic prior started at zero articulation,
augmented, on the `default` benchmark (84 scenes, 2,016 frames, held-out-town test split).
``default`` is this config with the prior started where the trailer's cameras put it
(``data.kinematic_start="trailer_vo"``); the configs derived from this one (gpu_default, mirror,
res_224, held_out_40ft) keep the prior from zero their documented rows were measured with.

Run:
    python -m experiments.train --config zero_start

Against the paper's dCAP (experiments/configs/paper.py, the reference row) three things change,
chosen on validation splits (the earlier 18-scene mini, docs/vision_experiments.md; the epoch
count on the default preset's val split):

* ``pose_head="hitch"``: the head regresses the hitch rotation (roll, pitch, yaw) and derives
  ``T_front_rear = T_front_kingpin @ R_hitch @ T_kingpin_rear`` through the two rigid lever arms,
  measured once on the training scenes, so translation and rotation can never disagree.
* ``kinematic_prior``: the refinement starts from the off-axle-hitch articulation integrated from
  the ego motion since the clip's first frame (started at zero: a vision-only calibrator does not
  know the start), with its sensitivity to that unknown start as an input; the streaming
  calibrator carries the same state online.
* augmentation: colour jitter (0.2), crops of up to 10 %, camera dropout 0.2.

Ego motion of this run (CTA and the prior): the export's ground-truth ego poses. The encoder is the
VGGT-shaped stub with random weights, frozen, as in the paper. 6 epochs of 288 steps.

Expected on the 2-core CPU (2026-12-20, fresh clone, venv included, one helper's short test runs
beside it for its first minutes): 9 min 38 s in all (about 1 min building the venv, 4.5 min
generating data/default with the rasterizer and 2 workers, 3.5 min training, the rest start-up
and the two evaluations); then (static calibration per trailer type from the training scenes)

    split 'val' (312 frames)
    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 1.259 | 1.207 | 0.044 | 0.321 | 0.103 |
    | dCAP (..., hitch head, kinematic prior) | 0.237 | 0.224 | 0.014 | 0.047 | 0.023 |
    split 'test' (552 frames, Town04 and Town06, never seen in training)
    | Static Calibration | 1.475 | 1.424 | 0.043 | 0.339 | 0.106 |
    | dCAP (..., hitch head, kinematic prior) | 0.550 | 0.496 | 0.047 | 0.169 | 0.048 |

(the rows are printed as "dCAP (w/ CCA, w/ CTA, hitch head, kinematic prior)"). Two runs on this
machine on 2026-12-20 printed these figures exactly; on 2026-12-22, with the same package versions
and data/default generated again (the same static rows), it printed 0.248 / 0.023 (val) and 0.582 /
0.049 (test), training 3.3 min; the fresh clone of 2026-12-16 printed 0.245 /
0.024 (val) and 0.538 / 0.046 (test), from a venv built that day (the cause of the difference was
not traced). Three seeds averaged, with a clip's first frame from the prior (``python -m
experiments.eval --ensemble ... --cold-start prior``): val 0.229 m, test 0.480 m / 0.037 rad
(docs/results.md, ``pose_default_test_cold``). 3 epochs: val
0.265 m / 0.031 rad. On the earlier mini's val split: paper.py 3.253 m / 0.195 rad, this config
1.435 / 0.116, with the paper's free head (``model.pose_head=free``) 1.857 / 0.152, without
augmentation 3.070 / 0.215, without images (``model.use_images=false``) 1.542 / 0.103. What
limits it: the articulation at the clip start, which only images can tell and which the
random-weight encoder does not see; with the true start the same kinematic prior alone is at
0.057 m (mini val).
"""

from dcap_jax.augment import AugmentConfig
from dcap_jax.configs import DataConfig, OptimConfig, TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        name="zero_start",
        model_preset="tiny",
        model={"frozen_encoder": True, "pose_head": "hitch", "kinematic_prior": True},
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=20, end_lr_fraction=0.05),
        data=DataConfig(root="data/default", generate_preset="default"),
        augment=AugmentConfig(brightness=0.2, contrast=0.2, saturation=0.2, crop=0.1, camera_dropout=0.2),
        batch_size=4,
        num_epochs=6,
        log_every=10,
        keep_last=2,
    )
