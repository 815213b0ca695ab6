"""docs/results.json, the machine-readable results, and the markdown tables generated from it.

Every number a results table in ``docs/results.md`` shows lives in ``docs/results.json``: a list of
tables, each with the split it was scored on, the command, machine and date that produced it, and
one row per method (``dT``, ``dx``, ``dy``, ``dz`` in m, ``rra_rad``, ``n`` frames scored; a method
that scored no frame keeps its row with ``n = 0`` and is shown with dashes, as in the paper).

    python -m experiments.pose_table --data data/default --split test --out runs/experiments/default_test \\
        --record docs/results.json --table-id pose_default_test          # writes one table
    python -m experiments.results_doc                                     # regenerates docs/results.md's tables

In ``docs/results.md`` a generated table sits between ``<!-- results:ID -->`` and
``<!-- /results:ID -->``; :func:`update_markdown` rewrites only those blocks (the prose around them
is written by hand). ``tests/dcap_jax/test_results_doc.py`` checks that the committed markdown is
what ``results.json`` generates.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

from dcap_jax import metrics

ROW_KEYS = ("dT", "dx", "dy", "dz", "rra_rad", "n")
TABLE_KEYS = ("id", "title", "split", "data", "command", "machine", "date", "rows")
MACHINE = "2-core CPU, shared with other jobs"
_BLOCK = re.compile(r"<!-- results:(?P<id>[\w.-]+) -->\n.*?<!-- /results:(?P=id) -->", re.S)


def load(path: str | os.PathLike) -> dict:
    """``results.json`` (``{"tables": [...]}``); a missing file is an empty one. Checked."""
    path = Path(path)
    if not path.is_file():
        return {"tables": []}
    try:
        results = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    validate(results, str(path))
    if "calibration_tables" in results:
        validate_calibration(results["calibration_tables"], str(path))
    return results


def validate(results: Mapping[str, Any], what: str = "results") -> None:
    """Raise a ValueError naming the table, row and field that break the format."""
    tables = results.get("tables")
    if not isinstance(tables, list):
        raise ValueError(f"{what}: needs a 'tables' list")
    seen = set()
    for t in tables:
        missing = [k for k in TABLE_KEYS if k not in t]
        if missing:
            raise ValueError(f"{what}: table {t.get('id')!r} lacks {missing}")
        if t["id"] in seen:
            raise ValueError(f"{what}: table id {t['id']!r} appears twice")
        seen.add(t["id"])
        for r in t["rows"]:
            if "method" not in r:
                raise ValueError(f"{what}: a row of table {t['id']!r} has no 'method'")
            if not isinstance(r.get("n"), int) or r["n"] < 0:
                raise ValueError(f"{what}: table {t['id']!r}, method {r['method']!r}: 'n' must be a count")
            bad = [k for k in ROW_KEYS[:-1] if r["n"] > 0 and not _finite(r.get(k))]
            if bad:
                raise ValueError(f"{what}: table {t['id']!r}, method {r['method']!r}: missing or non-finite {bad}")


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def make_table(table_id: str, title: str, rows: Mapping[str, Mapping[str, float]], *, split: str, data: str,
               command: str, date: str, machine: str = MACHINE, notes: Sequence[str] = (),
               scenario: str | None = None) -> dict:
    """A table record from ``{method: metrics.summarize(...)}`` (extra keys such as ``groups`` dropped)."""
    out_rows = []
    for method, s in rows.items():
        n = int(s["n"])
        out_rows.append({"method": method, **{k: (float(s[k]) if n > 0 else None) for k in ROW_KEYS[:-1]}, "n": n})
    table = {"id": table_id, "title": title, "split": split, "data": data, "command": command, "machine": machine,
             "date": date, "rows": out_rows, "notes": list(notes)}
    if scenario is not None:
        table["scenario"] = scenario
    validate({"tables": [table]}, table_id)
    return table


def upsert(results: dict, table: dict) -> dict:
    """``results`` with ``table`` replacing the table of the same id (or appended)."""
    tables = [t for t in results["tables"] if t["id"] != table["id"]]
    at = next((k for k, t in enumerate(results["tables"]) if t["id"] == table["id"]), len(tables))
    tables.insert(at, table)
    out = {**results, "tables": tables}
    validate(out)
    return out


def save(path: str | os.PathLike, results: dict) -> None:
    validate(results, str(path))
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(results, indent=1, ensure_ascii=False) + "\n")
    os.replace(tmp, path)


def record(path: str | os.PathLike, table: dict) -> None:
    """Insert or replace one table in the results file at ``path``."""
    save(path, upsert(load(path), table))


CALIBRATION_KEYS = ("id", "title", "split", "data", "command", "machine", "date", "temperature", "rows")
CALIBRATION_ROW_KEYS = ("method", "scenario", "component", "in68", "in95", "mean_scale")


def validate_calibration(tables: Any, what: str = "results") -> None:
    """``calibration_tables``: coverage of predicted uncertainty regions (rows of
    ``CALIBRATION_ROW_KEYS``, shares in [0, 1])."""
    if not isinstance(tables, list):
        raise ValueError(f"{what}: 'calibration_tables' must be a list")
    for t in tables:
        missing = [k for k in CALIBRATION_KEYS if k not in t]
        if missing:
            raise ValueError(f"{what}: calibration table {t.get('id')!r} lacks {missing}")
        for r in t["rows"]:
            lacks = [k for k in CALIBRATION_ROW_KEYS if k not in r]
            if lacks:
                raise ValueError(f"{what}: calibration table {t['id']!r}: a row lacks {lacks}")
            if not all(_finite(r[k]) and 0.0 <= r[k] <= 1.0 for k in ("in68", "in95")):
                raise ValueError(f"{what}: calibration table {t['id']!r}, {r['method']} / {r['scenario']} / "
                                 f"{r['component']}: shares must lie in [0, 1]")


def make_calibration_table(table_id: str, title: str, rows: Sequence[Mapping[str, Any]], *, split: str, data: str,
                           command: str, date: str, temperature: float, machine: str = MACHINE,
                           notes: Sequence[str] = ()) -> dict:
    """A ``calibration_tables`` record; ``rows``: dicts with ``CALIBRATION_ROW_KEYS``."""
    table = {"id": table_id, "title": title, "split": split, "data": data, "command": command, "machine": machine,
             "date": date, "temperature": float(temperature),
             "rows": [{k: (float(r[k]) if k in ("in68", "in95", "mean_scale") else str(r[k]))
                       for k in CALIBRATION_ROW_KEYS} for r in rows], "notes": list(notes)}
    validate_calibration([table], table_id)
    return table


def record_calibration(path: str | os.PathLike, table: dict) -> None:
    """Insert or replace one calibration table in the results file at ``path``."""
    results = load(path)
    tables = results.get("calibration_tables", [])
    at = next((k for k, t in enumerate(tables) if t["id"] == table["id"]), len(tables))
    tables = [t for t in tables if t["id"] != table["id"]]
    tables.insert(at, table)
    save(path, {**results, "calibration_tables": tables})


def render_calibration(table: Mapping[str, Any]) -> str:
    """The markdown of one calibration table (shares inside the nominal 68 % / 95 % regions)."""
    lines = [f"**{table['title']}** (split `{table['split']}` of `{table['data']}`)", "",
             "| Scales | Scenario | Component | inside 68 % | inside 95 % | mean scale |",
             "|---|---|---|---:|---:|---:|"]
    lines += [f"| {r['method']} | {r['scenario']} | {r['component']} | {r['in68']:.3f} | {r['in95']:.3f} | "
              f"{r['mean_scale']:.4f} |" for r in table["rows"]]
    lines += ["", "Components: tx, ty, tz translation error in CAM_FRONT axes (m), rx, ry, rz the rotation "
              "vector of the error in CAM_BACK axes (rad); mean scale: the mean predicted Laplace scale "
              "(norms: the mean 68 % radius).", ""]
    lines += [f"- {note}" for note in table.get("notes", [])]
    lines.append(f"- Produced by `{table['command']}` on the {table['machine']}, {table['date']}.")
    return "\n".join(lines)


def render_table(table: Mapping[str, Any]) -> str:
    """The markdown of one table: its title line, the pose table (with the axes caption), the
    frame counts, the split and provenance."""
    scored = {r["method"]: r for r in table["rows"] if r["n"] > 0}
    failed = [r["method"] for r in table["rows"] if r["n"] == 0]
    lines = [f"**{table['title']}** (split `{table['split']}` of `{table['data']}`)", ""]
    body = metrics.format_pose_table(scored, axes_note=False) if scored else "(no method scored a frame)"
    lines.append(body)
    lines += [f"| {m}† | - | - | - | - | - |" for m in failed]
    counts = sorted({r["n"] for r in scored.values()})
    frames = (f"{counts[0]} frames" if len(counts) == 1 else
              "frames: " + ", ".join(f"{m} {r['n']}" for m, r in scored.items()))
    lines += ["", f"{metrics.AXES_NOTE} {frames[0].upper() + frames[1:]}."
              + (" † no frame scored (see the notes)." if failed else ""), ""]
    lines += [f"- {note}" for note in table.get("notes", [])]
    lines.append(f"- Produced by `{table['command']}` on the {table['machine']}, {table['date']}.")
    return "\n".join(lines)


def update_markdown(text: str, results: Mapping[str, Any]) -> str:
    """``text`` with every ``<!-- results:ID -->`` block regenerated from ``results``.

    Raises ValueError for a block whose table is not in ``results``.
    """
    by_id = {t["id"]: render_table for t in results["tables"]}
    by_id.update({t["id"]: render_calibration for t in results.get("calibration_tables", [])})
    tables = {t["id"]: t for t in [*results["tables"], *results.get("calibration_tables", [])]}

    def block(m: re.Match) -> str:
        tid = m.group("id")
        if tid not in by_id:
            raise ValueError(f"the markdown has a block for table {tid!r}, which results.json does not hold")
        return f"<!-- results:{tid} -->\n{by_id[tid](tables[tid])}\n<!-- /results:{tid} -->"

    return _BLOCK.sub(block, text)


def block_ids(text: str) -> list[str]:
    return [m.group("id") for m in _BLOCK.finditer(text)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default="docs/results.json")
    p.add_argument("--md", default="docs/results.md")
    p.add_argument("--check", action="store_true", help="exit 1 if the markdown is not what the JSON generates")
    args = p.parse_args(argv)
    results = load(args.json)
    md = Path(args.md)
    text = md.read_text()
    new = update_markdown(text, results)
    if args.check:
        if new != text:
            sys.stderr.write(f"{md} is out of date: run python -m experiments.results_doc\n")
            return 1
        return 0
    tmp = md.with_name(f".{md.name}.tmp")
    tmp.write_text(new)
    os.replace(tmp, md)
    sys.stdout.write(f"regenerated {len(block_ids(new))} tables of {md} from {args.json}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
