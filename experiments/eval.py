"""Evaluate a training run on a split and print the paper's pose table next to static calibration.

    make eval RUN=runs/default                 # latest checkpoint, the held-out-town test split
    python -m experiments.eval --run runs/default --step best --split val
    python -m experiments.eval --run runs/held_out_40ft --trailer-types 40ft   # only the 40 ft scenes
    python -m experiments.eval --run runs/default --ensemble runs/default_s1,runs/default_s2 --split val
    python -m experiments.eval --run runs/default --cold-start prior --split val  # first frames: the prior
    python -m experiments.eval --run runs/default --ensemble runs/default_noimg --gate-straight 0.02,0.05 --split val
    python -m experiments.eval --run runs/default --gate-straight 0.02,0.05 --split val   # the cue's own pose there

Prints a markdown table (ΔT, Δx, Δy, Δz in meters, RRA in radians; the paper's Table 2 columns)
for "Static Calibration" and the run's dCAP variant, then the same per maneuver and by time since
the clip's first frame (:func:`dcap_jax.metrics.clip_time_groups`), and writes
``<run>/eval_<split>_<step>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from dcap_jax import checkpoint as ckpt
from dcap_jax import data, metrics, truck_inputs
from dcap_jax import train as tr
from dcap_jax.baselines import hitch, runner
from dcap_jax.checkpoint import write_json_atomic
from dcap_jax.models import dcap
from dcap_jax.stt4at import geometry

log = logging.getLogger("experiments.eval")


def variant_name(model_cfg) -> str:
    """The paper's row label of a dCAP ablation, e.g. ``dCAP (w/ CCA, w/o CTA)``, with this
    project's extensions appended where switched on (``hitch head``, ``kinematic prior``, ``no images``)."""
    cca = "w/" if model_cfg.use_cca else "w/o"
    cta = "w/" if model_cfg.use_cta else "w/o"
    extras = [name for on, name in ((model_cfg.pose_head == "hitch", "hitch head"),
                                    (model_cfg.kinematic_prior, "kinematic prior"),
                                    (not model_cfg.use_images, "no images"),
                                    (model_cfg.cold_start == "prior", "cold start from the prior"),
                                    (model_cfg.prior_yaw, "the prior's articulation"),
                                    (model_cfg.straight_prior > 0,
                                     f"the prior's pose within {model_cfg.straight_prior:g} rad of straight")) if on]
    return f"dCAP ({', '.join([f'{cca} CCA', f'{cta} CTA', *extras])})"


def trailer_vo_beta(root: str, scene_names, scene_index: np.ndarray, frame_index: np.ndarray,
                    travel: str = "kinematics") -> np.ndarray:
    """``(N,)`` rad: the trailer cameras' articulation (:func:`runner.trailer_vo_articulation`, the
    online cue a ``data.kinematic_start="trailer_vo"`` run's prior starts from) on the frames
    ``(scene_index (N,), frame_index (N,))`` of an export whose scenes are ``scene_names``."""
    return per_frame(runner.trailer_vo_articulation(root, travel=travel), scene_names, scene_index, frame_index)


def per_frame(beta: dict[str, np.ndarray], scene_names, scene_index: np.ndarray, frame_index: np.ndarray
              ) -> np.ndarray:
    """``(N,)`` float32: ``beta`` (``{scene: (T,)}``, an articulation per clip) on the frames
    ``(scene_index (N,), frame_index (N,))`` of an export whose scenes are ``scene_names``."""
    return np.array([beta[scene_names[int(i)]][int(f)] for i, f in zip(scene_index, frame_index)], np.float32)


def trailer_vo_poses(root: str, scene_names, scene_index: np.ndarray, frame_index: np.ndarray,
                     train_split: str = "train", known_types: tuple[str, ...] = (),
                     beta: np.ndarray | None = None, travel: str = "kinematics") -> np.ndarray:
    """``(N, 4, 4)``: the row ``runner.KINEMATICS_VO`` (:func:`trailer_vo_beta` through the lever
    arms measured on ``train_split``, of the nearest of ``known_types`` where given) on the frames
    ``(scene_index (N,), frame_index (N,))``: the articulation a ``data.kinematic_start="trailer_vo"``
    run's prior starts from, on the frames it predicted. ``beta (N,)``: that articulation, where the
    caller already has it; ``travel``: :func:`runner.measure_trailer_vo`'s."""
    b = trailer_vo_beta(root, scene_names, scene_index, frame_index, travel) if beta is None else beta
    geoms = runner.workshop_geometry(root, train_split)
    if known_types:
        geoms = {t: g for t, g in geoms.items() if t in known_types}
    types = runner.scene_trailer_types(root)
    names = [scene_names[int(i)] for i in scene_index]
    of = np.array([runner.nearest_trailer_type(types[n], geoms) for n in names])
    T = np.empty((len(names), 4, 4))
    for t in np.unique(of):
        sel = of == t
        T[sel] = np.asarray(hitch.front_rear_from_articulation(jnp.asarray(b[sel]), geoms[str(t)]), np.float64)
    return T


def gate_straight(T_run: np.ndarray, T_straight: np.ndarray, beta: np.ndarray, tau: float) -> np.ndarray:
    """``(N, 4, 4)``: ``T_straight`` on the frames whose articulation ``beta (N,)`` (the trailer
    cameras' online cue) lies within ``tau`` rad of straight, ``T_run`` elsewhere."""
    return np.where((np.abs(beta) < tau)[:, None, None], T_straight, T_run)


def evaluate_run(run_dir: str, step: int | str = "latest", split: str | None = None, max_batches: int = 0,
                 trailer_types: tuple[str, ...] = (), measured_geometry: bool = False,
                 ensemble: tuple[str, ...] = (), cold_start: str | None = None,
                 gate_taus: tuple[float, ...] = (), straight_prior: float | None = None,
                 prior_yaw: bool | None = None) -> dict:
    """Pose metrics of a run's checkpoint and of static calibration on ``split`` of its dataset
    (default ``"test"``: the held-out towns, scored once per reported run; validation is what
    training selects on), on its scenes of ``trailer_types`` only when given.

    A run trained on some trailer types (``data.trailer_types``) meets the others as unseen: static
    calibration and the truck geometry of dCAP's lever arms are then the nearest trained type's
    (:func:`runner.nearest_trailer_type`), unless ``measured_geometry``, which measures the lever
    arms of every type on the training split (a workshop measuring the new trailer once; its
    static calibration stays the nearest type's).

    ``ensemble``: further run folders (other seeds of the same recipe) whose checkpoints at ``step``
    predict the same frames; the ensemble's pose is the chordal mean of the members'
    (:func:`dcap_jax.stt4at.geometry.mean_pose`), a row next to the run's own. Members must read
    the same dataset at the same image size with the same truck inputs.

    ``gate_taus``: for a ``data.kinematic_start="trailer_vo"`` run, a row per ``tau`` that takes
    another pose on the frames where the trailer cameras put the trailer within ``tau`` rad of
    straight and the run's elsewhere (:func:`gate_straight`): with an ensemble its first member's
    (the same recipe without images, whose corrections transfer on straight road), without one
    the cue's own (the row ``runner.KINEMATICS_VO``, what the prior starts from).

    ``straight_prior`` (rad): score with this ``DCAPConfig.straight_prior`` (the prior's own pose
    near straight) instead of the run's; an inference rule, the parameters are the same.
    ``prior_yaw``: likewise ``DCAPConfig.prior_yaw`` (the prior's articulation, the network's hitch
    pitch and roll).

    ``cold_start`` (``"network"`` / ``"prior"``): score the checkpoints with this
    ``DCAPConfig.cold_start`` instead of the one they were trained with (an inference-time rule:
    the parameters are the same).

    Returns ``{"step", "split", "rows": {name: summary}, "by_maneuver": {name: {maneuver: summary}},
    "by_clip_time": {name: {bucket: summary}}, "ensemble", "cold_start", "table", "maneuver_table",
    "clip_time_table"}``; also written to ``<run_dir>/eval_<split>_<step>[tags].{json,md}``.
    """
    params, model_cfg, cfg, step = ckpt.load_params(run_dir, step)
    if any(not (np.isfinite(t) and t > 0) for t in gate_taus):
        raise ValueError(f"gate_taus must be positive radians, got {gate_taus}")
    travel = truck_inputs.cue_travel(cfg.data.kinematic_start)
    if gate_taus and travel is None:
        raise ValueError(f"gate_taus gates by the trailer cameras' articulation: {run_dir} has "
                         f"data.kinematic_start={cfg.data.kinematic_start!r}, not 'trailer_vo' or 'trailer_vo_cue'")

    def with_rule(m):
        m = m if cold_start is None else dataclasses.replace(m, cold_start=cold_start)
        m = m if prior_yaw is None else dataclasses.replace(m, prior_yaw=prior_yaw)
        return m if straight_prior is None else dataclasses.replace(m, straight_prior=straight_prior)

    model_cfg = with_rule(model_cfg)
    model_cfg.validate()
    split = split or "test"
    mesh = tr.make_mesh()
    params = jax.device_put(params, NamedSharding(mesh, PartitionSpec()))
    known = tuple(cfg.data.trailer_types)
    source = data.GrainSource(cfg.data.root, split, cfg.batch_size, model_cfg.image_size, train=False,
                              truck=dcap.needs_arms(model_cfg), ego_motion=cfg.data.ego_motion,
                              trailer_types=tuple(trailer_types), known_types=() if measured_geometry else known,
                              kinematic_start=cfg.data.kinematic_start)
    data.check_cameras(source.source, model_cfg, cfg.data.root)
    pred = tr.predict_source(params, model_cfg, source, mesh, max_batches)
    members = [pred["T_pred"]]
    for member in ensemble:
        m_params, m_model, m_cfg, _ = ckpt.load_params(member, step)
        m_model = with_rule(m_model)
        m_model.validate()
        for what, mine, theirs in (("dataset", cfg.data.root, m_cfg.data.root),
                                   ("image size", model_cfg.image_size, m_model.image_size),
                                   ("truck inputs", dcap.needs_arms(model_cfg), dcap.needs_arms(m_model)),
                                   ("ego motion", cfg.data.ego_motion, m_cfg.data.ego_motion)):
            if mine != theirs:
                raise ValueError(f"ensemble member {member} differs from {run_dir} in its {what}: "
                                 f"{theirs!r} against {mine!r}")
        m_params = jax.device_put(m_params, NamedSharding(mesh, PartitionSpec()))
        m_pred = tr.predict_source(m_params, m_model, source, mesh, max_batches)
        if not np.array_equal(m_pred["T_gt"], pred["T_gt"]):
            raise RuntimeError(f"ensemble member {member} was evaluated on other frames than {run_dir}")
        members.append(m_pred["T_pred"])
    # Static calibration is single-shot per trailer type (a workshop calibrates each trailer once), as
    # in experiments.pose_table, so both tables hold the same static row.
    T_static = runner.static_per_trailer_type(runner.load_split(cfg.data.root, cfg.data.train_split), known)
    trailer_of = {n: runner.nearest_trailer_type(t, T_static)
                  for n, t in runner.scene_trailer_types(cfg.data.root).items()}
    scene_names = source.source.scene_names
    T_static_frames = np.stack([T_static[trailer_of[scene_names[int(i)]]] for i in pred["scene_index"]])
    names = np.asarray(source.source.maneuver_names)[pred["maneuver"]]
    errors = {"Static Calibration": metrics.pose_errors(T_static_frames, pred["T_gt"])}
    if travel is not None:
        # What the run's prior starts from, without the network: what dCAP adds is the difference.
        beta = trailer_vo_beta(cfg.data.root, scene_names, pred["scene_index"], pred["frame_index"], travel)
        T_cue = trailer_vo_poses(cfg.data.root, scene_names, pred["scene_index"], pred["frame_index"],
                                 cfg.data.train_split, () if measured_geometry else known, beta)
        cue_row = runner.KINEMATICS_VO if travel == "kinematics" else f"{runner.KINEMATICS_VO}, travel along the cue"
        errors[cue_row] = metrics.pose_errors(T_cue, pred["T_gt"])
    elif cfg.data.kinematic_start == "lead_in":
        # Likewise: the kinematics over the CAN bus lead-in, what this run's prior is.
        beta = per_frame(runner.lead_in_articulation(cfg.data.root), scene_names, pred["scene_index"],
                         pred["frame_index"])
        T_lead = trailer_vo_poses(cfg.data.root, scene_names, pred["scene_index"], pred["frame_index"],
                                  cfg.data.train_split, () if measured_geometry else known, beta)
        errors[runner.KINEMATICS_LEAD_IN] = metrics.pose_errors(T_lead, pred["T_gt"])
    errors[variant_name(model_cfg)] = metrics.pose_errors(pred["T_pred"], pred["T_gt"])
    if (model_cfg.straight_prior > 0 or model_cfg.prior_yaw) and not ensemble:
        # What the network itself says, beside the rules that replace (part of) it by the prior's.
        raw_cfg = dataclasses.replace(model_cfg, straight_prior=0.0, prior_yaw=False)
        raw = tr.predict_source(params, raw_cfg, source, mesh, max_batches)
        errors[f"{variant_name(raw_cfg)}, the network's pose everywhere"] = metrics.pose_errors(raw["T_pred"],
                                                                                                raw["T_gt"])
    if ensemble:
        T_mean = np.asarray(geometry.mean_pose(np.stack(members)))
        errors[f"{variant_name(model_cfg)}, mean of {len(members)} runs"] = metrics.pose_errors(T_mean, pred["T_gt"])
    if gate_taus:  # a trailer_vo run (checked above): beta and T_cue are at hand
        T_near, near = (members[1], ensemble[0]) if ensemble else (T_cue, "the cue")
        for tau in gate_taus:
            T_gate = gate_straight(pred["T_pred"], T_near, beta, tau)
            name = f"{variant_name(model_cfg)}, {near} within {tau:g} rad of straight"
            errors[name] = metrics.pose_errors(T_gate, pred["T_gt"])
    summaries = {name: metrics.summarize(e, groups=names) for name, e in errors.items()}
    clip_time = metrics.clip_time_groups(pred["frame_index"])
    by_clip_time = {}
    for name, e in errors.items():
        groups = metrics.summarize(e, groups=clip_time)["groups"]
        by_clip_time[name] = {t: groups[t] for t in metrics.clip_time_labels() if t in groups}
    rows = {name: {k: v for k, v in s.items() if k != "groups"} for name, s in summaries.items()}
    by_maneuver = {name: s["groups"] for name, s in summaries.items()}
    maneuver_rows = {f"{name} / {m}": s for name, groups in by_maneuver.items() for m, s in groups.items()}
    result = {
        "run": str(run_dir),
        "step": step,
        "split": split,
        "trailer_types": list(trailer_types),
        "measured_geometry": measured_geometry,
        "ensemble": [str(run_dir), *map(str, ensemble)] if ensemble else [],
        "gate_taus": list(gate_taus),
        "cold_start": model_cfg.cold_start,
        "straight_prior": model_cfg.straight_prior,
        "prior_yaw": model_cfg.prior_yaw,
        "num_frames": int(len(pred["T_gt"])),
        "rows": rows,
        "by_maneuver": by_maneuver,
        "by_clip_time": by_clip_time,
        "table": metrics.format_pose_table(rows),
        "maneuver_table": metrics.format_pose_table(maneuver_rows),
        "clip_time_table": metrics.format_pose_table(
            {f"{name} / {t}": s for name, groups in by_clip_time.items() for t, s in groups.items()}),
    }
    # No dots in the tag: the suffix is set with Path.with_suffix.
    tag = ("".join(f"_{t}" for t in trailer_types) + ("_measured" if measured_geometry else "")
           + (f"_ens{len(members)}" if ensemble else "") + (f"_cold-{cold_start}" if cold_start else "")
           + (f"_straight{straight_prior:g}".replace(".", "p") if straight_prior is not None else "")
           + (f"_prioryaw{int(prior_yaw)}" if prior_yaw is not None else "")
           + ("_gate" + "-".join(f"{t:g}".replace(".", "p") for t in gate_taus) if gate_taus else ""))
    out = Path(run_dir) / f"eval_{split}_{step}{tag}"
    write_json_atomic(out.with_suffix(".json"), result)
    tmp = out.with_name(f".{out.name}.md.tmp")
    tmp.write_text("\n\n".join((result["table"], result["maneuver_table"], result["clip_time_table"])) + "\n")
    os.replace(tmp, out.with_suffix(".md"))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="run folder, e.g. runs/default")
    parser.add_argument("--step", default="latest", help="'latest', 'best' or a step number")
    parser.add_argument("--split", default="test",
                        help="dataset split (default: test, the held-out towns; never select anything on it)")
    parser.add_argument("--max-batches", type=int, default=0, help="evaluate only this many batches (0: all)")
    parser.add_argument("--trailer-types", default="", help="comma-separated: score only these trailer types' scenes")
    parser.add_argument("--measured-geometry", action="store_true",
                        help="lever arms of every trailer type measured on the training split, also of types "
                             "the run did not train on (default: the nearest trained type's)")
    parser.add_argument("--ensemble", default="",
                        help="comma-separated further run folders (other seeds): adds their mean pose as a row")
    parser.add_argument("--cold-start", choices=("network", "prior"), default=None,
                        help="score with this cold-start rule instead of the run's (model.cold_start)")
    parser.add_argument("--straight-prior", type=float, default=None,
                        help="score with this inference rule instead of the run's (model.straight_prior, rad): "
                             "the prior's own pose within it of straight")
    parser.add_argument("--prior-yaw", choices=("on", "off"), default=None,
                        help="score with this inference rule instead of the run's (model.prior_yaw): the "
                             "prior's articulation with the network's hitch pitch and roll")
    parser.add_argument("--gate-straight", default="",
                        help="comma-separated radians, on a trailer_vo run: a row per value taking another "
                             "pose where the trailer cameras put the trailer within it of straight: the "
                             "--ensemble member's (the recipe without images), else the cue's own")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    if not os.path.isdir(args.run):
        parser.error(f"run folder {args.run} does not exist")
    step = int(args.step) if args.step.isdigit() else args.step
    if step not in ("latest", "best") and not isinstance(step, int):
        parser.error(f"--step must be 'latest', 'best' or a number, got {args.step!r}")
    types = tuple(t for t in args.trailer_types.split(",") if t)
    members = tuple(r for r in args.ensemble.split(",") if r)
    for member in members:
        if not os.path.isdir(member):
            parser.error(f"ensemble run folder {member} does not exist")
    try:
        taus = tuple(float(t) for t in args.gate_straight.split(",") if t)
    except ValueError:
        parser.error(f"--gate-straight takes comma-separated radians, got {args.gate_straight!r}")
    result = evaluate_run(args.run, step, args.split, args.max_batches, types, args.measured_geometry, members,
                          args.cold_start, taus, args.straight_prior,
                          None if args.prior_yaw is None else args.prior_yaw == "on")
    held_out = " (held-out test towns)" if result["split"] == "test" else ""
    print(f"\n{args.run} step {result['step']}, split '{result['split']}'{held_out} ({result['num_frames']} frames)\n")
    print(result["table"])
    print()
    print(result["maneuver_table"])
    print("\nBy time since the clip's first frame (10 Hz; frame 0 has no history):\n")
    print(result["clip_time_table"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
