"""The default config with the model at 224 x 128 instead of 112 x 64 (issue 14, item 3): the
encoder reads data/default's 224 x 128 images as stored (112 patches a camera instead of 28).

Run:
    python -m experiments.train --config res_224

Expected: see docs/results.md ("Resolution"), where it sits beside the default (112 x 64, the
same 224 x 128 export resized on load) with training cost (benchmarks.bench_train on the same
machine, back to back).
"""

import dataclasses

from experiments.configs import zero_start


def get_config():
    cfg = zero_start.get_config()
    return dataclasses.replace(cfg, name="res_224", model={**cfg.model, "image_size": (128, 224)})
