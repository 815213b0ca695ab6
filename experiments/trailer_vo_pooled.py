"""The trailer's yaw from all its cameras' matches pooled, against the median of per-camera yaws.

    python -m experiments.trailer_vo_pooled --data data/default_arc data/default_arc_vt01 \
        data/default_arc_vt02 data/default_colours_sv [--record docs/results.json]

For each export's val split: the RMS error of the trailer's yaw increments against the true ones
(:func:`runner.true_trailer_yaw_increments`), and the cue's pose error (the row
``runner.KINEMATICS_VO`` through the lever arms measured on the training split), once with the
median of :func:`trailer_vo.nonholonomic_yaw` per camera (the default) and once with
:func:`trailer_vo.rig_nonholonomic_yaw`, each with its own noise fit on the training split
(:func:`runner.fit_trailer_vo`). Val only: it chooses whether the pooled yaw becomes the default.
The per-camera increments come from ``runs/trailer_vo``; the pooled ones are measured (about 3 s a
scene on 2 cores) into ``runs/trailer_vo_pooled``.

``data/default_arc`` holds the bytes of make train's ``data/default_colours``; ``_vt01`` and
``_vt02`` its views with Town01 or Town02 held out (``experiments.resplit --val-from
data/default``); ``data/default_colours_sv`` the stress val of ``--repaint-val``. Expect (2-core
CPU, 2026-12-25, in that order): the increments' RMS error 0.97 -> 0.87,
0.71 -> 0.66, 2.08 -> 2.18 and 1.82 -> 1.49 mrad; the cue's ΔT 0.093 -> 0.092, 0.103 -> 0.102,
0.324 -> 0.332 and 0.074 -> 0.074 m.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import os
import sys

import numpy as np
from tqdm import tqdm

from dcap_jax import metrics
from dcap_jax.baselines import runner, trailer_vo
from dcap_jax.stt4at import rig

CACHE = "runs/trailer_vo_pooled"


def pooled_increments(split: runner.Split, train: runner.Split, cfg: trailer_vo.VOConfig = trailer_vo.VOConfig(),
                      workers: int = 2) -> dict[str, np.ndarray]:
    """``{scene: (T - 1,)}``: :func:`trailer_vo.rig_nonholonomic_yaw` over the trailer cameras of
    every scene of ``split``, with the mounts and the travel's start share of ``train``."""
    mounts = runner.trailer_camera_mounts(train.root, "train")
    shrink = runner.fit_start_shrink(train)
    cams = list(rig.TRAILER_CAMS)

    def scene(s: runner.SceneData) -> tuple[str, np.ndarray]:
        T_mount = mounts[s.trailer_type if s.trailer_type in mounts else runner.nearest_trailer_type(s.trailer_type,
                                                                                                     mounts)]
        K = split.index.K[s.rows[0]][cams]
        travel = runner.trailer_axle_travel(s, shrink)
        paths = split.index.image_paths[s.rows][:, cams]
        feats = [[trailer_vo.keypoints(trailer_vo.read_gray(p), cfg) for p in row] for row in paths]
        return s.name, np.array([trailer_vo.rig_nonholonomic_yaw(feats[i], feats[i + 1], K, T_mount, float(travel[i]),
                                                                 cfg)[0] for i in range(len(s.rows) - 1)])

    out = {}
    # OpenCV releases the GIL; threads, since the JAX runtime of this process must not be forked.
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        for name, inc in tqdm(pool.map(scene, split.scenes), total=len(split.scenes), unit="scene",
                              desc=f"pooled yaw, {split.name}"):
            out[name] = inc
    return out


def _cached_pooled(split: runner.Split, train: runner.Split) -> dict[str, np.ndarray]:
    path = os.path.join(CACHE, f"{os.path.basename(os.path.abspath(split.root))}_{split.name}.npz")
    if os.path.isfile(path):
        with np.load(path) as z:
            have = dict(z)
        if set(have) == {s.name for s in split.scenes}:
            return have
    out = pooled_increments(split, train)
    os.makedirs(CACHE, exist_ok=True)
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, **out)
    os.replace(tmp, path)
    return out


def cue_poses(sp: runner.Split, beta: dict[str, np.ndarray]) -> np.ndarray:
    """``(N, 4, 4)``: the cue's poses on ``sp`` from its articulation ``{scene: (T,)}``, through the
    lever arms measured on the training split (``experiments.eval``'s row)."""
    from experiments import eval as evaluate

    names = [s.name for s in sp.scenes]
    scene_index = np.concatenate([np.full(len(s.rows), i) for i, s in enumerate(sp.scenes)])
    return evaluate.trailer_vo_poses(sp.root, names, scene_index, sp.frame_index,
                                     beta=np.concatenate([beta[n] for n in names]))


def increment_rms_mrad(sp: runner.Split, dyaw: dict[str, np.ndarray]) -> float:
    """The RMS error (mrad) of the trailer's increments ``{scene: (T - 1,)}`` against the true ones."""
    e = np.concatenate([dyaw[s.name] - runner.true_trailer_yaw_increments(sp, s) for s in sp.scenes])
    return float(np.sqrt(np.nanmean(e**2)) * 1e3)


def compare(root: str) -> dict[str, dict]:
    """``{"rows": {row: metrics.summarize(...)}, "rms_mrad": {row: float}}`` for one export's val."""
    train, val = runner.load_split(root, "train"), runner.load_split(root, "val")
    per_camera, _ = runner.measure_trailer_vo(train, (val,))
    pooled = {**_cached_pooled(train, train), **_cached_pooled(val, train)}
    rows, rms = {}, {}
    for name, combined in (("median of the cameras' yaws", None), ("the cameras' matches pooled", pooled)):
        fit = runner.fit_trailer_vo(train, per_camera, combined)
        dyaw = {s.name: trailer_vo.trailer_yaw_increments(per_camera[s.name]) if combined is None
                else combined[s.name] for s in val.scenes}
        beta = {s.name: runner._trailer_vo_beta(s, per_camera[s.name], fit, dyaw[s.name]) for s in val.scenes}
        rows[f"Cue, {name}"] = metrics.summarize(metrics.pose_errors(cue_poses(val, beta), val.T_front_rear))
        rms[f"Cue, {name}"] = increment_rms_mrad(val, dyaw)
    return {"rows": rows, "rms_mrad": rms}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", required=True, help="exports whose val splits are compared")
    p.add_argument("--record", default="", help="results file to record the table in (docs/results.json)")
    a = p.parse_args(argv)
    rows, notes = {}, []
    for root in a.data:
        r = compare(root)
        label = os.path.basename(os.path.abspath(root))
        for name, s in r["rows"].items():
            rows[f"{name} / {label} val"] = s
        notes.append(f"{label} val, increments' RMS error against the true ones: "
                     + ", ".join(f"{k[5:]} {v:.2f} mrad" for k, v in r["rms_mrad"].items()))
    sys.stdout.write(metrics.format_pose_table(rows) + "\n\n" + "\n".join(notes) + "\n")
    if a.record:
        from experiments import results_doc

        results_doc.record(a.record, results_doc.make_table(
            "trailer_vo_pooled_val", "The trailer's yaw from its cameras' matches pooled, against their median (val)",
            rows, split="val", data=", ".join(a.data), command="python -m experiments.trailer_vo_pooled --data "
            + " ".join(a.data) + f" --record {a.record}", date=datetime.date.today().isoformat(),
            machine="2-core CPU", notes=[*notes, "Not adopted: the increments' error falls on three of the four val "
                                         "splits, the cue's ΔT moves by 1 % or less (its error is in the start "
                                         "each clip must find, not in the increments)."]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
