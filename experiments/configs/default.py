"""Default run of `make train`: the tiny dCAP (CCA + CTA) on the mini benchmark, 2-core CPU.

Run:
    make train
    # or: python -m experiments.train --config default

The encoder is the VGGT-shaped stub with random weights (no pretrained weights exist for it).
It stays frozen, as in the paper: trained together with the decoder on the mini split's six
training scenes it overfit their towns (validation ΔT 5.86 m vs 5.65 m for static calibration in
a 6-epoch trial), frozen it acts as a fixed random projection and dCAP generalizes better. The
pose head starts at the static calibration (``static_pose_prior``). A 10x larger learning rate
(cosine-decayed) and 12 instead of 24 epochs fit the CPU budget.

Expected: 7.5 minutes on a shared 2-core CPU from a missing dataset (6.4 min generating
data/mini, 1.1 min training 360 steps and evaluating), then on the mini validation split (40
frames: a U-turn and a straight scene)

    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | 5.647 | 5.245 | 0.302 | 2.056 | 0.378 |
    | dCAP (w/ CCA, w/ CTA) | 5.331 | 4.904 | 0.312 | 2.054 | 0.356 |

(an earlier generator revision gave dCAP 5.347 m / 0.371 rad).

The margin is thin because the mini split's validation U-turn reaches 47 degrees of articulation
while its training scenes (straight, single turn, long curve) stay within 35.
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
