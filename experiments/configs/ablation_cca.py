"""Ablation (paper Table 2 / Tables 3-6): dCAP with use_cca=True, use_cta=False, otherwise the default run.

Run:
    python -m experiments.train --config ablation_cca

Expected: like default.py (about 10 minutes on 2 CPU cores); prints the pose table with the row
"dCAP (w/ CCA, w/o CTA)" next to Static Calibration. Compare the four
ablation runs with `python -m experiments.eval --run runs/ablation_cca`.
"""

import dataclasses

from experiments.configs import default


def get_config():
    cfg = default.get_config()
    return dataclasses.replace(cfg, name="ablation_cca", model={**cfg.model, "use_cca": True, "use_cta": False})
