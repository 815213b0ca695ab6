"""How much of the GNSS-free hitch kinematics' error is the clip's unknown start articulation.

    python -m experiments.kinematic_start --data data/default
    python -m experiments.kinematic_start --data data/default --record docs/results.json --date 2026-12-20

The off-axle-hitch model integrated from the tractor's wheel odometry and gyro
(:func:`dcap_jax.baselines.hitch.hitch_kinematics`, the inputs a vision-only calibrator also has)
needs one number that odometry cannot give: the articulation at the clip's first frame. One row
per start rule, on val and on the held-out-town test split:

* zero (the straight truck, as dCAP's kinematic prior starts);
* the steady state of the first odometry sample (:func:`hitch.steady_state_articulation`);
* the share of that steady state fitted by least squares on the training clips
  (:func:`dcap_jax.baselines.runner.fit_start_shrink`; the pose table's "Hitch kinematics
  (odometry, no GNSS)" row);
* the true start (an oracle no method has): what the rest of the model costs.

Prints the two tables (markdown); ``--record`` writes them into a results file as
``kinematic_start_<data>`` with the val and test rows side by side.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from dcap_jax import metrics
from dcap_jax.baselines import hitch, runner

ZERO, STEADY, SHARE, TRUE = ("start at zero", "start at the first sample's steady state",
                             "start at the fitted share of it", "true start (oracle)")


def start_rows(split: runner.Split, shrink: float) -> dict[str, dict]:
    """``{start rule: metrics.summarize(...)}`` of the GNSS-free kinematics on ``split``."""
    preds: dict[str, list[np.ndarray]] = {k: [] for k in (ZERO, STEADY, SHARE, TRUE)}
    for s in split.scenes:
        v, w = jnp.asarray(s.speed, jnp.float32), jnp.asarray(s.yaw_rate, jnp.float32)
        starts = {ZERO: 0.0, STEADY: hitch.steady_state_start(v[0], w[0], s.geometry, 1.0),
                  SHARE: hitch.steady_state_start(v[0], w[0], s.geometry, shrink), TRUE: float(s.articulation[0])}
        for name, beta0 in starts.items():
            beta = hitch.hitch_kinematics(v, w, s.geometry, dt=s.dt, beta0=beta0)
            preds[name].append(np.asarray(hitch.front_rear_from_articulation(beta, s.geometry), np.float64))
    return {k: metrics.summarize(metrics.pose_errors(np.concatenate(v), split.T_front_rear)) for k, v in preds.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/default", help="exported benchmark root")
    p.add_argument("--record", help="results file (docs/results.json) to write the table into")
    p.add_argument("--date", default=None, help="date stamped on the --record table (default: today, UTC)")
    args = p.parse_args(argv)
    train = runner.load_split(args.data, "train")
    shrink = runner.fit_start_shrink(train)
    rows = {}
    for name in ("val", "test"):
        summ = start_rows(runner.load_split(args.data, name), shrink)
        sys.stdout.write(f"\n{name} split (share fitted on train: {shrink:.3f})\n\n"
                         + metrics.format_pose_table(summ) + "\n")
        rows.update({f"{name} / {k}": v for k, v in summ.items()})
    if args.record:
        import datetime

        from experiments import results_doc

        table = results_doc.make_table(
            f"kinematic_start_{Path(args.data).name}",
            "Hitch kinematics from odometry with no GNSS, by how the clip's start articulation is guessed",
            rows, split="val, test", data=args.data,
            command="python -m experiments.kinematic_start " + shlex.join(argv if argv is not None else sys.argv[1:]),
            date=args.date or datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"),
            notes=[f"Share of the steady state fitted by least squares on the {len(train.scenes)} training "
                   f"clips: {shrink:.3f}.",
                   "Odometry: the exported wheel speed and tractor gyro (their noise, scale error and bias), "
                   "integrated with hitch.hitch_kinematics; geometry measured on the training scenes."])
        results_doc.record(args.record, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
