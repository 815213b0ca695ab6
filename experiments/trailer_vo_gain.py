"""How much of the trailer's yaw each trailer camera sees: measured over true yaw increments.

    python -m experiments.trailer_vo_gain --data data/default [--method planar]

For each split, on the frames where the trailer turns by more than ``--min-turn`` rad a frame,
prints the median of (camera yaw increment / true trailer yaw increment) per trailer camera and
for their median (what :func:`dcap_jax.baselines.trailer_vo.trailer_yaw_increments` passes on),
with the share of those frames each camera measured. The increments are those of
``experiments.pose_table --trailer-vo`` (cached under ``runs/trailer_vo``); the true increments
are :func:`runner.true_trailer_yaw_increments` (the export's poses). A diagnostic: it fits
nothing. Expect about 0.8-0.9 on train, 0.9-1.0 on val and about 0.5-0.6 on every camera of test
(2-core CPU, 2026-12-22; the increments measured in about 5 min when not cached).
"""

from __future__ import annotations

import argparse

import numpy as np

from dcap_jax import data as dcap_data
from dcap_jax import metrics
from dcap_jax.baselines import runner, trailer_vo
from dcap_jax.stt4at import rig


def gains(split: runner.Split, increments: dict[str, np.ndarray], min_turn: float) -> dict[str, tuple[float, float]]:
    """``{camera or "median of three": (median gain, share of turning frames measured)}``."""
    M = np.concatenate([np.asarray(increments[s.name], np.float64) for s in split.scenes], 1)
    tr = np.concatenate([runner.true_trailer_yaw_increments(split, s) for s in split.scenes])
    turning = np.abs(tr) > min_turn
    if not turning.any():
        raise ValueError(f"split {split.name!r} has no frame turning by more than {min_turn} rad")
    out = {}
    for name, m in [*zip(rig.TRAILER_CHANNELS, M), ("median of three", trailer_vo.trailer_yaw_increments(M))]:
        ok = turning & np.isfinite(m)
        out[name] = (float(np.median(m[ok] / tr[ok])) if ok.any() else float("nan"), float(ok.sum() / turning.sum()))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/default")
    p.add_argument("--min-turn", type=float, default=0.01, help="rad per frame")
    p.add_argument("--cache", default=runner.TRAILER_VO_CACHE)
    p.add_argument("--method", default=trailer_vo.VOConfig().method, choices=trailer_vo.METHODS,
                   help="two-view estimator (trailer_vo.VOConfig.method)")
    p.add_argument("--above-horizon-px", type=float, default=None,
                   help="only matches this far above the principal point's row (VOConfig.above_horizon_px)")
    p.add_argument("--val-row", action="store_true",
                   help="also score the KINEMATICS_VO row of this configuration on val (never on test)")
    a = p.parse_args(argv)
    train = runner.load_split(a.data, "train")
    others = tuple(runner.load_split(a.data, s) for s in ("val", "test") if dcap_data.split_scenes(a.data, s))
    cfg = trailer_vo.VOConfig(method=a.method, above_horizon_px=a.above_horizon_px)
    increments, _ = runner.measure_trailer_vo(train, others, a.cache, cfg)
    print("| split | " + " | ".join([*rig.TRAILER_CHANNELS, "median of three"]) + " |")
    print("|---|" + "---:|" * (len(rig.TRAILER_CHANNELS) + 1))
    for sp in (train, *others):
        g = gains(sp, increments, a.min_turn)
        print(f"| {sp.name} | " + " | ".join(f"{v:.2f} ({share:.2f} measured)" for v, share in g.values()) + " |")
    if a.val_row:
        val = next(sp for sp in others if sp.name == "val")
        fit = runner.fit_trailer_vo(train, increments)
        s = metrics.summarize(metrics.pose_errors(runner.trailer_vo_baseline(val, increments, fit), val.T_front_rear))
        print(f"val {runner.KINEMATICS_VO}: dT {s['dT']:.3f} m, RRA {s['rra_rad']:.4f} rad over {int(s['n'])} frames "
              f"(fit on train: {fit})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
