"""Baseline glue, normalized-pose alignment, COLMAP failure accounting and the experiment scripts.

One tiny analytic export (articulated_sim.nuscenes.synthetic trajectories with simulated GNSS-IMU
readings of both units) is shared by every test.
"""

import dataclasses
import os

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
