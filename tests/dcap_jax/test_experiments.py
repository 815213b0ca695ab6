"""Baseline glue, normalized-pose alignment, COLMAP failure accounting and the experiment scripts.

One tiny analytic export (articulated_sim.nuscenes.synthetic trajectories with simulated GNSS-IMU
readings of both units) is shared by every test.
"""

import dataclasses
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from articulated_sim import gnss
from articulated_sim.nuscenes import export, synthetic
from dcap_jax import metrics
from dcap_jax.baselines import hitch, runner
from dcap_jax.stt4at import reader

NUM_SCENES, NUM_FRAMES = 5, 24


def _with_trailer_rate(traj):
    """The synthetic trajectory leaves the trailer's angular velocity at zero; the gyro needs it."""
    T_wr = np.asarray(traj.T_world_trailer)
    yaw = np.unwrap(np.arctan2(T_wr[:, 1, 0], T_wr[:, 0, 0]))
    w = np.zeros((len(yaw), 3))
    w[:, 2] = np.gradient(yaw, 0.1)
    return traj.replace(trailer_angular_velocity=w)


def _write_export(root: str, with_gnss: bool = True, towns: tuple[str, ...] = ("Synthetic",) * NUM_SCENES,
                  test_towns: tuple[str, ...] = ()) -> dict:
    truth = {}
    for i in range(NUM_SCENES):
        name = f"scene-{i:04d}"
        traj, rig = synthetic.synthetic_trajectory(num_frames=NUM_FRAMES, yaw_rate=0.06 + 0.05 * i)
        traj = _with_trailer_rate(traj)
        if with_gnss:
            g = gnss.simulate_gnss_imu(jax.tree.map(np.asarray, traj), jax.random.key(i))
            readings = {u: {f: np.asarray(getattr(getattr(g, u), f), np.float64)
                            for f in ("position", "heading", "gyro")}
                        for u in ("tractor", "trailer")}
            readings["tractor"]["wheel_speed"] = np.asarray(g.wheel_speed, np.float64)
        else:
            readings = {u: {"position": np.asarray(getattr(traj, f"T_world_{u}"))[:, :3, 3]}
                        for u in ("tractor", "trailer")}
        town_map = synthetic.synthetic_map(name, traj)
        export.write_town_map(root, town_map)
        agents = synthetic.synthetic_agents(traj)
        export.write_scene(root, export.scene_from_trajectory(
            name=name, index=i, town=towns[i], trailer_type="53ft", traj=traj, rig=rig,
            images=synthetic.synthetic_images(NUM_FRAMES, rig.width, rig.height),
            lidar=synthetic.synthetic_lidar(traj, agents, synthetic.T_TRACTOR_LIDAR, seed=i),
            T_tractor_lidar=synthetic.T_TRACTOR_LIDAR, gnss=readings, maneuver_names=synthetic.MANEUVER_NAMES,
            agents=agents, map_name=name, world_offset=np.array([-town_map.origin[0], -town_map.origin[1], 0.0]),
        ))
        truth[name] = (traj, rig)
    export.finalize(root, "v1.0-mini", split_seed=0, manifest={"maneuvers": list(synthetic.MANEUVER_NAMES)},
                    test_towns=test_towns)
    return truth


@pytest.fixture(scope="module")
def export_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("exp") / "bench")
    truth = _write_export(root)
    return root, truth


@pytest.fixture(scope="module")
def splits(export_root):
    root, _ = export_root
    return runner.load_split(root, "train"), runner.load_split(root, "val")


@pytest.fixture(scope="module")
def baseline_preds(splits):
    train, val = splits
    return runner.run_baselines(val, runner.static_per_trailer_type(train), runner.fit_start_shrink(train))


def test_fit_pivot_recovers_the_fifth_wheel(splits):
    g = splits[1].scenes[0].geometry
    # synthetic.py: fifth wheel 0.3 m ahead of the tractor axle, kingpin 12.3 m ahead of the trailer axle.
    assert np.asarray(g.hitch_in_tractor)[:2] == pytest.approx([synthetic.HITCH_X, 0.0], abs=0.05)
    assert np.asarray(g.kingpin_in_trailer)[:2] == pytest.approx([synthetic.L2, 0.0], abs=0.05)
    assert float(g.hitch_offset) == pytest.approx(-synthetic.HITCH_X, abs=0.05)


def _perturb_scenes(root: str, scenes: set[str]) -> None:
    """Move the kingpin 2 m, the CAM_BACK mount 0.5 m and both GNSS antennas 0.3 m in ``scenes`` only."""
    import json
    import os

    folder = os.path.join(root, "v1.0-mini")
    load = lambda n: json.load(open(os.path.join(folder, f"{n}.json")))  # noqa: E731
    scene_tok = {r["token"] for r in load("scene") if r["name"] in scenes}
    samples = {r["token"] for r in load("sample") if r["scene_token"] in scene_tok}
    edits = {}
    tp = load("trailer_pose")
    for r in tp:
        if r["sample_token"] in samples:
            w, x, y, z = r["rotation"]
            yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            r["translation"][0] -= 2.0 * np.cos(yaw)
            r["translation"][1] -= 2.0 * np.sin(yaw)
    edits["trailer_pose"] = tp
    back = {r["calibrated_sensor_token"] for r in load("sample_data")
            if r["sample_token"] in samples and "/CAM_BACK/" in r["filename"]}
    cs = load("calibrated_sensor")
    for r in cs:
        if r["token"] in back:
            r["translation"][2] += 0.5
    edits["calibrated_sensor"] = cs
    gi = load("gnss_imu")
    for r in gi:
        if r["sample_token"] in samples:
            r["position"][0] += 0.3
    edits["gnss_imu"] = gi
    for name, recs in edits.items():
        json.dump(recs, open(os.path.join(folder, f"{name}.json"), "w"))


def test_fitted_values_read_training_scenes_only(tmp_path):
    """Static calibration (hence the pose prior) and the baselines' truck geometry do not move when
    the val and test scenes change; a fit that read them would (the control)."""
    from dcap_jax import data
    from dcap_jax.baselines import static

    root = str(tmp_path / "held_out")
    # scene-0000 is a test scene: its first frame (articulation 0) is the straightest of the export.
    _write_export(root, towns=("TownC", "TownA", "TownB", "TownA", "TownB"), test_towns=("TownC",))
    assert data.split_scenes(root, "test") == ["scene-0000"]
    held_out = set(data.split_scenes(root, "val")) | {"scene-0000"}
    assert held_out.isdisjoint(data.split_scenes(root, "train"))

    # experiments.resplit: a view of the same export whose val split is a whole training town.
    from experiments import resplit

    view = str(tmp_path / "view")
    resplit.resplit(root, ["TownB"], view)
    assert sorted(data.split_scenes(view, "val")) == ["scene-0002", "scene-0004"]
    assert sorted(data.split_scenes(view, "train")) == ["scene-0001", "scene-0003"]
    assert data.split_scenes(view, "test") == ["scene-0000"]
    assert os.path.islink(os.path.join(view, "samples"))
    assert [sc.name for sc in runner.load_split(view, "val").scenes] == data.split_scenes(view, "val")
    with pytest.raises(ValueError, match="are test towns"):
        resplit.resplit(root, ["TownC"], str(tmp_path / "v2"))
    with pytest.raises(ValueError, match="no train or val scene"):
        resplit.resplit(root, ["Nowhere"], str(tmp_path / "v2"))
    with pytest.raises(FileExistsError):
        resplit.resplit(root, ["TownA"], view)
    assert not os.path.exists(tmp_path / "v2") and sorted(data.split_scenes(view, "train")) == ["scene-0001",
                                                                                             "scene-0003"]
    # --val-from: the val scenes' files from another export of the same scenes (e.g. the one whose
    # training towns were not repainted); a root holding other tables is refused by name.
    other = str(tmp_path / "other")
    shutil.copytree(root, other, symlinks=True)
    mixed = str(tmp_path / "mixed")
    resplit.resplit(root, ["TownB"], mixed, val_from=other)
    for scene in os.listdir(os.path.join(root, "samples")):
        src = other if scene in ("scene-0002", "scene-0004") else root
        assert os.path.realpath(os.path.join(mixed, "samples", scene)) == os.path.realpath(
            os.path.join(src, "samples", scene)), scene
    assert [sc.name for sc in runner.load_split(mixed, "val").scenes] == ["scene-0002", "scene-0004"]
    version = reader.find_version(other)
    with open(os.path.join(other, version, "scene.json"), "a") as f:
        f.write(" ")
    with pytest.raises(ValueError, match="scene.json differs"):
        resplit.resplit(root, ["TownB"], str(tmp_path / "v3"), val_from=other)
    assert not os.path.exists(tmp_path / "v3")

    def fitted():
        geo = {s: np.concatenate([np.ravel(np.asarray(v))
                                  for v in jax.tree.leaves(runner.load_split(root, s).scenes[0].geometry)])
               for s in ("test", "val", "train")}
        return (geo, static.static_calibration_from_export(root, "train"),
                static.static_calibration_from_export(root, "all"))

    geo0, static0, all0 = fitted()
    assert all(np.allclose(g, geo0["train"]) for g in geo0.values())  # one truck, one geometry
    _perturb_scenes(root, held_out)
    geo1, static1, all1 = fitted()
    for s in geo0:
        np.testing.assert_allclose(geo1[s], geo0[s], atol=1e-6, err_msg=s)
    np.testing.assert_allclose(static1, static0, atol=1e-12)
    assert np.abs(all1 - all0).max() > 0.1  # the control: a calibration on every scene moved
    # Control for the geometry: the pivot fitted on the perturbed test scene itself moved by 2 m.

    tables, index = reader.load_tables(root, check=False), reader.load_frame_index(root, check=False)
    rows = index.frames_of(["scene-0000"])
    by_sample = {r["sample_token"]: r for r in tables["trailer_pose"]}
    toks = [r["token"] for r in tables["sample"] if r["scene_token"] == tables["scene"][0]["token"]]
    T_g_trailer = np.stack([runner._pose(by_sample[t]) for t in toks])
    _, kingpin = runner.fit_pivot(np.linalg.solve(index.T_global_tractor[rows], T_g_trailer))
    assert abs(kingpin[0] - synthetic.L2) > 1.5


def test_gnss_mounts_from_readings(splits):
    g = splits[1].scenes[0].geometry
    cfg = gnss.GnssImuConfig()
    # Mean of 24 x 5 readings with 2 cm noise: well inside 2 cm.
    assert np.asarray(g.T_tractor_gnss)[:3, 3] == pytest.approx(cfg.tractor_mount, abs=0.02)
    assert np.asarray(g.T_trailer_gnss)[:3, 3] == pytest.approx(cfg.trailer_mount, abs=0.02)


def test_baselines_cover_the_split_and_use_the_articulation(splits, baseline_preds):
    _, val = splits
    gt = val.T_front_rear
    assert set(baseline_preds) == set(runner.TABLE_ROWS)
    dT = {}
    for name, T in baseline_preds.items():
        assert T.shape == gt.shape and np.all(np.isfinite(T)), name
        dT[name] = metrics.summarize(metrics.pose_errors(T, gt))["dT"]
    # Static calibration ignores articulation; the hitch-aware GNSS estimators must not.
    assert dT[runner.GNSS_HITCH] < dT[runner.STATIC]
    assert dT[runner.KINEMATICS_GNSS] < dT[runner.STATIC]
    assert dT[runner.GNSS_HITCH] < 0.5
    assert not np.allclose(baseline_preds[runner.KINEMATICS_IDEAL], baseline_preds[runner.KINEMATICS])
    # The GNSS-free row starts each clip at the fitted share of its first sample's steady state.
    k = runner.fit_start_shrink(splits[0])
    first = np.cumsum([0] + [len(s.rows) for s in val.scenes[:-1]])  # run_baselines concatenates scenes
    for s, row in zip(val.scenes, first):
        beta0 = hitch.steady_state_start(jnp.float32(s.speed[0]), jnp.float32(s.yaw_rate[0]), s.geometry, k)
        np.testing.assert_allclose(baseline_preds[runner.KINEMATICS_NO_GNSS][row],
                                   np.asarray(hitch.front_rear_from_articulation(beta0, s.geometry)), atol=1e-5)


def test_kinematic_baselines_read_the_exported_wheel_speed(splits):
    """The odometry the baselines integrate is the export's noisy wheel speed and biased gyro; the
    noise-free ablation reads the truth (synthetic: 5 m/s)."""
    for s in splits[1].scenes:
        i = int(s.name[-4:])
        traj, _ = synthetic.synthetic_trajectory(num_frames=NUM_FRAMES, yaw_rate=0.06 + 0.05 * i)
        g = gnss.simulate_gnss_imu(jax.tree.map(np.asarray, _with_trailer_rate(traj)), jax.random.key(i))
        np.testing.assert_allclose(s.speed, np.asarray(g.wheel_speed), atol=1e-9)
        np.testing.assert_allclose(s.yaw_rate, np.asarray(g.tractor.gyro)[:, 2], atol=1e-9)
        assert np.abs(s.speed - 5.0).max() > 0.01
        np.testing.assert_allclose(s.speed_true, 5.0, rtol=1e-3)
        np.testing.assert_allclose(s.yaw_rate_true, 0.06 + 0.05 * i, rtol=1e-3)


def test_odometry_ego_motion_is_the_noisy_counterpart_of_the_poses(export_root):
    """dCAP's ego motion from the tractor's wheel speed and gyro (the baselines' odometry) follows
    the true ego-pose differences within the odometry's noise, is zero at each scene's start, and
    reaches the samples (CTA input and kinematic prior) when asked for."""
    from dcap_jax import data

    root, _ = export_root
    index = reader.load_frame_index(root, check=False)
    odo, truth = reader.odometry_ego_motion(root, index), index.prev_ego_motion
    first = index.frame_index == 0
    np.testing.assert_array_equal(odo[first], 0.0)
    # 5 m/s for 0.1 s with a 1 % scale and 0.05 m/s noise; the gyro's bias is a few mrad/s.
    np.testing.assert_allclose(odo[~first, 0], truth[~first, 0], atol=0.06)
    np.testing.assert_allclose(odo[~first, 2], truth[~first, 2], atol=3e-3)
    assert np.abs(odo[~first] - truth[~first]).max() > 1e-4  # noisy, not the poses again
    poses = data.make_source(root, "val", (16, 32), truck=True)
    noisy = data.make_source(root, "val", (16, 32), truck=True, ego_motion="odometry")
    row = int(np.flatnonzero(index.frame_index[poses._rows] == 5)[0])
    np.testing.assert_allclose(noisy[row]["ego_motion"][-1], odo[poses._rows[row]], rtol=1e-5, atol=1e-6)
    assert not np.allclose(noisy[row]["kin"], poses[row]["kin"])
    with pytest.raises(ValueError, match="ego_motion must be one of"):
        data.make_source(root, "val", (16, 32), ego_motion="gnss")


def test_missing_sensors_are_named(tmp_path):
    root = str(tmp_path / "no_gnss")
    _write_export(root, with_gnss=False)
    val = runner.load_split(root, "val")
    with pytest.raises(ValueError, match="GNSS-IMU"):
        runner.scene_baselines(val.scenes[0], np.eye(4))
    one_cam = dataclasses.replace(val.scenes[0], num_cams=1)
    with pytest.raises(ValueError, match="1 camera"):
        runner.require_sensors(one_cam, need_cams=6)


def test_normalized_poses_round_trip_and_scale_alignment(splits, export_root, tmp_path):
    _, val = splits
    _, truth = export_root
    rows, scale = [], 0.37
    # An arbitrary world frame and scale, as an SfM method would return.
    W = np.eye(4)
    W[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    W[:3, 3] = [3.0, -2.0, 1.0]
    for s in val.scenes:
        T_wc = np.asarray(truth[s.name][0].T_world_cam).copy()
        T_wc[..., :3, 3] *= scale
        rows.append(W @ T_wc)
    T_world_cam = np.concatenate(rows)
    T_world_cam[1] = np.nan  # a frame the method did not reconstruct
    path = str(tmp_path / "method.npz")
    runner.save_normalized_poses(path, T_world_cam, val.scene_name, val.frame_index)
    poses = runner.load_normalized_poses(path)
    T, valid = runner.align_normalized(poses, val)
    assert not valid[1] and valid.sum() == len(valid) - 1
    err = metrics.summarize(metrics.pose_errors(np.where(valid[:, None, None], T, val.T_front_rear), val.T_front_rear),
                            valid=valid)
    assert err["dT"] < 1e-6 and err["rra_rad"] < 1e-6
    bad = str(tmp_path / "bad.npz")
    np.savez(bad, T_world_cam=T_world_cam[:, :3], scene=val.scene_name.astype(str), frame_index=val.frame_index)
    with pytest.raises(ValueError, match="T_world_cam must be"):
        runner.load_normalized_poses(bad)


@pytest.fixture(scope="module")
def experiment_outputs(export_root, tmp_path_factory):
    from experiments import plots, pose_table

    root, _ = export_root
    out = tmp_path_factory.mktemp("results")
    result = pose_table.collect(root, "all", runs=[str(out / "no_such_run")])
    paths = pose_table.write_outputs(str(out), result)
    return out, result, paths, plots.make_all(str(out))


def test_pose_table_lists_every_baseline_and_notes_missing_runs(experiment_outputs):
    out, result, paths, _ = experiment_outputs
    md = paths["md"].read_text()
    for name in runner.TABLE_ROWS:
        assert f"| {name} |" in md
    assert "skipped" in md and "no_such_run" in md
    rows = paths["csv"].read_text().strip().splitlines()
    assert rows[0].startswith("method,dT") and len(rows) == 1 + len(runner.TABLE_ROWS)
    # The table's numbers are the metrics of the saved predictions.
    from experiments.scenario_tables import load_predictions

    pred = load_predictions(str(out))
    i = list(pred["methods"]).index(runner.GNSS_HITCH)
    dT = metrics.summarize(metrics.pose_errors(pred["T_pred"][i], pred["T_gt"]))["dT"]
    row = next(r for r in rows if r.startswith(runner.GNSS_HITCH + ","))
    assert float(row.split(",")[1]) == pytest.approx(dT, rel=1e-9)


def test_scenario_tables_split_by_maneuver(experiment_outputs):
    from experiments import scenario_tables

    out, result, _, _ = experiment_outputs
    pred = scenario_tables.load_predictions(str(out))
    # The synthetic maneuvers are "straight" and "single_turn": only Straight has frames.
    pred["maneuver"] = np.where(pred["frame_index"] < NUM_FRAMES // 2, "straight", "u_turn")
    rows = scenario_tables.scenario_rows(pred)
    assert rows["Straight"][runner.STATIC]["n"] == rows["U-turn"][runner.STATIC]["n"] > 0
    assert rows["Roundabout"][runner.STATIC]["n"] == 0
    md, csv_text = scenario_tables.render(rows)
    assert "No Roundabout frame" in md and "### U-turn" in md
    assert csv_text.count("Straight,") == len(runner.TABLE_ROWS)


def test_plots_show_the_predictions(experiment_outputs, tmp_path, monkeypatch):
    """The figures' lines are the methods' binned errors and implied articulation, not just pixels."""
    from PIL import Image

    from experiments import plots, scenario_tables

    out, _, _, pngs = experiment_outputs
    assert {"error_vs_articulation.png", "error_distributions.png"} <= {p.name for p in pngs}
    for p in pngs:
        with Image.open(p) as im:
            px = np.asarray(im.convert("L"), np.float64)
        assert px.shape[0] > 300 and px.std() > 10  # a decodable, non-blank figure
    drawn = {}
    save = plots._save

    def keep(fig, path):
        drawn[path.name] = {ax_i: {ln.get_label(): (np.asarray(ln.get_xdata(), float),
                                                    np.asarray(ln.get_ydata(), float))
                                   for ln in ax.get_lines()} for ax_i, ax in enumerate(fig.axes)}
        drawn[path.name]["yticks"] = [t.get_text() for t in fig.axes[0].get_yticklabels()]
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    pred = scenario_tables.load_predictions(str(out))
    first = pred["scene"] == pred["scene"][0]
    pred["maneuver"] = np.where(first, "u_turn", pred["maneuver"])  # give the series plot a U-turn to draw
    plots.plot_error_vs_articulation(pred, tmp_path)
    plots.plot_articulation_series(pred, "u_turn", tmp_path)
    plots.plot_error_distributions(pred, tmp_path)
    errs = scenario_tables.per_method_errors(pred)
    # Error vs articulation: one line per method, each point the mean ΔT of its 5-degree bin.
    lines = drawn["error_vs_articulation.png"][0]
    assert set(lines) == {str(m) for m in pred["methods"]}
    art = np.degrees(np.abs(pred["articulation"]))
    x, y = lines[runner.GNSS_HITCH]
    for c, v in zip(x, y):
        sel = np.abs(art - c) <= plots.BIN_DEG / 2
        if sel.any():
            assert v == pytest.approx(errs[runner.GNSS_HITCH][0]["dT"][sel].mean(), rel=1e-6)
    turning = ~np.isnan(y) & (x > 5)
    assert np.all(lines[runner.STATIC][1][turning] > y[turning])
    # The series: the truth line is the articulation; the hitch estimator's implied angle follows it.
    series = drawn["articulation_u_turn.png"][0]
    np.testing.assert_allclose(series["truth"][1], np.degrees(pred["articulation"][first]), atol=1e-9)
    assert np.abs(series[runner.GNSS_HITCH][1] - series["truth"][1]).mean() < 2.0
    assert np.abs(series[runner.STATIC][1] - series["truth"][1]).mean() > 2.0
    assert drawn["error_distributions.png"]["yticks"] == [str(m) for m in pred["methods"]]


def test_implied_articulation_inverts_the_hitch_model(splits):
    from dcap_jax.baselines import hitch
    from experiments.plots import implied_articulation

    g = splits[1].scenes[0].geometry
    beta = np.linspace(-1.2, 1.2, 7)
    T = np.asarray(hitch.front_rear_from_articulation(jax.numpy.asarray(beta, jax.numpy.float32), g), np.float64)
    mounts = [np.broadcast_to(np.asarray(m, np.float64), (7, 4, 4)) for m in (g.T_tractor_front, g.T_trailer_rear)]
    assert implied_articulation(T, *mounts) == pytest.approx(beta, abs=1e-5)


def test_colmap_failures_are_counted_not_raised(splits):
    pytest.importorskip("pycolmap")
    from dcap_jax.baselines import colmap

    _, val = splits
    # The synthetic images are flat colors: SIFT finds nothing, COLMAP must report it per window.
    res = colmap.reconstruct_split(val, window=10, progress=False)
    assert len(res.windows) == sum(-(-len(s.rows) // 10) for s in val.scenes)
    assert all(w.status != "ok" and w.frames_posed == 0 for w in res.windows)
    T, valid = runner.align_normalized(res.poses, val)
    assert not valid.any()
    assert f"0 of {len(res.windows)} windows reconstructed" in res.summary()
    with pytest.raises(ValueError, match="6"):
        colmap.reconstruct_window(np.asarray([["a.jpg"]]), np.eye(3)[None].repeat(6, 0))


def test_sweep_evaluates_vmapped_cells_and_rejects_undrivable_ones(export_root):
    import jax.numpy as jnp

    from dcap_jax.baselines import hitch
    from experiments import sweep

    _, truth = export_root
    trajs = [truth[f"scene-{i:04d}"][0] for i in (0, 4)]
    rig = truth["scene-0000"][1]
    batch = jax.tree.map(lambda *x: jnp.asarray(np.stack(x), jnp.float32), *trajs)
    geom = hitch.HitchGeometry(
        hitch_in_tractor=jnp.array([synthetic.HITCH_X, 0.0, 1.2]),
        kingpin_in_trailer=jnp.array([synthetic.L2, 0.0, 1.2]),
        T_tractor_front=jnp.asarray(rig.T_tractor_cam[0], jnp.float32),
        T_trailer_rear=jnp.asarray(rig.T_trailer_cam[3], jnp.float32),
        T_tractor_gnss=gnss.unit_mounts()[0], T_trailer_gnss=gnss.unit_mounts()[1])
    geoms = jax.tree.map(lambda x: jnp.stack([x, x]), geom)
    errors = sweep.evaluate_cells(batch, geoms, jax.random.key(0))
    assert set(errors) == set(runner.BASELINES)
    for e in errors.values():
        assert e["dT"].shape == (2,) and np.all(np.isfinite(e["dT"]))
    # The tighter turn (scene 4) articulates more: static calibration must get worse there.
    assert errors[runner.STATIC]["dT"][1] > errors[runner.STATIC]["dT"][0]
    assert np.all(errors[runner.GNSS_HITCH]["dT"] < errors[runner.STATIC]["dT"][1])
    scs, notes = sweep.plan(sweep.SweepConfig(speeds=(6.0,), radii=(1.0, 30.0), trailer_types=("53ft",), duration=14.0))
    assert scs[0] is None and scs[1] is not None and len(notes) == 1
    with pytest.raises(ValueError, match="maneuver"):
        sweep.SweepConfig(maneuver="wheelie").validate()


def test_kinematic_start_rows_put_the_true_start_first(splits):
    from experiments import kinematic_start as ks

    _, val = splits
    rows = ks.start_rows(val, 0.0)
    assert set(rows) == {ks.ZERO, ks.STEADY, ks.SHARE, ks.TRUE}
    assert all(r["n"] == len(val.rows) for r in rows.values())
    assert rows[ks.SHARE]["dT"] == pytest.approx(rows[ks.ZERO]["dT"])  # a share of 0 is the zero start
    assert ks.start_rows(val, 1.0)[ks.SHARE]["dT"] == pytest.approx(rows[ks.STEADY]["dT"])
    # The synthetic val clip turns from a straight trailer: the steady state is far off, the truth is not.
    assert rows[ks.TRUE]["dT"] < 0.1 * rows[ks.STEADY]["dT"]


def test_compare_bootstraps_two_methods_of_a_predictions_file(tmp_path):
    from experiments import compare

    clip = np.repeat(np.array([f"scene-{i:04d}" for i in range(6)]), 4)
    T_gt = np.tile(np.eye(4), (len(clip), 1, 1))
    worse = T_gt.copy()
    worse[:, 0, 3] = 0.3  # 0.3 m off on every frame
    path = tmp_path / "predictions.npz"
    np.savez(path, methods=np.array(["good", "worse"]), T_pred=np.stack([T_gt, worse]), T_gt=T_gt, scene=clip)
    out = compare.compare(str(path), "good", "worse", num=200)
    assert out["dT"]["clips"] == 6 and out["dT"]["diff"] == pytest.approx(-0.3)
    assert out["dT"]["lo"] == pytest.approx(-0.3) and out["dT"]["hi"] == pytest.approx(-0.3)
    assert out["rra_rad"]["diff"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="has no method"):
        compare.compare(str(path), "good", "dCAP")


def _camera_yaw_claiming(split: runner.Split, offset: float) -> dict[str, np.ndarray]:
    """Three cameras' yaw increments of a trailer that started ``offset`` rad away from the truth
    (the hitch model on each scene's own odometry), one camera off by a gross error in one frame."""
    out = {}
    for s in split.scenes:
        beta = np.asarray(hitch.hitch_kinematics(jnp.float32(s.speed), jnp.float32(s.yaw_rate), s.geometry, dt=s.dt,
                                                 beta0=jnp.float32(s.articulation[0] + offset)))
        d = 0.5 * (s.yaw_rate[1:] + s.yaw_rate[:-1]) * s.dt - np.diff(beta)
        per = np.stack([d, d + 1e-4, d - 1e-4])
        per[2, 3] = 0.5
        out[s.name] = per
    return out


def test_trailer_vo_row_starts_where_the_trailer_cameras_put_it(export_root, splits, baseline_preds):
    root, _ = export_root
    train, val = splits
    mounts = runner.trailer_camera_mounts(root)
    assert set(mounts) == {"53ft"} and mounts["53ft"].shape == (3, 4, 4)
    # CAM_BACK's mount agrees with the workshop geometry, measured the same way on training scenes;
    # the trailer frame's origin is its axle, ahead of the rear cameras.
    np.testing.assert_allclose(mounts["53ft"][0], np.asarray(val.scenes[0].geometry.T_trailer_rear), atol=1e-5)
    assert (mounts["53ft"][:, 0, 3] < -1.0).all()
    fit = runner.fit_trailer_vo(train, _camera_yaw_claiming(train, 0.0))
    assert fit.shrink == pytest.approx(runner.fit_start_shrink(train))
    assert 0.0 < fit.meas_std < 1e-3  # the median outvotes the gross error
    # Cameras that say the trailer started 0.2 rad off: the row follows them, the odometry-only row cannot.
    offset = 0.2
    T = runner.trailer_vo_baseline(val, _camera_yaw_claiming(val, offset), fit)
    assert T.shape == (len(val.rows), 4, 4) and np.isfinite(T).all()
    claimed = np.concatenate([np.asarray(hitch.front_rear_from_articulation(hitch.hitch_kinematics(
        jnp.float32(s.speed), jnp.float32(s.yaw_rate), s.geometry, dt=s.dt,
        beta0=jnp.float32(s.articulation[0] + offset)), s.geometry), np.float64) for s in val.scenes])
    late = val.frame_index >= 8  # frame 0 knows only the prior; the evidence builds up over the clip
    to_claim = metrics.pose_errors(T, claimed)["dT"][late]
    free_to_claim = metrics.pose_errors(baseline_preds[runner.KINEMATICS_NO_GNSS], claimed)["dT"][late]
    assert to_claim.mean() < 0.05 < free_to_claim.mean()


def test_trailer_vo_gain_reads_each_cameras_share_of_the_true_yaw(splits):
    from experiments import trailer_vo_gain

    _, val = splits
    true = {s.name: runner.true_trailer_yaw_increments(val, s) for s in val.scenes}
    claimed = {n: np.stack([0.5 * d, 0.9 * d, np.where(np.arange(d.size) % 2, np.nan, d)]) for n, d in true.items()}
    g = trailer_vo_gain.gains(val, claimed, min_turn=1e-4)
    assert g["CAM_BACK"][0] == pytest.approx(0.5) and g["CAM_BACK_LEFT"][0] == pytest.approx(0.9)
    assert g["CAM_BACK_RIGHT"][0] == pytest.approx(1.0) and 0.3 < g["CAM_BACK_RIGHT"][1] < 0.7
    # The median of two cameras is their mean (0.7) where the third is missing, else 0.9.
    assert 0.7 - 1e-6 <= g["median of three"][0] <= 0.9 + 1e-6 and g["median of three"][1] == 1.0
    with pytest.raises(ValueError, match="no frame turning"):
        trailer_vo_gain.gains(val, claimed, min_turn=10.0)
    # Every camera 1 mrad high: the median of three is 1 mrad off on every frame.
    high = {n: np.stack([d + 1e-3] * 3) for n, d in true.items()}
    e = trailer_vo_gain.increment_errors(val, high, min_turn=1e-4)
    assert e["all"] == pytest.approx(1e-3) and e["turning"] == pytest.approx(1e-3)


def test_trailer_vo_increments_are_cached_per_config(splits, tmp_path, monkeypatch):
    from dcap_jax.baselines import trailer_vo

    _, val = splits
    calls = []

    def fake(paths, K, T, cfg, travel=None):
        # The trailer axle's travel goes to the wheel constraint (the default) and to no other method.
        assert T.shape == (3, 4, 4)
        assert travel.shape == (len(paths) - 1,) if cfg.method == "nonholonomic" else travel is None
        calls.append(cfg)
        return np.full((3, len(paths) - 1), float(len(calls)))

    monkeypatch.setattr(trailer_vo, "scene_camera_increments", fake)
    mounts = {"53ft": np.tile(np.eye(4), (3, 1, 1))}
    cache = str(tmp_path / "vo" / "val.npz")
    first = runner.trailer_vo_increments(val, mounts, cache=cache)
    assert len(calls) == len(val.scenes) and os.path.isfile(cache)
    again = runner.trailer_vo_increments(val, mounts, cache=cache)
    assert len(calls) == len(val.scenes)  # read back, not measured again
    for name in first:
        np.testing.assert_array_equal(again[name], first[name])
    other = runner.trailer_vo_increments(val, mounts, cfg=trailer_vo.VOConfig(method="ransac"), cache=cache)
    assert len(calls) == 2 * len(val.scenes)  # another config measures again and replaces the cache
    assert all(not np.array_equal(other[n], first[n]) for n in first)


def test_trailer_vo_travel_along_an_articulation_reaches_the_wheel_constraint(splits, tmp_path, monkeypatch):
    """``travel_along`` hands the wheel constraint the axle's travel along the given articulation,
    keeps its own cache key, and along the kinematics' own articulation is the default's travel;
    an unknown travel source is refused."""
    from dcap_jax.baselines import trailer_vo

    train, val = splits
    seen = []

    def fake(paths, K, T, cfg, travel=None):
        seen.append(travel)
        return np.zeros((3, len(paths) - 1))

    monkeypatch.setattr(trailer_vo, "scene_camera_increments", fake)
    mounts = {"53ft": np.tile(np.eye(4), (3, 1, 1))}
    cache = str(tmp_path / "vo.npz")
    runner.trailer_vo_increments(val, mounts, cache=cache, start_shrink=0.3)
    default = list(seen)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    own = {}
    for s in val.scenes:
        beta0 = hitch.steady_state_start(f32(s.speed[0]), f32(s.yaw_rate[0]), s.geometry, f32(0.3))
        own[s.name] = np.asarray(hitch.hitch_kinematics(f32(s.speed), f32(s.yaw_rate), s.geometry, dt=s.dt,
                                                        beta0=beta0))
    runner.trailer_vo_increments(val, mounts, cache=cache, start_shrink=0.3, travel_along=("own", own))
    assert len(seen) == 2 * len(val.scenes)  # another key: measured again
    for a, b in zip(default, seen[len(val.scenes):]):
        np.testing.assert_allclose(b, a, rtol=1e-5)
    bent = {n: b - 0.5 for n, b in own.items()}
    runner.trailer_vo_increments(val, mounts, cache=cache, start_shrink=0.3, travel_along=("bent", bent))
    s0 = val.scenes[0]
    np.testing.assert_allclose(seen[-len(val.scenes)], runner.axle_travel_along(s0, bent[s0.name]))
    assert not np.allclose(seen[-len(val.scenes)], default[0])
    with pytest.raises(ValueError, match="travel must be one of"):
        runner.measure_trailer_vo(train, (), str(tmp_path), travel="gnss")


def test_kinematic_start_from_the_trailer_cameras_replaces_the_prior_only(export_root, monkeypatch):
    from dcap_jax import calibrator, configs, truck_inputs

    root, _ = export_root
    index = reader.load_frame_index(root)
    zero = truck_inputs.truck_inputs(root, index)
    # Each scene's claimed articulation, frame by frame: scene number + frame / 100.
    claimed = {name: si + np.arange(int((index.scene_index == si).sum())) / 100.0
               for si, name in enumerate(index.scene_names)}
    asked = []
    monkeypatch.setattr(runner, "trailer_vo_articulation",
                        lambda r, travel="kinematics": asked.append(travel) or (claimed if r == root else None))
    vo = truck_inputs.truck_inputs(root, index, kinematic_start="trailer_vo")
    # The cue measured with the axle's travel along its own articulation is asked for by its name.
    cue = truck_inputs.truck_inputs(root, index, kinematic_start="trailer_vo_cue")
    assert asked == ["kinematics", "cue"]
    np.testing.assert_array_equal(cue["kin"], vo["kin"])
    np.testing.assert_allclose(vo["kin"][:, 0], index.scene_index + index.frame_index / 100.0, atol=1e-6)
    np.testing.assert_array_equal(vo["kin"][:, 1], zero["kin"][:, 1])  # the sensitivity is the ego motion's
    np.testing.assert_array_equal(vo["arms"], zero["arms"])
    # experiments.eval's row of that articulation without the network: each frame's claimed value
    # through the same lever arms, frames in any order.
    from experiments import eval as evaluate

    order = np.arange(len(index))[::-1]
    T = evaluate.trailer_vo_poses(root, index.scene_names, index.scene_index[order], index.frame_index[order])
    beta = (index.scene_index + index.frame_index / 100.0)[order]
    geom = runner.workshop_geometry(root)["53ft"]
    np.testing.assert_allclose(T, hitch.front_rear_from_articulation(jnp.asarray(beta, jnp.float32), geom), atol=1e-6)
    with pytest.raises(ValueError, match="kinematic_start"):
        truck_inputs.truck_inputs(root, index, kinematic_start="gnss")
    bad = configs.TrainConfig(data=configs.DataConfig(kinematic_start="gnss"))
    with pytest.raises(ValueError, match="data.kinematic_start"):
        bad.validate()
    # The streaming calibrator needs the trailer cameras' cue for such a run, and refuses one for
    # a run whose prior starts at zero.
    cfg = configs.TrainConfig(data=configs.DataConfig(kinematic_start="trailer_vo"))
    monkeypatch.setattr("dcap_jax.checkpoint.load_params", lambda run_dir, step: (None, None, cfg, None))
    with pytest.raises(ValueError, match="kinematic_start='trailer_vo'.*trailer_yaw_cue"):
        calibrator.load_calibrator("runs/some_run")
    cfg = configs.TrainConfig()
    with pytest.raises(ValueError, match="kinematic_start='zero'.*no trailer_cue"):
        calibrator.load_calibrator("runs/some_run", trailer_cue=object())
    cfg = configs.TrainConfig(data=configs.DataConfig(kinematic_start="trailer_vo_cue"))
    with pytest.raises(ValueError, match="trailer_vo_cue.*streaming cue does not measure"):
        calibrator.load_calibrator("runs/some_run", trailer_cue=object())
    cfg = configs.TrainConfig(data=configs.DataConfig(kinematic_start="lead_in"))
    with pytest.raises(ValueError, match="kinematic_start='lead_in'.*lead_in_cue"):
        calibrator.load_calibrator("runs/some_run", trailer_cue=object())
    cfg = configs.TrainConfig()
    # experiments.eval's gate reads the same cue: the member's pose within tau of straight.
    got = evaluate.trailer_vo_beta(root, index.scene_names, index.scene_index[order], index.frame_index[order])
    np.testing.assert_allclose(got, beta, atol=1e-6)
    gated = evaluate.gate_straight(np.zeros((3, 4, 4)), np.ones((3, 4, 4)), np.array([0.01, -0.03, 0.2]), 0.05)
    np.testing.assert_array_equal(gated[:, 0, 0], [1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="kinematic_start='zero', not 'trailer_vo'"):
        evaluate.evaluate_run("runs/some_run", gate_taus=(0.05,))
    with pytest.raises(ValueError, match="positive radians"):
        evaluate.evaluate_run("runs/some_run", gate_taus=(-0.05,))


def test_trailer_yaw_cue_streams_the_batch_articulation(export_root, tmp_path, monkeypatch):
    """The online cue, frame by frame from the images and odometry, gives exactly the articulation
    that the batch path (cached increments, then the start fit) gives the training data. The
    two-view step is replaced by a stand-in that reads both images and the travel, since the
    synthetic export's noise images match nothing."""
    from dcap_jax.baselines import trailer_vo
    from dcap_jax.stt4at import rig

    def keypoints(image, cfg):
        return np.array([[image.mean()]]), None

    def body_yaw(fa, fb, K, T_body_cam, cfg, travel):
        d = float(fb[0][0, 0] - fa[0][0, 0])
        return np.nan if abs(d) < 0.05 else 1e-3 * d + 0.01 * travel + 1e-4 * T_body_cam[1, 3]

    monkeypatch.setattr(trailer_vo, "keypoints", keypoints)
    monkeypatch.setattr(trailer_vo, "_body_yaw", body_yaw)
    root, _ = export_root
    cache = str(tmp_path / "vo")
    measured = []
    measure = runner.measure_trailer_vo
    monkeypatch.setattr(runner, "measure_trailer_vo", lambda *a, **k: measured.append(1) or measure(*a, **k))
    batch = runner.trailer_vo_articulation(root, cache)
    # A second source of the same export reuses it, a copy each time; a rewritten cache file is read anew.
    again = runner.trailer_vo_articulation(root, cache)
    again[next(iter(again))][:] = 99.0
    assert len(measured) == 1 and all(np.array_equal(runner.trailer_vo_articulation(root, cache)[n], b)
                                      for n, b in batch.items())
    first = sorted(os.listdir(cache))[0]
    os.utime(os.path.join(cache, first), ns=(1, 1))
    runner.trailer_vo_articulation(root, cache)
    assert len(measured) == 2
    val = runner.load_split(root, "val")
    s = val.scenes[0]
    cams = list(rig.TRAILER_CAMS)
    cue = runner.trailer_yaw_cue(root, s.trailer_type, cache, K=val.index.K[s.rows[0]][cams])
    paths = val.index.image_paths[s.rows][:, cams]
    online = [cue.step([trailer_vo.read_gray(p) for p in paths[t]], s.speed[t], s.yaw_rate[t])
              for t in range(len(s.rows))]
    np.testing.assert_array_equal(online, batch[s.name])
    # Not the prior alone: without images (no increments) the cue keeps the prior's start.
    cue.reset()
    blind = [cue.step([None] * 3, s.speed[t], s.yaw_rate[t]) for t in range(len(s.rows))]
    assert np.isnan(cue.increments).all() and abs(blind[-1] - online[-1]) > 1e-3
    with pytest.raises(ValueError, match="2 images for 3 trailer cameras"):
        cue.step([None, None], 5.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        cue.step([None] * 3, float("nan"), 0.0)


def test_lead_in_row_reads_the_can_bus_before_the_clip(export_root, tmp_path):
    """Without a CAN bus the lead-in row is absent and asking for it names the missing file; with
    one, the clip starts where the hitch model over the lead-in's odometry puts it (the records
    inside the clip are not read for the start), and dCAP's prior takes the same articulation."""
    import types as pytypes

    from dcap_jax import truck_inputs

    root, _ = export_root
    sp = runner.load_split(root, "val")
    assert not any(runner.has_lead_in(s) for s in sp.scenes)
    with pytest.raises(ValueError, match="no CAN bus lead-in.*vehicle_monitor.json"):
        runner.lead_in_kinematics(sp.scenes[0], 0.0)

    lead_root = str(tmp_path / "lead")
    shutil.copytree(root, lead_root)
    L = 30
    fi = reader.load_frame_index(lead_root)
    for i, name in enumerate(fi.scene_names):
        odo = runner.load_split(lead_root, "all").scenes[i]
        w = np.where(np.arange(L) < 15, 0.1, 0.0)
        can = {"time": np.concatenate([(np.arange(L) - L) / 10.0, np.arange(NUM_FRAMES) / 10.0]),
               "wheel_speed": np.concatenate([np.full(L, 5.0), odo.speed]),
               "gyro": np.concatenate([np.stack([0 * w, 0 * w, w], -1), np.stack([0 * odo.yaw_rate, 0 * odo.yaw_rate,
                                                                                   odo.yaw_rate], -1)]),
               "accel": np.zeros((L + NUM_FRAMES, 3))}
        export.write_can_bus(lead_root, pytypes.SimpleNamespace(name=name, index=i, can_bus=can))
    train, val = runner.load_split(lead_root, "train"), runner.load_split(lead_root, "val")
    pred = runner.run_baselines(val, runner.static_per_trailer_type(train), runner.fit_start_shrink(train))
    assert set(pred) == set(runner.TABLE_ROWS) | {runner.KINEMATICS_LEAD_IN}
    s = val.scenes[0]
    assert s.lead_speed.shape == (L,) and s.lead_yaw_rate[0] == pytest.approx(0.1)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    start = hitch.lead_in_start(f32(np.r_[s.lead_speed, s.speed[0]]), f32(np.r_[s.lead_yaw_rate, s.yaw_rate[0]]),
                                s.geometry, runner.fit_start_shrink(train), dt=s.dt)
    beta = runner.lead_in_kinematics(s, runner.fit_start_shrink(train))
    assert beta[0] == pytest.approx(float(start), abs=1e-6) and abs(beta[0]) > 0.01
    # The fused filter's prior sits one frame earlier, at the lead-in's last record.
    before = hitch.lead_in_start(f32(s.lead_speed), f32(s.lead_yaw_rate), s.geometry, runner.fit_start_shrink(train),
                                 dt=s.dt)
    assert runner.lead_in_before(s, runner.fit_start_shrink(train)) == pytest.approx(float(before), abs=1e-6)
    np.testing.assert_allclose(pred[runner.KINEMATICS_LEAD_IN][: len(s.rows)],
                               np.asarray(hitch.front_rear_from_articulation(f32(beta), s.geometry)), atol=1e-5)
    kin = truck_inputs.truck_inputs(lead_root, fi, kinematic_start="lead_in")["kin"]
    np.testing.assert_allclose(kin[s.rows, 0], beta, atol=1e-6)
    # The fused filter's start spread is the training clips' lead-in error; a scene without a start is named.
    from dcap_jax.baselines import fusion

    starts = {sc.name: float(runner.lead_in_kinematics(sc, 0.0)[0]) for sc in train.scenes}
    nz = fusion.tune_from_split(train, lead_in_starts=starts)
    rms = np.sqrt(np.mean([(starts[sc.name] - sc.articulation[0]) ** 2 for sc in train.scenes]))
    # Floored as the steady-state start's spread, not the wide prior's (0.1 rad let GNSS headings pull it).
    assert nz.beta_std == pytest.approx(max(rms, fusion.FusionNoise().beta_ss_std / 4)) and nz.beta_ss_share == 0.0
    # The simulator's body rolls out of a curve: both roof antennas move to its outside.
    rolled = fusion.tune_from_split(train, lead_in_starts=starts, body_roll=True)
    assert rolled.gnss_roll_tractor < 0 and rolled.gnss_roll_trailer < 0 and nz.gnss_roll_tractor == 0.0
    with pytest.raises(ValueError, match="lacks the training scenes"):
        fusion.tune_from_split(train, lead_in_starts={})
    # The streaming cue, fed the lead-in and then the clip, gives the same articulation.
    cue = runner.lead_in_cue(lead_root, s.trailer_type)
    for v, w in zip(s.lead_speed, s.lead_yaw_rate):
        cue.feed(v, w)
    np.testing.assert_allclose([cue.step(None, v, w) for v, w in zip(s.speed, s.yaw_rate)], beta, atol=1e-5)
