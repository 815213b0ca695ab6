"""Calibration of dCAP's predicted uncertainty (issue 15), and its predictions for the fusion tables.

    python -m experiments.calibration_table --run runs/uncert_nll --data data/default \\
        --faults data/faults_default --seed 0 --out runs/uncert_nll/calibration \\
        --record docs/results.json --table-id calibration_default_test

For a run trained with ``model.uncertainty`` (the head of per-component Laplace scales ``b`` of the
pose error, :func:`dcap_jax.metrics.pose_error6`'s order):

1. validation split: the single temperature ``tau = mean(|e| / b)`` that minimises the Laplace NLL
   (:func:`dcap_jax.metrics.fit_temperature`); nothing is fitted on the test split;
   and, per region and level, the factor on its radius that holds that share of the val frames
   (:func:`dcap_jax.metrics.level_temperatures`, split conformal: a network's errors have heavier
   tails than its Laplace, so one temperature that fits the 68 % region leaves the 95 % one short);
2. test split (``--split``): the share of frames inside the predicted 68 % and 95 % regions, per
   component (central Laplace interval) and for the translation and rotation norms (the ball that
   holds that share of the predicted 3-D distribution), with the raw scales, with ``tau b``
   (:func:`dcap_jax.metrics.laplace_coverage`) and with the per-level factors;
3. dCAP predictions for :mod:`experiments.fusion_table` (``--dcap <out>/dcap``):
   ``clean.npz`` on the clean test split and one file per camera fault scenario (and
   ``<out>/dcap_val/clean.npz`` on the val split, where the fusion's choices are made, and with
   ``--train-predictions`` ``<out>/dcap_train/clean.npz`` on the training split), where the
   camera-health check (:func:`experiments.fusion_table.camera_ok`) masks a blacked-out, frozen or
   dropped camera out of dCAP's input, as camera dropout does in training. The covariance is the
   calibrated Laplace variance ``2 (tau b)^2`` per component (:func:`fusion.laplace_variance`).

Writes ``calibration.json`` and ``calibration.md`` under ``--out``; ``--record`` puts the test
coverage table into ``docs/results.json`` (``calibration_tables``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import time

import numpy as np

from articulated_sim import faults
from dcap_jax import metrics
from dcap_jax.baselines import fusion, runner
from experiments import fusion_table, results_doc
from experiments.pose_table import dcap_outputs

LEVELS = (0.68, 0.95)
CAMERA_SCENARIOS = tuple(s for s in faults.SCENARIOS if s.startswith("camera"))
log = logging.getLogger("experiments.calibration_table")


def run_outputs(run: str, sp: runner.Split, camera_ok: np.ndarray | None = None) -> dict:
    """``{"name", "T_pred", "scale" (N, 6), "error" (N, 6)}`` of a run on a split (split order)."""
    out = dcap_outputs(run, sp, camera_ok=camera_ok)
    if out["log_scale"] is None:
        raise ValueError(f"{run}: the run has no uncertainty head (train it with model.uncertainty=true "
                         "loss.w_nll=1)")
    return {**out, "scale": np.exp(out["log_scale"]), "error": metrics.pose_error6(out["T_pred"], sp.T_front_rear)}


def save_predictions(path: str, out: dict, sp: runner.Split, tau: float) -> None:
    """:func:`experiments.fusion_table.save_dcap` of a run's outputs, variances ``2 (tau b)^2``."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    var = np.asarray(fusion.laplace_variance(np.log(out["scale"]), tau), np.float64)
    fusion_table.save_dcap(path, out["T_pred"], var, sp.scene_name, sp.frame_index)


def coverage_rows(cov: dict, label: str) -> list[dict]:
    return [{"method": label, "component": name, "in68": v["in68"], "in95": v["in95"],
             "mean_scale": v["mean_scale"]} for name, v in cov.items()]


def level_text(result: dict, norms_only: bool = False) -> str:
    """The per-level factors of a result, ``"t_norm 1.14 / 1.71; ..."`` (every region, or the norms)."""
    return "; ".join(f"{name} {' / '.join(f'{t:.2f}' for t in taus.values())}"
                     for name, taus in result["level_temperatures"].items() if not norms_only or name.endswith("norm"))


def markdown(result: dict) -> str:
    lines = [f"Temperature (val, {result['val_frames']} frames): {result['temperature']:.3f}; per level "
             f"(68 % / 95 %, val quantiles): {level_text(result, norms_only=True)}", "",
             "| Scales | Scenario | Component | inside 68 % | inside 95 % | mean scale |",
             "|---|---|---|---:|---:|---:|"]
    for scen, entry in result["scenarios"].items():
        for r in entry["rows"]:
            lines.append(f"| {r['method']} | {scen} | {r['component']} | {r['in68']:.3f} | {r['in95']:.3f} | "
                         f"{r['mean_scale']:.4f} |")
    return "\n".join(lines) + "\n"


def calibration_record(result: dict, table_id: str, split: str, data: str, command: str, date: str) -> dict:
    """The ``calibration_tables`` record of a result (every scenario but val, raw and calibrated rows)."""
    tau = result["temperature"]
    rows = [dict(r, scenario=scen) for scen, e in result["scenarios"].items() if scen != "val" for r in e["rows"]]
    return results_doc.make_calibration_table(
        table_id, f"Calibration of dCAP's predicted uncertainty, {split} split", rows, split=split, data=data,
        command=command, date=date, temperature=tau,
        notes=[f"Temperature fitted on the val split ({result['val_frames']} frames): tau = mean(|e| / b) "
               f"= {tau:.3f}; nothing fitted on {split}.",
               "Component regions: the central Laplace interval |e_i| <= -b_i log(1 - p); t_norm / r_norm: "
               "the ball holding p of the predicted 3-D distribution (Monte Carlo radius).",
               "Per level (val quantiles): each region's radius grown by the factor that holds its level of "
               "the val frames (metrics.level_temperatures, split conformal), per component and norm: "
               + level_text(result) + ".",
               "Camera scenarios: the failed camera (camera-health check) masked out of dCAP's input."])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="run folder of a model.uncertainty=true run")
    p.add_argument("--data", default="data/default")
    p.add_argument("--split", default="test")
    p.add_argument("--faults", default="data/faults_default", help="folder of the faulted copies")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenarios", default=",".join(CAMERA_SCENARIOS),
                   help="camera fault scenarios to predict on (comma-separated; empty: none)")
    p.add_argument("--out", required=True)
    p.add_argument("--train-predictions", action="store_true",
                   help="also write <out>/dcap_train/clean.npz on the clean training split (what "
                        "experiments.fusion_table --dcap-error-fit fits dCAP's correlated error on)")
    p.add_argument("--record", default=None, help="results.json to put the test coverage table into")
    p.add_argument("--table-id", default="calibration_default_test")
    p.add_argument("--date", default=time.strftime("%Y-%m-%d"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    t0 = time.time()

    val = run_outputs(args.run, runner.load_split(args.data, "val"))
    tau = metrics.fit_temperature(val["error"], val["scale"])
    temps = metrics.level_temperatures(val["error"], val["scale"], LEVELS)
    log.info("temperature %.3f from %d val frames; per level %s", tau, len(val["error"]), temps)
    dcap_dir = os.path.join(args.out, "dcap")
    os.makedirs(dcap_dir, exist_ok=True)
    save_predictions(os.path.join(args.out, "dcap_val", "clean.npz"), val, runner.load_split(args.data, "val"), tau)
    train = runner.load_split(args.data, "train")
    if args.train_predictions:
        save_predictions(os.path.join(args.out, "dcap_train", "clean.npz"), run_outputs(args.run, train), train, tau)
    result = {"run": args.run, "temperature": tau, "val_frames": len(val["error"]), "scenarios": {},
              "level_temperatures": {name: {str(p): t for p, t in taus.items()} for name, taus in temps.items()}}
    result["scenarios"]["val"] = {"rows": coverage_rows(metrics.laplace_coverage(val["error"], val["scale"], LEVELS),
                                                        "raw")}
    cases = [("clean", args.data)] + [(s, fusion_table.faulted_root(args.faults, args.data, args.split, s, args.seed))
                                      for s in args.scenarios.split(",") if s]
    for scenario, root in cases:
        sp = fusion_table.load_faulted(root, args.split, train)
        cam_ok = None if scenario == "clean" else fusion_table.camera_ok(sp)
        out = run_outputs(args.run, sp, cam_ok)
        scaled = tau * out["scale"]
        rows = (coverage_rows(metrics.laplace_coverage(out["error"], out["scale"], LEVELS), "raw")
                + coverage_rows(metrics.laplace_coverage(out["error"], scaled, LEVELS), f"calibrated (tau {tau:.2f})")
                + coverage_rows(metrics.laplace_coverage(out["error"], out["scale"], LEVELS, temps),
                                "per level (val quantiles)"))
        summary = metrics.summarize(metrics.pose_errors(out["T_pred"], sp.T_front_rear))
        result["scenarios"][scenario] = {"rows": rows, "pose": summary,
                                         "camera_flagged": None if cam_ok is None else int((~cam_ok).sum())}
        save_predictions(os.path.join(dcap_dir, f"{scenario}.npz"), out, sp, tau)
        log.info("%s: dCAP %.3f m / %.4f rad", scenario, summary["dT"], summary["rra_rad"])
    os.makedirs(args.out, exist_ok=True)
    for name, text in (("calibration.json", json.dumps(result, indent=1, default=float)),
                       ("calibration.md", markdown(result))):
        tmp = os.path.join(args.out, f".{name}.tmp")
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, os.path.join(args.out, name))
    if args.record:
        command = "python -m experiments.calibration_table " + shlex.join(
            argv if argv is not None else sys.argv[1:])
        results_doc.record_calibration(args.record, calibration_record(result, args.table_id, args.split, args.data,
                                                                       command, args.date))
    sys.stdout.write(markdown(result))
    log.info("done in %.0f s", time.time() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
