"""Fault scenarios as seeded transforms of an export (articulated_sim.faults)."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from PIL import Image
from world_helpers import tree_digests

from articulated_sim import faults
from articulated_sim.nuscenes import synthetic
from dcap_jax.baselines import fusion
from dcap_jax.stt4at import reader

NUM_SCENES, NUM_FRAMES = 5, 12


@pytest.fixture(scope="module")
def export_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("bench"))
    synthetic.write_synthetic_dataset(root, num_scenes=NUM_SCENES, num_frames=NUM_FRAMES)
    return root


def _gnss(root: str) -> dict[tuple[str, str], dict]:
    return {(r["sample_token"], r["unit"]): r for r in reader.load_tables(root, check=False)["gnss_imu"]}


def _scene_tokens(root: str) -> dict[str, list[str]]:
    return faults._scene_samples(reader.load_tables(root, check=False))


def test_deterministic_by_seed_and_source_untouched(export_root, tmp_path):
    before = tree_digests(export_root)
    a = faults.apply_fault(export_root, str(tmp_path / "a"), "gnss_outage_one", seed=4, split="all")
    b = faults.apply_fault(export_root, str(tmp_path / "b"), "gnss_outage_one", seed=4, split="all")
    c = faults.apply_fault(export_root, str(tmp_path / "c"), "gnss_outage_one", seed=5, split="all")
    assert tree_digests(export_root) == before
    da, db = tree_digests(str(tmp_path / "a")), tree_digests(str(tmp_path / "b"))
    assert da == db and a == b
    assert a["scenes"] != c["scenes"]
    assert not os.path.exists(str(tmp_path / "a") + ".tmp")
    with pytest.raises(ValueError, match="exists"):
        faults.apply_fault(export_root, str(tmp_path / "a"), "gnss_outage_one", seed=4)
    with pytest.raises(ValueError, match="unknown fault scenario"):
        faults.apply_fault(export_root, str(tmp_path / "d"), "tunnel")
    reader.load_tables(str(tmp_path / "a"))  # the faulted copy still passes the schema check


def test_outage_only_in_its_window_and_split(export_root, tmp_path):
    out = str(tmp_path / "out")
    manifest = faults.apply_fault(export_root, out, "gnss_outage_both", seed=0, split="val")
    val = reader.read_splits(export_root)["stt4at_val"]
    assert sorted(manifest["scenes"]) == sorted(val)
    clean, faulted, toks = _gnss(export_root), _gnss(out), _scene_tokens(export_root)
    for scene, samples in toks.items():
        plan = manifest["scenes"].get(scene)
        for f, tok in enumerate(samples):
            for unit in faults.GNSS_UNITS:
                rec = faulted[(tok, unit)]
                out_now = plan is not None and plan["frames"][0] <= f < plan["frames"][1]
                if out_now:
                    assert all(math.isnan(p) for p in rec["position"]) and math.isnan(rec["heading"])
                else:
                    assert rec == clean[(tok, unit)]
    for plan in manifest["scenes"].values():
        a, b = plan["frames"]
        assert a < NUM_FRAMES // 2 and b == NUM_FRAMES  # 10-30 s outlasts the 1.2 s clip


def test_multipath_and_odometry_scale(export_root, tmp_path):
    mp = faults.apply_fault(export_root, str(tmp_path / "mp"), "multipath", seed=1, split="all")
    clean, faulted, toks = _gnss(export_root), _gnss(str(tmp_path / "mp")), _scene_tokens(export_root)
    for scene, plan in mp["scenes"].items():
        (unit,), (a, b) = plan["units"], plan["frames"]
        assert a >= faults.MULTIPATH_EARLIEST and 2.0 <= np.linalg.norm(plan["offset"]) <= 5.0
        for f, tok in enumerate(toks[scene]):
            d = np.subtract(faulted[(tok, unit)]["position"], clean[(tok, unit)]["position"])
            np.testing.assert_allclose(d, plan["offset"] if a <= f < b else 0.0, atol=1e-9)
    # A CAN bus on one scene (its lead-in included) is scaled with the wheel speed; the source's stays.
    bus = os.path.join(export_root, "can_bus", "scene-0001_vehicle_monitor.json")
    os.makedirs(os.path.dirname(bus), exist_ok=True)
    with open(bus, "w") as f:
        json.dump([{"utime": 1, "vehicle_speed": 18.0, "yaw_rate": 1.0}, {"utime": 2, "vehicle_speed": 36.0,
                                                                           "yaw_rate": 2.0}], f)
    try:
        od = faults.apply_fault(export_root, str(tmp_path / "od"), "odometry_scale", seed=1, split="all")
        assert reader.can_bus_odometry(export_root, "scene-0001")["speed"].tolist() == [5.0, 10.0]
    finally:  # the module's export stays as the other tests expect it
        os.unlink(bus)
        os.rmdir(os.path.dirname(bus))
    scaled = reader.can_bus_odometry(str(tmp_path / "od"), "scene-0001")
    np.testing.assert_allclose(scaled["speed"], [5.0 * od["scenes"]["scene-0001"]["scale"],
                                                 10.0 * od["scenes"]["scene-0001"]["scale"]])
    np.testing.assert_allclose(scaled["yaw_rate"], np.radians([1.0, 2.0]))
    faulted = _gnss(str(tmp_path / "od"))
    index = reader.load_frame_index(export_root, check=False)
    for si, scene in enumerate(index.scene_names):
        rows = np.flatnonzero(index.scene_index == si)
        dt = np.median(np.diff(index.timestamp[rows])) * 1e-6
        ego_speed = index.prev_ego_motion[rows, 0] / dt
        ego_speed[0] = ego_speed[1]
        wheel = np.array([faulted[(tok, "tractor")]["wheel_speed"] for tok in toks[scene]])
        scale = od["scenes"][scene]["scale"]
        assert 0.03 <= abs(scale - 1.0) <= 0.08
        np.testing.assert_allclose(wheel, scale * ego_speed, rtol=1e-6)


def _bytes(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def _grey(path: str) -> np.ndarray:
    return np.asarray(Image.open(path).convert("L"), np.float32)


def test_camera_faults_are_written_and_detected(export_root, tmp_path):
    index = reader.load_frame_index(export_root, check=False)
    cams = list(reader.CAMERA_CHANNELS)
    for scenario in ("camera_drop", "camera_blackout", "camera_frozen"):
        out = str(tmp_path / scenario)
        manifest = faults.apply_fault(export_root, out, scenario, seed=2, split="all")
        for si, scene in enumerate(index.scene_names):
            plan = manifest["scenes"][scene]
            rows = np.flatnonzero(index.scene_index == si)
            paths = [[os.path.join(out, os.path.relpath(p, export_root)) for p in index.image_paths[r]] for r in rows]
            grey = np.stack([[_grey(p) for p in frame] for frame in paths])
            health = fusion.camera_health(grey, speed=np.full(len(rows), 5.0))
            a, b = plan["frames"]
            c = cams.index(plan["camera"])
            expect = np.zeros((len(rows), len(cams)), bool)
            # A frozen camera shows its onset frame first: the repeats start one frame later.
            expect[a + (scenario == "camera_frozen"):b, c] = True
            np.testing.assert_array_equal(~np.asarray(health["ok"]), expect, err_msg=f"{scenario} {scene}")
            if scenario == "camera_frozen":
                onset = _bytes(paths[a][c])
                assert all(_bytes(paths[f][c]) == onset for f in range(a, b))
        if scenario == "camera_drop":
            with open(os.path.join(out, reader.find_version(out), "sample_data.json")) as f:
                sd = json.load(f)
            dropped = [r for r in sd if r.get("fault") == "dropped"]
            assert len(dropped) == NUM_SCENES * NUM_FRAMES
            assert all(_grey(os.path.join(out, r["filename"])).max() == 0 for r in dropped[:3])
    # The clean export raises no alarm.
    grey = np.stack([[_grey(p) for p in frame] for frame in index.image_paths[:NUM_FRAMES]])
    assert bool(np.all(fusion.camera_health(grey, speed=np.full(NUM_FRAMES, 5.0))["ok"]))
