"""Run a trained dCAP online, frame by frame, through the streaming calibrator, and check it
against the batch evaluation of the same checkpoint.

    python -m experiments.stream_eval --run runs/default --split val

Every clip of the split goes through :class:`dcap_jax.calibrator.DynamicCalibrator` (reset at each
clip's first frame, the truck's geometry measured on the training split) one frame at a time: the
six images as the loader decodes them, the ego motion, and, for a run trained with
``data.kinematic_start="trailer_vo"``, the trailer cameras' grayscale
frames at the export's resolution and the wheel odometry and gyro for its
:class:`~dcap_jax.baselines.trailer_vo.TrailerYawCue` (fitted on the training split); for one
trained with ``data.kinematic_start="lead_in"`` (``make train``'s default), the odometry for its
:class:`~dcap_jax.baselines.hitch.OdometryCue`, fed the clip's CAN bus lead-in first. Prints ΔT and
RRA of the streamed poses, the largest difference from the batched model's poses on the same
frames (what ``experiments.eval`` scores), and the time per frame of the cue and of the whole step;
writes ``<run>/stream_<split>_<step>.json``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np
from tqdm import tqdm

from dcap_jax import checkpoint as ckpt
from dcap_jax import data, metrics
from dcap_jax import train as tr
from dcap_jax.baselines import runner, trailer_vo
from dcap_jax.calibrator import DynamicCalibrator
from dcap_jax.models import dcap
from dcap_jax.stt4at import rig

log = logging.getLogger("experiments.stream_eval")


class _TimedCue:
    """A :class:`TrailerYawCue` or :class:`~dcap_jax.baselines.hitch.OdometryCue` that adds up the
    seconds its steps take (the lead-in's :meth:`feed` before a clip is not counted)."""

    def __init__(self, cue):
        self.cue, self.seconds, self.steps = cue, 0.0, 0
        self.needs_images = cue.needs_images

    def reset(self) -> None:
        self.cue.reset()

    def feed(self, speed, yaw_rate) -> float:
        return self.cue.feed(speed, yaw_rate)

    def step(self, images, speed, yaw_rate) -> float:
        t = time.perf_counter()
        beta = self.cue.step(images, speed, yaw_rate)
        self.seconds += time.perf_counter() - t
        self.steps += 1
        return beta


def stream_run(run_dir: str, split: str = "val", step: int | str = "best") -> dict:
    """Stream every clip of ``split`` through the run's calibrator. Returns ``{"rows": {name:
    summary}, "max_dt_m", "max_rot_rad" (streamed against batched), "ms_per_frame",
    "cue_ms_per_frame", "frames"}``."""
    params, model_cfg, cfg, step = ckpt.load_params(run_dir, step)
    root = cfg.data.root
    truck = dcap.needs_arms(model_cfg)
    if cfg.data.kinematic_start == "trailer_vo_cue":
        raise ValueError(f"{run_dir}: data.kinematic_start='trailer_vo_cue' has no streaming cue yet; "
                         "use experiments.eval")
    vo = cfg.data.kinematic_start == "trailer_vo"
    lead = cfg.data.kinematic_start == "lead_in"
    source = data.make_source(root, split, model_cfg.image_size, truck=truck, ego_motion=cfg.data.ego_motion,
                              kinematic_start=cfg.data.kinematic_start)
    sp = runner.load_split(root, split)
    geoms = runner.workshop_geometry(root, cfg.data.train_split) if truck else {}
    trailer_cams = list(rig.TRAILER_CAMS)
    calibs: dict[str, tuple[DynamicCalibrator, _TimedCue | None]] = {}
    sample_of = {}
    for i in range(len(source)):
        rows, _ = source.queue_rows(i)
        sample_of[int(rows[-1])] = i
    index = sp.index
    T_stream, T_gt, rows_done = [], [], []
    seconds = 0.0
    for s in tqdm(sp.scenes, desc=f"streaming {split}", unit="clip"):
        if s.trailer_type not in calibs:
            cue = _TimedCue(runner.trailer_yaw_cue(root, s.trailer_type, K=index.K[s.rows[0]][trailer_cams])) \
                if vo else _TimedCue(runner.lead_in_cue(root, s.trailer_type)) if lead else None
            geom = geoms[runner.nearest_trailer_type(s.trailer_type, geoms)] if truck else None
            calibs[s.trailer_type] = DynamicCalibrator(model_cfg, params, geom, cue), cue
        calib, cue = calibs[s.trailer_type]
        calib.reset()
        if lead:  # the CAN bus since the truck set off, before the clip's first image
            for v, w in zip(s.lead_speed, s.lead_yaw_rate):
                cue.feed(float(v), float(w))
        for f, g in enumerate(s.rows):
            sample = source[sample_of[int(g)]]
            images = sample["images"][-1].astype(np.float32) / 255.0
            extra = {}
            if vo:
                extra = {"trailer_images_t": [trailer_vo.read_gray(p) for p in index.image_paths[g][trailer_cams]],
                         "odometry_t": (float(s.speed[f]), float(s.yaw_rate[f]))}
            elif lead:
                extra = {"odometry_t": (float(s.speed[f]), float(s.yaw_rate[f]))}
            t = time.perf_counter()
            T_stream.append(calib.step(images, sample["ego_motion"][-1], **extra))
            seconds += time.perf_counter() - t
            T_gt.append(sample["T_front_rear"][-1])
            rows_done.append(int(g))
    T_stream, T_gt = np.stack(T_stream), np.stack(T_gt)
    batch_source = data.GrainSource(root, split, cfg.batch_size, model_cfg.image_size, train=False, truck=truck,
                                    ego_motion=cfg.data.ego_motion, kinematic_start=cfg.data.kinematic_start)
    pred = tr.predict_source(params, model_cfg, batch_source, tr.make_mesh())
    where = {(int(a), int(b)): n for n, (a, b) in enumerate(zip(pred["scene_index"], pred["frame_index"]))}
    order = [where[(int(index.scene_index[g]), int(index.frame_index[g]))] for g in rows_done]
    T_batch = pred["T_pred"][order]
    diff = metrics.pose_errors(T_stream, T_batch)
    cue_timer = [c for _, c in calibs.values() if c is not None]
    cue_seconds = sum(c.seconds for c in cue_timer)
    result = {
        "run": str(run_dir), "step": step, "split": split, "frames": len(rows_done),
        "rows": {"dCAP, streamed": metrics.summarize(metrics.pose_errors(T_stream, T_gt)),
                 "dCAP, batched": metrics.summarize(metrics.pose_errors(T_batch, T_gt))},
        "max_dt_m": float(diff["dT"].max()), "max_rot_rad": float(diff["rra_rad"].max()),
        "ms_per_frame": 1e3 * seconds / len(rows_done),
        "cue_ms_per_frame": 1e3 * cue_seconds / len(rows_done) if vo or lead else None,
    }
    ckpt.write_json_atomic(f"{run_dir}/stream_{split}_{step}.json", result)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", default="runs/default")
    p.add_argument("--split", default="val")
    p.add_argument("--step", default="best")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    step = int(args.step) if args.step.isdigit() else args.step
    r = stream_run(args.run, args.split, step)
    lines = [f"split {r['split']!r} ({r['frames']} frames), {args.run} step {r['step']}",
             "| Method | ΔT (m) | RRA (rad) |", "|---|---|---|"]
    lines += [f"| {name} | {s['dT']:.3f} | {s['rra_rad']:.3f} |" for name, s in r["rows"].items()]
    lines.append(f"streamed against batched: at most {r['max_dt_m']:.2e} m and {r['max_rot_rad']:.2e} rad apart")
    cue = "" if r["cue_ms_per_frame"] is None else f" (the trailer cameras' cue {r['cue_ms_per_frame']:.0f} ms)"
    lines.append(f"{r['ms_per_frame']:.0f} ms per frame{cue}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
