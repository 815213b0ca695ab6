"""How much of the trailer's yaw each trailer camera sees: measured over true yaw increments.

    python -m experiments.trailer_vo_gain --data data/default [--method planar]

For each split, on the frames where the trailer turns by more than ``--min-turn`` rad a frame,
prints the median of (camera yaw increment / true trailer yaw increment) per trailer camera and
for their median (what :func:`dcap_jax.baselines.trailer_vo.trailer_yaw_increments` passes on),
with the share of those frames each camera measured, and the RMS error of the median of three
against the true increments (all frames, turning frames). The increments are those of
``experiments.pose_table --trailer-vo`` (cached under ``runs/trailer_vo``); the true increments
are :func:`runner.true_trailer_yaw_increments` (the export's poses). A diagnostic: it fits
nothing. Expect, with the default (``nonholonomic``) method, medians of three of 1.01 on train and
val and 0.87 on test, RMS errors 1.38 / 0.97 / 1.19 mrad over all frames of train / val / test;
with ``--method usac_accurate`` 0.84 / 0.93 / 0.58 and 2.82 / 2.05 / 2.69 mrad (2-core CPU,
2026-12-24; the increments measured in about 5 min when not cached).
"""

from __future__ import annotations

import argparse

import numpy as np

from dcap_jax import data as dcap_data
from dcap_jax import metrics
from dcap_jax.baselines import runner, trailer_vo
from dcap_jax.stt4at import rig


def _measured_and_true(split: runner.Split, increments: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The split's per-camera increments ``(3, N)`` and the true trailer yaw increments ``(N,)``."""
    M = np.concatenate([np.asarray(increments[s.name], np.float64) for s in split.scenes], 1)
    return M, np.concatenate([runner.true_trailer_yaw_increments(split, s) for s in split.scenes])


def gains(split: runner.Split, increments: dict[str, np.ndarray], min_turn: float) -> dict[str, tuple[float, float]]:
    """``{camera or "median of three": (median gain, share of turning frames measured)}``."""
    M, tr = _measured_and_true(split, increments)
    turning = np.abs(tr) > min_turn
    if not turning.any():
        raise ValueError(f"split {split.name!r} has no frame turning by more than {min_turn} rad")
    out = {}
    for name, m in [*zip(rig.TRAILER_CHANNELS, M), ("median of three", trailer_vo.trailer_yaw_increments(M))]:
        ok = turning & np.isfinite(m)
        out[name] = (float(np.median(m[ok] / tr[ok])) if ok.any() else float("nan"), float(ok.sum() / turning.sum()))
    return out


def increment_errors(split: runner.Split, increments: dict[str, np.ndarray], min_turn: float) -> dict[str, float]:
    """RMS error (rad) of the median of three against the true yaw increments: ``{"all": ...,
    "turning": ...}`` (frames turning by more than ``min_turn`` rad), over the frames measured."""
    M, tr = _measured_and_true(split, increments)
    err = trailer_vo.trailer_yaw_increments(M) - tr
    ok = np.isfinite(err)
    turning = ok & (np.abs(tr) > min_turn)
    rms = lambda e: float(np.sqrt(np.mean(e**2))) if e.size else float("nan")  # noqa: E731
    return {"all": rms(err[ok]), "turning": rms(err[turning])}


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
    head = [*rig.TRAILER_CHANNELS, "median of three", "RMS error, all / turning (mrad)"]
    print("| split | " + " | ".join(head) + " |")
    print("|---|" + "---:|" * len(head))
    for sp in (train, *others):
        g = gains(sp, increments, a.min_turn)
        e = increment_errors(sp, increments, a.min_turn)
        print(f"| {sp.name} | " + " | ".join(f"{v:.2f} ({share:.2f} measured)" for v, share in g.values())
              + f" | {1e3 * e['all']:.2f} / {1e3 * e['turning']:.2f} |")
    if a.val_row:
        val = next(sp for sp in others if sp.name == "val")
        fit = runner.fit_trailer_vo(train, increments)
        s = metrics.summarize(metrics.pose_errors(runner.trailer_vo_baseline(val, increments, fit), val.T_front_rear))
        print(f"val {runner.KINEMATICS_VO}: dT {s['dT']:.3f} m, RRA {s['rra_rad']:.4f} rad over {int(s['n'])} frames "
              f"(fit on train: {fit})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
