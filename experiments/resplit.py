"""A view of an export whose validation split is whole towns that training never sees.

    python -m experiments.resplit --src data/default --val-towns Town01 --out data/default_valtown
    python -m experiments.train --config default --set data.root=data/default_valtown --run-dir runs/vt_default

The `default` preset's ``stt4at_val`` is a stratified share of the training towns' scenes: it
cannot see what changes between towns, so a model that memorizes the training towns is chosen on
it and only the held-out-town test split shows the cost. This writes a second root beside the
export, with one change: in its ``splits.json``, every train or val scene of ``--val-towns`` is
val, and the remaining train and val scenes are train. The test split (its own towns) is kept as
it is. Everything else is a symbolic link to the source: images, tables and maps are not copied.
Everything fitted on the training split (static calibration, truck geometry, dCAP) is then
fitted without the val towns.

``--val-from ROOT``: the val scenes' files (images, per-scene tables) come from ROOT, another
export of the same scenes: the one without ``--randomize-appearance`` when ``--src`` repainted its
training towns (articulated_sim.dataset), so that a town held out for val keeps its own look::

    python -m experiments.resplit --src data/default_ar --val-towns Town01 --val-from data/default \
        --out data/default_ar_vt01

ROOT must hold the same scenes with the same tables (every file of its version folder but the
splits, byte for byte); anything else is refused with the first file that differs.

Refuses a val town that is a test town, or that no train or val scene lies in, and an ``--out``
that exists. The new root is built in a temporary folder and renamed into place.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile

from dcap_jax.stt4at import reader, rig


def _check_same_scenes(src: str, other: str, version: str) -> None:
    """Refuse ``other`` unless it holds ``src``'s scenes: the same tables in ``version``."""
    reader.check_complete(other)
    if reader.find_version(other) != version:
        raise ValueError(f"{other} holds version {reader.find_version(other)!r}, {src} holds {version!r}")
    mine, theirs = (sorted(f for f in os.listdir(os.path.join(r, version)) if f != "splits.json") for r in (src, other))
    if mine != theirs:
        raise ValueError(f"{other} and {src} hold different tables: {theirs} against {mine}")
    for f in mine:
        with open(os.path.join(src, version, f), "rb") as a, open(os.path.join(other, version, f), "rb") as b:
            if a.read() != b.read():
                raise ValueError(f"{other} is not an export of {src}'s scenes: {version}/{f} differs")


def resplit(src: str, val_towns: list[str], out: str, val_from: str | None = None) -> dict[str, list[str]]:
    """Write the view at ``out``; returns its splits (split key -> scene names). With ``val_from``,
    the val scenes' sample folders are ``val_from``'s (an export of the same scenes)."""
    if os.path.exists(out):
        raise FileExistsError(f"{out} exists; remove it or choose another --out")
    reader.check_complete(src)
    version = reader.find_version(src)
    if val_from is not None:
        _check_same_scenes(src, val_from, version)
    splits = reader.read_splits(src, version)
    index = reader.load_frame_index(src, version, check=False)
    town = {name: str(index.town[index.scene_index == k][0]) for k, name in enumerate(index.scene_names)}
    train_key, val_key, test_key = (rig.SPLIT_KEYS[s] for s in ("train", "val", "test"))
    seen = splits[train_key] + splits[val_key]
    test_towns = sorted({town[n] for n in splits.get(test_key, [])})
    wrong = sorted(set(val_towns) & set(test_towns))
    if wrong:
        raise ValueError(f"val town(s) {wrong} are test towns of {src} (test towns: {test_towns})")
    known = sorted({town[n] for n in seen})
    missing = sorted(set(val_towns) - set(known))
    if missing:
        raise ValueError(f"no train or val scene of {src} lies in {missing} (their towns: {known})")
    new = {train_key: [n for n in seen if town[n] not in val_towns],
           val_key: [n for n in seen if town[n] in val_towns]}
    if not new[train_key]:
        raise ValueError(f"holding out {val_towns} leaves no training scene")
    new.update({k: v for k, v in splits.items() if k not in new})
    src_abs = os.path.abspath(src)
    parent = os.path.dirname(os.path.abspath(out)) or "."
    tmp = tempfile.mkdtemp(prefix=".resplit-", dir=parent)
    try:
        os.chmod(tmp, 0o755)  # mkdtemp's 0700 would hide the view from other users of the source
        for entry in os.listdir(src_abs):
            if entry != version and not (val_from is not None and entry == "samples"):
                os.symlink(os.path.join(src_abs, entry), os.path.join(tmp, entry))
        if val_from is not None:
            os.mkdir(os.path.join(tmp, "samples"))
            val = set(new[val_key])
            for scene in os.listdir(os.path.join(src_abs, "samples")):
                root = os.path.abspath(val_from) if scene in val else src_abs
                os.symlink(os.path.join(root, "samples", scene), os.path.join(tmp, "samples", scene))
        os.mkdir(os.path.join(tmp, version))
        for entry in os.listdir(os.path.join(src_abs, version)):
            if entry != "splits.json":
                os.symlink(os.path.join(src_abs, version, entry), os.path.join(tmp, version, entry))
        with open(os.path.join(tmp, version, "splits.json"), "w") as f:
            json.dump(new, f, indent=1)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return new


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--src", default="data/default", help="the export to split again")
    p.add_argument("--val-towns", dest="val_towns", nargs="+", required=True, help="towns whose scenes become val")
    p.add_argument("--out", required=True, help="the new root (must not exist)")
    p.add_argument("--val-from", dest="val_from", default=None,
                   help="another export of the same scenes whose files the val scenes take (e.g. data/default "
                        "for a --src generated with --randomize-appearance)")
    args = p.parse_args(argv)
    try:
        new = resplit(args.src, args.val_towns, args.out, args.val_from)
    except (ValueError, FileExistsError) as e:
        p.error(str(e))
    sys.stdout.write(f"{args.out}: " + ", ".join(f"{k} {len(v)} scenes" for k, v in new.items()) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
