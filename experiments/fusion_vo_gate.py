"""The fused filter's gate on the trailer cameras' yaw increments, chosen on val (issue 15).

    python -m experiments.fusion_vo_gate --data data/default --split val --record docs/results.json

Per variant of ``FusionNoise.gate_trailer_yaw`` / ``tail_trailer_yaw`` (:func:`fusion.gated_update`'s
likelihood beyond the gate), the two rows that fuse the increments (``experiments.fusion_table
--trailer-vo``): GNSS out over the whole clip (odometry + trailer cameras) and odometry + GNSS +
trailer cameras, on the clean split. Everything else as in ``fusion_table``: the filter tuned on
the clean training split, the increments' std from :func:`runner.fit_trailer_vo` there. The test
split is refused: this is the choice, and test is scored once with the chosen defaults.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import jax.numpy as jnp
import numpy as np

from dcap_jax import metrics
from dcap_jax.baselines import fusion, runner
from experiments import fusion_table

VARIANTS = (
    ("99.9 % gate (10.83), bounded tail", 10.83, 0.0),
    ("99.9 % gate (10.83), Huber tail", 10.83, 1.0),
    ("99.99 % gate (15.14), Huber tail", 15.14, 1.0),
    ("5-sigma gate (25), Huber tail", 25.0, 1.0),
    ("gate 100, Huber tail", 100.0, 1.0),
    ("no gate", float("inf"), 0.0),
)
"""``(name, gate_trailer_yaw, tail_trailer_yaw)``."""
log = logging.getLogger(__name__)


def sweep(sp: runner.Split, noise: fusion.FusionNoise, increments: dict) -> dict[str, dict]:
    """``{"<variant> / <row>": metrics.summarize(...)}`` over the split's scenes, plus the gated-out
    count per variant under ``"<variant> / rejected"`` (``{"n": count}``)."""
    gt = sp.T_front_rear
    out = {}
    for name, gate, tail in VARIANTS:
        nz = noise.replace(gate_trailer_yaw=gate, tail_trailer_yaw=tail)
        pred = {fusion_table.VO_OUT: [], fusion_table.FUSED_VO: []}
        rejected = 0
        for s in sp.scenes:
            inputs = fusion.scene_inputs(s)
            dyaw = jnp.asarray(fusion_table.trailer_yaw_input(increments[s.name]), jnp.float32)
            no_gnss = fusion.fuse_jit(**{**inputs, "tractor": None, "trailer": None}, noise=nz, trailer_yaw=dyaw,
                                      dt=s.dt)
            pred[fusion_table.VO_OUT].append(np.asarray(no_gnss.T_front_rear, np.float64))
            rejected += int(no_gnss.rejected[:, 3].sum())
            fused = fusion.fuse_jit(**inputs, noise=nz, trailer_yaw=dyaw, dt=s.dt)
            pred[fusion_table.FUSED_VO].append(np.asarray(fused.T_front_rear, np.float64))
        for row, T in pred.items():
            out[f"{name} / {row}"] = metrics.summarize(metrics.pose_errors(np.concatenate(T), gt))
        out[f"{name} / rejected"] = {"n": rejected}
        log.info("%s: GNSS out %.3f m, fused %.3f m, %d increments gated out", name,
                 out[f"{name} / {fusion_table.VO_OUT}"]["dT"], out[f"{name} / {fusion_table.FUSED_VO}"]["dT"],
                 rejected)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/default")
    p.add_argument("--split", default="val")
    p.add_argument("--trailer-vo", default=runner.TRAILER_VO_CACHE, help="increments' cache folder")
    p.add_argument("--record", default=None, help="results.json to put the table into")
    p.add_argument("--table-id", default="fusion_vo_gate_default_val")
    p.add_argument("--date", default=time.strftime("%Y-%m-%d"))
    args = p.parse_args(argv)
    if args.split == "test":
        raise SystemExit("fusion_vo_gate chooses a setting: run it on val (test is scored once, by fusion_table)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    train = runner.load_split(args.data, "train")
    sp = fusion_table.load_faulted(args.data, args.split, train)
    increments, fit = runner.measure_trailer_vo(train, (sp,), args.trailer_vo)
    noise = fusion.tune_from_split(train).replace(trailer_yaw=fit.meas_std)
    res = sweep(sp, noise, increments)
    rows = {k: v for k, v in res.items() if not k.endswith(" / rejected")}
    lines = [f"| {k} | {v['dT']:.3f} | {v['rra_rad']:.4f} |" for k, v in rows.items()]
    sys.stdout.write("\n".join(["| Variant / row | ΔT (m) | RRA (rad) |", "|---|---:|---:|", *lines]) + "\n")
    if args.record:
        from experiments import results_doc

        notes = [f"Increments gated out with GNSS out ({len(sp.scenes)} clips): " + "; ".join(
            f"{name}: {res[f'{name} / rejected']['n']}" for name, _, _ in VARIANTS),
            f"Increment std {fit.meas_std * 1e3:.2f} mrad a frame (runner.fit_trailer_vo, clean training split)."]
        command = (f"python -m experiments.fusion_vo_gate --data {args.data} --split {args.split} "
                   f"--trailer-vo {args.trailer_vo}")
        results_doc.record(args.record, results_doc.make_table(
            args.table_id, f"The trailer-yaw gate of the fused filter (issue 15), {args.split} split, clean", rows,
            split=args.split, data=args.data, command=command, date=args.date, notes=notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
