"""Ablation (paper Table 2 / Tables 3-6): dCAP with use_cca=False, use_cta=False, otherwise as configs/paper.py.

Run:
    python -m experiments.train --config ablation_none

Expected on `data/default` (generated first if missing; 2-core CPU, partly shared, 2026-12-20, measured as
runs/abl/ablation_none): about 1.8 minutes of training and evaluation
once the data exists, then the pose tables of the validation split (312 frames) and of the
held-out-town test split (552 frames) with

    val:  | Static Calibration | 1.259 | ... | 0.103 |
          | dCAP (w/o CCA, w/o CTA) | 2.465 | ... | 0.118 |
    test: | Static Calibration | 1.475 | ... | 0.106 |
          | dCAP (w/o CCA, w/o CTA) | 2.888 | ... | 0.340 |

(ΔT m, RRA rad). Compare the four ablation runs with `python -m experiments.pose_table`, or
re-evaluate this one with `python -m experiments.eval --run runs/ablation_none`.
"""

import dataclasses

from experiments.configs import paper


def get_config():
    cfg = paper.get_config()
    return dataclasses.replace(cfg, name="ablation_none", model={**cfg.model, "use_cca": False, "use_cta": False})
