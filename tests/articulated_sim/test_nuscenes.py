"""The nuScenes-format export, checked with the official nuscenes-devkit and our schema check."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from articulated_sim.nuscenes import export, synthetic
from dcap_jax.stt4at import reader, schema
from dcap_jax.stt4at import rig as stt4at_rig

nuscenes = pytest.importorskip("nuscenes", reason="nuscenes-devkit is installed by the Makefile's venv bootstrap")
from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.data_classes import LidarPointCloud  # noqa: E402
from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box  # noqa: E402

VERSION = "v1.0-mini"
NUM_SCENES = 5
NUM_FRAMES = 7
T_TRACTOR_LIDAR = synthetic.T_TRACTOR_LIDAR


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("nusc"))
    truth = synthetic.write_synthetic_dataset(root, num_scenes=NUM_SCENES, num_frames=NUM_FRAMES, version=VERSION)
    return root, truth


@pytest.fixture(scope="module")
def nusc(exported):
    return NuScenes(VERSION, exported[0], verbose=False)


def _sample_of(nusc, scene_name: str) -> list[dict]:
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    out, tok = [], scene["first_sample_token"]
    while tok:
        out.append(nusc.get("sample", tok))
        tok = out[-1]["next"]
    return out


def test_devkit_loads_all_tables(nusc, exported):
    for name in schema.NUSCENES_TABLES:
        assert len(getattr(nusc, name)) > 0, name
    assert len(nusc.scene) == NUM_SCENES
    assert len(nusc.sample) == NUM_SCENES * NUM_FRAMES
    for sample in nusc.sample:
        assert set(sample["data"]) == set(stt4at_rig.CHANNELS)


def test_trailer_camera_boxes_match_ground_truth(nusc, exported):
    """get_sample_data in every trailer camera returns the simulator's boxes in that camera to 1e-6 m."""
    _, truth = exported
    checked = 0
    for name, (traj, rig, agents) in truth.items():
        for f, sample in enumerate(_sample_of(nusc, name)):
            for c in (3, 4, 5):
                ch = stt4at_rig.CHANNELS[c]
                _, boxes, K = nusc.get_sample_data(sample["data"][ch], box_vis_level=BoxVisibility.NONE)
                np.testing.assert_allclose(K, rig.K[c], atol=1e-12)
                T_cam_world = np.linalg.inv(traj.T_world_cam[f, c])
                present = np.flatnonzero(agents.present[f])
                assert len(boxes) == len(present)
                by_name = {b.name: b for b in boxes}
                for a in present:
                    box = by_name[agents.category[a]]
                    gt = T_cam_world @ agents.T_world_box[f, a]
                    np.testing.assert_allclose(box.center, gt[:3, 3], atol=1e-6)
                    np.testing.assert_allclose(box.rotation_matrix, gt[:3, :3], atol=1e-9)
                    np.testing.assert_allclose(box.wlh, agents.size[a], atol=1e-12)
                    checked += 1
    assert checked == sum(3 * int(a.present.sum()) for _, _, a in truth.values())


def test_each_trailer_frame_has_its_own_calibration(nusc, exported):
    _, truth = exported
    traj, _, _ = truth["scene-0002"]
    samples = _sample_of(nusc, "scene-0002")
    for c, ch in enumerate(stt4at_rig.CHANNELS[:6]):
        tokens = [nusc.get("sample_data", s["data"][ch])["calibrated_sensor_token"] for s in samples]
        assert len(set(tokens)) == (len(samples) if c >= 3 else 1), ch
    # The recorded extrinsics follow the articulation: the rear camera's tractor-frame pose changes.
    t0 = nusc.get("calibrated_sensor",
                  nusc.get("sample_data", samples[0]["data"]["CAM_BACK"])["calibrated_sensor_token"])
    t1 = nusc.get("calibrated_sensor",
                  nusc.get("sample_data", samples[-1]["data"]["CAM_BACK"])["calibrated_sensor_token"])
    assert abs(traj.articulation[-1]) > 0.01
    assert np.linalg.norm(np.subtract(t0["translation"], t1["translation"])) > 0.05


def test_num_lidar_pts_matches_devkit_points_in_box(nusc):
    for sample in nusc.sample[::3]:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pc = LidarPointCloud.from_file(os.path.join(nusc.dataroot, sd["filename"]))
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        from pyquaternion import Quaternion

        pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
        pc.translate(np.array(cs["translation"]))
        pc.rotate(Quaternion(pose["rotation"]).rotation_matrix)
        pc.translate(np.array(pose["translation"]))
        for ann_tok in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            inside = points_in_box(nusc.get_box(ann_tok), pc.points[:3]).sum()
            assert ann["num_lidar_pts"] > 0
            # float32 storage of the points can move one sitting exactly on a face.
            assert abs(int(inside) - ann["num_lidar_pts"]) <= 1, (ann_tok, inside, ann["num_lidar_pts"])


def test_headless_renderers_draw(nusc, tmp_path):
    """The devkit's headless renderers draw our samples.

    Not ``render_sample``: with numpy >= 2.4 the devkit's map underlay of LIDAR_TOP calls ``int()``
    on a 1-element array and raises, whatever the dataset (``underlay_map=False`` avoids it).
    """
    import matplotlib.pyplot as plt

    sample = nusc.sample[3]
    calls = {
        ch: (lambda p, ch=ch: nusc.render_sample_data(sample["data"][ch], out_path=p, verbose=False))
        for ch in stt4at_rig.CHANNELS[:6]
    }
    calls["lidar"] = lambda p: nusc.render_sample_data(sample["data"]["LIDAR_TOP"], underlay_map=False, out_path=p,
                                                       verbose=False)
    calls["annotation"] = lambda p: nusc.render_annotation(sample["anns"][0], out_path=p)
    calls["pointcloud"] = lambda p: nusc.render_pointcloud_in_image(sample["token"], camera_channel="CAM_BACK",
                                                                    out_path=p, verbose=False)
    calls["map"] = lambda p: nusc.render_egoposes_on_map(log_location="Synthetic", out_path=p)
    for name, call in calls.items():
        path = str(tmp_path / f"{name}.png")
        call(path)
        plt.close("all")
        assert os.path.getsize(path) > 5000, name


def test_detection_eval_scores_ground_truth_as_perfect(nusc, exported, tmp_path):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from nuscenes.eval.detection.utils import category_to_detection_name

    root, _ = exported
    split = stt4at_rig.SPLIT_KEYS["val"]
    scenes = set(reader.read_splits(root)[split])
    results = {}
    for sample in nusc.sample:
        if nusc.get("scene", sample["scene_token"])["name"] not in scenes:
            continue
        boxes = []
        for tok in sample["anns"]:
            ann = nusc.get("sample_annotation", tok)
            boxes.append({
                "sample_token": sample["token"], "translation": ann["translation"], "size": ann["size"],
                "rotation": ann["rotation"], "velocity": list(nusc.box_velocity(tok)[:2]),
                "detection_name": category_to_detection_name(ann["category_name"]), "detection_score": 0.9,
                "attribute_name": nusc.get("attribute", ann["attribute_tokens"][0])["name"],
            })
        results[sample["token"]] = boxes
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"meta": {"use_camera": True, "use_lidar": False, "use_radar": False,
                                         "use_map": False, "use_external": False}, "results": results}))
    ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), eval_set=split,
                       output_dir=str(tmp_path / "eval"), verbose=False)
    metrics, _ = ev.evaluate()
    aps = metrics.mean_dist_aps
    for cls in ("car", "truck", "pedestrian"):
        assert aps[cls] > 0.99, (cls, aps)
        assert metrics.get_label_tp(cls, "trans_err") < 1e-6
        assert metrics.get_label_tp(cls, "orient_err") < 1e-6


def test_splits_are_8_to_2_at_sequence_level(exported):
    root, truth = exported
    splits = reader.read_splits(root)
    train, val = splits[stt4at_rig.SPLIT_KEYS["train"]], splits[stt4at_rig.SPLIT_KEYS["val"]]
    assert not set(train) & set(val)
    assert sorted(train + val) == sorted(truth)
    assert len(val) == 1 and len(train) == 4
    # One town ("Synthetic") and none held out: the test split is there, empty.
    assert export.make_splits(list(truth), 0) | {stt4at_rig.SPLIT_KEYS["test"]: []} == splits
    big = export.make_splits([f"s{i}" for i in range(87)], seed=3)
    assert len(big[stt4at_rig.SPLIT_KEYS["val"]]) == 17
    assert big != export.make_splits([f"s{i}" for i in range(87)], seed=4)


def test_test_split_is_whole_held_out_towns():
    keys = stt4at_rig.SPLIT_KEYS
    town_names = [f"Town{k:02d}" for k in range(8)]
    town_of = {f"scene-{i:04d}": town_names[i % 8] for i in range(87)}
    held = export.pick_test_towns(list(town_of.values()), 2, seed=5)
    assert len(held) == 2 and set(held) <= set(town_names)
    assert held == export.pick_test_towns(list(town_of.values()), 2, seed=5)
    assert any(export.pick_test_towns(town_names, 2, seed=k) != held for k in range(6, 10))
    splits = export.make_benchmark_splits(town_of, held, seed=5)
    train, val, test = (splits[keys[k]] for k in ("train", "val", "test"))
    assert sorted(train + val + test) == sorted(town_of) and len(set(train + val + test)) == 87
    assert {town_of[n] for n in test} == set(held)
    assert not {town_of[n] for n in train + val} & set(held)
    # The rest is the paper's 8:2 sequence split.
    assert splits[keys["val"]] == export.make_splits(train + val, 5)[keys["val"]]
    assert len(val) == round(0.2 * (len(train) + len(val)))
    # Stratified: every stratum of two or more non-test scenes is in train and in val.
    strata = {n: ("turn" if i % 3 else "straight") for i, n in enumerate(sorted(town_of))}
    st = export.make_benchmark_splits(town_of, held, seed=5, strata=strata)
    assert st[keys["test"]] == test
    assert {strata[n] for n in st[keys["val"]]} == {strata[n] for n in st[keys["train"]]} == {"turn", "straight"}
    with pytest.raises(ValueError, match="hold out"):
        export.pick_test_towns(["Town01", "Town02"], 2, seed=0)
    with pytest.raises(ValueError, match="nothing left"):
        export.make_benchmark_splits({"a": "Town01"}, ("Town01",), seed=0)


def test_incomplete_export_is_never_read(tmp_path):
    from dcap_jax import data
    from dcap_jax.perception import inject

    root = str(tmp_path / "half")
    synthetic.write_synthetic_dataset(root, num_scenes=2, num_frames=3, version=VERSION)
    assert len(reader.load_frame_index(root)) == 6
    # A generator resuming (or killed while) writing a scene: the old tables are not the export.
    export.mark_incomplete(root)
    for read in (lambda: reader.load_frame_index(root), lambda: data.make_source(root, "train", (16, 32)),
                 lambda: inject.load_view(root, "all", VERSION)):
        with pytest.raises(ValueError, match="incomplete export"):
            read()
    export.finalize(root, VERSION, split_seed=0, manifest={"maneuvers": list(synthetic.MANEUVER_NAMES)})
    assert len(reader.load_frame_index(root)) == 6


def test_truncated_jpeg_and_lidar_files_name_the_file_and_scene(exported, tmp_path):
    root, _ = exported
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    sd = json.loads((broken / VERSION / "sample_data.json").read_text())
    for fmt, ext in (("jpg", ".jpg"), ("pcd", ".pcd.bin")):
        rec = next(r for r in sd if r["fileformat"] == fmt and "scene-0002" in r["filename"])
        path = broken / rec["filename"]
        good = path.read_bytes()
        path.write_bytes(good[: len(good) // 2 + 1])
        with pytest.raises(schema.SchemaError, match="truncated") as err:
            reader.load_tables(str(broken), VERSION)
        assert "scene scene-0002" in str(err.value) and str(path) in str(err.value), str(err.value)
        path.write_bytes(good)
    reader.load_tables(str(broken), VERSION)


def test_truncated_scene_table_names_the_file_and_scene(tmp_path):
    root = str(tmp_path / "cut")
    synthetic.write_synthetic_dataset(root, num_scenes=2, num_frames=3, version=VERSION)
    path = os.path.join(root, "samples", "scene-0001", "tables.json")
    text = open(path).read()
    with open(path, "w") as f:
        f.write(text[: len(text) // 2])
    with pytest.raises(ValueError, match=f"scene scene-0001: {path} is not valid JSON"):
        export.finalize(root, VERSION, split_seed=0)


def test_schema_check_passes_on_export_and_reader_agrees(exported):
    root, truth = exported
    tables = reader.load_tables(root)
    schema.validate(tables, root=root)
    fi = reader.load_frame_index(root)
    assert len(fi) == NUM_SCENES * NUM_FRAMES
    traj, _, _ = truth["scene-0003"]
    rows = fi.frames_of(["scene-0003"])
    np.testing.assert_allclose(fi.T_front_rear[rows], traj.T_front_rear, atol=1e-9)
    np.testing.assert_allclose(fi.articulation[rows], traj.articulation, atol=1e-12)


def _first(tables, table, pred=lambda r: True):
    return next(r for r in tables[table] if pred(r))


def _swap_to_xyzw(t):
    rec = _first(t, "ego_pose")
    w, x, y, z = rec["rotation"]
    rec["rotation"] = [x, y, z, w]
    return "ego_pose", rec["token"], "rotation"


def _unnormalized(t):
    rec = _first(t, "sample_annotation")
    rec["rotation"] = [2 * v for v in rec["rotation"]]
    return "sample_annotation", rec["token"], "rotation"


def _dangling(t):
    rec = _first(t, "sample_data")
    rec["ego_pose_token"] = "0" * 32
    return "sample_data", rec["token"], "ego_pose_token"


def _shared_trailer_calibration(t):
    back = [r for r in t["sample_data"] if "CAM_BACK_LEFT" in r["filename"]]
    back[1]["calibrated_sensor_token"] = back[0]["calibrated_sensor_token"]
    return "sample_data", back[0]["token"], "calibrated_sensor_token"


def _time_goes_back(t):
    scene = t["scene"][0]
    first = _first(t, "sample", lambda r: r["token"] == scene["first_sample_token"])
    second = _first(t, "sample", lambda r: r["token"] == first["next"])
    second["timestamp"] = first["timestamp"] - 1
    return "sample", second["token"], "timestamp"


def _missing_field(t):
    rec = _first(t, "calibrated_sensor")
    del rec["camera_intrinsic"]
    return "calibrated_sensor", rec["token"], "camera_intrinsic"


def _camera_upside_down(t):
    rec = _first(t, "calibrated_sensor", lambda r: r["camera_intrinsic"])
    w, x, y, z = rec["rotation"]
    rec["rotation"] = [-z, y, -x, w]  # q * (0, 0, 0, 1): the camera rolled 180 degrees about its optical axis
    return "calibrated_sensor", rec["token"], "rotation"


@pytest.mark.parametrize(
    "corrupt",
    [_swap_to_xyzw, _unnormalized, _dangling, _shared_trailer_calibration, _time_goes_back, _missing_field,
     _camera_upside_down],
)
def test_schema_check_names_table_record_and_field(exported, corrupt):
    root, _ = exported
    tables = copy.deepcopy(reader.load_tables(root, check=False))
    table, tok, field = corrupt(tables)
    with pytest.raises(schema.SchemaError) as err:
        schema.validate(tables)
    assert (err.value.table, err.value.token, err.value.field) == (table, tok, field), str(err.value)
    assert table in str(err.value) and tok in str(err.value) and field in str(err.value)


def test_truncated_or_missing_files_are_named(exported, tmp_path):
    root, _ = exported
    broken = tmp_path / "broken"
    shutil.copytree(os.path.join(root, VERSION), broken / VERSION)
    os.symlink(os.path.join(root, "samples"), broken / "samples")
    os.symlink(os.path.join(root, "maps"), broken / "maps")
    path = broken / VERSION / "sample_annotation.json"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(schema.SchemaError, match="sample_annotation"):
        reader.load_tables(str(broken), VERSION)
    path.write_text(text)
    sd = json.loads((broken / VERSION / "sample_data.json").read_text())
    sd[4]["filename"] = sd[4]["filename"].replace(".jpg", "_gone.jpg")
    (broken / VERSION / "sample_data.json").write_text(json.dumps(sd))
    with pytest.raises(schema.SchemaError, match=f"table 'sample_data', record '{sd[4]['token']}', field 'filename'"):
        reader.load_tables(str(broken), VERSION)
    (broken / VERSION / "maneuver.json").unlink()
    with pytest.raises(schema.SchemaError, match="maneuver"):
        reader.load_tables(str(broken), VERSION)


def _tree_digest(folder: str) -> str:
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in sorted(os.walk(folder)):
        dirnames.sort()
        for fn in sorted(filenames):
            h.update(os.path.relpath(os.path.join(dirpath, fn), folder).encode())
            with open(os.path.join(dirpath, fn), "rb") as f:
                h.update(f.read())
    return h.hexdigest()


def test_export_is_deterministic_and_resumes(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    synthetic.write_synthetic_dataset(a, num_scenes=2, num_frames=3, version=VERSION)
    # b: a crash left a half-written scene folder behind; it must not count, and a rerun heals it.
    os.makedirs(os.path.join(b, "samples", ".scene-0001.tmp", "CAM_FRONT"))
    open(os.path.join(b, "samples", ".scene-0001.tmp", "CAM_FRONT", "junk.jpg"), "w").close()
    assert export.complete_scenes(b) == []
    synthetic.write_synthetic_dataset(b, num_scenes=2, num_frames=3, version=VERSION)
    assert export.complete_scenes(b) == ["scene-0000", "scene-0001"]
    assert not os.path.exists(os.path.join(b, "samples", ".scene-0001.tmp"))
    assert _tree_digest(a) == _tree_digest(b)


def test_bad_scene_input_is_rejected_before_writing(tmp_path):
    traj, rig = synthetic.synthetic_trajectory(num_frames=3)
    kwargs = dict(name="scene-0000", index=0, town="Synthetic", trailer_type="dry_van", traj=traj, rig=rig,
                  images=synthetic.synthetic_images(3, rig.width, rig.height)[:2],
                  lidar=[np.zeros((0, 4))] * 3, T_tractor_lidar=T_TRACTOR_LIDAR, gnss={},
                  maneuver_names=synthetic.MANEUVER_NAMES)
    with pytest.raises(ValueError, match="images"):
        export.write_scene(str(tmp_path), export.scene_from_trajectory(**kwargs))
    kwargs["images"] = synthetic.synthetic_images(3, rig.width, rig.height)
    agents = synthetic.synthetic_agents(traj)
    kwargs["agents"] = export.AgentTracks(category=("car", "truck", "pedestrian"), size=agents.size,
                                          T_world_box=agents.T_world_box, present=agents.present)
    with pytest.raises(ValueError, match="nuScenes category"):
        export.write_scene(str(tmp_path), export.scene_from_trajectory(**kwargs))
    assert export.complete_scenes(str(tmp_path)) == []


def test_can_bus_lead_in_is_written_in_the_devkits_layout(tmp_path):
    """The CAN bus: the devkit's CAN bus API reads both messages in its units, the reader gets the
    odometry back (lead-in records before the scene's first sample), and a malformed one is
    refused before anything is written."""
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    from dcap_jax.stt4at import reader

    traj, rig = synthetic.synthetic_trajectory(num_frames=3)
    rng = np.random.default_rng(0)
    t = np.concatenate([[-0.2, -0.1], np.asarray(traj.time, np.float64)])
    can = {"time": t, "wheel_speed": rng.uniform(4, 6, 5), "gyro": rng.normal(0, 0.1, (5, 3)),
           "accel": rng.normal(0, 1, (5, 3))}
    kwargs = dict(name="scene-0002", index=2, town="Synthetic", trailer_type="dry_van", traj=traj, rig=rig,
                  images=synthetic.synthetic_images(3, rig.width, rig.height), lidar=[np.zeros((0, 4))] * 3,
                  T_tractor_lidar=T_TRACTOR_LIDAR, gnss={}, maneuver_names=synthetic.MANEUVER_NAMES)
    root = str(tmp_path / "out")
    for bad, match in (({**can, "gyro": can["gyro"][:, :2]}, "can_bus gyro"),
                       ({**can, "time": t[:4]}, "can_bus wheel_speed"),
                       ({**can, "time": t - 0.05}, "every frame of the clip"),
                       ({k: v for k, v in can.items() if k != "accel"}, "can_bus needs")):
        with pytest.raises(ValueError, match=match):
            export.write_scene(root, export.scene_from_trajectory(**kwargs, can_bus=bad))
    assert not os.path.exists(os.path.join(root, "can_bus"))
    export.write_scene(root, export.scene_from_trajectory(**kwargs, can_bus=can))

    bus = NuScenesCanBus(dataroot=root)
    vm = bus.get_messages("scene-0002", "vehicle_monitor")
    imu = bus.get_messages("scene-0002", "ms_imu")
    assert len(vm) == len(imu) == 5
    np.testing.assert_allclose([m["vehicle_speed"] for m in vm], can["wheel_speed"] * 3.6)
    np.testing.assert_allclose([m["yaw_rate"] for m in vm], np.degrees(can["gyro"][:, 2]))
    np.testing.assert_allclose([m["rotation_rate"] for m in imu], can["gyro"])
    np.testing.assert_allclose([m["linear_accel"] for m in imu], can["accel"])
    ts = export.scene_timestamps(2, np.asarray(traj.time))
    assert [m["utime"] for m in vm][2:] == ts.tolist() and vm[1]["utime"] == ts[0] - 100_000
    got = reader.can_bus_odometry(root, "scene-0002")
    np.testing.assert_allclose(got["speed"], can["wheel_speed"])
    np.testing.assert_allclose(got["yaw_rate"], can["gyro"][:, 2])
    assert reader.can_bus_odometry(root, "scene-0001") is None
    with open(os.path.join(root, "can_bus", "scene-0002_vehicle_monitor.json"), "w") as f:
        f.write('[{"utime": 1}]')
    with pytest.raises(ValueError, match="scene-0002_vehicle_monitor.json.*vehicle_speed"):
        reader.can_bus_odometry(root, "scene-0002")
