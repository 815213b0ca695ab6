"""The default config trained without the 40 ft trailer: train on the 53 ft and 48 ft scenes of
data/default, score the 40 ft scenes of val (for choosing) and test as a trailer type never seen.

Run:
    python -m experiments.train --config held_out_40ft --no-eval
    python -m experiments.eval --run runs/held_out_40ft --split val --trailer-types 40ft
    python -m experiments.eval --run runs/held_out_40ft --split test --trailer-types 40ft
    python -m experiments.eval --run runs/held_out_40ft --split test --trailer-types 40ft --measured-geometry

For the unseen type, static calibration and dCAP's lever arms (hitch head, kinematic prior) are
the 48 ft trailer's, the trained type nearest in length; ``--measured-geometry`` instead measures
the 40 ft lever arms on the training split (a workshop measuring the new trailer once, nothing
learned from its images). Figures: docs/results.md ("Held-out trailer type").

Expected on the 2-core CPU (2026-12-16, shared with other jobs): 1,188 training steps in ~6 min;
on the 40 ft scenes of test (168 frames) static (48 ft's) 2.502 m / 0.019 rad, dCAP with the 48 ft
lever arms 2.563 m / 0.039 rad, with the measured 40 ft lever arms 0.357 m / 0.039 rad (val, 144
frames: 3.534 / 0.129, 2.571 / 0.042, 0.376 / 0.042).
"""

import dataclasses

from experiments.configs import zero_start


def get_config():
    cfg = zero_start.get_config()
    return dataclasses.replace(cfg, name="held_out_40ft",
                               data=dataclasses.replace(cfg.data, trailer_types=("53ft", "48ft")))
