"""The paper's pose table (Table 2): every baseline and the four dCAP variants on a split.

    python -m experiments.pose_table --data data/default --split test --out runs/experiments
    python -m experiments.pose_table --data data/default --split test --out runs/experiments \\
        --run runs/ablation_none --run runs/ablation_cca --run runs/ablation_cta --run runs/ablation_cca_cta \\
        --normalized VGGT=vggt_val.npz --colmap

Rows: Static Calibration (one shot per trailer type, straightest train frame), the paper's
GNSS-IMU Kalman filter, the GNSS-IMU estimator with the hitch constraint, hitch kinematics from
odometry with and without GNSS-bearing correction and with no GNSS at all (started at the share of
the first odometry sample's steady state fitted on the training split), the same GNSS-free
kinematics started where the trailer cameras' yaw puts it (``--trailer-vo``: a vision-only
calibrator without learning, :mod:`dcap_jax.baselines.trailer_vo`), COLMAP (``--colmap``, needs pycolmap) and any
normalized-scale method given as a pose file (``--normalized NAME=FILE.npz``, format in
:mod:`dcap_jax.baselines.runner`) after the appendix's per-frame scale alignment, then one row per
``--run`` folder (default: the four ablation runs under runs/; a missing folder is skipped with a
note). Columns ΔT, Δx, Δy, Δz (m), RRA (rad), plus the number of frames scored; a method that
fails on some frames (COLMAP) is scored on the frames it reconstructed and the count says so.

Writes to ``--out``: ``pose_table.md`` and ``pose_table.csv``, and ``predictions.npz`` (every
method's per-frame ``T_front_rear`` and validity plus ground truth, articulation, maneuver,
scene), which :mod:`experiments.scenario_tables` and :mod:`experiments.plots` read.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import os
import shlex
import sys
from pathlib import Path

import numpy as np

from dcap_jax import metrics
from dcap_jax.baselines import runner

DEFAULT_RUNS = ("runs/ablation_none", "runs/ablation_cca", "runs/ablation_cta", "runs/ablation_cca_cta")
CSV_COLUMNS = ("method", "dT", "dx", "dy", "dz", "rra_rad", "rra_deg", "n")


def dcap_predictions(run_dir: str, split: runner.Split, step: int | str = "latest") -> tuple[str, np.ndarray]:
    """A training run's predictions on ``split`` -> ``(row name, T_front_rear (N, 4, 4))`` in split order.

    The latest checkpoint, not the best: "best" is chosen by validation ΔT, and scoring it on that
    same validation split would flatter every dCAP row.
    """
    out = dcap_outputs(run_dir, split, step)
    return out["name"], out["T_pred"]


class _MaskedSource:
    """A batch source whose batches get ``camera_mask (B, 6)`` from a per-frame table, the masked
    cameras' images blacked out (what training's camera dropout feeds the model)."""

    def __init__(self, source, mask_of):
        self.source, self._mask_of = source, mask_of

    @property
    def steps_per_epoch(self) -> int:
        return self.source.steps_per_epoch

    def epoch(self, epoch: int, start: int = 0):
        for batch in self.source.epoch(epoch, start):
            mask = np.stack([self._mask_of(int(s), int(f)) for s, f in zip(batch["scene_index"], batch["frame_index"])])
            images = np.where(mask[:, None, :, None, None, None], batch["images"], 0).astype(batch["images"].dtype)
            yield {**batch, "images": images, "camera_mask": mask}


def dcap_outputs(run_dir: str, split: runner.Split, step: int | str = "latest",
                 camera_ok: np.ndarray | None = None) -> dict:
    """A run's outputs on ``split`` in split order: ``{"name", "T_pred" (N, 4, 4), "log_scale" (N, 6)
    or None}`` (scales only from a run with ``model.uncertainty``).

    ``camera_ok (N, 6)`` bool in split order (e.g. :func:`experiments.fusion_table.camera_ok`, the
    camera health check): cameras marked False are masked out of the model's input, as camera
    dropout does in training. The latest checkpoint, as :func:`dcap_predictions`.
    """
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    from dcap_jax import checkpoint as ckpt
    from dcap_jax import data
    from dcap_jax import train as tr
    from dcap_jax.models import dcap
    from experiments.eval import variant_name

    params, model_cfg, cfg, _ = ckpt.load_params(run_dir, step)
    mesh = tr.make_mesh()
    params = jax.device_put(params, NamedSharding(mesh, PartitionSpec()))
    source = data.GrainSource(split.root, split.name, cfg.batch_size, model_cfg.image_size, train=False,
                              truck=dcap.needs_arms(model_cfg), ego_motion=cfg.data.ego_motion,
                              kinematic_start=cfg.data.kinematic_start)
    names = np.asarray(source.source.scene_names, dtype=object)
    if camera_ok is not None:
        camera_ok = np.asarray(camera_ok, bool)
        if camera_ok.shape != (len(split.rows), 6):
            raise ValueError(f"camera_ok must be ({len(split.rows)}, 6) in split order, got {camera_ok.shape}")
        row_of = {(str(s), int(f)): i for i, (s, f) in enumerate(zip(split.scene_name, split.frame_index))}
        source = _MaskedSource(source, lambda s, f: camera_ok[row_of[(str(names[s]), f)]])
    pred = tr.predict_source(params, model_cfg, source, mesh)
    at = {(str(s), int(f)): i for i, (s, f) in enumerate(zip(names[pred["scene_index"]], pred["frame_index"]))}
    order = [at.get((str(s), int(f))) for s, f in zip(split.scene_name, split.frame_index)]
    if any(i is None for i in order):
        raise ValueError(f"{run_dir}: predictions do not cover every frame of split {split.name!r}")
    order = np.asarray(order)
    scales = pred.get("log_scale")
    return {"name": variant_name(model_cfg), "T_pred": np.asarray(pred["T_pred"], np.float64)[order],
            "log_scale": None if scales is None else np.asarray(scales, np.float64)[order]}


def collect(data: str, split: str = "val", runs: list[str] | None = None, normalized: dict[str, str] | None = None,
            colmap: bool = False, colmap_window: int = 5, trailer_vo_cache: str | None = None) -> dict:
    """Every method's predictions on ``split``.

    ``trailer_vo_cache``: a folder; when given, the ``runner.KINEMATICS_VO`` row is added (the
    trailer cameras' yaw increments of ``split`` and of the training split, which fits its prior
    and noise, are kept there between runs).

    Returns ``{"split": Split, "pred": {name: (N, 4, 4)}, "valid": {name: (N,) bool}, "notes": [str]}``.
    """
    val = runner.load_split(data, split)
    train = runner.load_split(data, "train")
    pred = runner.run_baselines(val, runner.static_per_trailer_type(train), runner.fit_start_shrink(train))
    valid = {k: np.ones(len(val.rows), bool) for k in pred}
    notes: list[str] = []
    if colmap:
        from dcap_jax.baselines import colmap as colmap_mod

        result = colmap_mod.reconstruct_split(val, window=colmap_window)
        T, ok = runner.align_normalized(result.poses, val)
        pred["COLMAP"], valid["COLMAP"] = T, ok
        notes.append(result.summary())
    if trailer_vo_cache is not None:
        pred[runner.KINEMATICS_VO], note = trailer_vo_predictions(val, train, trailer_vo_cache)
        valid[runner.KINEMATICS_VO] = np.ones(len(val.rows), bool)
        notes.append(note)
    for name, path in (normalized or {}).items():
        T, ok = runner.align_normalized(runner.load_normalized_poses(path), val)
        pred[name], valid[name] = T, ok
        notes.append(f"{name}: {int(ok.sum())} of {len(ok)} frames aligned from {path}")
    for run in runs if runs is not None else DEFAULT_RUNS:
        if not os.path.isdir(run):
            notes.append(f"skipped {run}: run folder missing (train it with python -m experiments.train "
                         f"--config {Path(run).name})")
            continue
        name, T = dcap_predictions(run, val)
        if name in pred:
            name = f"{name} [{run}]"
        pred[name], valid[name] = T, np.ones(len(val.rows), bool)
    return {"split": val, "pred": pred, "valid": valid, "notes": notes}


def trailer_vo_predictions(split: runner.Split, train: runner.Split, cache: str) -> tuple[np.ndarray, str]:
    """``runner.KINEMATICS_VO`` on ``split``: its predictions ``(N, 4, 4)`` and a note of what was fitted."""
    increments, fit = runner.measure_trailer_vo(train, (split,), cache)
    note = (f"{runner.KINEMATICS_VO}: images of the three trailer cameras and the tractor's odometry, no GNSS; "
            f"fitted on the training split: start prior {fit.shrink:.3f} x the steady state, spread "
            f"{fit.prior_std:.3f} rad; yaw-increment noise {fit.meas_std * 1e3:.2f} mrad per frame (robust)")
    return runner.trailer_vo_baseline(split, increments, fit), note


def summaries(result: dict) -> dict[str, dict]:
    """``{name: metrics.summarize(...)}`` with per-maneuver groups, invalid frames excluded."""
    split = result["split"]
    gt = split.T_front_rear
    out = {}
    for name, T in result["pred"].items():
        ok = result["valid"][name]
        # Invalid rows hold placeholders; score them against themselves so they cannot leak in.
        errors = metrics.pose_errors(np.where(ok[:, None, None], T, gt), gt)
        out[name] = metrics.summarize(errors, groups=split.maneuver, valid=ok)
    return out


def table_rows(summ: dict[str, dict]) -> dict[str, dict]:
    """Rows for :func:`metrics.format_pose_table`; a method with no scored frame is left out."""
    return {name: {k: v for k, v in s.items() if k != "groups"} for name, s in summ.items() if s["n"] > 0}


def to_csv(rows: dict[str, dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(CSV_COLUMNS)
    for name, s in rows.items():
        w.writerow([name] + [s[k] for k in CSV_COLUMNS[1:]])
    return buf.getvalue()


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_predictions(path: Path, result: dict) -> None:
    """``predictions.npz``: ``methods`` (M,), ``T_pred`` (M, N, 4, 4), ``valid`` (M, N) and the split's
    ``T_gt``, ``articulation``, ``maneuver``, ``scene``, ``frame_index``, ``dt`` (N,), the mounts
    ``T_tractor_front``, ``T_trailer_rear`` (N, 4, 4), and the ``split`` name and dataset ``root``."""
    split = result["split"]
    names = list(result["pred"])
    dt = np.concatenate([np.full(len(s.rows), s.dt) for s in split.scenes])
    # The rigid mounts turn any T_front_rear back into an articulation angle (plots.py).
    mounts = {k: np.concatenate([np.broadcast_to(np.asarray(getattr(s.geometry, k), np.float64), (len(s.rows), 4, 4))
                                 for s in split.scenes]) for k in ("T_tractor_front", "T_trailer_rear")}
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez_compressed(
        tmp, methods=np.asarray(names, dtype=str), T_pred=np.stack([result["pred"][n] for n in names]),
        valid=np.stack([result["valid"][n] for n in names]), T_gt=split.T_front_rear,
        articulation=split.articulation, maneuver=split.maneuver.astype(str), scene=split.scene_name.astype(str),
        frame_index=split.frame_index, dt=dt, split=np.asarray(split.name), root=np.asarray(split.root), **mounts,
    )
    os.replace(tmp, path)


def write_outputs(out: str, result: dict) -> dict[str, Path]:
    """Write the table (md, csv) and predictions.npz under ``out``; returns their paths."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    summ = summaries(result)
    rows = table_rows(summ)
    split = result["split"]
    # As in the paper's table: a method that reconstructed no frame keeps its row, with dashes.
    failed = [f"| {name}† | - | - | - | - | - |" for name, s in summ.items() if s["n"] == 0]
    held_out = (" (held-out towns: scored once per reported run, never used to select anything)"
                if split.name == "test" else "")
    md = [f"Pose table, split '{split.name}'{held_out} of {split.root} ({len(split.rows)} frames, "
          f"{len(split.scenes)} scenes). ΔT, Δx, Δy, Δz in m, RRA in rad.", "",
          "\n".join([metrics.format_pose_table(rows)] + failed), ""]
    if failed:
        md += ["† no frame reconstructed (see the notes below).", ""]
    md += ["Frames scored: " + ", ".join(f"{n} {s['n']}" for n, s in rows.items()), ""]
    md += [f"- {note}" for note in result["notes"]]
    paths = {"md": out_dir / "pose_table.md", "csv": out_dir / "pose_table.csv", "npz": out_dir / "predictions.npz"}
    _write(paths["md"], "\n".join(md) + "\n")
    _write(paths["csv"], to_csv(rows))
    save_predictions(paths["npz"], result)
    return paths


def _named_paths(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--normalized expects NAME=FILE.npz, got {item!r}")
        if not os.path.isfile(path):
            raise ValueError(f"--normalized {name}: file {path} does not exist")
        out[name] = path
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/default", help="exported benchmark root")
    p.add_argument("--split", default="test", choices=("train", "val", "test", "all"),
                   help="default: the held-out-town test split (what docs/ reports; never select on it)")
    p.add_argument("--out", default="runs/experiments", help="output folder")
    p.add_argument("--run", action="append", default=None, help="dCAP run folder (repeat); default: the four ablations")
    p.add_argument("--normalized", action="append", default=[], help="NAME=FILE.npz normalized-scale poses (repeat)")
    p.add_argument("--colmap", action="store_true", help="run COLMAP (pycolmap) on windows of the split")
    p.add_argument("--colmap-window", type=int, default=5, help="frames per COLMAP window (x 6 cameras)")
    p.add_argument("--trailer-vo", action="store_true",
                   help=f"add the {runner.KINEMATICS_VO!r} row (OpenCV on the trailer cameras, minutes per split)")
    p.add_argument("--trailer-vo-cache", default=runner.TRAILER_VO_CACHE,
                   help="folder keeping the trailer cameras' yaw increments between runs")
    p.add_argument("--record", help="results file (docs/results.json) to write this table into")
    p.add_argument("--table-id", dest="table_id", help="id of the table in --record (default: pose_<data>_<split>)")
    p.add_argument("--date", default=None, help="date stamped on the --record table (default: today, UTC)")
    p.add_argument("--note", action="append", default=[], help="a note for the --record table (repeat)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    if not os.path.isdir(args.data):
        p.error(f"dataset {args.data} does not exist "
                f"(python -m articulated_sim.dataset --preset mini --out {args.data})")
    try:
        normalized = _named_paths(args.normalized)
    except ValueError as e:
        p.error(str(e))
    result = collect(args.data, args.split, args.run, normalized, args.colmap, args.colmap_window,
                     args.trailer_vo_cache if args.trailer_vo else None)
    result["notes"] += args.note
    paths = write_outputs(args.out, result)
    if args.record:
        record_result(args.record, result, args.table_id or f"pose_{Path(args.data).name}_{args.split}",
                      "python -m experiments.pose_table " + shlex.join(argv if argv is not None else sys.argv[1:]),
                      args.date)
    sys.stdout.write(paths["md"].read_text())
    return 0


def record_result(path: str, result: dict, table_id: str, command: str, date: str | None = None) -> dict:
    """Write the pose table of ``result`` (:func:`collect`) into the results file at ``path``."""
    import datetime

    from experiments import results_doc

    split = result["split"]
    table = results_doc.make_table(
        table_id, f"Pose table (paper Table 2), {split.name} split", summaries(result), split=split.name,
        data=split.root, command=command,
        date=date or datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"),
        notes=list(result["notes"]))
    results_doc.record(path, table)
    return table


if __name__ == "__main__":
    sys.exit(main())
