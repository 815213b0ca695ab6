"""Baseline glue, normalized-pose alignment, COLMAP failure accounting and the experiment scripts.

One tiny analytic export (articulated_sim.nuscenes.synthetic trajectories with simulated GNSS-IMU
readings of both units) is shared by every test.
"""

import dataclasses

import jax
import numpy as np
import pytest

from articulated_sim import gnss
from articulated_sim.nuscenes import export, synthetic
from dcap_jax import metrics
from dcap_jax.baselines import sources

NUM_SCENES, NUM_FRAMES = 5, 24


def _with_trailer_rate(traj):
    """The synthetic trajectory leaves the trailer's angular velocity at zero; the gyro needs it."""
    T_wr = np.asarray(traj.T_world_trailer)
    yaw = np.unwrap(np.arctan2(T_wr[:, 1, 0], T_wr[:, 0, 0]))
    w = np.zeros((len(yaw), 3))
    w[:, 2] = np.gradient(yaw, 0.1)
    return traj.replace(trailer_angular_velocity=w)


def _write_export(root: str, with_gnss: bool = True) -> dict:
    truth = {}
    for i in range(NUM_SCENES):
        name = f"scene-{i:04d}"
        traj, rig = synthetic.synthetic_trajectory(num_frames=NUM_FRAMES, yaw_rate=0.06 + 0.05 * i)
        traj = _with_trailer_rate(traj)
        if with_gnss:
            g = gnss.simulate_gnss_imu(jax.tree.map(np.asarray, traj), jax.random.key(i))
            readings = {u: {f: np.asarray(getattr(getattr(g, u), f), np.float64) for f in ("position", "heading", "gyro")}
                        for u in ("tractor", "trailer")}
        else:
            readings = {u: {"position": np.asarray(getattr(traj, f"T_world_{u}"))[:, :3, 3]} for u in ("tractor", "trailer")}
        town_map = synthetic.synthetic_map(name, traj)
        export.write_town_map(root, town_map)
        agents = synthetic.synthetic_agents(traj)
        export.write_scene(root, export.scene_from_trajectory(
            name=name, index=i, town="Synthetic", trailer_type="53ft", traj=traj, rig=rig,
            images=synthetic.synthetic_images(NUM_FRAMES, rig.width, rig.height),
            lidar=synthetic.synthetic_lidar(traj, agents, synthetic.T_TRACTOR_LIDAR, seed=i),
            T_tractor_lidar=synthetic.T_TRACTOR_LIDAR, gnss=readings, maneuver_names=synthetic.MANEUVER_NAMES,
            agents=agents, map_name=name, world_offset=np.array([-town_map.origin[0], -town_map.origin[1], 0.0]),
        ))
        truth[name] = (traj, rig)
    export.finalize(root, "v1.0-mini", split_seed=0, manifest={"maneuvers": list(synthetic.MANEUVER_NAMES)})
    return truth


@pytest.fixture(scope="module")
def export_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("exp") / "bench")
    truth = _write_export(root)
    return root, truth


@pytest.fixture(scope="module")
def splits(export_root):
    root, _ = export_root
    return sources.load_split(root, "train"), sources.load_split(root, "val")


@pytest.fixture(scope="module")
def baseline_preds(splits):
    train, val = splits
    return sources.run_baselines(val, sources.static_per_trailer_type(train))


def test_fit_pivot_recovers_the_fifth_wheel(splits):
    g = splits[1].scenes[0].geometry
    # synthetic.py: fifth wheel 0.3 m ahead of the tractor axle, kingpin 12.3 m ahead of the trailer axle.
    assert np.asarray(g.hitch_in_tractor)[:2] == pytest.approx([synthetic.HITCH_X, 0.0], abs=0.05)
    assert np.asarray(g.kingpin_in_trailer)[:2] == pytest.approx([synthetic.L2, 0.0], abs=0.05)
    assert float(g.hitch_offset) == pytest.approx(-synthetic.HITCH_X, abs=0.05)


def test_gnss_mounts_from_readings(splits):
    g = splits[1].scenes[0].geometry
    cfg = gnss.GnssImuConfig()
    # Mean of 24 x 5 readings with 2 cm noise: well inside 2 cm.
    assert np.asarray(g.T_tractor_gnss)[:3, 3] == pytest.approx(cfg.tractor_mount, abs=0.02)
    assert np.asarray(g.T_trailer_gnss)[:3, 3] == pytest.approx(cfg.trailer_mount, abs=0.02)


def test_baselines_cover_the_split_and_use_the_articulation(splits, baseline_preds):
    _, val = splits
    gt = val.T_front_rear
    assert set(baseline_preds) == set(sources.BASELINES)
    dT = {}
    for name, T in baseline_preds.items():
        assert T.shape == gt.shape and np.all(np.isfinite(T)), name
        dT[name] = metrics.summarize(metrics.pose_errors(T, gt))["dT"]
    # Static calibration ignores articulation; the hitch-aware GNSS estimators must not.
    assert dT[sources.GNSS_HITCH] < dT[sources.STATIC]
    assert dT[sources.KINEMATICS_GNSS] < dT[sources.STATIC]
    assert dT[sources.GNSS_HITCH] < 0.5


def test_missing_sensors_are_named(tmp_path):
    root = str(tmp_path / "no_gnss")
    _write_export(root, with_gnss=False)
    val = sources.load_split(root, "val")
    with pytest.raises(ValueError, match="GNSS-IMU"):
        sources.scene_baselines(val.scenes[0], np.eye(4))
    one_cam = dataclasses.replace(val.scenes[0], num_cams=1)
    with pytest.raises(ValueError, match="1 camera"):
        sources.require_sensors(one_cam, need_cams=6)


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
    sources.save_normalized_poses(path, T_world_cam, val.scene_name, val.frame_index)
    poses = sources.load_normalized_poses(path)
    T, valid = sources.align_normalized(poses, val)
    assert not valid[1] and valid.sum() == len(valid) - 1
    err = metrics.summarize(metrics.pose_errors(np.where(valid[:, None, None], T, val.T_front_rear), val.T_front_rear),
                            valid=valid)
    assert err["dT"] < 1e-6 and err["rra_rad"] < 1e-6
    bad = str(tmp_path / "bad.npz")
    np.savez(bad, T_world_cam=T_world_cam[:, :3], scene=val.scene_name.astype(str), frame_index=val.frame_index)
    with pytest.raises(ValueError, match="T_world_cam must be"):
        sources.load_normalized_poses(bad)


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
    for name in sources.BASELINES:
        assert f"| {name} |" in md
    assert "skipped" in md and "no_such_run" in md
    rows = paths["csv"].read_text().strip().splitlines()
    assert rows[0].startswith("method,dT") and len(rows) == 1 + len(sources.BASELINES)
    # The table's numbers are the metrics of the saved predictions.
    from experiments.scenario_tables import load_predictions

    pred = load_predictions(str(out))
    i = list(pred["methods"]).index(sources.GNSS_HITCH)
    dT = metrics.summarize(metrics.pose_errors(pred["T_pred"][i], pred["T_gt"]))["dT"]
    row = next(r for r in rows if r.startswith(sources.GNSS_HITCH + ","))
    assert float(row.split(",")[1]) == pytest.approx(dT, rel=1e-9)


def test_scenario_tables_split_by_maneuver(experiment_outputs):
    from experiments import scenario_tables

    out, result, _, _ = experiment_outputs
    pred = scenario_tables.load_predictions(str(out))
    # The synthetic maneuvers are "straight" and "single_turn": only Straight has frames.
    pred["maneuver"] = np.where(pred["frame_index"] < NUM_FRAMES // 2, "straight", "u_turn")
    rows = scenario_tables.scenario_rows(pred)
    assert rows["Straight"][sources.STATIC]["n"] == rows["U-turn"][sources.STATIC]["n"] > 0
    assert rows["Roundabout"][sources.STATIC]["n"] == 0
    md, csv_text = scenario_tables.render(rows)
    assert "No Roundabout frame" in md and "### U-turn" in md
    assert csv_text.count("Straight,") == len(sources.BASELINES)


def test_plots_are_written(experiment_outputs):
    _, _, _, pngs = experiment_outputs
    names = {p.name for p in pngs}
    assert {"error_vs_articulation.png", "error_distributions.png"} <= names
    for p in pngs:
        assert p.stat().st_size > 5000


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
    T, valid = sources.align_normalized(res.poses, val)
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
        hitch_in_tractor=jnp.array([synthetic.HITCH_X, 0.0, 1.2]), kingpin_in_trailer=jnp.array([synthetic.L2, 0.0, 1.2]),
        T_tractor_front=jnp.asarray(rig.T_tractor_cam[0], jnp.float32), T_trailer_rear=jnp.asarray(rig.T_trailer_cam[3], jnp.float32),
        T_tractor_gnss=gnss.unit_mounts()[0], T_trailer_gnss=gnss.unit_mounts()[1])
    geoms = jax.tree.map(lambda x: jnp.stack([x, x]), geom)
    errors = sweep.evaluate_cells(batch, geoms, jax.random.key(0))
    assert set(errors) == set(sources.BASELINES)
    for e in errors.values():
        assert e["dT"].shape == (2,) and np.all(np.isfinite(e["dT"]))
    # The tighter turn (scene 4) articulates more: static calibration must get worse there.
    assert errors[sources.STATIC]["dT"][1] > errors[sources.STATIC]["dT"][0]
    assert np.all(errors[sources.GNSS_HITCH]["dT"] < errors[sources.STATIC]["dT"][1])
    scs, notes = sweep.plan(sweep.SweepConfig(speeds=(6.0,), radii=(1.0, 30.0), trailer_types=("53ft",), duration=14.0))
    assert scs[0] is None and scs[1] is not None and len(notes) == 1
    with pytest.raises(ValueError, match="maneuver"):
        sweep.SweepConfig(maneuver="wheelie").validate()
