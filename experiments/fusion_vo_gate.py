"""The fused filter's handling of the trailer cameras' yaw increments, chosen on val (issue 15).

    python -m experiments.fusion_vo_gate --data data/default --split val --record docs/results.json

Per variant of :class:`fusion.FusionNoise` (the increments' gate ``gate_trailer_yaw``, the
likelihood beyond it ``tail_trailer_yaw``, the robust update ``huber_trailer_yaw`` of
:func:`fusion.gated_update`, the start hypotheses ``beta_ss_*`` of :func:`fusion.tune_from_split`), the two rows
that fuse the increments (``experiments.fusion_table --trailer-vo``): GNSS out over the whole clip
(odometry + trailer cameras) and odometry + GNSS + trailer cameras, on the clean split. Inputs as
in ``fusion_table``: the filter tuned on the clean training split, each increment's std from
:func:`runner.increment_std` (:func:`runner.fit_trailer_vo` there), the camera-health mask. The
test split is refused: this is the choice, and test is scored once with the chosen defaults.
Expect about 30 s on 2 CPU cores for val's 13 clips (one compile, the noise traced).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import jax.numpy as jnp
import numpy as np

from dcap_jax import metrics
from dcap_jax.baselines import fusion, runner
from experiments import fusion_table

VARIANTS = (
    ("steady-state start on every clip, 5-sigma gate (25), Huber tail (2026-12-22)", False, {}),
    ("steady-state start on every clip, 99.9 % gate (10.83)", False, {"gate_trailer_yaw": 10.83}),
    ("steady-state start on every clip, robust update (Huber 3)", False, {"huber_trailer_yaw": 3.0}),
    ("steady-state start on every clip, robust update (Huber 2)", False, {"huber_trailer_yaw": 2.0}),
    ("training prior only, robust update (Huber 3)", False, {"beta_ss_share": 0.0, "huber_trailer_yaw": 3.0}),
    ("steady-state start on gentle curves, prior not shifted, 5-sigma gate (25)", True, {"beta_ss_gain": 0.0}),
    ("steady-state start on gentle curves, prior not shifted, robust update (Huber 3)", True,
     {"beta_ss_gain": 0.0, "huber_trailer_yaw": 3.0}),
    ("steady-state start on gentle curves, 5-sigma gate (25)", True, {}),
    ("steady-state start on gentle curves, robust update (Huber 3)", True, {"huber_trailer_yaw": 3.0}),
    ("steady-state start on gentle curves, robust update (Huber 2)", True, {"huber_trailer_yaw": 2.0}),
    ("steady-state start on gentle curves, robust update (Huber 3), no gate", True,
     {"huber_trailer_yaw": 3.0, "gate_trailer_yaw": float("inf")}),
)
"""``(name, by_curve, FusionNoise overrides)``: ``by_curve`` takes the start hypotheses of
:func:`fusion.tune_from_split` ``(start_by_curve=True)``, the steady state held on gentle curves
only (``beta_ss_max``) and the prior's mean moved by a share of it (``beta_ss_gain``), else those
until 2026-12-24 (the steady state on every clip, at the share over all training clips); the
overrides go over :data:`BASE`."""
BASE = {"gate_trailer_yaw": 25.0, "tail_trailer_yaw": 1.0, "huber_trailer_yaw": float("inf")}
"""The trailer-yaw settings of 2026-12-22 (5-sigma gate, Huber likelihood tail, plain update)."""
log = logging.getLogger(__name__)


def sweep(sp: runner.Split, noise: dict[bool, fusion.FusionNoise], increments: dict, fit: runner.TrailerVOFit,
          cam_ok: np.ndarray | None = None) -> dict[str, dict]:
    """``{"<variant> / <row>": metrics.summarize(...)}`` over the split's scenes, plus the gated-out
    count per variant under ``"<variant> / rejected"`` (``{"n": count}``). ``noise``: tuned on the
    training split, ``{by_curve: FusionNoise}`` (:data:`VARIANTS`); ``cam_ok (N, 6)``:
    :func:`fusion_table.camera_ok` of the split."""
    gt = sp.T_front_rear
    out = {}
    for name, by_curve, over in VARIANTS:
        nz = noise[by_curve].replace(**{**BASE, **over})
        pred = {fusion_table.VO_OUT: [], fusion_table.FUSED_VO: []}
        rejected, off = 0, 0
        for s in sp.scenes:
            ok_s = None if cam_ok is None else cam_ok[off:off + len(s.rows)]
            off += len(s.rows)
            inputs = fusion.scene_inputs(s)
            yaw_in = {"trailer_yaw": jnp.asarray(fusion_table.trailer_yaw_input(increments[s.name], ok_s), jnp.float32),
                      "trailer_yaw_std": jnp.asarray(fusion_table.trailer_yaw_std_input(increments[s.name], fit, ok_s),
                                                     jnp.float32)}
            no_gnss = fusion.fuse_jit(**{**inputs, "tractor": None, "trailer": None}, noise=nz, **yaw_in, dt=s.dt)
            pred[fusion_table.VO_OUT].append(np.asarray(no_gnss.T_front_rear, np.float64))
            rejected += int(no_gnss.rejected[:, 3].sum())
            fused = fusion.fuse_jit(**inputs, noise=nz, **yaw_in, dt=s.dt)
            pred[fusion_table.FUSED_VO].append(np.asarray(fused.T_front_rear, np.float64))
        for row, T in pred.items():
            out[f"{name} / {row}"] = metrics.summarize(metrics.pose_errors(np.concatenate(T), gt))
        out[f"{name} / rejected"] = {"n": rejected}
        log.info("%s: GNSS out %.3f m, fused %.3f m, %d increments gated out", name,
                 out[f"{name} / {fusion_table.VO_OUT}"]["dT"], out[f"{name} / {fusion_table.FUSED_VO}"]["dT"],
                 rejected)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/default")
    p.add_argument("--split", default="val")
    p.add_argument("--trailer-vo", default=runner.TRAILER_VO_CACHE, help="increments' cache folder")
    p.add_argument("--record", default=None, help="results.json to put the table into")
    p.add_argument("--table-id", default="fusion_vo_gate_default_val")
    p.add_argument("--date", default=time.strftime("%Y-%m-%d"))
    args = p.parse_args(argv)
    if args.split == "test":
        raise SystemExit("fusion_vo_gate chooses a setting: run it on val (test is scored once, by fusion_table)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    train = runner.load_split(args.data, "train")
    sp = fusion_table.load_faulted(args.data, args.split, train)
    increments, fit = runner.measure_trailer_vo(train, (sp,), args.trailer_vo)
    noise = {b: fusion.tune_from_split(train, start_by_curve=b).replace(trailer_yaw=fit.meas_std)
             for b in (False, True)}
    res = sweep(sp, noise, increments, fit, fusion_table.camera_ok(sp))
    rows = {k: v for k, v in res.items() if not k.endswith(" / rejected")}
    lines = [f"| {k} | {v['dT']:.3f} | {v['rra_rad']:.4f} |" for k, v in rows.items()]
    sys.stdout.write("\n".join(["| Variant / row | ΔT (m) | RRA (rad) |", "|---|---:|---:|", *lines]) + "\n")
    if args.record:
        from experiments import results_doc

        notes = [f"Increments gated out with GNSS out ({len(sp.scenes)} clips): " + "; ".join(
            f"{name}: {res[f'{name} / rejected']['n']}" for name, _, _ in VARIANTS),
            f"Increments' std per frame (runner.increment_std: floor {fit.spread_floor * 1e3:.2f} mrad, gain "
            f"{fit.spread_gain:g} on the cameras' range; runner.fit_trailer_vo, clean training split); "
            f"Steady-state start (fusion.tune_from_split): on every clip share {noise[False].beta_ss_share:.2f}; "
            f"on gentle curves (|steady state| <= {noise[True].beta_ss_max:.3f} rad) share "
            f"{noise[True].beta_ss_share:.2f}; spread {noise[True].beta_ss_std * 1e3:.1f} mrad."]
        command = (f"python -m experiments.fusion_vo_gate --data {args.data} --split {args.split} "
                   f"--trailer-vo {args.trailer_vo}")
        results_doc.record(args.record, results_doc.make_table(
            args.table_id,
            f"The fused filter's trailer-yaw update and start hypotheses (issue 15), {args.split} split, clean", rows,
            split=args.split, data=args.data, command=command, date=args.date, notes=notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
