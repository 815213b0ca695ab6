"""Default run of `make train`: the tiny dCAP (CCA + CTA) on the mini benchmark, 2-core CPU.

Run:
    make train
    # or: python -m experiments.train --config default

The encoder is the VGGT-shaped stub with random weights (no pretrained weights exist for it).
It stays frozen, as in the paper: trained together with the decoder on the earlier 8-scene mini's
six training scenes it overfit their towns (validation ΔT 5.86 m vs 5.65 m for static calibration in
a 6-epoch trial), frozen it acts as a fixed random projection and dCAP generalizes better. The
pose head starts at the static calibration (``static_pose_prior``). A 10x larger learning rate
(cosine-decayed) and 12 instead of 24 epochs fit the CPU budget.

Expected (measured on an idle 2-core CPU, load ~1; 18-scene mini, stratified split): 5.9 minutes
from a missing dataset (4.5 min generating data/mini, 1.3 min training 864 steps and evaluating),
then on the mini validation split (144 frames: one right-hand scene of each of U-turn, roundabout,
single turn, turn sequence, long curve, lane change)

    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 4.936 | 4.674 | 0.202 | 1.424 | 0.329 |
    | dCAP (w/ CCA, w/ CTA) | 7.764 | 7.429 | 0.348 | 1.835 | 0.467 |

dCAP does NOT beat static calibration here. It fits the 12 training scenes (training ΔT ~0.5-1 m)
and is worse than static on validation from the first epoch on. None of these changes helped
(validation ΔT / RRA at the end): a trainable encoder 7.82 m / 0.515 rad; lr 3e-4 8.09 / 0.602;
lr 1e-4 for 8 epochs 6.68 / 0.479; batch 8 at lr 3e-4 for 8 epochs 6.93 / 0.478; no refinement
context, lr 3e-4, 4 epochs 6.80 / 0.392. The data is not what blocks it: a two-parameter linear
fit of the articulation angle on the current frame's ego-motion curvature (dyaw / dx) has a 5.8
deg mean error on validation (18.8 deg for a constant), but dCAP only sees the ego motion as an
offset on CTA's layer-normalised keys and values, and the cab side cameras see the trailer only
beyond ~30 deg of articulation, so what it learns from the random-feature tokens does not carry
over to new scenes. On the earlier 8-scene mini (its only U-turn in validation, 2 s clips) this
config gave static 5.647 m / 0.378 rad vs dCAP 5.331 m / 0.356 rad.
"""

from dcap_jax.train import DataConfig, OptimConfig, TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        name="default",
        model_preset="tiny",
        model={"frozen_encoder": True},
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=20, end_lr_fraction=0.05),
        data=DataConfig(root="data/mini", generate_preset="mini"),
        batch_size=4,
        num_epochs=12,
        log_every=10,
        keep_last=2,
    )
