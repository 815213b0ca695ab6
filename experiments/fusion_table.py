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
correlated error as a Gauss-Markov state of the filter (:func:`fusion.tune_dcap_error`);
``--dcap-skip N`` keeps dCAP's first N frames of each clip out of the filter (:func:`skip_clip_start`);
``--dcap-frame-fit`` (dCAP's predictions on the training split) grows dCAP's covariance by the
frame's place in the clip (:func:`fusion.fit_dcap_frame_scale`, :func:`fusion.inflate_dcap_by_frame`).
``--lead-in`` starts every filter where the CAN bus lead-in (the tractor's odometry before the
clip) puts the trailer, its spread the training clips' (:func:`lead_in_starts`), and adds the row
``runner.KINEMATICS_LEAD_IN``.

With ``--trailer-vo`` (the increments' cache folder, :func:`runner.measure_trailer_vo`) the trailer
cameras' yaw increments (:mod:`dcap_jax.baselines.trailer_vo`) are fused as a measurement
(``fuse(trailer_yaw=..., trailer_yaw_std=...)``, each increment's std from the three cameras'
disagreement, :func:`runner.increment_std`, fitted by :func:`runner.fit_trailer_vo` on the clean
training split) and four rows join: the learning-free ``runner.KINEMATICS_VO`` for comparison,
the fused estimator from odometry + trailer cameras with both GNSS units ignored over the whole
clip, the fused estimator from odometry + GNSS + trailer cameras, and with ``--dcap`` also the
GNSS-out and all-sources rows with dCAP (there ``--vo-dcap-scale`` multiplies the increments' std,
``inf`` drops them: dCAP's kinematic prior is built from the same increments, so the filter would
count them twice; :func:`vo_with_dcap`). The camera scenarios' increments are measured on the
faulted copy's images (their own cache files); the other scenarios leave the images alone (hard
links of the clean files), so they reuse the clean split's. Increments from a camera that
:func:`fusion.camera_health` flags at either frame of the pair are dropped before the median over
the trailer's cameras.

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
from dcap_jax.baselines import fusion, hitch, runner
from dcap_jax.stt4at import reader, rig
from experiments.pose_table import save_predictions

FUSED = "Fused (odometry + GNSS)"
DCAP = "dCAP alone"
FUSED_ALL = "Fused (odometry + GNSS + dCAP)"
ROWS = (runner.STATIC, runner.GNSS_HITCH, runner.KINEMATICS, runner.KINEMATICS_GNSS, FUSED)
GNSS_OUT = "GNSS out: odometry + dCAP"
DCAP_ROWS = (DCAP, FUSED_ALL, GNSS_OUT)
VO_OUT = "GNSS out: odometry + trailer cameras"
FUSED_VO = "Fused (odometry + GNSS + trailer cameras)"
VO_ROWS = (runner.KINEMATICS_VO, VO_OUT, FUSED_VO)
DCAP_VO_OUT = "GNSS out: odometry + dCAP + trailer cameras"
FUSED_ALL_VO = "Fused (odometry + GNSS + dCAP + trailer cameras)"
DCAP_VO_ROWS = (DCAP_VO_OUT, FUSED_ALL_VO)
ALL_ROWS = (runner.KINEMATICS_LEAD_IN,) + ROWS + DCAP_ROWS + VO_ROWS + DCAP_VO_ROWS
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


def trailer_yaw_input(per_camera: np.ndarray, cam_ok: np.ndarray | None = None) -> np.ndarray:
    """:func:`fusion.fuse`'s ``trailer_yaw (T,)`` from one scene's per-camera increments ``(3, T - 1)``
    (``rig.TRAILER_CAMS`` order): the median over the trailer's cameras
    (:func:`trailer_vo.trailer_yaw_increments`), NaN at frame 0. ``cam_ok (T, 6)``
    (:func:`fusion.camera_health`): a camera's increment is dropped where it failed at either frame
    of the pair (a frozen camera measures no rotation, a dark one matches noise)."""
    from dcap_jax.baselines import trailer_vo

    return np.concatenate([[np.nan], trailer_vo.trailer_yaw_increments(_healthy(per_camera, cam_ok))])


def _healthy(per_camera: np.ndarray, cam_ok: np.ndarray | None) -> np.ndarray:
    per_camera = np.array(per_camera, np.float64)
    if cam_ok is not None:
        ok = np.asarray(cam_ok, bool)[:, list(rig.TRAILER_CAMS)].T  # (3, T)
        per_camera[~(ok[:, 1:] & ok[:, :-1])] = np.nan
    return per_camera


def trailer_yaw_std_input(per_camera: np.ndarray, fit: runner.TrailerVOFit, cam_ok: np.ndarray | None = None
                          ) -> np.ndarray:
    """:func:`fusion.fuse`'s ``trailer_yaw_std (T,)`` beside :func:`trailer_yaw_input`: the per-frame
    std of :func:`runner.increment_std` over the same healthy cameras, NaN at frame 0."""
    return np.concatenate([[np.nan], runner.increment_std(_healthy(per_camera, cam_ok), fit)])


def increment_diagnostics(sp: runner.Split, increments: dict, meas_std: float) -> dict[str, float]:
    """How the trailer cameras' increments (median over cameras, no camera-health mask) compare with the truth:
    the least-squares slope of measured on true, the median ratio where the trailer turns by more
    than 10 mrad a frame, the residual RMS (mrad) and the share beyond 5 ``meas_std`` (the gate)."""
    from dcap_jax.baselines import trailer_vo

    m = np.concatenate([trailer_vo.trailer_yaw_increments(increments[s.name]) for s in sp.scenes])
    t = np.concatenate([runner.true_trailer_yaw_increments(sp, s) for s in sp.scenes])
    ok = np.isfinite(m)
    m, t = m[ok], t[ok]
    turn = np.abs(t) > 0.01
    r = m - t
    return {"slope": float(m @ t / max(t @ t, 1e-12)),
            "turn_ratio": float(np.median(m[turn] / t[turn])) if turn.any() else float("nan"),
            "rms_mrad": float(1e3 * np.sqrt(np.mean(r**2))), "beyond_5sigma": float(np.mean(np.abs(r) > 5 * meas_std)),
            "n": int(ok.sum())}


def by_maneuver(pred: dict, gt: np.ndarray, maneuver: np.ndarray, rows) -> dict[str, dict[str, float]]:
    """``{maneuver: {row: mean ΔT (m)}}`` for ``rows`` of ``pred``."""
    err = {k: np.linalg.norm(pred[k][:, :3, 3] - gt[:, :3, 3], axis=-1) for k in rows if k in pred}
    return {str(g): {k: float(e[maneuver == g].mean()) for k, e in err.items()} for g in np.unique(maneuver)}


def skip_clip_start(T: np.ndarray, skip: int) -> np.ndarray:
    """One clip's dCAP poses ``(T, 4, 4)`` as the filter takes them: NaN (no report) on the first
    ``skip`` frames. At a clip's first frame dCAP's kinematic prior holds only the start guess (the
    trailer cameras have measured no increment yet), the guess the filter's own start hypotheses
    already carry, and the scale head does not know how wrong it can be there (``--dcap-skip``)."""
    out = np.array(T, np.float64)
    out[:max(int(skip), 0)] = np.nan
    return out


def vo_with_dcap(yaw_in: dict, scale: float) -> dict:
    """The trailer-yaw inputs of :func:`fusion.fuse` for a filter that also takes dCAP: the increments'
    std ``trailer_yaw_std`` times ``scale`` (1: unchanged), or none at all where ``scale`` is inf.
    dCAP's kinematic prior is built from the same increments (``data.kinematic_start='trailer_vo'``),
    so fusing both counts them twice; ``scale = sqrt(2)`` halves their weight, ``inf`` counts them
    through dCAP only."""
    if scale == 1.0:
        return yaw_in
    if not np.isfinite(scale):
        return {k: jnp.full_like(v, jnp.nan) for k, v in yaw_in.items()}
    return {**yaw_in, "trailer_yaw_std": yaw_in["trailer_yaw_std"] * scale}


def dcap_error_noise(train: runner.Split, T_dcap: np.ndarray, cov_dcap: np.ndarray, noise: fusion.FusionNoise,
                     frame_scale: np.ndarray | None = None) -> fusion.FusionNoise:
    """``noise`` with dCAP's correlated error carried as a state (:func:`fusion.tune_dcap_error`),
    fitted on the TRAINING split's dCAP predictions ``T_dcap (N, 4, 4)``, ``cov_dcap (N, 6, 6)``
    and normalized by the std the filter sees: grown by the frame's place in the clip where
    ``frame_scale`` (:func:`fusion.fit_dcap_frame_scale`) is given."""
    if frame_scale is not None:
        cov_dcap = fusion.inflate_dcap_by_frame(cov_dcap, train.frame_index, frame_scale)
    return fusion.tune_dcap_error(train, T_dcap, cov_dcap, noise)


def with_dcap_components(noise: fusion.FusionNoise, spec: str) -> fusion.FusionNoise:
    """``noise`` taking the components of ``spec`` (``--dcap-components``: ``"all"`` or a comma list of
    :data:`fusion.DCAP_COMPONENTS`) of dCAP's pose (:func:`fusion.dcap_components`)."""
    return noise if spec == "all" else noise.replace(dcap_use=fusion.dcap_components(tuple(spec.split(","))))


def lead_in_starts(train: runner.Split, shrink: float) -> dict[str, float]:
    """``{scene: rad}``: each training clip's articulation at frame 0 from its CAN bus lead-in
    (:func:`runner.lead_in_kinematics`), what :func:`fusion.tune_from_split` fits ``beta_std`` on."""
    return {s.name: float(runner.lead_in_kinematics(s, shrink)[0]) for s in train.scenes}


def run_rows(sp: runner.Split, T_static: dict, noise: fusion.FusionNoise, dcap: tuple | None = None,
             cam_ok: np.ndarray | None = None, dcap_inflation: float = 1.0,
             vo: tuple | None = None, dcap_skip: int = 0, dcap_frame_scale: np.ndarray | None = None,
             vo_dcap_scale: float = 1.0, lead_in_shrink: float | None = None) -> tuple[dict, dict, dict]:
    """``({row: (N, 4, 4)}, {row: (N,) valid}, fused diagnostics)`` over the split's scenes.

    ``dcap``: ``(T (N, 4, 4), cov (N, 6, 6))`` from :func:`load_dcap` adds the dCAP rows; its
    covariance is scaled by :func:`fusion.dcap_covariance_weight` of ``cam_ok (N, 6)`` and by
    ``dcap_inflation`` (dCAP's errors are correlated from frame to frame, which the filter's
    white-noise model does not know: a factor chosen on the val split, see ``--dcap-inflation``);
    the filter skips dCAP's first ``dcap_skip`` frames of each clip (:func:`skip_clip_start`; the
    "dCAP alone" row keeps them); ``dcap_frame_scale (B, 6)`` (:func:`fusion.fit_dcap_frame_scale`)
    first grows it by the frame's place in the clip (:func:`fusion.inflate_dcap_by_frame`).
    ``vo``: ``(increments {scene: (3, T - 1)}, runner.TrailerVOFit)`` of
    :func:`runner.measure_trailer_vo` adds the trailer-camera rows (``noise.trailer_yaw`` is the
    std the filter gives each increment); in the rows with dCAP too, their std is scaled by
    ``vo_dcap_scale`` (:func:`vo_with_dcap`). ``lead_in_shrink`` (the training split's
    :func:`runner.fit_start_shrink`): every filter starts where the CAN bus lead-in puts the trailer
    (``fuse(beta_start=...)``, ``noise`` tuned with :func:`lead_in_starts`), and the row
    ``runner.KINEMATICS_LEAD_IN`` joins.
    """
    rows = ROWS + (DCAP_ROWS if dcap is not None else ())
    if lead_in_shrink is not None:
        rows = (runner.KINEMATICS_LEAD_IN,) + rows
    if vo is not None:
        rows += VO_ROWS + (DCAP_VO_ROWS if dcap is not None else ())
    pred = {k: [] for k in rows if k != runner.KINEMATICS_VO}
    diag = {"held": [], "rejected": [], "cov": [], "scale": [], "cov_dcap": [], "rejected_dcap": [],
            "cov_vo": [], "rejected_vo": [], "rejected_vo_fused": [], "reported_vo": []}
    off = 0
    for s in sp.scenes:
        base = runner.scene_baselines(s, T_static[s.trailer_type])
        for k in ROWS[:-1]:
            pred[k].append(base[k])
        beta_start = None
        if lead_in_shrink is not None:
            beta_lead = runner.lead_in_kinematics(s, lead_in_shrink)
            beta_start = runner.lead_in_before(s, lead_in_shrink)
            pred[runner.KINEMATICS_LEAD_IN].append(np.asarray(hitch.front_rear_from_articulation(
                jnp.asarray(beta_lead, jnp.float32), s.geometry), np.float64))
        inputs = fusion.scene_inputs(s, beta_start)
        out = fusion.fuse_jit(**inputs, noise=noise, dt=s.dt)
        pred[FUSED].append(np.asarray(out.T_front_rear, np.float64))
        if dcap is not None:
            sl = slice(off, off + len(s.rows))
            weight = (np.asarray(fusion.dcap_covariance_weight(cam_ok[sl])) if cam_ok is not None
                      else np.ones(len(s.rows)))
            pred[DCAP].append(dcap[0][sl])
            cov_s = dcap[1][sl]
            if dcap_frame_scale is not None:
                cov_s = fusion.inflate_dcap_by_frame(cov_s, sp.frame_index[sl], dcap_frame_scale)
            with_dcap = dict(inputs, noise=noise,
                             dcap_pose=jnp.asarray(skip_clip_start(dcap[0][sl], dcap_skip), jnp.float32),
                             dcap_cov=jnp.asarray(cov_s * dcap_inflation, jnp.float32),
                             dcap_weight=jnp.asarray(weight, jnp.float32), dt=s.dt)
            full = fusion.fuse_jit(**with_dcap)
            pred[FUSED_ALL].append(np.asarray(full.T_front_rear, np.float64))
            diag["cov_dcap"].append(np.asarray(full.cov_front_rear, np.float64))
            diag["rejected_dcap"].append(np.asarray(full.rejected[:, 2]))
            no_gnss = fusion.fuse_jit(**{**with_dcap, "tractor": None, "trailer": None})
            pred[GNSS_OUT].append(np.asarray(no_gnss.T_front_rear, np.float64))
        if vo is not None:
            sl = slice(off, off + len(s.rows))
            ok_s = None if cam_ok is None else cam_ok[sl]
            yaw_in = {"trailer_yaw": jnp.asarray(trailer_yaw_input(vo[0][s.name], ok_s), jnp.float32),
                      "trailer_yaw_std": jnp.asarray(trailer_yaw_std_input(vo[0][s.name], vo[1], ok_s), jnp.float32)}
            vo_out = fusion.fuse_jit(**{**inputs, "tractor": None, "trailer": None}, noise=noise, **yaw_in, dt=s.dt)
            pred[VO_OUT].append(np.asarray(vo_out.T_front_rear, np.float64))
            fused_vo = fusion.fuse_jit(**inputs, noise=noise, **yaw_in, dt=s.dt)
            pred[FUSED_VO].append(np.asarray(fused_vo.T_front_rear, np.float64))
            diag["cov_vo"].append(np.asarray(vo_out.cov_front_rear, np.float64))
            diag["rejected_vo"].append(np.asarray(vo_out.rejected[:, 3]))
            diag["rejected_vo_fused"].append(np.asarray(fused_vo.rejected[:, 3]))
            diag["reported_vo"].append(np.asarray(vo_out.used[:, 4] | vo_out.rejected[:, 3]))
            if dcap is not None:
                with_both = {**with_dcap, **vo_with_dcap(yaw_in, vo_dcap_scale)}
                pred[FUSED_ALL_VO].append(np.asarray(fusion.fuse_jit(**with_both).T_front_rear, np.float64))
                pred[DCAP_VO_OUT].append(np.asarray(
                    fusion.fuse_jit(**{**with_both, "tractor": None, "trailer": None}).T_front_rear, np.float64))
        off += len(s.rows)
        diag["held"].append(np.asarray(out.held))
        diag["rejected"].append(np.asarray(out.rejected))
        diag["cov"].append(np.asarray(out.cov_front_rear, np.float64))
        diag["scale"].append(np.asarray(out.x[-1:, fusion.SCALE]))
    pred = {k: np.concatenate(v) for k, v in pred.items()}
    if vo is not None:
        pred[runner.KINEMATICS_VO] = runner.trailer_vo_baseline(sp, *vo)
        pred = {k: pred[k] for k in rows}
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


def _increment_note(v: dict) -> str:
    def one(d):
        return (f"measured / true {d['slope']:.2f} (slope), {d['turn_ratio']:.2f} (median on turns over 10 mrad a "
                f"frame), residual RMS {d['rms_mrad']:.2f} mrad, {100 * d['beyond_5sigma']:.1f} % beyond 5 sigma")
    text = f"Increments against the truth: {one(v['increments'])}"
    if "increments_train" in v:
        text += f"; on the training split {one(v['increments_train'])}"
    man = "; ".join(f"{g} " + " / ".join(f"{x:.3f}" for x in rows.values()) for g, rows in v["by_maneuver"].items())
    return f"{text}. ΔT (m) by maneuver ({' / '.join(next(iter(v['by_maneuver'].values())))}): {man}."


def scenario_markdown(scenario: str, entry: dict, summ: dict, n: int) -> list[str]:
    """Markdown lines of one scenario: its table and the fused filter's diagnostics."""
    md = [f"### {scenario}", "", "| Method | ΔT (m) | Δz (m) | RRA (rad) | frames scored |",
          "|---|---:|---:|---:|---:|"]
    md += [_row(k, summ[k], n) for k in ALL_ROWS if k in summ]
    cov, gate = entry["fused_coverage"], entry["gnss_gate"]
    md += ["", (f"Fused: {entry['fused_held_frames']} held frames; gate rejections {entry['fused_rejected']}; "
                f"translation errors inside the fused 68 % / 95 % intervals: {cov['in68']:.2f} / {cov['in95']:.2f}.")]
    if gate["planted"]:
        md.append(f"Gate: {gate['planted_rejected']} of {gate['planted']} multipath fixes rejected, "
                  f"{gate['clean_rejected']} clean fixes rejected.")
    if "scale_abs_error" in entry:
        md.append(f"Odometry scale at the clip's end: mean absolute error {entry['scale_abs_error']:.4f}.")
    if "trailer_vo" in entry:
        v = entry["trailer_vo"]
        md.append(f"Trailer cameras: {v['reported']} increments reported; gated out {v['rejected_gnss_out']} "
                  f"(GNSS out), {v['rejected_fused']} (with GNSS); GNSS out, translation errors inside the "
                  f"68 % / 95 % intervals: {v['coverage_gnss_out']['in68']:.2f} / "
                  f"{v['coverage_gnss_out']['in95']:.2f}. {_increment_note(v)}")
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
    p.add_argument("--dcap-skip", type=int, default=0,
                   help="the filter ignores dCAP's first N frames of each clip (skip_clip_start; choose it on "
                        "the val split); the dCAP alone row keeps them")
    p.add_argument("--dcap-error-fit", default=None,
                   help="dCAP predictions on the clean TRAINING split (save_dcap): fit dCAP's correlated error "
                        "(fusion.tune_dcap_error) and carry it as a state; default: dCAP's error is white")
    p.add_argument("--dcap-frame-fit", default=None,
                   help="dCAP predictions on the clean TRAINING split (save_dcap): grow dCAP's covariance by the "
                        "frame's place in the clip (fusion.fit_dcap_frame_scale); default: no growth")
    p.add_argument("--vo-dcap-scale", type=float, default=1.0,
                   help="factor on the trailer cameras' increment std in the rows that also fuse dCAP (inf: drop "
                        "them there; dCAP's prior is built from them); choose it on the val split")
    p.add_argument("--huber-trailer-yaw", type=float, default=float("inf"),
                   help="FusionNoise.huber_trailer_yaw: the increments' robust (Huber) update, in sigma; inf: off")
    p.add_argument("--huber-dcap", type=float, default=float("inf"),
                   help="FusionNoise.huber_dcap: dCAP's robust (Huber) update, in sigma; inf: off (choose on val)")
    p.add_argument("--trailer-vo", nargs="?", const=runner.TRAILER_VO_CACHE, default=None,
                   help="fuse the trailer cameras' yaw increments (cache folder of runner.measure_trailer_vo, "
                        f"default {runner.TRAILER_VO_CACHE}); adds the trailer-camera rows")
    p.add_argument("--lead-in", action="store_true",
                   help="start every filter where the CAN bus lead-in (the odometry before each clip) puts the "
                        "trailer, its spread fitted on the training split; adds the lead-in kinematics row")
    p.add_argument("--dcap-components", default="all",
                   help="the components of dCAP's pose the filter takes (comma list of "
                        f"{','.join(fusion.DCAP_COMPONENTS)}, or all); e.g. z,roll,pitch: only the hitch's pitch "
                        "and roll, the articulation left to odometry and GNSS (FusionNoise.dcap_use)")
    p.add_argument("--body-roll", action="store_true",
                   help="model each GNSS antenna's sideways shift with the body's roll in curves "
                        "(FusionNoise.gnss_roll_*, fitted on the training split; off: the planar model)")
    p.add_argument("--record", default=None, help="results.json to put every scenario's rows into")
    p.add_argument("--table-id", default="fusion_dcap_default_test")
    p.add_argument("--date", default=time.strftime("%Y-%m-%d"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    t0 = time.time()
    train = runner.load_split(args.data, "train")
    shrink = runner.fit_start_shrink(train) if args.lead_in else None
    starts = lead_in_starts(train, shrink) if args.lead_in else None
    noise = fusion.tune_from_split(train, lead_in_starts=starts, body_roll=args.body_roll).replace(
        huber_trailer_yaw=args.huber_trailer_yaw, huber_dcap=args.huber_dcap)
    noise = with_dcap_components(noise, args.dcap_components)
    frame_scale = None
    if args.dcap_frame_fit:
        T_tr, cov_tr = load_dcap(args.dcap_frame_fit, train)
        frame_scale = fusion.fit_dcap_frame_scale(train, T_tr, cov_tr)
        log.info("dCAP variance factors by frame in clip (bins from %s) from %s:\n%s", fusion.DCAP_FRAME_EDGES,
                 args.dcap_frame_fit, np.round(frame_scale, 2))
    if args.dcap_error_fit:
        noise = dcap_error_noise(train, *load_dcap(args.dcap_error_fit, train), noise, frame_scale)
        log.info("dCAP error model from %s: tau %s s, correlated share %s", args.dcap_error_fit,
                 np.round(noise.dcap_tau, 2), np.round(noise.dcap_corr, 2))
    T_static = runner.static_per_trailer_type(train)
    clean_vo = None  # the clean split's increments and the training fit, measured with the clean scenario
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
        cam_ok = camera_ok(sp) if camera or dcap_file or args.trailer_vo else None
        dcap = load_dcap(dcap_file, sp) if dcap_file else None
        vo = None
        if args.trailer_vo:
            if clean_vo is None or scenario.startswith("camera"):
                # measure_trailer_vo keys its cache by each split's export: a faulted copy's images
                # are measured and kept apart from the clean ones.
                increments, fit = runner.measure_trailer_vo(train, (sp,), args.trailer_vo)
                vo = (increments, fit)
                if clean_vo is None:
                    clean_vo = vo
            else:
                vo = clean_vo
            noise_run = noise.replace(trailer_yaw=vo[1].meas_std)
        else:
            noise_run = noise
        pred, valid, diag = run_rows(sp, T_static, noise_run, dcap, cam_ok, args.dcap_inflation, vo,
                                     args.dcap_skip, frame_scale, args.vo_dcap_scale, shrink)
        gt = sp.T_front_rear
        summ = score(pred, valid, gt)
        entry = {"rows": {k: {m: v[m] for m in ("dT", "dx", "dy", "dz", "rra_rad", "n") if m in v}
                          for k, v in summ.items()},
                 "fused_held_frames": int(diag["held"].sum()),
                 "fused_rejected": dict(zip(fusion.SOURCES[1:4], diag["rejected"].sum(0).tolist())),
                 "fused_coverage": coverage(pred[FUSED], diag["cov"], gt)}
        if dcap is not None:
            entry["fused_dcap_coverage"] = coverage(pred[FUSED_ALL], diag["cov_dcap"], gt)
            entry["dcap_rejected"] = int(diag["rejected_dcap"].sum())
        if vo is not None:
            entry["trailer_vo"] = {"reported": int(diag["reported_vo"].sum()),
                                   "rejected_gnss_out": int(diag["rejected_vo"].sum()),
                                   "rejected_fused": int(diag["rejected_vo_fused"].sum()),
                                   "meas_std": vo[1].meas_std,
                                   "coverage_gnss_out": coverage(pred[VO_OUT], diag["cov_vo"], gt),
                                   "increments": increment_diagnostics(sp, vo[0], vo[1].meas_std),
                                   "by_maneuver": by_maneuver(pred, gt, sp.maneuver, (runner.KINEMATICS_VO, VO_OUT,
                                                                                     FUSED, FUSED_VO))}
            if scenario == "clean":
                entry["trailer_vo"]["increments_train"] = increment_diagnostics(train, vo[0], vo[1].meas_std)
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
        if frame_scale is not None:
            entry["dcap_frame_scale"] = {"edges": list(fusion.DCAP_FRAME_EDGES), "factors": frame_scale.tolist()}
        results[scenario] = entry
        md += scenario_markdown(scenario, entry, summ, len(gt))
        # Every row's poses in experiments.pose_table's format: the detection table's --predictions.
        save_predictions(Path(args.out) / f"predictions_{scenario}.npz", {"split": sp, "pred": pred, "valid": valid})
    header = [(f"Fault tables: split '{args.split}' of {args.data}, fault seed {args.seed}, "
               f"{len(train.scenes)} training scenes for tuning; {time.time() - t0:.0f} s."), "",
              ("dCAP rows from " + args.dcap if args.dcap else
               "No dCAP rows: no --dcap predictions given (experiments.calibration_table writes them)."), ""]
    if clean_vo is not None:
        header += [f"Trailer-camera rows: increments under {args.trailer_vo}, std {clean_vo[1].meas_std * 1e3:.2f} "
                   "mrad a frame (runner.fit_trailer_vo on the clean training split).", ""]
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
    notes += [f"{scen}: trailer cameras (std {v['meas_std'] * 1e3:.2f} mrad a frame, fitted on the clean training "
              f"split), {v['reported']} increments; gated out {v['rejected_gnss_out']} with GNSS out, "
              f"{v['rejected_fused']} with GNSS; GNSS out, translation errors inside the 68 % / 95 % intervals "
              f"{v['coverage_gnss_out']['in68']:.2f} / {v['coverage_gnss_out']['in95']:.2f}. " + _increment_note(v)
              for scen, v in ((scen, e["trailer_vo"]) for scen, e in results.items() if "trailer_vo" in e)]
    # The scenario list is part of the command only where it is not the default (all of them).
    skip = ("record", "table_id", "date") + (("scenarios",) if args.scenarios == ",".join(faults.SCENARIOS) else ())
    skip += (("vo_dcap_scale",) if args.vo_dcap_scale == 1.0 else ()) + (
        ("huber_trailer_yaw",) if args.huber_trailer_yaw == float("inf") else ()) + (
        ("huber_dcap",) if args.huber_dcap == float("inf") else ())
    command = "python -m experiments.fusion_table " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None and k not in skip)
    sources = " and ".join(x for x, on in (("dCAP's predicted covariance", args.dcap),
                                           ("the trailer cameras' yaw", args.trailer_vo)) if on) or "odometry and GNSS"
    table = results_doc.make_table(
        args.table_id, f"Fusion with {sources} per fault (issue 15), {args.split} split",
        rows, split=args.split, data=f"{args.data} (+ seeded faulted copies under {args.faults})", command=command,
        date=args.date, notes=notes)
    results_doc.record(args.record, table)


if __name__ == "__main__":
    sys.exit(main())
