"""experiments.fusion_table's dCAP prediction files."""

import types

import numpy as np
import pytest

from experiments import fusion_table


def test_dcap_file_round_trip_in_split_order(tmp_path):
    rng = np.random.default_rng(0)
    T = np.broadcast_to(np.eye(4), (4, 4, 4)).copy()
    T[:, 0, 3] = np.arange(4)
    var = rng.uniform(0.01, 0.1, (4, 6))
    path = str(tmp_path / "clean.npz")
    fusion_table.save_dcap(path, T, var, np.array(["b", "a", "a", "b"]), np.array([0, 1, 0, 1]))
    split = types.SimpleNamespace(scene_name=np.array(["a", "a", "b", "b", "c"], dtype=object),
                                  frame_index=np.array([0, 1, 0, 1, 0]))
    T_out, cov = fusion_table.load_dcap(path, split)
    np.testing.assert_array_equal(T_out[:4, 0, 3], [2, 1, 0, 3])
    np.testing.assert_allclose(np.diagonal(cov[0]), var[2])
    assert np.all(np.isnan(T_out[4])) and np.all(np.isnan(cov[4]))  # scene c has no prediction
    with pytest.raises(ValueError, match="cov"):
        fusion_table.save_dcap(path, T, var[:, :5], np.array(["a"] * 4), np.arange(4))


def test_vo_with_dcap_scales_or_drops_the_increments_counted_through_dcap():
    import jax.numpy as jnp

    yaw_in = {"trailer_yaw": jnp.array([np.nan, 0.01, 0.02]), "trailer_yaw_std": jnp.array([np.nan, 1e-3, 2e-3])}
    assert fusion_table.vo_with_dcap(yaw_in, 1.0) is yaw_in
    half = fusion_table.vo_with_dcap(yaw_in, 2.0**0.5)
    np.testing.assert_allclose(np.asarray(half["trailer_yaw_std"][1:]), np.array([1e-3, 2e-3]) * 2**0.5, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(half["trailer_yaw"]), np.asarray(yaw_in["trailer_yaw"]))
    dropped = fusion_table.vo_with_dcap(yaw_in, float("inf"))
    assert all(np.isnan(np.asarray(v)).all() for v in dropped.values())


def test_trailer_yaw_input_shifts_by_a_frame_and_drops_failed_cameras():
    per_camera = np.array([[0.01, 0.02, 0.03], [0.011, 0.5, 0.031], [0.012, 0.022, np.nan]])  # (3, T - 1), T = 4
    out = fusion_table.trailer_yaw_input(per_camera)
    assert out.shape == (4,) and np.isnan(out[0])
    np.testing.assert_allclose(out[1:], [0.011, 0.022, 0.0305])
    # The second trailer camera (rig.TRAILER_CAMS[1]) frozen at frame 2: its increments into and out
    # of frame 2 are dropped before the median.
    ok = np.ones((4, 6), bool)
    ok[2, fusion_table.rig.TRAILER_CAMS[1]] = False
    masked = fusion_table.trailer_yaw_input(per_camera, ok)
    np.testing.assert_allclose(masked[1:], [0.011, 0.021, 0.03])


def test_measure_trailer_vo_keeps_each_export_in_its_own_cache(monkeypatch, tmp_path):
    """A faulted copy holds the clean export's scene names: its increments must not be read from,
    or written to, the clean export's cache file."""
    from dcap_jax.baselines import runner

    caches = []
    monkeypatch.setattr(runner, "trailer_camera_mounts", lambda root, split="train": {})
    monkeypatch.setattr(runner, "trailer_vo_increments",
                        lambda sp, mounts, cfg=None, cache=None, start_shrink=0.0: caches.append(cache) or {})
    monkeypatch.setattr(runner, "fit_start_shrink", lambda train: 0.0)
    monkeypatch.setattr(runner, "fit_trailer_vo", lambda train, increments: None)
    train = types.SimpleNamespace(root="data/default", name="train")
    clean = types.SimpleNamespace(root="data/default", name="val")
    faulted = types.SimpleNamespace(root="data/faults_default/default_val_camera_drop_s0", name="val")
    runner.measure_trailer_vo(train, (clean, faulted), str(tmp_path))
    assert caches == [str(tmp_path / "default_train.npz"), str(tmp_path / "default_val.npz"),
                      str(tmp_path / "default_val_camera_drop_s0_val.npz")]


def test_the_gate_sweep_refuses_the_test_split():
    from experiments import fusion_vo_gate

    with pytest.raises(SystemExit, match="run it on val"):
        fusion_vo_gate.main(["--split", "test"])
    from experiments import fusion_dcap_sweep

    with pytest.raises(SystemExit, match="chooses on val"):
        fusion_dcap_sweep.main(["--split", "test", "--dcap", "x", "--train-dcap", "y"])
