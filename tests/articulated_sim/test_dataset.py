"""The generator's pieces (plan, clip, static-geom packing, LiDAR beams, visibility, stats, CLI).

The end-to-end run (MJX rollouts + rendering) costs minutes of compilation on a 2-core CPU, so it
lives in ``benchmarks/bench_data.py``; here every piece is checked on its own, fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from world_helpers import tree_digests

from articulated_sim import agents, dataset, render, scenarios, towns, truck
from articulated_sim.nuscenes import export, synthetic
from dcap_jax.stt4at import geometry, rig


def test_paper_preset_matches_the_paper_scale():
    cfg = dataset.PRESETS["paper"]
    cfg.validate()
    per = cfg.frames_per_scene()
    assert cfg.scenes == 87 and len(set(cfg.towns)) == 8 and sum(per) == 4533
    assert max(per) - min(per) <= 1 and (cfg.width, cfg.height) == (1600, 900)
    mini = dataset.PRESETS["mini"]
    mini.validate()
    assert mini.scenes * 4 == mini.frames and (mini.width, mini.height) == (112, 64)


def _splits_of(cfg):
    sc, town_of, _, _ = dataset._plan(cfg)
    got = [scenarios.MANEUVERS[int(m)] for m in np.asarray(sc.maneuver)]
    dirs = np.asarray(sc.direction).astype(int).tolist()
    strata = {dataset.scene_name(i): f"{m}/{d:+d}" for i, (m, d) in enumerate(zip(got, dirs))}
    towns_of = {dataset.scene_name(i): t for i, t in enumerate(town_of)}
    splits = export.make_benchmark_splits(towns_of, dataset.test_towns(cfg), cfg.seed, strata=strata)
    return {k: splits[rig.SPLIT_KEYS[k]] for k in ("train", "val", "test")}, strata, towns_of


def test_default_preset_is_the_papers_protocol_at_cpu_scale():
    cfg = dataset.PRESETS["default"]
    cfg.validate()
    assert sum(cfg.frames_per_scene()) >= 2000 and (cfg.width, cfg.height) == dataset.DEFAULT_RESOLUTION
    assert set(cfg.trailer_types) == set(truck.TRAILER_TYPE_NAMES) and len(set(cfg.towns)) == 8
    sc, town_of, trailer_of, lengths = dataset._plan(cfg)
    names = [scenarios.MANEUVERS[int(m)] for m in np.asarray(sc.maneuver)]
    # The paper's frame shares, as well as whole scenes allow.
    assert {k: names.count(k) for k in scenarios.MANEUVERS} == scenarios.frame_counts(cfg.scenes)
    turning = [d for m, d in zip(names, np.asarray(sc.direction).tolist()) if m != "straight"]
    assert set(turning) == {-1, 1}
    splits, strata, towns_of = _splits_of(cfg)
    held = set(dataset.test_towns(cfg))
    assert len(held) == 2 and {towns_of[n] for n in splits["test"]} == held
    assert not {towns_of[n] for n in splits["train"] + splits["val"]} & held
    maneuver = {n: s.split("/")[0] for n, s in strata.items()}
    # Every maneuver with 2+ scenes is in test and in train; every trailer type in every split.
    for m in set(maneuver.values()):
        if list(maneuver.values()).count(m) >= 2:
            assert any(maneuver[n] == m for n in splits["test"]) and any(maneuver[n] == m for n in splits["train"]), m
    trailer = {dataset.scene_name(i): t for i, t in enumerate(trailer_of)}
    for k, names_k in splits.items():
        assert {trailer[n] for n in names_k} == set(truck.TRAILER_TYPE_NAMES), k
    n_rest = len(splits["train"]) + len(splits["val"])
    assert abs(len(splits["val"]) - 0.2 * n_rest) <= 3


def test_mini_plan_shows_every_maneuver_in_every_split():
    cfg = dataset.PRESETS["mini"]
    sc, _, _, _ = dataset._plan(cfg)
    got = [scenarios.MANEUVERS[int(m)] for m in np.asarray(sc.maneuver)]
    assert got == [cfg.maneuver_plan[i % len(cfg.maneuver_plan)] for i in range(cfg.scenes)]
    dirs = np.asarray(sc.direction).astype(int).tolist()
    assert dirs == [cfg.direction_plan[i % len(cfg.direction_plan)] for i in range(cfg.scenes)]
    splits, strata, towns_of = _splits_of(cfg)
    assert sorted(sum(splits.values(), [])) == sorted(strata)
    # Training sees every maneuver turning both ways; val and test hold every maneuver too.
    assert {strata[n] for n in splits["train"]} == set(strata.values())
    for k in ("val", "test"):
        assert {strata[n].split("/")[0] for n in splits[k]} == set(got), k


def test_town_plan_round_robin_without_test_towns():
    cfg = dataclasses.replace(dataset.PRESETS["default"], test_towns=0)
    _, town_of, _, _ = dataset._plan(cfg)
    assert town_of == [cfg.towns[i % 8] for i in range(cfg.scenes)]
    with pytest.raises(ValueError, match="test_towns"):
        dataclasses.replace(cfg, towns=("Town01", "Town02"), test_towns=2).validate()


def test_repainted_scenes_are_a_share_of_the_training_split():
    cfg = dataset.PRESETS["default"]
    train = dataset.planned_splits(cfg)[rig.SPLIT_KEYS["train"]]
    share = {p: dataset.repainted_scenes(dataclasses.replace(cfg, randomize_appearance=p)) for p in (0.0, 0.5, 1.0)}
    assert share[0.0] == [] and share[1.0] == sorted(train)
    assert len(share[0.5]) == round(0.5 * len(train)) and set(share[0.5]) < set(train)
    assert share[0.5] == dataset.repainted_scenes(dataclasses.replace(cfg, randomize_appearance=0.5))
    with pytest.raises(ValueError, match="randomize_appearance"):
        dataclasses.replace(cfg, randomize_appearance=1.5).validate()
    with pytest.raises(ValueError, match="keep-textures"):
        dataclasses.replace(cfg, repaint_textures=False).validate()
    dataclasses.replace(cfg, randomize_appearance=1.0, repaint_textures=False).validate()


def test_repaint_plan_adds_every_val_scene_with_its_textures_for_the_stress_split():
    cfg = dataclasses.replace(dataset.PRESETS["default"], randomize_appearance=0.5, repaint_textures=False)
    splits = dataset.planned_splits(cfg)
    val, test = splits[rig.SPLIT_KEYS["val"]], splits[rig.SPLIT_KEYS["test"]]
    plain = dataset.repaint_plan(cfg)
    assert plain == dict.fromkeys(dataset.repainted_scenes(cfg), False)
    stress = dataset.repaint_plan(dataclasses.replace(cfg, repaint_val=True))
    assert val and stress == plain | dict.fromkeys(val, True)
    assert not set(stress) & set(test)
    # The stress split needs no training repaint.
    assert dataset.repaint_plan(dataclasses.replace(dataset.PRESETS["default"], repaint_val=True)) == dict.fromkeys(
        val, True)


def test_stratified_split_fraction_and_singletons():
    strata = {f"s{i:02d}": ("a" if i < 10 else "b" if i < 13 else "c") for i in range(14)}
    splits = export.make_stratified_splits(strata, seed=1)
    val = splits[rig.SPLIT_KEYS["val"]]
    assert sum(strata[n] == "a" for n in val) == 2 and sum(strata[n] == "b" for n in val) == 1
    assert "s13" in splits[rig.SPLIT_KEYS["train"]]  # a lone scene stays in train
    assert splits == export.make_stratified_splits(strata, seed=1)
    others = [export.make_stratified_splits(strata, seed=k)[rig.SPLIT_KEYS["val"]] for k in range(2, 6)]
    assert any(v != val for v in others)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(scenes=0), "scenes"),
        (dict(frames=5), "frames"),
        (dict(frames=87 * 500), "do not fit"),
        (dict(towns=("Town99",)), "towns"),
        (dict(trailer_types=("60ft",)), "trailer types"),
        (dict(width=3), "width"),
        (dict(version="trainval"), "version"),
        (dict(maneuver_plan=("u_turn", "wheelie")), "maneuver_plan"),
        (dict(split="kfold"), "split"),
        (dict(direction_plan=(1, 0)), "direction_plan"),
    ],
)
def test_bad_config_is_refused_before_anything_runs(change, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(dataset.PRESETS["paper"], **change).validate()


def test_plan_is_deterministic_and_follows_the_paper_shares():
    cfg = dataclasses.replace(dataset.PRESETS["paper"], scenes=40, frames=40 * 20)
    sc, town_of, trailer_of, lengths = dataset._plan(cfg)
    sc2, _, _, _ = dataset._plan(cfg)
    np.testing.assert_array_equal(np.asarray(sc.frame_s), np.asarray(sc2.frame_s))
    counts = scenarios.frame_counts(40)
    got = {m: int(np.sum(np.asarray(sc.maneuver) == k)) for k, m in enumerate(scenarios.MANEUVERS)}
    assert got == {m: counts.get(m, 0) for m in scenarios.MANEUVERS}
    assert set(town_of) == set(towns.TOWN_NAMES) and len(set(trailer_of)) == 3
    chunks = dataset._rollout_chunks(cfg, trailer_of)
    assert sorted(i for _, idx in chunks for i in idx) == list(range(40))
    assert all(len(idx) <= cfg.rollout_chunk and {trailer_of[i] for i in idx} == {tt} for tt, idx in chunks)


def test_clip_covers_the_maneuver():
    sc = scenarios.make_scenario("u_turn", duration=20.0)
    start = dataset._clip_start(sc, 52)
    s = np.asarray(sc.frame_s)
    lo, hi = np.asarray(sc.span)
    clip = s[start : start + 52]
    assert 0 <= start <= s.shape[0] - 52
    assert np.any((clip >= lo) & (clip <= hi))
    # The clip sits on the curved part, not at the start of the lead-in.
    assert np.mean((clip >= lo) & (clip <= hi)) > 0.9


@pytest.fixture(scope="module")
def two_towns():
    sc = scenarios.make_scenario("single_turn", duration=15.0)
    path = scenarios.reference_path(sc)
    return [towns.build_town(n, jax.random.key(i), path) for i, n in enumerate(("Town01", "Town06"))]


def test_packed_towns_share_one_type_layout_and_render_the_same(two_towns):
    slots = dataset.type_slots(two_towns)
    packed = [dataset.pack_static(t.geoms, slots) for t in two_towns]
    np.testing.assert_array_equal(packed[0].type, packed[1].type)
    for town, p in zip(two_towns, packed):
        assert int(np.sum(np.asarray(p.rgba)[:, 3] > 0)) == towns.num_geoms(town)
    # Packing only reorders visible geoms and adds invisible ones: the camera sees the same image.
    town = two_towns[1]

    T_world_cam = np.asarray(geometry.look_at_cv(np.array([5.0, -3.0, 3.0]), np.array([40.0, 0.0, 0.0])))[None, None]
    K = np.asarray(geometry.intrinsics_from_fov(24, 16, 1.9))[None]
    a = render.render(jax.tree.map(lambda x: x[None], town.geoms), T_world_cam, K, 24, 16)
    b = render.render(jax.tree.map(lambda x: np.asarray(x)[None], packed[1]), T_world_cam, K, 24, 16)
    np.testing.assert_array_equal(np.asarray(a["rgb"]), np.asarray(b["rgb"]))
    with pytest.raises(ValueError, match="slots"):
        dataset.pack_static(two_towns[0].geoms, {k: 0 for k in slots})


def test_visibility_levels_follow_the_instance_pixels():
    """An agent fully on its own pixels is level 4; hidden behind something else it is level 1."""

    W, H = 64, 48
    T_world_cam = np.tile(np.eye(4), (1, 6, 1, 1))
    T_world_cam[0, :] = np.asarray(geometry.look_at_cv(np.array([0.0, 0.0, 1.0]), np.array([10.0, 0.0, 1.0])))
    K = np.tile(np.asarray(geometry.intrinsics_from_fov(W, H, 1.5)), (6, 1, 1))
    tracks = agents.AgentTracks(
        center=np.array([[[10.0, 0.0, 1.0], [10.0, 3.0, 1.0]]]), size=np.array([[2.0, 4.0, 2.0], [2.0, 4.0, 2.0]]),
        yaw=np.zeros((1, 2)), rotation=np.tile([1.0, 0, 0, 0], (1, 2, 1)), velocity=np.zeros((1, 2, 3)),
        category=np.array([0, 0]), instance=np.array([0, 1]), valid=np.array([True, True]), lane=np.zeros(2, int),
        rgb=np.zeros((2, 3)), counts=(2, 0, 0),
    )
    instance = np.full((1, 6, H, W), 0, np.int32)  # every pixel shows agent 0; agent 1 is hidden
    vis = dataset._visibility(instance, T_world_cam, K, tracks, np.array([0, 1]))
    assert vis.tolist() == [[4, 1]]


def test_stats_table_and_plot(tmp_path):
    root = str(tmp_path / "ds")
    synthetic.write_synthetic_dataset(root, num_scenes=3, num_frames=6)
    st = dataset.frame_stats(root)
    assert st["frames"] == 18 and st["straight"] + st["turning"] == 18
    # The synthetic scenes label the second half of each scene as a turn.
    assert st["counts"]["single_turn"] == 3 * 3
    md, png = dataset.write_stats(root, str(tmp_path / "stats"))
    text = open(md).read()
    assert "| single_turn | 9 | 50.0 % | 100.0 % |" in text and "| straight | 9 | 50.0 % |" in text
    assert os.path.getsize(png) > 10_000


def test_cli_overrides_and_refuses_a_changed_config(tmp_path):
    p = argparse.Namespace(
        preset="mini", out="x", scenes=4, frames=None, width=None, height=None, seed=3, duration=None,
        towns="Town01,Town02", trailer_types=None)
    cfg = dataset._config_from_args(p)
    assert (cfg.scenes, cfg.frames, cfg.seed, cfg.towns) == (4, 16, 3, ("Town01", "Town02"))
    assert cfg.test_towns == 1  # two towns: one held out, one left for train and val
    # make train's flags (experiments/configs/default.py): the training towns' colours, textures kept.
    painted = dataset._config_from_args(argparse.Namespace(**vars(p), randomize_appearance=1.0, keep_textures=True))
    assert (painted.randomize_appearance, painted.repaint_textures) == (1.0, False)
    assert not painted.repaint_val
    assert dataset._config_from_args(argparse.Namespace(**vars(p), repaint_val=True)).repaint_val
    out = tmp_path / "d"
    out.mkdir()
    (out / "generator_config.json").write_text(json.dumps(dataclasses.asdict(cfg) | {"generator_version": 0}))
    with pytest.raises(ValueError, match="another configuration"):
        dataset.generate(cfg, str(out), progress=False)


def test_one_generator_per_folder(tmp_path):
    cfg = dataset.PRESETS["mini"]
    out = tmp_path / "d"
    out.mkdir()
    (out / ".lock").write_text(str(os.getpid()))  # a live writer
    with pytest.raises(ValueError, match="another generator"):
        dataset.generate(cfg, str(out), progress=False)
    # A lock left by a killed run is taken over (here the run then stops at the config check).
    (out / ".lock").write_text("999999999")
    (out / "generator_config.json").write_text("{}")
    with pytest.raises(ValueError, match="another configuration"):
        dataset.generate(cfg, str(out), progress=False)
    assert not (out / ".lock").exists()


@pytest.mark.slow
def test_generator_bytes_do_not_depend_on_the_worker_count(tmp_path):
    """End to end on a tiny config (about a minute, mostly compilation): 1 worker process, and 2
    with --randomize-appearance. Every file but the training scenes' images and the two manifests
    must be the same bytes: the worker count changes nothing, and the repaint reaches the train
    scenes' towns only (the split is known up front). One export serves both checks: a third took
    a quarter of the suite's longest file (the training images are rendered by the same workers
    as the val and test images compared here)."""
    from dcap_jax import data
    from dcap_jax.stt4at import reader

    cfg = dataclasses.replace(
        dataset.PRESETS["mini"], scenes=3, frames=9, duration=3.0, width=32, height=16, rollout_chunk=2,
        lidar_channels=4, lidar_azimuths=16, num_vehicles=1, num_pedestrians=1, num_cyclists=1,
        maneuver_plan=("straight",), direction_plan=(), split="random", towns=("Town01", "Town02"), test_towns=1)
    # The suite's persistent cache (conftest): the second run's workers load what the first compiled,
    # and a later session loads all of it.
    cache = jax.config.jax_compilation_cache_dir or str(tmp_path / "jax_cache")
    one, two = str(tmp_path / "w1"), str(tmp_path / "w2")
    dataset.generate(cfg, one, progress=False, workers=1, compile_cache=cache)
    dataset.generate(dataclasses.replace(cfg, randomize_appearance=1.0), two, progress=False, workers=2,
                     compile_cache=cache)
    a, b = tree_digests(one), tree_digests(two)
    assert set(a) == set(b) and len(a) > 3 * 3 * 7
    differ = {p for p in a if a[p] != b[p]} - {"generator_config.json", "dataset.json"}
    train, val, test = (data.split_scenes(one, s) for s in ("train", "val", "test"))
    assert train and {p.split(os.sep)[1] for p in differ} == set(train)
    assert all(p.startswith("samples") and "CAM_" in p and p.endswith(".jpg") for p in differ)
    # What is compared includes images: those of the val and test scenes.
    assert any(p.endswith(".jpg") and p.split(os.sep)[1] in val + test for p in a)
    assert dataset.planned_splits(cfg) == reader.read_splits(one)
    assert json.load(open(os.path.join(two, "generator_config.json")))["randomize_appearance"] == 1.0
    assert "randomize_appearance" not in json.load(open(os.path.join(one, "generator_config.json")))
    # The test split is the held-out town's scenes; train and val never see it.
    held = dataset.test_towns(cfg)
    fi = reader.load_frame_index(one)
    town = dict(zip(fi.scene_names, [fi.town[fi.scene_index == k][0] for k in range(len(fi.scene_names))]))
    assert test and {town[n] for n in test} == set(held)
    assert not {town[n] for n in train + val} & set(held)
    # Wheel odometry is exported next to the tractor's gyro, and on the CAN bus from the rollout's
    # first frame (these clips start there: no lead-in), the same readings.
    gi = reader.load_tables(one)["gnss_imu"]
    assert all(("wheel_speed" in r) == (r["unit"] == "tractor") for r in gi)
    for k, name in enumerate(fi.scene_names):
        bus = reader.can_bus_odometry(one, name)
        rows = np.flatnonzero(fi.scene_index == k)
        tractor = {r["timestamp"]: r for r in gi if r["unit"] == "tractor"}
        assert bus["utime"].tolist() == fi.timestamp[rows].tolist()
        np.testing.assert_allclose(bus["speed"], [tractor[t]["wheel_speed"] for t in fi.timestamp[rows]], rtol=1e-12)
        np.testing.assert_allclose(bus["yaw_rate"], [tractor[t]["gyro"][2] for t in fi.timestamp[rows]], rtol=1e-12)
    assert not os.path.exists(os.path.join(one, ".incomplete"))
