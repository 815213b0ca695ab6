"""How much of the trailer's yaw each trailer camera sees: measured over true yaw increments.

    python -m experiments.trailer_vo_gain --data data/default

For each split, on the frames where the trailer turns by more than ``--min-turn`` rad a frame,
prints the median of (camera yaw increment / true trailer yaw increment) per trailer camera and
for their median (what :func:`dcap_jax.baselines.trailer_vo.trailer_yaw_increments` passes on),
with the share of those frames each camera measured. The increments are those of
``experiments.pose_table --trailer-vo`` (cached under ``runs/trailer_vo``); the true increments
come from the export's articulation through :func:`hitch.trailer_yaw_change`. A diagnostic: it fits
nothing. Expect about 0.8-0.9 on train, 0.9-1.0 on val and about 0.5-0.6 on every camera of test
(2-core CPU, 2026-12-22).
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp
import numpy as np

from dcap_jax import data as dcap_data
from dcap_jax.baselines import hitch, runner, trailer_vo
from dcap_jax.stt4at import rig


def gains(split: runner.Split, increments: dict[str, np.ndarray], min_turn: float) -> dict[str, tuple[float, float]]:
    """``{camera or "median of three": (median gain, share of turning frames measured)}``."""
    meas, true = [], []
    for s in split.scenes:
        meas.append(np.asarray(increments[s.name], np.float64))
        true.append(np.asarray(hitch.trailer_yaw_change(jnp.asarray(s.yaw_rate, jnp.float32),
                                                        jnp.asarray(s.articulation, jnp.float32), s.dt)))
    M, tr = np.concatenate(meas, 1), np.concatenate(true)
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
    a = p.parse_args(argv)
    train = runner.load_split(a.data, "train")
    others = tuple(runner.load_split(a.data, s) for s in ("val", "test") if dcap_data.split_scenes(a.data, s))
    increments, _ = runner.measure_trailer_vo(train, others, a.cache)
    print("| split | " + " | ".join([*rig.TRAILER_CHANNELS, "median of three"]) + " |")
    print("|---|" + "---:|" * (len(rig.TRAILER_CHANNELS) + 1))
    for sp in (train, *others):
        g = gains(sp, increments, a.min_turn)
        print(f"| {sp.name} | " + " | ".join(f"{v:.2f} ({share:.2f} measured)" for v, share in g.values()) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
