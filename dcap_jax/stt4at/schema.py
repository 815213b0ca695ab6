"""The benchmark's table schema and the check that runs on export and on load.

The official nuscenes-devkit does no validation at all (a quaternion stored in the wrong order
loads silently), so this module checks what the devkit and our loaders rely on and names the
table, record and field of the first problem it finds:

* every table exists and parses; every record has its fields with the right types;
* tokens are unique and every ``*_token`` reference resolves (``prev``/``next`` chains included);
* quaternions are unit norm and scalar-first ``(w, x, y, z)``: vehicles, boxes and the LiDAR stand
  upright and camera ``y`` axes (OpenCV, down) point down, which a scalar-last quaternion breaks;
* timestamps increase along every scene and every sensor stream, and key frames carry their
  sample's timestamp;
* the sensor table's cameras are one rig preset's (``rig.RIGS``: the paper's six, or the mirror
  rig's eight), every sample has all of that rig's channels, and every trailer-camera ``sample_data`` has its own
  ``calibrated_sensor`` record (the time-varying extrinsics).

Tables are plain ``dict[str, list[dict]]`` as read from ``<root>/<version>/<table>.json``.
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from typing import Any, Iterable

from dcap_jax.stt4at.rig import LIDAR_CHANNEL, Rig, rig_of_cameras

NUSCENES_TABLES: tuple[str, ...] = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
"""The 13 tables every nuScenes-format dataset has (the devkit refuses to load without any one)."""

EXTRA_TABLES: tuple[str, ...] = ("trailer_pose", "gnss_imu", "maneuver", "map_layer")
"""Our additions, in the spirit of MAN TruckScenes' extra ego-motion tables."""

ALL_TABLES = NUSCENES_TABLES + EXTRA_TABLES

CAN_BUS_DIR = "can_bus"
CAN_BUS_MESSAGES: dict[str, tuple[str, ...]] = {
    "vehicle_monitor": ("utime", "vehicle_speed", "yaw_rate"),
    "ms_imu": ("utime", "rotation_rate", "linear_accel"),
}
"""The CAN bus messages written per scene (``can_bus/<scene>_<message>.json``, a list of records with
these keys), in the units of nuScenes' CAN bus expansion, so its devkit API
(``nuscenes.can_bus.can_bus_api.NuScenesCanBus(dataroot=root).get_messages(scene, message)``)
reads them: ``vehicle_monitor`` the wheel odometry's ``vehicle_speed`` (km/h) and the gyro's
``yaw_rate`` (deg/s); ``ms_imu`` the tractor unit's ``rotation_rate`` (rad/s) and ``linear_accel``
(m/s^2, specific force), x forward, y left, z up. One record per 10 Hz frame, from the rollout's
first frame: the records before the scene's first sample are the lead-in, what the truck's bus held
before the clip began; those inside it equal the ``gnss_imu`` records of unit ``tractor``."""


QUAT_TOL = 1e-6
# cos(60 deg): a vehicle or box tilted more than this, or a camera whose "down" axis points up,
# is what a scalar-last quaternion read as scalar-first looks like.
_UPRIGHT_MIN = 0.5
_MIN_MOVE = 0.2  # m between frames before the heading is checked against the motion
_ARTICULATION_TOL = 0.02  # rad: hitch roll/pitch make the joint yaw differ slightly from the yaw difference

_STR, _INT, _FLOAT, _BOOL, _LIST, _TOKEN, _OPT_TOKEN = "str", "int", "float", "bool", "list", "token", "opt"

# table -> {field: kind}; a 'token' field must name a record of the table in _REFS, 'opt' may be "".
_FIELDS: dict[str, dict[str, str]] = {
    "attribute": {"token": _STR, "name": _STR, "description": _STR},
    "calibrated_sensor": {
        "token": _STR, "sensor_token": _TOKEN, "translation": "vec3", "rotation": "quat",
        "camera_intrinsic": _LIST,
    },
    "category": {"token": _STR, "name": _STR, "description": _STR},
    "ego_pose": {"token": _STR, "timestamp": _INT, "translation": "vec3", "rotation": "quat"},
    "instance": {
        "token": _STR, "category_token": _TOKEN, "nbr_annotations": _INT,
        "first_annotation_token": _TOKEN, "last_annotation_token": _TOKEN,
    },
    "log": {"token": _STR, "logfile": _STR, "vehicle": _STR, "date_captured": _STR, "location": _STR},
    "map": {"token": _STR, "log_tokens": _LIST, "category": _STR, "filename": _STR},
    "sample": {"token": _STR, "timestamp": _INT, "scene_token": _TOKEN, "prev": _OPT_TOKEN, "next": _OPT_TOKEN},
    "sample_annotation": {
        "token": _STR, "sample_token": _TOKEN, "instance_token": _TOKEN, "attribute_tokens": _LIST,
        "visibility_token": _TOKEN, "translation": "vec3", "size": "vec3", "rotation": "quat",
        "num_lidar_pts": _INT, "num_radar_pts": _INT, "prev": _OPT_TOKEN, "next": _OPT_TOKEN,
    },
    "sample_data": {
        "token": _STR, "sample_token": _TOKEN, "ego_pose_token": _TOKEN, "calibrated_sensor_token": _TOKEN,
        "filename": _STR, "fileformat": _STR, "width": _INT, "height": _INT, "timestamp": _INT,
        "is_key_frame": _BOOL, "prev": _OPT_TOKEN, "next": _OPT_TOKEN,
    },
    "scene": {
        "token": _STR, "name": _STR, "description": _STR, "log_token": _TOKEN, "nbr_samples": _INT,
        "first_sample_token": _TOKEN, "last_sample_token": _TOKEN,
    },
    "sensor": {"token": _STR, "channel": _STR, "modality": _STR},
    "visibility": {"token": _STR, "level": _STR, "description": _STR},
    "trailer_pose": {
        "token": _STR, "sample_token": _TOKEN, "timestamp": _INT, "translation": "vec3", "rotation": "quat",
        "articulation": _FLOAT, "hitch_rpy": "vec3",
    },
    "gnss_imu": {"token": _STR, "sample_token": _TOKEN, "timestamp": _INT, "unit": _STR},
    "maneuver": {"token": _STR, "sample_token": _TOKEN, "name": _STR, "index": _INT},
    "map_layer": {"token": _STR, "map_token": _TOKEN, "layer": _STR, "filename": _STR},
}

# (table, field) -> referenced table.
_REFS: dict[tuple[str, str], str] = {
    ("calibrated_sensor", "sensor_token"): "sensor",
    ("instance", "category_token"): "category",
    ("instance", "first_annotation_token"): "sample_annotation",
    ("instance", "last_annotation_token"): "sample_annotation",
    ("sample", "scene_token"): "scene",
    ("sample", "prev"): "sample",
    ("sample", "next"): "sample",
    ("sample_annotation", "sample_token"): "sample",
    ("sample_annotation", "instance_token"): "instance",
    ("sample_annotation", "visibility_token"): "visibility",
    ("sample_annotation", "prev"): "sample_annotation",
    ("sample_annotation", "next"): "sample_annotation",
    ("sample_data", "sample_token"): "sample",
    ("sample_data", "ego_pose_token"): "ego_pose",
    ("sample_data", "calibrated_sensor_token"): "calibrated_sensor",
    ("sample_data", "prev"): "sample_data",
    ("sample_data", "next"): "sample_data",
    ("scene", "log_token"): "log",
    ("scene", "first_sample_token"): "sample",
    ("scene", "last_sample_token"): "sample",
    ("trailer_pose", "sample_token"): "sample",
    ("gnss_imu", "sample_token"): "sample",
    ("maneuver", "sample_token"): "sample",
    ("map_layer", "map_token"): "map",
}


class SchemaError(ValueError):
    """A dataset that breaks the schema; names the table, the record's token and the field."""

    def __init__(self, table: str, token: str | None, field: str | None, problem: str):
        self.table, self.token, self.field, self.problem = table, token, field, problem
        where = f"table '{table}'"
        if token is not None:
            where += f", record '{token}'"
        if field is not None:
            where += f", field '{field}'"
        super().__init__(f"{where}: {problem}")


Tables = dict[str, list[dict[str, Any]]]


def read_tables(table_root: str, names: Iterable[str] = ALL_TABLES) -> Tables:
    """Read ``<table_root>/<name>.json`` for each name; a missing or truncated file is a SchemaError."""
    tables: Tables = {}
    for name in names:
        path = os.path.join(table_root, f"{name}.json")
        if not os.path.isfile(path):
            raise SchemaError(name, None, None, f"file {path} is missing")
        try:
            with open(path) as f:
                data = json.load(f)
        except json.JSONDecodeError as e:
            raise SchemaError(name, None, None, f"{path} is not valid JSON (truncated?): {e}") from None
        if not isinstance(data, list):
            raise SchemaError(name, None, None, f"{path} must hold a JSON list of records")
        tables[name] = data
    return tables


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_value(table: str, token: str, field: str, kind: str, v: Any) -> None:
    bad = None
    if kind in (_STR, _TOKEN, _OPT_TOKEN):
        if not isinstance(v, str):
            bad = f"must be a string, got {type(v).__name__}"
        elif kind == _TOKEN and not v:
            bad = "must not be empty"
    elif kind == _INT:
        if not isinstance(v, int) or isinstance(v, bool):
            bad = f"must be an integer, got {v!r}"
    elif kind == _FLOAT:
        if not _is_num(v):
            bad = f"must be a finite number, got {v!r}"
    elif kind == _BOOL:
        if not isinstance(v, bool):
            bad = f"must be true/false, got {v!r}"
    elif kind == _LIST:
        if not isinstance(v, list):
            bad = f"must be a list, got {type(v).__name__}"
    elif kind in ("vec3", "quat"):
        n = 3 if kind == "vec3" else 4
        if not (isinstance(v, list) and len(v) == n and all(_is_num(x) for x in v)):
            bad = f"must be a list of {n} finite numbers, got {v!r}"
        elif kind == "quat" and abs(math.sqrt(sum(x * x for x in v)) - 1.0) > QUAT_TOL:
            bad = f"quaternion must have unit norm, got norm {math.sqrt(sum(x * x for x in v)):.9f}"
    if bad:
        raise SchemaError(table, token, field, bad)


def _rot(q: list[float]) -> list[list[float]]:
    """Rotation matrix of a unit (w, x, y, z) quaternion (plain Python: the check runs on JSON)."""
    w, x, y, z = q
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def _check_upright(table: str, rec: dict, what: str) -> None:
    if _rot(rec["rotation"])[2][2] < _UPRIGHT_MIN:
        raise SchemaError(
            table, rec["token"], "rotation",
            f"{what} is tilted more than 60 degrees: the quaternion is not in (w, x, y, z) order?",
        )


def validate(tables: Tables, root: str | None = None) -> None:
    """Raise :class:`SchemaError` on the first problem; ``root`` also checks that files exist."""
    for name in ALL_TABLES:
        if name not in tables:
            raise SchemaError(name, None, None, "table is missing")

    index: dict[str, dict[str, dict]] = {}
    for name in ALL_TABLES:
        fields = _FIELDS[name]
        index[name] = {}
        for i, rec in enumerate(tables[name]):
            if not isinstance(rec, dict):
                raise SchemaError(name, f"#{i}", None, "record must be a JSON object")
            token = rec.get("token")
            if not isinstance(token, str) or not token:
                raise SchemaError(name, f"#{i}", "token", "missing or empty token")
            for field, kind in fields.items():
                if field not in rec:
                    raise SchemaError(name, token, field, "field is missing")
                _check_value(name, token, field, kind, rec[field])
            if token in index[name]:
                raise SchemaError(name, token, "token", "duplicate token")
            index[name][token] = rec

    for (name, field), target in _REFS.items():
        for rec in tables[name]:
            ref = rec[field]
            if ref == "" and _FIELDS[name][field] == _OPT_TOKEN:
                continue
            if ref not in index[target]:
                raise SchemaError(name, rec["token"], field, f"references unknown {target} '{ref}'")
    for rec in tables["sample_annotation"]:
        for ref in rec["attribute_tokens"]:
            if ref not in index["attribute"]:
                raise SchemaError("sample_annotation", rec["token"], "attribute_tokens", f"unknown attribute '{ref}'")
    for rec in tables["map"]:
        if not rec["log_tokens"]:
            raise SchemaError("map", rec["token"], "log_tokens", "must list at least one log")
        for ref in rec["log_tokens"]:
            if ref not in index["log"]:
                raise SchemaError("map", rec["token"], "log_tokens", f"unknown log '{ref}'")
    mapped_logs = {t for rec in tables["map"] for t in rec["log_tokens"]}
    for rec in tables["log"]:
        if rec["token"] not in mapped_logs:
            raise SchemaError("log", rec["token"], "token", "no map record lists this log")

    _check_orientation(tables, index)
    chains = _check_chains(tables, index)
    channels_of = _check_sensors_per_sample(tables, index)
    _check_motion(tables, index, chains, channels_of)
    if root is not None:
        _check_files(tables, root)


def _check_orientation(tables: Tables, index: dict[str, dict[str, dict]]) -> None:
    for rec in tables["ego_pose"]:
        _check_upright("ego_pose", rec, "the tractor")
    for rec in tables["trailer_pose"]:
        _check_upright("trailer_pose", rec, "the trailer")
    for rec in tables["sample_annotation"]:
        _check_upright("sample_annotation", rec, "the box")
        if any(s <= 0 for s in rec["size"]):
            raise SchemaError("sample_annotation", rec["token"], "size", f"sizes must be positive, got {rec['size']}")
    for rec in tables["calibrated_sensor"]:
        modality = index["sensor"][rec["sensor_token"]]["modality"]
        R = _rot(rec["rotation"])
        if modality == "camera":
            K = rec["camera_intrinsic"]
            if not (len(K) == 3 and all(isinstance(r, list) and len(r) == 3 and all(_is_num(x) for x in r) for r in K)):
                raise SchemaError("calibrated_sensor", rec["token"], "camera_intrinsic", "must be a 3x3 matrix")
            if K[0][0] <= 0 or K[1][1] <= 0 or K[2] != [0, 0, 1]:
                raise SchemaError("calibrated_sensor", rec["token"], "camera_intrinsic", f"not a pinhole matrix: {K}")
            # OpenCV y (down) expressed in the tractor frame: its z component must be negative.
            if R[2][1] > -_UPRIGHT_MIN:
                raise SchemaError(
                    "calibrated_sensor", rec["token"], "rotation",
                    "camera y axis does not point down: not an OpenCV camera, or not (w, x, y, z) order",
                )
        elif R[2][2] < _UPRIGHT_MIN:
            raise SchemaError(
                "calibrated_sensor", rec["token"], "rotation",
                "sensor is tilted more than 60 degrees: the quaternion is not in (w, x, y, z) order?",
            )


def _walk(table: str, index: dict[str, dict], first: str, what: str) -> list[dict]:
    """Follow a ``next`` chain from ``first``, checking that ``prev`` mirrors it."""
    out, prev, token = [], "", first
    seen = set()
    while token:
        if token in seen:
            raise SchemaError(table, token, "next", f"{what} chain loops")
        seen.add(token)
        rec = index[table][token]
        if rec["prev"] != prev:
            raise SchemaError(table, token, "prev", f"expected '{prev}', got '{rec['prev']}'")
        out.append(rec)
        prev, token = token, rec["next"]
    return out


def _check_chains(tables: Tables, index: dict[str, dict[str, dict]]) -> dict[str, list[dict]]:
    in_scene: dict[str, list[dict]] = {}
    for scene in tables["scene"]:
        chain = _walk("sample", index, scene["first_sample_token"], "sample")
        if chain[-1]["token"] != scene["last_sample_token"]:
            raise SchemaError("scene", scene["token"], "last_sample_token", "is not the end of the sample chain")
        if len(chain) != scene["nbr_samples"]:
            raise SchemaError("scene", scene["token"], "nbr_samples",
                              f"says {scene['nbr_samples']}, chain has {len(chain)}")
        for a, b in zip(chain, chain[1:]):
            if b["timestamp"] <= a["timestamp"]:
                raise SchemaError("sample", b["token"], "timestamp", "timestamps must increase along the scene")
        for s in chain:
            if s["scene_token"] != scene["token"]:
                raise SchemaError("sample", s["token"], "scene_token", "is not the scene whose chain holds it")
        in_scene[scene["token"]] = chain
    n_chained = sum(len(c) for c in in_scene.values())
    if n_chained != len(tables["sample"]):
        orphan = next(s for s in tables["sample"]
                      if s["token"] not in {r["token"] for c in in_scene.values() for r in c})
        raise SchemaError("sample", orphan["token"], "prev", "sample is not on its scene's chain")

    for table in ("sample_data", "sample_annotation"):
        for rec in tables[table]:
            if rec["prev"] == "":
                chain = _walk(table, index, rec["token"], table)
                for a, b in zip(chain, chain[1:]):
                    ta = (index["sample"][a["sample_token"]]["timestamp"] if table == "sample_annotation"
                          else a["timestamp"])
                    tb = (index["sample"][b["sample_token"]]["timestamp"] if table == "sample_annotation"
                          else b["timestamp"])
                    if tb <= ta:
                        raise SchemaError(table, b["token"], "timestamp", "timestamps must increase along the chain")
                if table == "sample_data":
                    channels = {_channel(index, r) for r in chain}
                    if len(channels) != 1:
                        raise SchemaError(table, rec["token"], "next", f"chain mixes channels {sorted(channels)}")

    counts: dict[str, int] = defaultdict(int)
    for rec in tables["sample_annotation"]:
        counts[rec["instance_token"]] += 1
    for inst in tables["instance"]:
        chain = _walk("sample_annotation", index, inst["first_annotation_token"], "annotation")
        if chain[-1]["token"] != inst["last_annotation_token"]:
            raise SchemaError("instance", inst["token"], "last_annotation_token", "is not the end of its chain")
        if inst["nbr_annotations"] != counts[inst["token"]] or len(chain) != counts[inst["token"]]:
            raise SchemaError("instance", inst["token"], "nbr_annotations", "does not match its annotations")
    return in_scene


def _channel(index: dict[str, dict[str, dict]], sd: dict) -> str:
    return index["sensor"][index["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]


def export_rig(tables: Tables) -> Rig:
    """The rig preset of an export's sensor table (its camera channels); SchemaError when none matches."""
    cams = [r["channel"] for r in tables["sensor"] if r.get("channel") != LIDAR_CHANNEL]
    try:
        return rig_of_cameras(cams)
    except ValueError as e:
        raise SchemaError("sensor", None, "channel", str(e)) from None


def _check_sensors_per_sample(tables: Tables, index: dict[str, dict[str, dict]]) -> dict[str, dict[str, dict]]:
    layout = export_rig(tables)
    channels_of: dict[str, dict[str, dict]] = defaultdict(dict)
    cs_users: dict[str, int] = defaultdict(int)
    for sd in tables["sample_data"]:
        cs_users[sd["calibrated_sensor_token"]] += 1
        if not sd["is_key_frame"]:
            continue
        ch = _channel(index, sd)
        if ch in channels_of[sd["sample_token"]]:
            raise SchemaError("sample_data", sd["token"], "sample_token", f"second key frame of {ch} in one sample")
        channels_of[sd["sample_token"]][ch] = sd
        sample_ts = index["sample"][sd["sample_token"]]["timestamp"]
        if sd["timestamp"] != sample_ts:
            raise SchemaError("sample_data", sd["token"], "timestamp",
                              f"key frame at {sd['timestamp']}, sample at {sample_ts}")
        if index["ego_pose"][sd["ego_pose_token"]]["timestamp"] != sd["timestamp"]:
            raise SchemaError("sample_data", sd["token"], "ego_pose_token", "ego pose is from another instant")
    for s in tables["sample"]:
        missing = [c for c in layout.channels if c not in channels_of[s["token"]]]
        if missing:
            raise SchemaError("sample", s["token"], "data", f"no key frame for {missing}")
        for ch in layout.trailer_channels:
            sd = channels_of[s["token"]][ch]
            if cs_users[sd["calibrated_sensor_token"]] != 1:
                raise SchemaError(
                    "sample_data", sd["token"], "calibrated_sensor_token",
                    f"{ch} shares its calibrated_sensor with other frames: trailer extrinsics must be per frame",
                )
    return channels_of


def _yaw(q: list[float]) -> float:
    R = _rot(q)
    return math.atan2(R[1][0], R[0][0])


def _check_motion(tables: Tables, index: dict[str, dict[str, dict]], chains: dict[str, list[dict]],
                  channels_of: dict[str, dict[str, dict]]) -> None:
    """Headings against motion: what catches a scalar-last yaw quaternion that still looks upright.

    A pure-yaw (w, 0, 0, z) read in the wrong order is a 180-degree turn about a near-vertical axis:
    still upright, but the tractor then drives backwards, and the trailer's heading no longer
    matches the tractor's minus the recorded articulation. (The simulated trucks never reverse.)
    """
    trailer_of = {r["sample_token"]: r for r in tables["trailer_pose"]}
    for chain in chains.values():
        egos = [index["ego_pose"][channels_of[s["token"]]["LIDAR_TOP"]["ego_pose_token"]] for s in chain]
        for a, b in zip(egos, egos[1:]):
            d = [b["translation"][i] - a["translation"][i] for i in range(3)]
            if math.hypot(d[0], d[1]) < _MIN_MOVE:
                continue
            R = _rot(a["rotation"])
            forward = sum(R[i][0] * d[i] for i in range(3))
            if forward <= 0:
                raise SchemaError(
                    "ego_pose", a["token"], "rotation",
                    "the tractor moves backwards relative to its heading: quaternion not in (w, x, y, z) order?",
                )
        for s, ego in zip(chain, egos):
            tp = trailer_of.get(s["token"])
            if tp is None:
                raise SchemaError("trailer_pose", None, "sample_token", f"no record for sample '{s['token']}'")
            expect = _yaw(ego["rotation"]) - _yaw(tp["rotation"])
            err = (expect - tp["articulation"] + math.pi) % (2 * math.pi) - math.pi
            if abs(err) > _ARTICULATION_TOL:
                raise SchemaError(
                    "trailer_pose", tp["token"], "rotation",
                    f"tractor yaw minus trailer yaw differs from the articulation by {err:.3g} rad",
                )


INCOMPLETE_MARKER = ".incomplete"
"""A file in an export's root while it is being written (or after a writer died): not readable."""
PCD_POINT_BYTES = 5 * 4  # float32 x, y, z, intensity, ring


def _check_files(tables: Tables, root: str) -> None:
    scene_of_sample = {}
    scene_name = {r["token"]: r["name"] for r in tables["scene"]}
    for r in tables["sample"]:
        scene_of_sample[r["token"]] = scene_name.get(r["scene_token"], "?")
    for table in ("sample_data", "map", "map_layer"):
        for rec in tables[table]:
            path = os.path.join(root, rec["filename"])
            where = f"scene {scene_of_sample.get(rec.get('sample_token'), '?')}: " if table == "sample_data" else ""
            if not os.path.isfile(path):
                raise SchemaError(table, rec["token"], "filename", f"{where}file {path} does not exist")
            if table == "sample_data":
                problem = _file_problem(path, rec.get("fileformat"))
                if problem:
                    raise SchemaError(table, rec["token"], "filename", f"{where}file {path} {problem}")


def _file_problem(path: str, fileformat: str | None) -> str | None:
    """Why a sensor file is unreadable, from its size and JPEG markers alone (cheap), or None."""
    size = os.path.getsize(path)
    if fileformat == "pcd":
        if size % PCD_POINT_BYTES:
            return f"has {size} bytes, not a whole number of {PCD_POINT_BYTES}-byte points (truncated?)"
    elif fileformat == "jpg":
        with open(path, "rb") as f:
            head = f.read(2)
            f.seek(max(size - 2, 0))
            tail = f.read(2)
        if head != b"\xff\xd8":
            return "is not a JPEG (no start-of-image marker)"
        if tail != b"\xff\xd9":
            return "is a truncated JPEG (no end-of-image marker)"
    return None
