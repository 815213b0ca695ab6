"""Ablation (paper Table 2 / Tables 3-6): dCAP with use_cca=True, use_cta=True, otherwise as configs/paper.py.

Run:
    python -m experiments.train --config ablation_cca_cta

Expected on `data/default` (generated first if missing; 2-core CPU, partly shared, 2026-12-20, measured as
runs/abl/paper, the same config as configs/paper.py): about 2.3 minutes of training and evaluation
once the data exists, then the pose tables of the validation split (312 frames) and of the
held-out-town test split (552 frames) with

    val:  | Static Calibration | 1.259 | ... | 0.103 |
          | dCAP (w/ CCA, w/ CTA) | 1.949 | ... | 0.082 |
    test: | Static Calibration | 1.475 | ... | 0.106 |
          | dCAP (w/ CCA, w/ CTA) | 5.813 | ... | 1.110 |

(ΔT m, RRA rad). Compare the four ablation runs with `python -m experiments.pose_table`, or
re-evaluate this one with `python -m experiments.eval --run runs/ablation_cca_cta`.
"""

import dataclasses

from experiments.configs import paper


def get_config():
    cfg = paper.get_config()
    return dataclasses.replace(cfg, name="ablation_cca_cta", model={**cfg.model, "use_cca": True, "use_cta": True})
