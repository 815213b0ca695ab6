"""Fault tables of issue 15: every image-free baseline and the fused estimator, per sensor fault.

    python -m experiments.fusion_table --data data/mini --split val --faults data/faults --out runs/fusion

For the clean split and each scenario of :mod:`articulated_sim.faults` (a faulted copy of the
export, built under ``--faults`` on first use, seeded by ``--seed``), rows: Static Calibration,
GNSS-IMU + hitch constraint, Hitch kinematics (odometry), Hitch kinematics + GNSS bearing, and the
fused estimator (:mod:`dcap_jax.baselines.fusion`, tuned on the clean training split) from
odometry + GNSS. With ``--dcap DIR`` (dCAP predictions with a covariance, :func:`save_dcap`;
:mod:`experiments.calibration_table` writes them from a run with the uncertainty head) three more:
dCAP alone, the fused estimator with dCAP's poses (odometry + GNSS + dCAP), and the same with both
GNSS units ignored over the whole clip (odometry + dCAP); dCAP's covariance is scaled by the
camera-health weight (:func:`fusion.dcap_covariance_weight`, on its white part) and by
``--dcap-inflation``; ``--dcap-error-fit`` (dCAP's predictions on the training split) adds its
correlated error as a Gauss-Markov state of the filter (:func:`fusion.tune_dcap_error`).

The truck geometry and the static calibration come from the clean training split (a workshop
measures the truck once; the faults are on the evaluated split only). The wheel speed is the
export's ``gnss_imu.wheel_speed`` where it has one (the odometry-scale fault writes it).
A baseline that turns NaN (the GNSS filters do not bridge an outage) is scored on the frames it
still gives a pose, and the ``n`` column says how many.

Camera scenarios also get the detector's table (:func:`fusion.camera_health` against the
manifest's fault frames). Writes ``fusion_table.md``, ``fusion_table.json`` and, per scenario,
``predictions_<scenario>.npz`` (every row's poses, the format of ``experiments.pose_table``: what
``experiments.detection_table --predictions`` reads) under ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from articulated_sim import faults
from dcap_jax import metrics
from dcap_jax.baselines import fusion, runner
from dcap_jax.stt4at import reader, rig
from experiments.pose_table import save_predictions

FUSED = "Fused (odometry + GNSS)"
DCAP = "dCAP alone"
FUSED_ALL = "Fused (odometry + GNSS + dCAP)"
ROWS = (runner.STATIC, runner.GNSS_HITCH, runner.KINEMATICS, runner.KINEMATICS_GNSS, FUSED)
GNSS_OUT = "GNSS out: odometry + dCAP"
DCAP_ROWS = (DCAP, FUSED_ALL, GNSS_OUT)
log = logging.getLogger(__name__)


def faulted_root(faults_dir: str, data: str, split: str, scenario: str, seed: int) -> str:
    """The faulted copy of ``data`` for a scenario, built if missing."""
    out = os.path.join(faults_dir, f"{os.path.basename(os.path.normpath(data))}_{split}_{scenario}_s{seed}")
    if not os.path.isdir(out):
        faults.apply_fault(data, out, scenario, seed=seed, split=split)
    return out


def _wheel_speed(root: str) -> dict[str, float]:
    return {r["sample_token"]: float(r["wheel_speed"]) for r in reader.load_tables(root, check=False)["gnss_imu"]
            if r["unit"] == "tractor" and "wheel_speed" in r}


def load_faulted(root: str, split: str, train: runner.Split) -> runner.Split:
    """``split`` of ``root`` with the geometry of the clean training split and the exported wheel speed."""
    sp = runner.load_split(root, split)
    geom = {s.trailer_type: s.geometry for s in train.scenes}
    wheel = _wheel_speed(root)
    tables = reader.load_tables(root, check=False)
    per_scene = faults._scene_samples(tables)
    scenes = []
    for s in sp.scenes:
        toks = per_scene[s.name]
        speed = np.array([wheel.get(t, np.nan) for t in toks]) if all(t in wheel for t in toks) else s.speed
        scenes.append(dataclasses.replace(s, geometry=geom[s.trailer_type], speed=speed))
    return dataclasses.replace(sp, scenes=tuple(scenes))


def save_dcap(path: str, T_front_rear: np.ndarray, cov: np.ndarray, scene: np.ndarray, frame_index: np.ndarray) -> None:
    """Write dCAP predictions for :func:`load_dcap`: ``T_front_rear (M, 4, 4)``, ``cov (M, 6, 6)`` or
    ``(M, 6)`` (variances, :func:`fusion.pose_residual`'s order), ``scene (M,)``, ``frame_index (M,)``."""
    T_front_rear, cov = np.asarray(T_front_rear, np.float64), np.asarray(cov, np.float64)
    M = len(T_front_rear)
    if (T_front_rear.shape != (M, 4, 4) or cov.shape not in ((M, 6, 6), (M, 6)) or len(scene) != M
            or len(frame_index) != M):
        raise ValueError(f"{path}: dCAP predictions need T_front_rear (M, 4, 4), cov (M, 6, 6) or (M, 6), scene and "
                         f"frame_index (M,); got {T_front_rear.shape}, {cov.shape}, {len(scene)}, {len(frame_index)}")
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, T_front_rear=T_front_rear, cov=cov, scene=np.asarray(scene, str),
             frame_index=np.asarray(frame_index, np.int64))
    os.replace(tmp, path)


def load_dcap(path: str, sp: runner.Split) -> tuple[np.ndarray, np.ndarray]:
    """dCAP predictions of :func:`save_dcap` in split order: ``(T (N, 4, 4), cov (N, 6, 6))``, NaN where missing."""
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("T_front_rear", "cov", "scene", "frame_index") if k not in z]
        if missing:
            raise ValueError(f"{path}: dCAP prediction file lacks {missing} (see experiments.fusion_table.save_dcap)")
        T, cov, scene, frame = z["T_front_rear"], z["cov"], z["scene"].astype(str), z["frame_index"]
    cov = np.stack([np.diag(c) for c in cov]) if cov.ndim == 2 else cov
    at = {(s, int(f)): i for i, (s, f) in enumerate(zip(scene, frame))}
    order = np.array([at.get((str(s), int(f)), -1) for s, f in zip(sp.scene_name, sp.frame_index)])
    have = order >= 0
    T_out = np.where(have[:, None, None], T[np.maximum(order, 0)], np.nan)
    cov_out = np.where(have[:, None, None], cov[np.maximum(order, 0)], np.nan)
    return T_out, cov_out


def camera_ok(sp: runner.Split) -> np.ndarray:
    """:func:`fusion.camera_health` over the split's images: ``(N, 6)`` bool, True = healthy."""
    from PIL import Image

    out = []
    for s in sp.scenes:
        grey = np.stack([[np.asarray(Image.open(p).convert("L"), np.float32) for p in sp.index.image_paths[r]]
                         for r in s.rows])
        out.append(np.asarray(fusion.camera_health(grey, speed=s.speed)["ok"]))
    return np.concatenate(out)


def run_rows(sp: runner.Split, T_static: dict, noise: fusion.FusionNoise, dcap: tuple | None = None,
             cam_ok: np.ndarray | None = None, dcap_inflation: float = 1.0) -> tuple[dict, dict, dict]:
    """``({row: (N, 4, 4)}, {row: (N,) valid}, fused diagnostics)`` over the split's scenes.

    ``dcap``: ``(T (N, 4, 4), cov (N, 6, 6))`` from :func:`load_dcap` adds the dCAP rows; its
    covariance is scaled by :func:`fusion.dcap_covariance_weight` of ``cam_ok (N, 6)`` and by
    ``dcap_inflation`` (dCAP's errors are correlated from frame to frame, which the filter's
    white-noise model does not know: a factor chosen on the val split, see ``--dcap-inflation``).
    """
    rows = ROWS + (DCAP_ROWS if dcap is not None else ())
    pred = {k: [] for k in rows}
    diag = {"held": [], "rejected": [], "cov": [], "scale": [], "cov_dcap": [], "rejected_dcap": []}
    off = 0
    for s in sp.scenes:
        base = runner.scene_baselines(s, T_static[s.trailer_type])
        for k in ROWS[:-1]:
            pred[k].append(base[k])
        inputs = fusion.scene_inputs(s)
        out = fusion.fuse_jit(**inputs, noise=noise, dt=s.dt)
        pred[FUSED].append(np.asarray(out.T_front_rear, np.float64))
        if dcap is not None:
            sl = slice(off, off + len(s.rows))
            weight = (np.asarray(fusion.dcap_covariance_weight(cam_ok[sl])) if cam_ok is not None
                      else np.ones(len(s.rows)))
            pred[DCAP].append(dcap[0][sl])
            with_dcap = dict(inputs, noise=noise, dcap_pose=jnp.asarray(dcap[0][sl], jnp.float32),
                             dcap_cov=jnp.asarray(dcap[1][sl] * dcap_inflation, jnp.float32),
                             dcap_weight=jnp.asarray(weight, jnp.float32), dt=s.dt)
            full = fusion.fuse_jit(**with_dcap)
            pred[FUSED_ALL].append(np.asarray(full.T_front_rear, np.float64))
            diag["cov_dcap"].append(np.asarray(full.cov_front_rear, np.float64))
            diag["rejected_dcap"].append(np.asarray(full.rejected[:, 2]))
            no_gnss = fusion.fuse_jit(**{**with_dcap, "tractor": None, "trailer": None})
            pred[GNSS_OUT].append(np.asarray(no_gnss.T_front_rear, np.float64))
        off += len(s.rows)
        diag["held"].append(np.asarray(out.held))
        diag["rejected"].append(np.asarray(out.rejected))
        diag["cov"].append(np.asarray(out.cov_front_rear, np.float64))
        diag["scale"].append(np.asarray(out.x[-1:, fusion.SCALE]))
    pred = {k: np.concatenate(v) for k, v in pred.items()}
    valid = {k: np.all(np.isfinite(v.reshape(len(v), -1)), -1) for k, v in pred.items()}
    return pred, valid, {k: np.concatenate(v) for k, v in diag.items() if v}


def score(pred: dict, valid: dict, gt: np.ndarray) -> dict[str, dict]:
    out = {}
    for k, T in pred.items():
        ok = valid[k]
        errors = metrics.pose_errors(np.where(ok[:, None, None], T, gt), gt)
        out[k] = metrics.summarize(errors, valid=ok) if ok.any() else {"n": 0}
    return out


def coverage(T_pred: np.ndarray, cov: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Share of (frame, translation axis) pairs whose error lies inside the fused 68 % / 95 % intervals."""
    err = np.abs(T_pred[:, :3, 3] - gt[:, :3, 3])
    sd = np.sqrt(np.maximum(np.diagonal(cov[:, :3, :3], axis1=1, axis2=2), 1e-12))
    return {"in68": float(np.mean(err < sd)), "in95": float(np.mean(err < 1.96 * sd))}


def detector_table(sp: runner.Split, cam_ok: np.ndarray, manifest: dict | None) -> dict[str, int]:
    """Frames x cameras flagged (``~cam_ok (N, 6)``) against the manifest's fault frames."""
    tp = fp = fn = tn = 0
    cams = list(rig.CAMERA_NAMES)
    scenario = manifest["scenario"] if manifest else "clean"
    off = 0
    for s in sp.scenes:
        flagged = ~cam_ok[off:off + len(s.rows)]
        off += len(s.rows)
        truth = np.zeros_like(flagged)
        plan = (manifest or {}).get("scenes", {}).get(s.name)
        if plan and "camera" in plan:
            a, b = plan["frames"]
            truth[a + (scenario == "camera_frozen"):b, cams.index(plan["camera"])] = True
        tp += int(np.sum(flagged & truth))
        fp += int(np.sum(flagged & ~truth))
        fn += int(np.sum(~flagged & truth))
        tn += int(np.sum(~flagged & ~truth))
    return {"true_pos": tp, "false_pos": fp, "missed": fn, "true_neg": tn}


def planted_rejections(sp: runner.Split, rejected: np.ndarray, manifest: dict | None) -> dict[str, int]:
    """Gate rejections of the GNSS units ``(N, 2)`` split into faulted fixes and clean ones."""
    planted = np.zeros_like(rejected)
    off = 0
    for s in sp.scenes:
        plan = (manifest or {}).get("scenes", {}).get(s.name)
        if plan and plan.get("offset") is not None:
            a, b = plan["frames"]
            for unit in plan["units"]:
                planted[off + a:off + b, faults.GNSS_UNITS.index(unit)] = True
        off += len(s.rows)
    return {"planted": int(planted.sum()), "planted_rejected": int((planted & rejected).sum()),
            "clean_rejected": int((~planted & rejected).sum())}


def _row(name: str, s: dict, n_total: int) -> str:
    if s["n"] == 0:
        return f"| {name} | - | - | - | 0 / {n_total} |"
    return f"| {name} | {s['dT']:.3f} | {s['dz']:.3f} | {s['rra_rad']:.4f} | {s['n']} / {n_total} |"


def scenario_markdown(scenario: str, entry: dict, summ: dict, n: int) -> list[str]:
    """Markdown lines of one scenario: its table and the fused filter's diagnostics."""
    md = [f"### {scenario}", "", "| Method | ΔT (m) | Δz (m) | RRA (rad) | frames scored |",
          "|---|---:|---:|---:|---:|"]
    md += [_row(k, summ[k], n) for k in ROWS + DCAP_ROWS if k in summ]
    cov, gate = entry["fused_coverage"], entry["gnss_gate"]
    md += ["", (f"Fused: {entry['fused_held_frames']} held frames; gate rejections {entry['fused_rejected']}; "
                f"translation errors inside the fused 68 % / 95 % intervals: {cov['in68']:.2f} / {cov['in95']:.2f}.")]
    if gate["planted"]:
        md.append(f"Gate: {gate['planted_rejected']} of {gate['planted']} multipath fixes rejected, "
                  f"{gate['clean_rejected']} clean fixes rejected.")
    if "scale_abs_error" in entry:
        md.append(f"Odometry scale at the clip's end: mean absolute error {entry['scale_abs_error']:.4f}.")
    if "detector" in entry:
        d = entry["detector"]
        md.append(f"Camera detector (frames x cameras): {d['true_pos']} faults flagged, {d['missed']} missed, "
                  f"{d['false_pos']} false alarms of {d['false_pos'] + d['true_neg']} healthy.")
    return [*md, ""]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/mini")
    p.add_argument("--split", default="val")
    p.add_argument("--faults", default="data/faults", help="folder of the faulted copies")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenarios", default=",".join(faults.SCENARIOS))
    p.add_argument("--out", default="runs/fusion")
    p.add_argument("--dcap", default=None,
                   help="folder of dCAP predictions (save_dcap): <scenario>.npz, else clean.npz for the "
                        "scenarios that leave the images alone; adds the dCAP rows")
    p.add_argument("--dcap-inflation", type=float, default=1.0,
                   help="factor on dCAP's covariance in the filter (choose it on the val split)")
    p.add_argument("--dcap-error-fit", default=None,
                   help="dCAP predictions on the clean TRAINING split (save_dcap): fit dCAP's correlated error "
                        "(fusion.tune_dcap_error) and carry it as a state; default: dCAP's error is white")
    p.add_argument("--record", default=None, help="results.json to put every scenario's rows into")
    p.add_argument("--table-id", default="fusion_dcap_default_test")
    p.add_argument("--date", default=time.strftime("%Y-%m-%d"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    t0 = time.time()
    train = runner.load_split(args.data, "train")
    noise = fusion.tune_from_split(train)
    if args.dcap_error_fit:
        noise = fusion.tune_dcap_error(train, *load_dcap(args.dcap_error_fit, train), noise)
        log.info("dCAP error model from %s: tau %s s, correlated share %s", args.dcap_error_fit,
                 np.round(noise.dcap_tau, 2), np.round(noise.dcap_corr, 2))
    T_static = runner.static_per_trailer_type(train)
    results, md = {}, []
    os.makedirs(args.out, exist_ok=True)
    for scenario in ["clean"] + [x for x in args.scenarios.split(",") if x]:
        root = (args.data if scenario == "clean"
                else faulted_root(args.faults, args.data, args.split, scenario, args.seed))
        sp = load_faulted(root, args.split, train)
        camera = scenario.startswith("camera") or scenario == "clean"
        dcap_file = None
        if args.dcap:
            for cand in (scenario, None if scenario.startswith("camera") else "clean"):
                if cand and os.path.isfile(os.path.join(args.dcap, f"{cand}.npz")):
                    dcap_file = os.path.join(args.dcap, f"{cand}.npz")
                    break
        cam_ok = camera_ok(sp) if camera or dcap_file else None
        dcap = load_dcap(dcap_file, sp) if dcap_file else None
        pred, valid, diag = run_rows(sp, T_static, noise, dcap, cam_ok, args.dcap_inflation)
        gt = sp.T_front_rear
        summ = score(pred, valid, gt)
        entry = {"rows": {k: {m: v[m] for m in ("dT", "dx", "dy", "dz", "rra_rad", "n") if m in v}
                          for k, v in summ.items()},
                 "fused_held_frames": int(diag["held"].sum()),
                 "fused_rejected": dict(zip(("gnss_tractor", "gnss_trailer", "dcap"),
                                            diag["rejected"].sum(0).tolist())),
                 "fused_coverage": coverage(pred[FUSED], diag["cov"], gt)}
        if dcap is not None:
            entry["fused_dcap_coverage"] = coverage(pred[FUSED_ALL], diag["cov_dcap"], gt)
            entry["dcap_rejected"] = int(diag["rejected_dcap"].sum())
        manifest = faults.load_manifest(root)
        entry["gnss_gate"] = planted_rejections(sp, diag["rejected"][:, :2], manifest)
        if scenario == "odometry_scale":
            # The state's scale is true speed over wheel speed: the inverse of the fault's factor.
            truth = np.array([1.0 / manifest["scenes"][s.name]["scale"] for s in sp.scenes])
            entry["scale_abs_error"] = float(np.mean(np.abs(diag["scale"] - truth)))
        if camera:
            entry["detector"] = detector_table(sp, cam_ok, manifest)
        if dcap_file:
            entry["dcap_file"] = dcap_file
        results[scenario] = entry
        md += scenario_markdown(scenario, entry, summ, len(gt))
        # Every row's poses in experiments.pose_table's format: the detection table's --predictions.
        save_predictions(Path(args.out) / f"predictions_{scenario}.npz", {"split": sp, "pred": pred, "valid": valid})
    header = [(f"Fault tables: split '{args.split}' of {args.data}, fault seed {args.seed}, "
               f"{len(train.scenes)} training scenes for tuning; {time.time() - t0:.0f} s."), "",
              ("dCAP rows from " + args.dcap if args.dcap else
               "No dCAP rows: no --dcap predictions given (experiments.calibration_table writes them)."), ""]
    for name, text in (("fusion_table.md", "\n".join(header + md) + "\n"),
                       ("fusion_table.json", json.dumps({"noise": dataclasses.asdict(noise), "scenarios": results},
                                                        indent=1, default=float))):
        tmp = os.path.join(args.out, f".{name}.tmp")
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, os.path.join(args.out, name))
    if args.record:
        record_rows(args, results)
    sys.stdout.write("\n".join(header + md) + "\n")
    return 0


def record_rows(args: argparse.Namespace, results: dict) -> None:
    """Every scenario's rows (``"<scenario> / <method>"``) as one table of ``args.record``."""
    from experiments import results_doc

    rows = {f"{scen} / {k}": v for scen, e in results.items() for k, v in e["rows"].items()}
    notes = [f"{scen}: fused with dCAP, {e['dcap_rejected']} dCAP frames gated out; translation errors inside the "
             f"fused 68 % / 95 % intervals {e['fused_dcap_coverage']['in68']:.2f} / "
             f"{e['fused_dcap_coverage']['in95']:.2f}" for scen, e in results.items() if "fused_dcap_coverage" in e]
    command = "python -m experiments.fusion_table " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
        if v is not None and k not in ("record", "table_id", "date", "scenarios"))
    table = results_doc.make_table(
        args.table_id, f"Fusion with dCAP's predicted covariance per fault (issue 15), {args.split} split",
        rows, split=args.split, data=f"{args.data} (+ seeded faulted copies under {args.faults})", command=command,
        date=args.date, notes=notes)
    results_doc.record(args.record, table)


if __name__ == "__main__":
    sys.exit(main())
