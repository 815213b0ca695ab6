"""The paper's dCAP (CCA + CTA, free 7-D pose head, 3-frame CTA, no augmentation), tiny, on `default`.

Now trained on the `default` preset (3 epochs, the 864 steps it took on the earlier mini). On
`default` (2-core CPU, partly shared, 2026-12-20, runs/abl/paper: about 2.3 min of training and
evaluation once data/default exists) it prints val 1.949 m / 0.082 rad (static 1.259 / 0.103) and
test 5.813 m / 1.110 rad (static 1.475 / 0.106): worse than static on the held-out towns. The
figures further below are the earlier 18-scene mini's.

This was `make train`'s config until the hitch head and the kinematic prior (experiments/configs/
default.py); it stays as the paper's reference row and the base of the four ablation configs.

Run:
    python -m experiments.train --config paper

The encoder is the VGGT-shaped stub with random weights (no pretrained weights exist for it).
It stays frozen, as in the paper: trained together with the decoder on the earlier 8-scene mini's
six training scenes it overfit their towns (validation ΔT 5.86 m vs 5.65 m for static calibration in
a 6-epoch trial), frozen it acts as a fixed random projection and dCAP generalizes better. The
pose head starts at the static calibration (``static_pose_prior``). A 10x larger learning rate
(cosine-decayed) and 12 instead of 24 epochs fit the CPU budget.

Expected (18-scene mini, stratified split; generation measured on an idle 2-core CPU, training
on a loaded one): about 6 minutes from a missing dataset (4.5 min generating data/mini, 1.3-1.6
min training 864 steps and evaluating), then on the mini validation split (144 frames: one
right-hand scene of each of U-turn, roundabout, single turn, turn sequence, long curve, lane
change)

    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 4.936 | 4.674 | 0.202 | 1.424 | 0.329 |
    | dCAP (w/ CCA, w/ CTA) | 3.253 | 2.849 | 0.216 | 1.293 | 0.195 |

What made the difference is ``DCAPConfig.ego_scale`` (1, 1, 20): CTA's ego motion (dx, dy, dyaw)
enters through W_delta, and a 10 Hz yaw step is only ~0.01-0.1 rad; scaled 1:1 the model never
picked up the articulation in 864 steps (validation 7.764 m / 0.467 rad, worse than static), while
a linear fit of the articulation on the ego-motion curvature alone has 5.8 deg mean error on this
split. Variants tried with the unscaled ego motion, none better than static: a trainable encoder
7.82 m / 0.515 rad; lr 3e-4 8.09 / 0.602; lr 1e-4 for 8 epochs 6.68 / 0.479; batch 8 at lr 3e-4
for 8 epochs 6.93 / 0.478; no refinement context 6.80 / 0.392. The cab side cameras show the
trailer only beyond ~30 deg of articulation at 112x64, and the random-weight stub's image tokens
mostly memorize the towns, so most of what generalizes comes through CTA.
"""

from dcap_jax.configs import DataConfig, OptimConfig, TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        name="paper",
        model_preset="tiny",
        model={"frozen_encoder": True},
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=20, end_lr_fraction=0.05),
        data=DataConfig(root="data/default", generate_preset="default"),
        batch_size=4,
        num_epochs=3,
        log_every=10,
        keep_last=2,
    )
