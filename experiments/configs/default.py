"""Default run of `make train`: the tiny dCAP (CCA + CTA) on the mini benchmark, 2-core CPU.

Run:
    make train
    # or: python -m experiments.train --config default

The encoder is the random, untrained VGGT-shaped stub (no pretrained weights exist for it), so
it is trained together with the decoder here (``frozen_encoder=False``); the paper freezes its
pretrained VGGT, as gpu_full.py does. The pose head starts at the static calibration
(``static_pose_prior``). Larger learning rate and fewer epochs than the paper's 1e-4 / 24 epochs
fit the CPU budget.

Expected: about 10 minutes on 2 CPU cores (dataset generation included), then a table like

    | Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) |
    | Static Calibration | ... |
    | dCAP (w/ CCA, w/ CTA) | ... |

with dCAP below static calibration on ΔT and RRA.
"""

from dcap_jax.train import DataConfig, OptimConfig, TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        name="default",
        model_preset="tiny",
        model={"frozen_encoder": False},
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=20, end_lr_fraction=0.05),
        data=DataConfig(root="data/mini", generate_preset="mini"),
        batch_size=4,
        num_epochs=6,
        log_every=10,
        keep_last=2,
    )
