"""The articulation read from the mirror views' trailer mask, with the kinematic prior: a vision cue.

    python -m experiments.mirror_cue --pretrained runs/pretrain_mirror_cb --split val
    python -m experiments.mirror_cue --pretrained runs/pretrain_mirror_cb --split test --record docs/results.json
    python -m experiments.mirror_cue --pretrained runs/pretrain_mirror_cb --ensemble runs/pretrain_mirror_s1 --split val

The encoder pretrained on the mirror rig's dense frames (experiments/configs/pretrain_mirror.py)
segments the trailer's own body in CAM_MIRROR_LEFT / CAM_MIRROR_RIGHT (val IoU 0.88); its camera
tokens, which dCAP reads, do not carry the articulation (a ridge probe on them is no better than
the training mean), but the mask does: where the trailer's flank sits in the two views moves with
the articulation. Per frame:

1. ``profile``: the predicted trailer mask of the two mirror views (16 x 28 maps) averaged over
   rows and over columns, and the squares of those shares (the image position is not linear in
   the angle) -> ``(N, F)``;
2. a ridge regression fitted on the *training* split (its true articulation) maps it to the
   articulation ``beta_img``;
3. the kinematic prior integrated from zero over the ego motion since the clip start
   (``kin = (beta_kin, sensitivity)``, :mod:`dcap_jax.truck_inputs`) is linear in the unknown
   start: ``beta = beta_kin + sensitivity * beta_0``; ``beta_0`` is estimated causally, by least
   squares over the clip's frames so far, from ``beta_img - beta_kin``;
4. ``T_front_rear = T_front_kingpin @ R_hitch(0, 0, -beta) @ T_kingpin_rear`` through the lever
   arms measured on the training scenes (:func:`dcap_jax.baselines.hitch.front_rear_from_hitch`).

Inputs at test time: the images and the ego motion (no GNSS), as dCAP's. The ridge strength is
chosen on val. ``--weight-power P`` adds rows whose start fit weights each frame by the mirror
views' mean softmax confidence to the power P (:func:`confidence_weight`), so that frames whose
predicted mask is uncertain pull the start less. The images are read at the encoder's 64 x 112
through the pretraining loader.

``--diagnose`` also prints what explains the result, none of it an input of the method: the same
ridge on the export's *true* trailer masks, the mirror-view trailer IoU of the head, and a ridge
probe from the frozen camera tokens (what dCAP reads; pretrained and random encoder) to the
articulation.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from articulated_sim.types import SEG_CLASSES
from dcap_jax import metrics
from dcap_jax import pretrain as pt
from dcap_jax.baselines import hitch
from dcap_jax.models.encoder import Encoder
from dcap_jax.models.geometry_heads import output_size
from dcap_jax.stt4at import reader, rig
from dcap_jax.truck_inputs import truck_inputs

log = logging.getLogger("experiments.mirror_cue")
MIRROR_CAMS = ("CAM_MIRROR_LEFT", "CAM_MIRROR_RIGHT")


def profile(seg: np.ndarray, cams: tuple[int, ...], trailer_class: int) -> np.ndarray:
    """Row and column shares of the trailer class in views ``cams``, and their squares.
    ``seg (N, S, h, w)`` int -> ``(N, 2 len(cams) (h + w))``."""
    m = (seg[:, list(cams)] == trailer_class).astype(np.float64)
    x = np.concatenate([m.mean(2).reshape(len(m), -1), m.mean(3).reshape(len(m), -1)], axis=1)
    return np.concatenate([x, x**2], axis=1)


def fit_ridge(X: np.ndarray, y: np.ndarray, lam: float):
    """Ridge on standardized features; returns ``predict(Z) -> (M,)``. ``X (N, F)``, ``y (N,)``."""
    mu, sd = X.mean(0), X.std(0) + 1e-6
    A = (X - mu) / sd
    w = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ (y - y.mean()))
    return lambda Z: ((Z - mu) / sd) @ w + y.mean()


def causal_start(beta_img: np.ndarray, kin: np.ndarray, scene: np.ndarray, frame: np.ndarray,
                 weight: np.ndarray | None = None) -> np.ndarray:
    """The articulation per frame: the kinematic prior with its start fitted by least squares to
    ``beta_img`` over the clip's frames up to and including this one, each frame weighted by
    ``weight`` (all 1 when None).

    ``beta_img (N,)``, ``kin (N, 2)`` = (beta from a zero start, d beta / d beta_0), ``scene``,
    ``frame (N,)``, ``weight (N,)`` >= 0 -> ``(N,)`` rad."""
    k, s = kin[:, 0].astype(np.float64), kin[:, 1].astype(np.float64)
    wt = np.ones_like(k) if weight is None else np.asarray(weight, np.float64)
    if wt.shape != k.shape or np.any(wt < 0) or not np.all(np.isfinite(wt)):
        raise ValueError(f"weight must be {k.shape} finite and >= 0, got shape {wt.shape}")
    out = np.empty_like(k)
    for sc in np.unique(scene):
        ii = np.flatnonzero(scene == sc)
        ii = ii[np.argsort(frame[ii])]
        beta0 = np.cumsum(wt[ii] * s[ii] * (beta_img[ii] - k[ii])) / (np.cumsum(wt[ii] * s[ii] ** 2) + 1e-9)
        out[ii] = k[ii] + s[ii] * beta0
    return out


def front_rear(beta: np.ndarray, arms: np.ndarray) -> np.ndarray:
    """``beta (N,)`` rad, ``arms (N, 2, 4, 4)`` -> ``T_front_rear (N, 4, 4)`` (no roll or pitch)."""
    rpy = jnp.stack([jnp.zeros(len(beta)), jnp.zeros(len(beta)), -jnp.asarray(beta)], axis=-1)
    return np.asarray(hitch.front_rear_from_hitch(hitch.hitch_rotation(rpy), jnp.asarray(arms)), np.float64)


def token_probe(params, model_cfg, images: dict, y: dict, split: str, lam: float) -> float:
    """Val MAE (rad) of a ridge from the frozen encoder's camera tokens of every camera to the
    articulation, fitted on ``images["train"]``. ``images[sp] (N, S, H, W, 3)`` uint8, ``y[sp] (N,)``."""
    enc = jax.jit(lambda p, x: Encoder(model_cfg).apply({"params": p}, x.astype(jnp.float32) / 255.0))
    tok = {sp: np.concatenate([np.asarray(enc(params, jnp.asarray(im[i : i + 16]))) for i in range(0, len(im), 16)])
           for sp, im in images.items()}
    flat = {sp: t.reshape(len(t), -1).astype(np.float64) for sp, t in tok.items()}
    return float(np.abs(fit_ridge(flat["train"], y["train"], lam)(flat[split]) - y[split]).mean())


def diagnose(state, frames: dict, pred_seg: np.ndarray, y: dict, cams: tuple[int, ...], split: str,
             lam: float) -> dict:
    """The figures of ``--diagnose`` (module docstring) on ``split``, from what :func:`run` loaded:
    ``frames[sp]`` (:func:`dcap_jax.pretrain.load_frames` of "train" and ``split``), the predicted
    classes ``pred_seg (N, S, h, w)`` of ``split`` and the true articulation ``y[sp] (N,)``."""
    spec = state.spec
    trailer = SEG_CLASSES.index("trailer")
    true = {sp: profile(f["seg"], cams, trailer) for sp, f in frames.items()}
    pred = pred_seg[:, list(cams)] == trailer
    gt = frames[split]["seg"][:, list(cams)] == trailer
    h, w = spec.model.image_size
    rand = Encoder(spec.model).init(jax.random.PRNGKey(0), jnp.zeros((1, spec.model.num_cams, h, w, 3)))["params"]
    images = {sp: f["images"] for sp, f in frames.items()}
    return {"true-mask ridge MAE (rad)": float(np.abs(fit_ridge(true["train"], y["train"], lam)(true[split])
                                                      - y[split]).mean()),
            "mirror-view trailer IoU": float((pred & gt).sum() / max((pred | gt).sum(), 1)),
            "token probe MAE, pretrained encoder (rad)": token_probe(state.params["params"]["encoder"], spec.model,
                                                                      images, y, split, 1000.0),
            "token probe MAE, random encoder (rad)": token_probe(rand, spec.model, images, y, split, 1000.0),
            "training-mean predictor MAE (rad)": float(np.abs(y[split] - y["train"].mean()).mean())}


def confidence_weight(conf: np.ndarray, cams: tuple[int, ...], power: float) -> np.ndarray:
    """Per-frame weight of the start fit: the mirror views' mean softmax confidence to ``power``
    (0: every frame alike). ``conf (N, S, h, w)`` -> ``(N,)``."""
    return conf[:, list(cams)].mean(axis=(1, 2, 3)).astype(np.float64) ** power


def pretrained_root(pretrained: str) -> str:
    """The export a pretraining run was trained on (its ``pretrain_metrics.json``)."""
    with open(os.path.join(pretrained, "pretrain_metrics.json")) as f:
        return json.load(f)["pretrain"]["data_root"]


def member_features(pretrained: str, root: str, images: dict[str, np.ndarray],
                    cams: tuple[int, ...]) -> dict[str, np.ndarray]:
    """The mask profiles (:func:`profile`) of one more pretrained encoder, which must have been
    pretrained on ``root`` at the size of ``images[sp] (N_sp, S, H, W, 3)`` (the frames :func:`run`
    already loaded). ``-> {sp: (N_sp, F)}``."""
    its_root = pretrained_root(pretrained)
    if os.path.normpath(its_root) != os.path.normpath(root):
        raise ValueError(f"ensemble member {pretrained} was pretrained on {its_root}, not {root}")
    state = pt.restore(pretrained)
    size = tuple(next(iter(images.values())).shape[2:4])
    if tuple(state.spec.model.image_size) != size:
        raise ValueError(f"ensemble member {pretrained} reads {tuple(state.spec.model.image_size)} images, "
                         f"the first encoder {size}")
    trailer = SEG_CLASSES.index("trailer")
    return {sp: profile(pt.predict_frames(state.params, state.spec, im)["seg"], cams, trailer)
            for sp, im in images.items()}


def run(pretrained: str, split: str, lams: tuple[float, ...], powers: tuple[float, ...] = (),
        diagnose_lam: float | None = None, ensemble: tuple[str, ...] = ()) -> dict:
    """Rows ``{name: metrics.summarize(...)}`` per ridge strength on ``split``, plus articulation MAEs;
    ``powers``: also the start fit weighted by :func:`confidence_weight` to each power;
    ``diagnose_lam``: also ``out["diagnostics"]`` (:func:`diagnose`, with that ridge strength);
    ``ensemble``: further pretrained encoders (other seeds or recipes on the same export), each with
    its own ridge; rows for the mean of all encoders' per-frame articulation, then its causal start."""
    state = pt.restore(pretrained)
    spec = state.spec
    root = pretrained_root(pretrained)
    index = reader.load_frame_index(root, check=False)
    cams = tuple(index.cameras.index(c) for c in MIRROR_CAMS if c in index.cameras)
    if len(cams) != len(MIRROR_CAMS):
        raise ValueError(f"{root} has no mirror cameras ({index.cameras}); generate it with --rig mirror --dense")
    splits = reader.read_splits(root)
    trailer = SEG_CLASSES.index("trailer")
    hw = output_size(spec.model, spec.heads)
    feats, rows, kept, images = {}, {}, {}, {}
    for sp in ("train", split):
        frames = pt.load_frames(root, sp, spec.model.image_size, hw)
        pred = pt.predict_frames(state.params, spec, frames["images"])
        feats[sp] = profile(pred["seg"], cams, trailer)
        rows[sp] = index.frames_of(list(splits[rig.SPLIT_KEYS[sp]]))
        if diagnose_lam is not None:  # held only then: the training frames' images are large
            kept[sp] = frames
        if ensemble:  # the members read the same images
            images[sp] = frames["images"]
    conf = pred["seg_conf"]
    members = [member_features(m, root, images, cams) for m in ensemble]
    truck = truck_inputs(root, index)
    r = rows[split]
    y, gt = index.articulation[r], index.T_front_rear[r]
    out = {"rows": {}, "articulation_mae": {}, "n": len(r), "data": root}
    beta_zero = truck["kin"][r, 0].astype(np.float64)
    out["articulation_mae"]["kinematic prior from zero"] = float(np.abs(beta_zero - y).mean())
    out["rows"]["Hitch kinematics from the ego motion, started at zero (no image)"] = metrics.summarize(
        metrics.pose_errors(front_rear(beta_zero, truck["arms"][r]), gt))
    for lam in lams:
        beta_img = fit_ridge(feats["train"], index.articulation[rows["train"]], lam)(feats[split])
        beta = causal_start(beta_img, truck["kin"][r], index.scene_index[r], index.frame_index[r])
        named = [(f"mirror-view trailer mask, per frame (ridge {lam:g})", beta_img),
                 (f"mirror-view trailer mask + kinematic prior, causal start (ridge {lam:g})", beta)]
        if members:
            y_train = index.articulation[rows["train"]]
            mean_img = np.mean([beta_img] + [fit_ridge(f["train"], y_train, lam)(f[split]) for f in members], axis=0)
            k = len(members) + 1
            mean_start = causal_start(mean_img, truck["kin"][r], index.scene_index[r], index.frame_index[r])
            named += [(f"mirror-view trailer mask, per frame, mean of {k} encoders (ridge {lam:g})", mean_img),
                      (f"mirror-view trailer mask + kinematic prior, causal start, mean of {k} encoders "
                       f"(ridge {lam:g})", mean_start)]
        for pw in powers:
            weighted = causal_start(beta_img, truck["kin"][r], index.scene_index[r], index.frame_index[r],
                                    confidence_weight(conf, cams, pw))
            named.append((f"mirror-view trailer mask + kinematic prior, causal start weighted by mask "
                          f"confidence^{pw:g} (ridge {lam:g})", weighted))
        for name, b in named:
            out["articulation_mae"][name] = float(np.abs(b - y).mean())
            out["rows"][name] = metrics.summarize(metrics.pose_errors(front_rear(b, truck["arms"][r]), gt))
    if diagnose_lam is not None:
        out["diagnostics"] = diagnose(state, kept, pred["seg"], {sp: index.articulation[rw] for sp, rw in rows.items()},
                                      cams, split, diagnose_lam)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", required=True, help="pretraining run on a mirror-rig dense export")
    p.add_argument("--split", default="val", choices=("val", "test"))
    p.add_argument("--lam", default="1,10,100", help="comma-separated ridge strengths")
    p.add_argument("--weight-power", default="", help="comma-separated powers of the mask confidence that "
                   "weight the start fit (rows added; empty: none)")
    p.add_argument("--ensemble", default="", help="comma-separated further pretraining runs on the same export: "
                   "adds the rows of the mean articulation of every encoder")
    p.add_argument("--record", help="results file (docs/results.json) to write the table into")
    p.add_argument("--table-id", default=None)
    p.add_argument("--date", default=time.strftime("%Y-%m-%d", time.gmtime()))
    p.add_argument("--diagnose", action="store_true", help="also print the true-mask ridge, the trailer IoU and "
                   "a ridge probe on the camera tokens (first --lam for the masks)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    powers = tuple(float(v) for v in a.weight_power.split(",") if v)
    lams = tuple(float(v) for v in a.lam.split(","))
    members = tuple(m for m in a.ensemble.split(",") if m)
    res = run(a.pretrained, a.split, lams, powers, lams[0] if a.diagnose else None, members)
    print(f"split '{a.split}' of {res['data']} ({res['n']} frames)\n")
    print("| Method | ΔT (m) | Δx (m) | Δy (m) | Δz (m) | RRA (rad) | articulation MAE (rad) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, s in res["rows"].items():
        key = "kinematic prior from zero" if name.startswith("Hitch kinematics") else name
        print(f"| {name} | {s['dT']:.3f} | {s['dx']:.3f} | {s['dy']:.3f} | {s['dz']:.3f} | {s['rra_rad']:.3f} | "
              f"{res['articulation_mae'][key]:.4f} |")
    for k, v in res.get("diagnostics", {}).items():
        print(f"{k}: {v:.4f}")
    if a.record:
        from experiments import results_doc

        cmd = f"python -m experiments.mirror_cue --pretrained {a.pretrained} --split {a.split} --lam {a.lam}" + (
            f" --weight-power {a.weight_power}" if powers else "") + (f" --ensemble {a.ensemble}" if members else "")
        notes = ["Articulation MAE (rad): " + "; ".join(f"{k} {v:.4f}" for k, v in res["articulation_mae"].items())
                 + "."]
        table = results_doc.make_table(a.table_id or f"mirror_cue_{a.split}",
                                       "Articulation from the mirror views' trailer mask (pretrained seg head) "
                                       "with the kinematic prior", res["rows"], split=a.split, data=res["data"],
                                       command=cmd, date=a.date, notes=notes)
        results_doc.record(a.record, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
