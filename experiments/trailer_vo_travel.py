"""The trailer cameras' cue with the trailer axle's travel taken along the cue's own articulation.

    python -m experiments.trailer_vo_travel --data data/default_arc data/default_arc_vt01 \\
        data/default_arc_vt02 data/default_colours_sv [--split val] [--record docs/results.json]

For each export's split: the row ``runner.KINEMATICS_VO`` (hitch kinematics from the odometry, its
start pinned by the trailer cameras' yaw increments, through the lever arms measured on the
training split) twice: the increments measured with the axle's travel along the GNSS-free
kinematics (``runner.measure_trailer_vo(travel="kinematics")``, the default) and again along the
first cue's articulation (``travel="cue"``), each with its own noise fit on the training split.
Also the increments' RMS error against the true ones. The val splits choose (``data/default_arc``
holds the bytes of make train's ``data/default_colours``; ``_vt01`` / ``_vt02`` its views with
Town01 / Town02 held out; ``data/default_colours_sv`` the stress val of ``--repaint-val``); test is
scored once, on ``data/default_arc``. Measuring the second increments takes about 2.5 s a scene on
2 cores (cached in ``runs/trailer_vo``, ``..._cue.npz``).

Expect (2-core CPU, 2026-12-25), ΔT of the cue: on val 0.093 -> 0.076, 0.103 -> 0.077, 0.324 ->
0.130 and 0.074 -> 0.067 m (default val, Town01 held out, Town02 held out, stress val); on test
(``data/default_arc``) 0.150 -> 0.151.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys

from dcap_jax import metrics
from dcap_jax.baselines import runner, trailer_vo
from experiments.trailer_vo_pooled import cue_poses, increment_rms_mrad

ROWS = {"kinematics": "Cue, travel along the GNSS-free kinematics", "cue": "Cue, travel along the cue's articulation"}


def compare(root: str, split: str) -> dict[str, dict]:
    """``{"rows": {row: metrics.summarize(...)}, "rms_mrad": {row: float}}`` on one export's split."""
    train, sp = runner.load_split(root, "train"), runner.load_split(root, split)
    rows, rms = {}, {}
    for travel, name in ROWS.items():
        increments, fit = runner.measure_trailer_vo(train, (sp,), travel=travel)
        beta = {s.name: runner._trailer_vo_beta(s, increments[s.name], fit) for s in sp.scenes}
        rows[name] = metrics.summarize(metrics.pose_errors(cue_poses(sp, beta), sp.T_front_rear), groups=sp.maneuver)
        rms[name] = increment_rms_mrad(sp, {s.name: trailer_vo.trailer_yaw_increments(increments[s.name])
                                            for s in sp.scenes})
    return {"rows": rows, "rms_mrad": rms}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--split", default="val", choices=("val", "test"))
    p.add_argument("--record", default="", help="results file to record the table in (docs/results.json)")
    p.add_argument("--table-id", default=None, help="default: trailer_vo_travel_<split>")
    a = p.parse_args(argv)
    rows, notes = {}, []
    for root in a.data:
        r = compare(root, a.split)
        label = os.path.basename(os.path.abspath(root))
        for name, s in r["rows"].items():
            rows[f"{name} / {label} {a.split}"] = {k: v for k, v in s.items() if k != "groups"}
            for m, g in sorted(s["groups"].items()):
                if m != "straight":
                    rows[f"{name} / {label} {a.split} / {m}"] = g
        notes.append(f"{label} {a.split}, increments' RMS error against the true ones: "
                     + ", ".join(f"{k[5:]} {v:.2f} mrad" for k, v in r["rms_mrad"].items()))
    sys.stdout.write(metrics.format_pose_table(rows) + "\n\n" + "\n".join(notes) + "\n")
    if a.record:
        from experiments import results_doc

        results_doc.record(a.record, results_doc.make_table(
            a.table_id or f"trailer_vo_travel_{a.split}",
            f"The trailer cameras' cue with the axle's travel along its own articulation ({a.split})", rows,
            split=a.split, data=", ".join(a.data),
            command=f"python -m experiments.trailer_vo_travel --data {' '.join(a.data)} --split {a.split} "
                    f"--record {a.record}", date=datetime.date.today().isoformat(), machine="2-core CPU",
            notes=notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
