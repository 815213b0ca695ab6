"""`make pretrain`: generate the dense export if missing, pretrain the encoder, print its val figures.

    make pretrain                                            # experiments/configs/pretrain.py -> runs/pretrain
    python -m experiments.pretrain --set num_steps=300 --run-dir runs/pretrain_short

Then train dCAP on it: ``python -m experiments.train --set pretrained_encoder=runs/pretrain``
(frozen; add ``--set model.frozen_encoder=false`` to fine-tune it). A run folder that already holds
a checkpoint is refused (pretraining is short: use a new ``--run-dir``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time

import numpy as np
from PIL import Image

from articulated_sim import viz
from articulated_sim.types import SEG_CLASSES
from dcap_jax import pretrain as pt
from dcap_jax.configs import override
from dcap_jax.models.geometry_heads import output_size
from dcap_jax.stt4at import reader
from dcap_jax.stt4at.rig import CAMERA_NAMES
from experiments import configs

log = logging.getLogger("experiments.pretrain")


def ensure_dense_dataset(cfg: pt.PretrainConfig) -> None:
    """Generate ``cfg.data_root`` (``generate_preset`` with ``--dense`` and ``generate_args``) when it is missing."""
    if os.path.isdir(cfg.data_root):
        return
    cmd = [sys.executable, "-m", "articulated_sim.dataset", "--preset", cfg.generate_preset, "--out", cfg.data_root,
           "--dense", *cfg.generate_args]
    log.info("dataset %s not found; generating it: %s", cfg.data_root, " ".join(cmd))
    subprocess.run(cmd, check=True)


def prediction_png(path: str, frames: dict, pred: dict, i: int) -> None:
    """One frame: per camera (rig order) a row RGB | depth true | depth predicted | classes true | predicted."""
    h, w = frames["depth"].shape[2:]
    rows = []
    for c in range(frames["depth"].shape[1]):
        rgb = np.asarray(Image.fromarray(frames["images"][i, c]).resize((w, h), Image.BILINEAR))
        tiles = [rgb, viz.colorize_depth(frames["depth"][i, c]), viz.colorize_depth(pred["depth"][i, c]),
                 viz.colorize_seg(frames["seg"][i, c]), viz.colorize_seg(pred["seg"][i, c])]
        rows.append(np.concatenate([np.pad(t, ((1, 1), (1, 1), (0, 0))) for t in tiles], axis=1))
    img = np.concatenate(rows, axis=0)
    tmp = f"{path}.tmp"
    Image.fromarray(img).resize((img.shape[1] * 4, img.shape[0] * 4), Image.NEAREST).save(tmp, format="PNG")
    os.replace(tmp, path)


def _iou(val: dict, name: str) -> str:
    v = val["seg_iou"][SEG_CLASSES.index(name)]
    return "- (in no validation pixel, true or predicted)" if v is None else f"{v:.3f}"


def summary_table(val: dict, cameras: tuple[str, ...] = CAMERA_NAMES) -> str:
    lines = [f"depth abs-rel {val['depth_abs_rel']:.3f}, delta<1.25 {val['depth_delta1']:.3f}; "
             f"segmentation mIoU {val['seg_miou']:.3f} (pixel accuracy {val['seg_pixel_acc']:.3f}); "
             f"IoU tractor {_iou(val, 'tractor')}, trailer {_iou(val, 'trailer')}",
             "", "| Camera (in CAM_FRONT) | ΔT (m) | RRA (rad) | mean training pose ΔT (m) | RRA (rad) |",
             "|---|---|---|---|---|"]
    for name in cameras[1:]:
        lines.append(f"| {name} | {val[f'{name}_dT']:.3f} | {val[f'{name}_rra_rad']:.4f} | "
                     f"{val[f'{name}_mean_pose_dT']:.3f} | {val[f'{name}_mean_pose_rra_rad']:.4f} |")
    return "\n".join(lines)


def record_table(path: str, cfg: pt.PretrainConfig, val_frames: dict, pred: dict, val: dict, T_mean: np.ndarray,
                 command: str, date: str, cameras: tuple[str, ...] = CAMERA_NAMES) -> dict:
    """Write ``pretrain_<data>_<split>`` into ``path`` (docs/results.json): CAM_BACK's pose from the
    pretrained camera head against the training mean pose, the dense figures as notes."""
    from dcap_jax import metrics
    from experiments import results_doc

    c = cameras.index("CAM_BACK")
    gt = val_frames["T_front_cam"][:, c]
    rows = {"Camera head on the pretrained encoder (CAM_BACK in CAM_FRONT)":
            metrics.summarize(metrics.pose_errors(pred["T_front_cam"][:, c], gt)),
            "Mean training pose of CAM_BACK (all trailer types)":
            metrics.summarize(metrics.pose_errors(np.broadcast_to(T_mean[c], gt.shape), gt))}
    notes = [f"Depth (pixels with a surface, {val_frames['depth'].shape[2]} x {val_frames['depth'].shape[3]} maps): "
             f"abs-rel {val['depth_abs_rel']:.3f}, delta < 1.25 {val['depth_delta1']:.3f}.",
             f"Segmentation: mIoU {val['seg_miou']:.3f} over the classes present, pixel accuracy "
             f"{val['seg_pixel_acc']:.3f}; IoU tractor {_iou(val, 'tractor')}, trailer {_iou(val, 'trailer')}.",
             "Other cameras, ΔT m / RRA rad (mean training pose in brackets): " + "; ".join(
                 f"{n} {val[f'{n}_dT']:.2f} / {val[f'{n}_rra_rad']:.3f} ({val[f'{n}_mean_pose_dT']:.2f} / "
                 f"{val[f'{n}_mean_pose_rra_rad']:.3f})" for n in cameras[1:] if n != "CAM_BACK") + ".",
             f"Pretraining: {val.get('train_steps', cfg.num_steps)} steps of {cfg.batch_size} frames x "
             f"{len(cameras)} cameras, "
             f"{val['train_seconds'] / 60:.1f} min of training on the shared CPU."]
    table = results_doc.make_table(
        f"pretrain_{os.path.basename(cfg.data_root.rstrip('/'))}_{cfg.val_split}",
        "Encoder pretraining on simulator supervision: its own validation figures", rows, split=cfg.val_split,
        data=cfg.data_root, command=command, date=date, notes=notes)
    results_doc.record(path, table)
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="pretrain", help="config name under experiments/configs or a .py path")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. num_steps=500 or heads.features=64")
    parser.add_argument("--run-dir", default=None, help="run folder (default runs/<config name>)")
    parser.add_argument("--score-only", action="store_true",
                        help="do not train: score the checkpoint already in --run-dir on the val split")
    parser.add_argument("--record", help="results file (docs/results.json) to write the val table into")
    parser.add_argument("--date", default=time.strftime("%Y-%m-%d", time.gmtime()), help="date of the --record table")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)

    t0 = time.perf_counter()
    cfg = override(configs.load(args.config, pt.PretrainConfig), args.set)
    cfg.validate()
    ensure_dense_dataset(cfg)
    run_dir = args.run_dir or os.path.join("runs", cfg.name)
    model_cfg = cfg.model_config()
    out_hw = output_size(model_cfg, cfg.heads)
    cameras = tuple(reader.load_frame_index(cfg.data_root, check=False).cameras)
    frames = pt.load_frames(cfg.data_root, cfg.split, model_cfg.image_size, out_hw, image_seg=cfg.recolour > 0)
    val_frames = pt.load_frames(cfg.data_root, cfg.val_split, model_cfg.image_size, out_hw, cfg.max_val_frames)
    log.info("loaded %d training and %d validation frames in %.0f s", len(frames["images"]),
             len(val_frames["images"]), time.perf_counter() - t0)
    if args.score_only:
        state = pt.restore(run_dir)
        with open(os.path.join(run_dir, "pretrain_metrics.json")) as f:
            train_s = json.load(f)["val"]["train_seconds"]
        pred = pt.predict_frames(state.params, state.spec, val_frames["images"])
        val = pt.dense_metrics(pred, val_frames, cfg.heads.num_classes, pt.mean_pose(frames["T_front_cam"]), cameras)
        val["train_seconds"] = train_s
    else:
        state, val = pt.pretrain(cfg, run_dir, frames, val_frames, cameras)
        pred = pt.predict_frames(state.params, state.spec, val_frames["images"])
    png = os.path.join(run_dir, "val_predictions.png")
    prediction_png(png, val_frames, pred, 0)
    if args.record:
        command = "python -m experiments.pretrain " + " ".join(
            [f"--config {args.config}"] * (args.config != "pretrain") + [f"--set {a}" for a in args.set])
        record_table(args.record, cfg, val_frames, pred, val, pt.mean_pose(frames["T_front_cam"]), command.strip(),
                     args.date, cameras)
    print(f"\n{cfg.name}: {int(state.step)} of {cfg.num_steps} steps on {len(frames['images'])} training frames of "
          f"{cfg.data_root}; split '{cfg.val_split}' ({len(val_frames['images'])} frames)\n")
    print(summary_table(val, cameras))
    print(f"\nwrote {run_dir}/checkpoints, {run_dir}/pretrain_metrics.json, {png}")
    print(f"pretraining {val['train_seconds'] / 60:.1f} min, total {(time.perf_counter() - t0) / 60:.1f} min")
    print(json.dumps({k: v for k, v in val.items() if k != "seg_iou"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
