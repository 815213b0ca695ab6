"""The Grain pipeline reads the exported benchmark from disk and keeps the sample contract."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from articulated_sim.nuscenes import synthetic
from dcap_jax import data
from dcap_jax.stt4at import schema

NUM_SCENES, NUM_FRAMES = 5, 6
SIZE = (12, 16)  # model resolution (H, W); stored images are 24 x 32


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("bench"))
    truth = synthetic.write_synthetic_dataset(root, num_scenes=NUM_SCENES, num_frames=NUM_FRAMES)
    return root, truth


@pytest.fixture(scope="module")
def train(exported):
    return data.make_source(exported[0], "train", SIZE)


def _ego_motion_np(T_prev: np.ndarray, T_cur: np.ndarray) -> np.ndarray:
    T = np.linalg.inv(T_prev) @ T_cur
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def test_sample_contract_shapes_and_dtypes(train):
    s = train[0]
    H, W = SIZE
    expect = {
        "images": ((3, 6, H, W, 3), np.uint8), "intrinsics": ((6, 3, 3), np.float32),
        "T_tractor_cam": ((3, 6, 4, 4), np.float32), "ego_motion": ((3, 3), np.float32),
        "history_valid": ((3,), np.bool_), "T_front_rear": ((3, 4, 4), np.float32),
        "articulation": ((3,), np.float32), "maneuver": ((), np.int32), "scene_index": ((), np.int32),
        "frame_index": ((), np.int32),
    }
    assert set(s) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert s[k].shape == shape and s[k].dtype == dtype, (k, s[k].shape, s[k].dtype)


def test_queue_follows_the_scene_and_falls_back_to_the_current_frame(train, exported):
    _, truth = exported
    seen = set()
    for i in range(len(train)):
        s = train[i]
        f = int(s["frame_index"])
        name = train.scene_names[int(s["scene_index"])]
        traj, rig, _ = truth[name]
        seen.add(f)
        expect_valid = np.array([f >= 2, f >= 1, True])
        np.testing.assert_array_equal(s["history_valid"], expect_valid)
        frames = np.where(expect_valid, f - np.array([2, 1, 0]), f)
        # The flat test images encode the camera in red and the frame in blue (JPEG: a few levels off).
        blue = s["images"][..., 2].mean(axis=(2, 3))
        red = s["images"][..., 0].mean(axis=(2, 3))
        np.testing.assert_allclose(blue, np.broadcast_to(10.0 * frames[:, None], (3, 6)), atol=4)
        np.testing.assert_allclose(red, np.broadcast_to(40.0 * np.arange(6), (3, 6)), atol=4)
        np.testing.assert_allclose(s["T_front_rear"], traj.T_front_rear[frames], atol=2e-5)
        np.testing.assert_allclose(s["T_tractor_cam"], traj.T_tractor_cam[frames], atol=2e-5)
        np.testing.assert_allclose(s["articulation"], traj.articulation[frames], atol=1e-6)
        assert s["maneuver"] == traj.maneuver[f]
        for q in range(3):
            if q > 0 and expect_valid[q - 1]:
                want = _ego_motion_np(traj.T_world_tractor[frames[q - 1]], traj.T_world_tractor[frames[q]])
                assert np.linalg.norm(want[:2]) > 0.1
            else:
                want = np.zeros(3)
            np.testing.assert_allclose(s["ego_motion"][q], want, atol=1e-5)
        scale = np.array([SIZE[1] / rig.width, SIZE[0] / rig.height, 1.0])
        np.testing.assert_allclose(s["intrinsics"], rig.K * scale[None, :, None], rtol=1e-6)
    assert seen == set(range(NUM_FRAMES))


def test_splits_partition_the_scenes(exported):
    root, truth = exported
    train = data.make_source(root, "train", SIZE)
    val = data.make_source(root, "val", SIZE)
    def names(src):
        return {src.scene_names[int(src[i]["scene_index"])] for i in range(len(src))}

    tr, va = names(train), names(val)
    assert not tr & va and tr | va == set(truth)
    assert len(train) + len(val) == NUM_SCENES * NUM_FRAMES
    assert len(data.make_source(root, "all", SIZE)) == NUM_SCENES * NUM_FRAMES


def _keys(batches) -> list[tuple[int, int]]:
    return [(int(s), int(f)) for b in batches for s, f in zip(b["scene_index"], b["frame_index"])]


def test_grain_source_batches_shuffles_by_seed_and_shards(exported):
    root, _ = exported
    n = len(data.make_source(root, "train", SIZE))
    batch = next(data.GrainSource(root, "train", 4, SIZE).epoch(0))
    assert batch["images"].shape == (4, 3, 6) + SIZE + (3,)
    assert batch["T_front_rear"].shape == (4, 3, 4, 4) and batch["maneuver"].shape == (4,)

    seeded = data.GrainSource(root, "train", 1, SIZE, seed=1)
    a = _keys(seeded.epoch(0))
    assert a == _keys(data.GrainSource(root, "train", 1, SIZE, seed=1).epoch(0))
    assert a != _keys(data.GrainSource(root, "train", 1, SIZE, seed=2).epoch(0))
    assert sorted(a) == sorted(_keys(data.GrainSource(root, "train", 1, SIZE, train=False).epoch(0)))
    assert len(set(a)) == n
    assert _keys(seeded.epoch(0, start=2)) == a[2:]  # resuming mid-epoch yields the same tail

    shards = [_keys(data.GrainSource(root, "train", 3, SIZE, seed=1, shard_index=i, shard_count=3).epoch(0))
              for i in range(3)]
    assert all(shards) and len(set().union(*map(set, shards))) == sum(len(s) for s in shards)
    assert set().union(*map(set, shards)) <= set(a)

    second = _keys(seeded.epoch(1))
    assert sorted(second) == sorted(a) and second != a  # every epoch reshuffles


def test_worker_processes_give_the_same_batches(exported):
    root, _ = exported
    local = list(data.GrainSource(root, "val", 2, SIZE, train=False, worker_count=0).epoch(0))
    remote = list(data.GrainSource(root, "val", 2, SIZE, train=False, worker_count=1).epoch(0))
    assert len(local) == len(remote) > 0
    for x, y in zip(local, remote):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(split="bogus"), "split"),
        (dict(batch_size=0), "batch_size"),
        (dict(image_size=(0, 16)), "image_size"),
        (dict(shard_index=2, shard_count=2), "shard_index"),
        (dict(worker_count=-1), "worker_count"),
        (dict(batch_size=1000), "fewer than"),
    ],
)
def test_bad_arguments_raise_value_error(exported, kwargs, match):
    args = dict(root=exported[0], split="train", batch_size=2, image_size=SIZE) | kwargs
    with pytest.raises(ValueError, match=match):
        data.GrainSource(**args)


def test_corrupted_export_is_refused_with_its_table_named(exported, tmp_path):
    root, _ = exported
    broken = str(tmp_path / "broken")
    shutil.copytree(root, broken)
    path = os.path.join(broken, "v1.0-mini", "calibrated_sensor.json")
    with open(path) as f:
        text = f.read()
    with open(path, "w") as f:
        f.write(text[: len(text) - 100])
    with pytest.raises(schema.SchemaError, match="calibrated_sensor"):
        data.make_source(broken, "train", SIZE)
    with pytest.raises(ValueError, match="does not exist"):
        data.make_source(str(tmp_path / "nowhere"), "train", SIZE)


def test_image_broken_after_loading_names_the_file_and_scene(exported, tmp_path):
    root, _ = exported
    broken = str(tmp_path / "broken")
    shutil.copytree(root, broken)
    src = data.make_source(broken, "all", SIZE)
    sample = src[0]  # decodes fine
    path = src._paths[0][3]
    with open(path, "rb") as f:
        good = f.read()
    with open(path, "wb") as f:
        f.write(good[: len(good) // 2])  # truncated under a running loader
    with pytest.raises(ValueError, match=f"scene {src.scene_names[0]}, frame 0: cannot read {path}"):
        src[0]
    os.remove(path)
    with pytest.raises(ValueError, match=f"cannot read {path}"):
        src[0]
    assert sample["images"].shape[1] == 6


def test_test_split_is_readable(exported):
    root, _ = exported
    # The synthetic export has one town and holds none out: 'test' exists and is empty.
    assert data.split_scenes(root, "test") == []
    with pytest.raises(ValueError, match="no frames"):
        data.make_source(root, "test", SIZE)
    with pytest.raises(ValueError, match="split must be one of"):
        data.split_scenes(root, "holdout")


def test_trailer_type_filter_keeps_only_those_scenes(exported, tmp_path):
    import json

    from dcap_jax.baselines import runner

    root = str(tmp_path / "typed")
    shutil.copytree(exported[0], root)
    log_path = os.path.join(root, "v1.0-mini", "log.json")
    with open(log_path) as f:
        logs = json.load(f)
    kinds = ["53ft", "48ft", "40ft", "40ft", "53ft"]
    for rec, kind in zip(sorted(logs, key=lambda r: r["logfile"]), kinds):
        rec["trailer_type"] = kind
    with open(log_path, "w") as f:
        json.dump(logs, f)
    type_of = runner.scene_trailer_types(root)
    src = data.make_source(root, "all", SIZE, trailer_types=("40ft",))
    seen = {src.scene_names[int(src[i]["scene_index"])] for i in range(len(src))}
    assert seen == {n for n, t in type_of.items() if t == "40ft"} and len(seen) == 2
    assert len(src) == 2 * NUM_FRAMES
    with pytest.raises(ValueError, match=r"no scene has trailer type\(s\) \['28ft'\]"):
        data.make_source(root, "all", SIZE, trailer_types=("28ft",))
    # What stands in for a type never trained on: the nearest in nominal length.
    assert runner.nearest_trailer_type("40ft", {"53ft", "48ft"}) == "48ft"
    assert runner.nearest_trailer_type("53ft", {"53ft", "48ft"}) == "53ft"
    with pytest.raises(ValueError, match="no nominal length"):
        runner.nearest_trailer_type("dry_van", {"53ft"})
    split = runner.load_split(root, "all")
    assert set(runner.static_per_trailer_type(split, ("53ft", "48ft"))) == {"53ft", "48ft"}
    assert set(runner.static_per_trailer_type(split)) == {"53ft", "48ft", "40ft"}
