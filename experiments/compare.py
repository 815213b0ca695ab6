"""Can a split rank two methods? A paired bootstrap over its clips of their ΔT and RRA difference.

    python -m experiments.compare --pred runs/experiments/default_test/predictions.npz \\
        --a "Hitch kinematics (odometry, no GNSS)" --b "dCAP (w/ CCA, w/ CTA, hitch head, kinematic prior)"

Reads the ``predictions.npz`` that :mod:`experiments.pose_table` writes and prints, for ΔT (m)
and RRA (rad), the split's mean difference A - B and its central 90 % interval when whole clips
are resampled (:func:`dcap_jax.metrics.clip_bootstrap_diff`). An interval that holds 0 means the
split cannot tell the two apart: on the `default` preset each split holds one or two clips of each
high-articulation maneuver, and those clips decide the means.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from dcap_jax import metrics


def compare(pred: str, a: str, b: str, num: int = 2000, level: float = 0.9, seed: int = 0) -> dict[str, dict]:
    """``{"dT": ..., "rra_rad": ...}`` of :func:`metrics.clip_bootstrap_diff` for methods ``a`` and
    ``b`` of the predictions file ``pred``. Raises ValueError naming the methods it holds."""
    with np.load(pred) as z:
        methods = [str(m) for m in z["methods"]]
        missing = [m for m in (a, b) if m not in methods]
        if missing:
            raise ValueError(f"{pred} has no method {missing}; it holds {methods}")
        err = {m: metrics.pose_errors(z["T_pred"][methods.index(m)], z["T_gt"]) for m in (a, b)}
        clip = z["scene"]
    return {k: metrics.clip_bootstrap_diff(err[a][k], err[b][k], clip, num, level, seed) for k in ("dT", "rra_rad")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pred", required=True, help="predictions.npz of experiments.pose_table")
    p.add_argument("--a", required=True, help="method name A (a row of the pose table)")
    p.add_argument("--b", required=True, help="method name B")
    p.add_argument("--num", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--level", type=float, default=0.9, help="interval level")
    args = p.parse_args(argv)
    try:
        out = compare(args.pred, args.a, args.b, args.num, args.level)
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))
    for key, unit in (("dT", "m"), ("rra_rad", "rad")):
        r = out[key]
        sys.stdout.write(f"{key}: A - B = {r['diff']:+.3f} {unit}, {args.level:.0%} interval over {r['clips']} clips "
                         f"[{r['lo']:+.3f}, {r['hi']:+.3f}]\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
