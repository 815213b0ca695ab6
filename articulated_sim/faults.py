"""Sensor faults as seeded transforms of an exported benchmark: a faulted copy, the source untouched.

    python -m articulated_sim.faults --data data/mini --split val --scenario gnss_outage_both --seed 0 \\
        --out data/faults/mini_val_gnss_outage_both
    python -m articulated_sim.faults --list

Each scenario (``SCENARIOS``) draws its parameters per scene from ``(seed, scene name)`` and changes
only the scenes of ``split``: the other scenes (the training split a baseline fits on) stay
byte-identical. What was done is written to ``<out>/faults.json`` (scenario, seed, and per scene
the unit / camera, frame window, offsets, scale): the ground truth of the fault detector and of
the fault tables. Same source, scenario and seed, same output (tested).

Scenarios (T = frames of a scene at 10 Hz; windows are clipped to the clip):

* ``gnss_outage_one`` / ``gnss_outage_both``: one (seeded) / both GNSS units stop reporting
  position and heading (set to NaN; the IMU's gyro and accel keep reporting) for 10-30 s from a
  start drawn in the clip's first half.
* ``gnss_outage_clip``: both units out for the whole clip.
* ``multipath``: one unit's position jumps by 2-5 m (horizontal, seeded direction) for 0.5-2 s,
  once per scene, starting after the first 3 frames (a jump needs earlier fixes to jump from);
  heading unaffected.
* ``camera_drop``: one camera (seeded, any of the six) delivers no image for the whole clip; the
  file holds an all-zero image (what dCAP's camera dropout feeds the model) and its
  ``sample_data`` records get ``"fault": "dropped"`` (the driver knows the stream is gone).
* ``camera_blackout``: one camera is covered for 1-3 s: a dark, low-contrast noise image
  (mean ~6, std ~2 grey levels), not flagged in the tables: it has to be detected.
* ``camera_frozen``: one camera repeats the frame at the onset for 1-3 s (the same JPEG bytes),
  not flagged.
* ``odometry_scale``: the tractor's wheel speed (``gnss_imu.wheel_speed`` of the tractor unit)
  scaled by ``1 +- U(3 %, 8 %)``; an export that has no ``wheel_speed`` (generator < v4) gets one,
  computed from ``ego_pose`` as the baselines do, then scaled. The CAN bus's ``vehicle_speed``
  (its lead-in included) gets the same scale.

The copy hard-links every file it does not change (an export is tens of MB of JPEGs); changed
files are written new, so the source never changes. It is built in ``<out>.tmp`` and renamed.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
import sys

import numpy as np

from dcap_jax.stt4at import reader, rig, schema

log = logging.getLogger(__name__)

GNSS_UNITS = ("tractor", "trailer")
SCENARIOS = ("gnss_outage_one", "gnss_outage_both", "gnss_outage_clip", "multipath", "camera_drop",
             "camera_blackout", "camera_frozen", "odometry_scale")
MANIFEST = "faults.json"
MULTIPATH_EARLIEST = 3


@dataclasses.dataclass(frozen=True)
class FaultConfig:
    """Ranges the scenarios draw from (seconds, metres, relative)."""

    outage_s: tuple[float, float] = (10.0, 30.0)
    multipath_s: tuple[float, float] = (0.5, 2.0)
    multipath_m: tuple[float, float] = (2.0, 5.0)
    camera_s: tuple[float, float] = (1.0, 3.0)
    blackout_level: tuple[float, float] = (6.0, 2.0)  # mean, std in grey levels
    odometry_scale: tuple[float, float] = (0.03, 0.08)
    frame_rate_hz: float = rig.FRAME_RATE_HZ

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and not (len(v) == 2 and all(math.isfinite(x) and x >= 0 for x in v)):
                raise ValueError(f"FaultConfig.{f.name} must be two finite non-negative numbers, got {v}")
            if isinstance(v, tuple) and f.name != "blackout_level" and v[0] > v[1]:
                raise ValueError(f"FaultConfig.{f.name} must be a range (low <= high), got {v}")


def scene_rng(seed: int, scenario: str, scene: str) -> np.random.Generator:
    """The draws of one scene: independent of the other scenes and of the order they are visited."""
    digest = hashlib.sha256(f"{seed}/{scenario}/{scene}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _window(rng: np.random.Generator, T: int, seconds: tuple[float, float], hz: float,
            start_in_first_half: bool = True, earliest: int = 0) -> tuple[int, int]:
    """``[start, stop)`` frames of a fault lasting U(seconds), clipped to the clip."""
    length = max(1, round(rng.uniform(*seconds) * hz))
    hi = max(1, T // 2) if start_in_first_half else max(1, T - length + 1)
    start = min(int(rng.integers(0, hi)) + earliest, max(T - 1, 0))
    return start, min(T, start + length)


def plan_scene(scenario: str, scene: str, T: int, seed: int, config: FaultConfig = FaultConfig()) -> dict:
    """The fault parameters of one scene of T frames (what faults.json records)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown fault scenario {scenario!r}; choose one of {SCENARIOS}")
    rng = scene_rng(seed, scenario, scene)
    hz = config.frame_rate_hz
    if scenario == "gnss_outage_clip":
        return {"units": list(GNSS_UNITS), "frames": [0, T]}
    if scenario in ("gnss_outage_one", "gnss_outage_both"):
        units = list(GNSS_UNITS) if scenario.endswith("both") else [GNSS_UNITS[int(rng.integers(2))]]
        return {"units": units, "frames": list(_window(rng, T, config.outage_s, hz))}
    if scenario == "multipath":
        unit = GNSS_UNITS[int(rng.integers(2))]
        # A jump is relative to earlier fixes: it starts after the first MULTIPATH_EARLIEST frames.
        frames = _window(rng, T, config.multipath_s, hz, start_in_first_half=False, earliest=MULTIPATH_EARLIEST)
        angle, mag = rng.uniform(0, 2 * math.pi), rng.uniform(*config.multipath_m)
        return {"units": [unit], "frames": list(frames), "offset": [mag * math.cos(angle), mag * math.sin(angle), 0.0]}
    if scenario == "odometry_scale":
        sign = 1.0 if rng.integers(2) else -1.0
        return {"scale": 1.0 + sign * rng.uniform(*config.odometry_scale), "frames": [0, T]}
    camera = rig.CAMERA_NAMES[int(rng.integers(len(rig.CAMERA_NAMES)))]
    if scenario == "camera_drop":
        return {"camera": camera, "frames": [0, T]}
    return {"camera": camera, "frames": list(_window(rng, T, config.camera_s, hz)),
            "image_seed": int(rng.integers(2**31))}


def _read_json(path: str):
    with open(path) as f:
        return json.load(f)


def _write_json(path: str, obj) -> None:
    # Unlink first: the copy's files are hard links to the source's.
    if os.path.exists(path):
        os.unlink(path)
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)


def _link_tree(src: str, dst: str) -> None:
    def link(s, d):
        try:
            os.link(s, d)
        except OSError:  # another file system, or links not allowed
            shutil.copy2(s, d)
    shutil.copytree(src, dst, copy_function=link, ignore=shutil.ignore_patterns(".lock", "*.tmp"))


def _scene_samples(tables: dict) -> dict[str, list[str]]:
    """scene name -> its sample tokens in time order."""
    samples = {r["token"]: r for r in tables["sample"]}
    out = {}
    for sc in tables["scene"]:
        tok, toks = sc["first_sample_token"], []
        while tok:
            toks.append(tok)
            tok = samples[tok]["next"]
        out[sc["name"]] = toks
    return out


def _camera_files(tables: dict) -> dict[tuple[str, str], dict]:
    """(sample token, camera channel) -> its key-frame sample_data record."""
    channel_of = {r["token"]: r["channel"] for r in tables["sensor"]}
    cs_channel = {r["token"]: channel_of[r["sensor_token"]] for r in tables["calibrated_sensor"]}
    return {(sd["sample_token"], cs_channel[sd["calibrated_sensor_token"]]): sd for sd in tables["sample_data"]
            if sd["is_key_frame"] and cs_channel[sd["calibrated_sensor_token"]] in rig.CAMERA_NAMES}


def _wheel_speed_from_ego(tables: dict, toks: list[str]) -> list[float]:
    """Forward speed of the rear axle from consecutive ego poses (as sources.load_split derives it)."""
    ego = {r["token"]: r for r in tables["ego_pose"]}
    sd_ego = {sd["sample_token"]: sd["ego_pose_token"] for sd in tables["sample_data"]}
    poses = [ego[sd_ego[t]] for t in toks]
    out = []
    for k in range(len(poses)):
        a, b = poses[max(k - 1, 0)], poses[k]
        w, x, y, z = a["rotation"]
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        d = np.subtract(b["translation"], a["translation"])
        dt = max((b["timestamp"] - a["timestamp"]) * 1e-6, 1e-9)
        out.append(float((math.cos(yaw) * d[0] + math.sin(yaw) * d[1]) / dt))
    if len(out) > 1:
        out[0] = out[1]
    return out


def _write_image(path: str, image: np.ndarray) -> None:
    from PIL import Image

    if os.path.exists(path):
        os.unlink(path)
    Image.fromarray(image).save(path, quality=95)


def _image_shape(path: str) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.height, im.width


def _apply_scene(root: str, tables: dict, toks: list[str], scenario: str, plan: dict, config: FaultConfig,
                 changed: dict[str, dict]) -> None:
    """Apply one scene's plan: records go to ``changed`` (token -> new record), images are rewritten."""
    a, b = plan["frames"]
    gnss = {(r["sample_token"], r["unit"]): r for r in tables["gnss_imu"]}
    if scenario.startswith("gnss_outage") or scenario == "multipath":
        for tok in toks[a:b]:
            for unit in plan["units"]:
                rec = dict(changed.get(gnss[(tok, unit)]["token"], gnss[(tok, unit)]))
                if scenario == "multipath":
                    rec["position"] = [p + o for p, o in zip(rec["position"], plan["offset"])]
                else:
                    rec["position"], rec["heading"] = [math.nan] * 3, math.nan
                changed[rec["token"]] = rec
        return
    if scenario == "odometry_scale":
        recs = [gnss[(tok, "tractor")] for tok in toks]
        speeds = ([r["wheel_speed"] for r in recs] if all("wheel_speed" in r for r in recs)
                  else _wheel_speed_from_ego(tables, toks))
        for r, v in zip(recs, speeds):
            changed[r["token"]] = {**r, "wheel_speed": float(v) * plan["scale"]}
        return
    cams = _camera_files(tables)
    rng = np.random.default_rng(plan.get("image_seed", 0))
    onset = os.path.join(root, cams[(toks[a], plan["camera"])]["filename"])
    frozen = None
    if scenario == "camera_frozen":
        with open(onset, "rb") as f:
            frozen = f.read()
    for tok in toks[a:b]:
        sd = cams[(tok, plan["camera"])]
        path = os.path.join(root, sd["filename"])
        if scenario == "camera_frozen":
            os.unlink(path)
            with open(path, "wb") as f:
                f.write(frozen)
            continue
        h, w = _image_shape(path)
        if scenario == "camera_drop":
            _write_image(path, np.zeros((h, w, 3), np.uint8))
            changed[sd["token"]] = {**sd, "fault": "dropped"}
        else:
            mean, std = config.blackout_level
            _write_image(path, np.clip(rng.normal(mean, std, (h, w, 3)), 0, 255).astype(np.uint8))


def _scale_can_bus(root: str, scene: str, scale: float) -> None:
    """The same scale on the scene's CAN bus wheel speed, lead-in included (a tyre's radius is wrong
    over the whole drive), where the export has a CAN bus."""
    path = os.path.join(root, schema.CAN_BUS_DIR, f"{scene}_vehicle_monitor.json")
    if os.path.isfile(path):
        _write_json(path, [{**r, "vehicle_speed": float(r["vehicle_speed"]) * scale} for r in _read_json(path)])


def _rewrite_tables(root: str, version: str, changed: dict[str, dict]) -> None:
    """Replace changed records (by token) in the merged tables and in every scene's tables.json."""
    for name in ("gnss_imu", "sample_data"):
        path = os.path.join(root, version, f"{name}.json")
        recs = _read_json(path)
        if any(r["token"] in changed for r in recs):
            _write_json(path, [changed.get(r["token"], r) for r in recs])
    samples = os.path.join(root, "samples")
    for scene in sorted(os.listdir(samples)):
        path = os.path.join(samples, scene, "tables.json")
        if not os.path.isfile(path):
            continue
        doc = _read_json(path)
        hit = False
        for name, recs in doc.get("tables", {}).items():
            if isinstance(recs, list) and any(isinstance(r, dict) and r.get("token") in changed for r in recs):
                doc["tables"][name] = [changed.get(r.get("token"), r) for r in recs]
                hit = True
        if hit:
            _write_json(path, doc)


def apply_fault(src: str, out: str, scenario: str, seed: int = 0, split: str = "val",
                config: FaultConfig = FaultConfig()) -> dict:
    """Write a faulted copy of the export ``src`` to ``out`` (must not exist). Returns the manifest.

    Only the scenes of ``split`` ('train', 'val', 'test' or 'all') change; see the module docstring.
    """
    config.validate()
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown fault scenario {scenario!r}; choose one of {SCENARIOS}")
    if os.path.exists(out):
        raise ValueError(f"{out} exists; faults write a new folder (remove it first)")
    version = reader.find_version(src)
    tables = reader.load_tables(src, version, check=False)
    per_scene = _scene_samples(tables)
    if split == "all":
        scenes = list(per_scene)
    else:
        if split not in rig.SPLIT_KEYS:
            raise ValueError(f"split must be one of {tuple(rig.SPLIT_KEYS) + ('all',)}, got {split!r}")
        key = rig.SPLIT_KEYS[split]
        splits = reader.read_splits(src, version)
        if key not in splits:
            raise ValueError(f"{src}: splits.json has no '{key}' entry")
        scenes = list(splits[key])
    tmp = f"{out.rstrip(os.sep)}.tmp"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    _link_tree(src, tmp)
    changed: dict[str, dict] = {}
    plans = {}
    for scene in scenes:
        toks = per_scene[scene]
        plans[scene] = plan_scene(scenario, scene, len(toks), seed, config)
        _apply_scene(tmp, tables, toks, scenario, plans[scene], config, changed)
        if scenario == "odometry_scale":
            _scale_can_bus(tmp, scene, plans[scene]["scale"])
    _rewrite_tables(tmp, version, changed)
    manifest = {"scenario": scenario, "seed": seed, "split": split, "source": os.path.abspath(src),
                "config": dataclasses.asdict(config), "scenes": plans}
    _write_json(os.path.join(tmp, MANIFEST), manifest)
    os.replace(tmp, out)
    log.info("%s: %s (seed %d) on %d scenes of %s", out, scenario, seed, len(scenes), split)
    return manifest


def load_manifest(root: str) -> dict | None:
    """The faults.json of a faulted export, or None for a clean one."""
    path = os.path.join(root, MANIFEST)
    return _read_json(path) if os.path.isfile(path) else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/mini", help="source export (left untouched)")
    p.add_argument("--out", help="faulted copy (a new folder)")
    p.add_argument("--scenario", choices=SCENARIOS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="val", help="train, val, test or all: the scenes that get the fault")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if args.list:
        sys.stdout.write("\n".join(SCENARIOS) + "\n")
        return 0
    if not args.out or not args.scenario:
        p.error("--out and --scenario are required")
    try:
        apply_fault(args.data, args.out, args.scenario, args.seed, args.split)
    except ValueError as e:
        p.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
