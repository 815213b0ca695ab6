"""dCAP's covariance in the fused filter, chosen on val (issue 15): a grid of ``fusion_table`` options.

    python -m experiments.fusion_dcap_sweep --data data/default --dcap runs/uncert_vo/calibration/dcap_val \\
        --train-dcap runs/uncert_vo/calibration/dcap_train/clean.npz --out runs/fusion_v2/sweep

Per configuration (dCAP's error model white or a Gauss-Markov state, ``--dcap-error-fit``; its
covariance grown by the frame's place in the clip or not, ``--dcap-frame-fit``; ``--dcap-skip``;
``--dcap-inflation``; ``--vo-dcap-scale``; the increments' robust update ``--huber-trailer-yaw``; dCAP's
``--huber-dcap``),
with ``--lead-in`` every filter started where the CAN bus lead-in puts the trailer, the rows of
:func:`fusion_table.run_rows` on the clean split, with the inputs and the
training-split fits of ``fusion_table`` (both fits from ``--train-dcap``, the training split's dCAP
predictions). The test split is refused: this is the choice; test is scored once with
``fusion_table`` and the chosen flags. Writes ``sweep.json`` (every configuration's rows) and
prints the two goal rows per configuration. About 5 s a configuration on 2 CPU cores after a
minute of loading.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys

from dcap_jax.baselines import fusion, runner
from experiments import fusion_table

GOAL_ROWS = (fusion_table.FUSED_ALL_VO, fusion_table.DCAP_VO_OUT)


def configs(grid: dict) -> list[dict]:
    """Every combination of ``grid`` ``{option: values}`` as ``[{option: value}]``."""
    keys = list(grid)
    return [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/default")
    p.add_argument("--split", default="val")
    p.add_argument("--dcap", required=True, help="folder with the split's clean.npz (fusion_table.save_dcap)")
    p.add_argument("--train-dcap", required=True, help="the training split's dCAP predictions (save_dcap)")
    p.add_argument("--trailer-vo", default=runner.TRAILER_VO_CACHE)
    p.add_argument("--error", default="white,gm")
    p.add_argument("--frame-fit", default="0,1")
    p.add_argument("--skip", default="0,1")
    p.add_argument("--inflation", default="1,3,10")
    p.add_argument("--vo-scale", default="1,1.4142,inf")
    p.add_argument("--huber", default="inf",
                   help="FusionNoise.huber_trailer_yaw values (the increments' robust update, sigma)")
    p.add_argument("--huber-dcap", default="inf",
                   help="FusionNoise.huber_dcap values (dCAP's robust update, sigma)")
    p.add_argument("--lead-in", action="store_true", help="fusion_table's --lead-in: every filter starts where the "
                                                          "CAN bus lead-in puts the trailer")
    p.add_argument("--body-roll", action="store_true", help="fusion_table's --body-roll")
    p.add_argument("--components", default="all",
                   help="fusion_table's --dcap-components to try, separated by ';' (e.g. 'all;z,roll,pitch')")
    p.add_argument("--out", default="runs/fusion_v2/sweep")
    args = p.parse_args(argv)
    if args.split == "test":
        raise SystemExit("fusion_dcap_sweep chooses on val; score test once with experiments.fusion_table")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    train = runner.load_split(args.data, "train")
    sp = fusion_table.load_faulted(args.data, args.split, train)
    shrink = runner.fit_start_shrink(train) if args.lead_in else None
    noise0 = fusion.tune_from_split(train, lead_in_starts=fusion_table.lead_in_starts(train, shrink)
                                    if args.lead_in else None, body_roll=args.body_roll)
    T_tr, cov_tr = fusion_table.load_dcap(args.train_dcap, train)
    frame_scale = fusion.fit_dcap_frame_scale(train, T_tr, cov_tr)
    noise = {(False, False): noise0, (False, True): noise0,
             (True, False): fusion_table.dcap_error_noise(train, T_tr, cov_tr, noise0),
             (True, True): fusion_table.dcap_error_noise(train, T_tr, cov_tr, noise0, frame_scale)}
    T_static = runner.static_per_trailer_type(train)
    cam_ok = fusion_table.camera_ok(sp)
    dcap = fusion_table.load_dcap(os.path.join(args.dcap, "clean.npz"), sp)
    vo = runner.measure_trailer_vo(train, (sp,), args.trailer_vo)
    grid = {"error": args.error.split(","), "frame_fit": [bool(int(x)) for x in args.frame_fit.split(",")],
            "skip": [int(x) for x in args.skip.split(",")], "inflation": [float(x) for x in args.inflation.split(",")],
            "vo_scale": [float(x) for x in args.vo_scale.split(",")],
            "huber": [float(x) for x in args.huber.split(",")],
            "huber_dcap": [float(x) for x in args.huber_dcap.split(",")],
            "components": args.components.split(";")}
    gt = sp.T_front_rear
    results = []
    for c in configs(grid):
        nz = noise[(c["error"] == "gm", c["frame_fit"])].replace(trailer_yaw=vo[1].meas_std,
                                                                 huber_trailer_yaw=c["huber"],
                                                                 huber_dcap=c["huber_dcap"])
        nz = fusion_table.with_dcap_components(nz, c["components"])
        pred, valid, diag = fusion_table.run_rows(sp, T_static, nz, dcap, cam_ok, c["inflation"], vo, c["skip"],
                                                  frame_scale if c["frame_fit"] else None, c["vo_scale"], shrink)
        summ = fusion_table.score(pred, valid, gt)
        rows = {k: {m: float(v[m]) for m in ("dT", "dx", "dy", "dz", "rra_rad")} for k, v in summ.items() if v["n"]}
        total = sum(rows[k]["dT"] for k in GOAL_ROWS)
        results.append({"config": c, "sum": total, "rows": rows, "dcap_rejected": int(diag["rejected_dcap"].sum())})
        print(f"{c}: {rows[GOAL_ROWS[0]]['dT']:.4f} + {rows[GOAL_ROWS[1]]['dT']:.4f} = {total:.4f}"
              f" (dCAP gated out {results[-1]['dcap_rejected']})", flush=True)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "sweep.json"), "w") as f:
        json.dump({"frame_scale": {"edges": list(fusion.DCAP_FRAME_EDGES), "factors": frame_scale.tolist()},
                   "configs": results}, f, indent=1)
    best = min(results, key=lambda r: r["sum"])
    print("least sum:", best["config"], f"{best['sum']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
