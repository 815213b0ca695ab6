"""Losses and metrics against hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dcap_jax import metrics
from dcap_jax.losses import pose_loss, quat_l1
from dcap_jax.metrics import format_pose_table, pose_errors, scale_align, summarize
from dcap_jax.stt4at import geometry


def _T(rotvec, t):
    """float64 numpy rigid transform from a rotation vector and a translation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


# CAM_BACK in CAM_FRONT: looking backwards = 180 degrees about the camera y axis, ~15 m behind.
T_REAR = _T([0.0, np.pi, 0.0], [0.3, 0.1, -15.0])


def _enc(T):
    return np.asarray(geometry.pose_to_encoding(jnp.asarray(T, jnp.float32)))


def test_translation_l1_is_mean_abs_component_error():
    target = jnp.asarray(T_REAR[None], jnp.float32)
    enc = _enc(T_REAR)
    pred = np.stack([enc, enc])[None].copy()  # (1, 2, 7)
    pred[0, 0, :3] += [1.0, -2.0, 0.5]  # iteration 0: mean |.| = 3.5 / 3
    pred[0, 1, :3] += [0.3, 0.0, 0.0]  # iteration 1: 0.1
    loss, aux = pose_loss(jnp.asarray(pred), target)
    np.testing.assert_allclose(aux["loss_trans_iters"], [3.5 / 3, 0.1], rtol=1e-5)
    np.testing.assert_allclose(aux["loss_rot_iters"], [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(aux["loss_trans"], 0.1, rtol=1e-5)
    np.testing.assert_allclose(loss, (3.5 / 3 + 0.1) / 2, rtol=1e-5)


def test_rotation_l1_ignores_quaternion_sign_and_weights_apply():
    target = jnp.asarray(T_REAR[None], jnp.float32)
    enc = _enc(T_REAR)
    flipped = enc.copy()
    flipped[3:] *= -1
    ident = enc.copy()
    ident[3:] = [1.0, 0.0, 0.0, 0.0]
    _, aux = pose_loss(jnp.asarray(np.stack([flipped, ident])[None]), target)
    # -q is the same rotation; identity vs (0, 0, +-1, 0): |1| + |1| over 4 components = 0.5.
    np.testing.assert_allclose(aux["loss_rot_iters"], [0.0, 0.5], atol=1e-6)
    loss, _ = pose_loss(jnp.asarray(ident[None, None]), target, w_trans=1.0, w_rot=2.0)
    np.testing.assert_allclose(loss, 1.0, rtol=1e-6)


def test_quat_l1_is_symmetric_in_sign():
    q = jnp.array([0.1, 0.7, -0.7, 0.1])
    p = jnp.array([0.2, 0.6, -0.7, 0.3])
    np.testing.assert_allclose(quat_l1(p, q), quat_l1(-p, q))
    np.testing.assert_allclose(quat_l1(p, q), np.abs(p - q).mean(), rtol=1e-6)


def test_pose_loss_gradient_is_finite_at_the_target():
    target = jnp.asarray(T_REAR[None], jnp.float32)
    enc = jnp.asarray(_enc(T_REAR)[None, None])
    g = jax.grad(lambda e: pose_loss(e, target)[0])(enc)
    assert np.all(np.isfinite(g))


def test_pose_loss_rejects_bad_shapes():
    with pytest.raises(ValueError, match="pose_enc"):
        pose_loss(jnp.zeros((2, 7)), jnp.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="T_target"):
        pose_loss(jnp.zeros((2, 3, 7)), jnp.zeros((3, 4, 4)))


def test_pose_errors_hand_computed():
    gt = np.stack([T_REAR, T_REAR, T_REAR])
    pred = gt.copy()
    pred[0, :3, 3] += [3.0, -4.0, 0.0]
    pred[1, :3, :3] = gt[1, :3, :3] @ Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix()
    pred[2, :3, :3] = gt[2, :3, :3] @ Rotation.from_rotvec([1e-7, 0.0, 0.0]).as_matrix()
    e = pose_errors(pred, gt)
    np.testing.assert_allclose(e["dT"], [5.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(e["dx"], [3.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(e["dy"], [4.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(e["dz"], [0.0, 0.0, 0.0], atol=1e-12)
    # The geodesic angle, accurate at 0.1 rad and at 1e-7 rad (where arccos(trace) gives 0).
    np.testing.assert_allclose(e["rra_rad"], [0.0, 0.1, 1e-7], rtol=1e-6, atol=1e-12)


def test_rra_near_180_degrees_and_matches_corrected_paper_formula():
    rng = np.random.default_rng(0)
    gt = np.stack([_T(rng.normal(size=3), rng.normal(size=3)) for _ in range(20)])
    rel = Rotation.random(20, random_state=1).as_matrix()
    pred = gt.copy()
    pred[:, :3, :3] = gt[:, :3, :3] @ rel
    rra = pose_errors(pred, gt)["rra_rad"]
    R_hat, R = pred[:, :3, :3], gt[:, :3, :3]
    formula = np.arccos(np.clip((np.trace(np.swapaxes(R_hat, 1, 2) @ R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(rra, formula, atol=1e-6)
    pred[0, :3, :3] = gt[0, :3, :3] @ Rotation.from_rotvec([0.0, np.pi - 1e-6, 0.0]).as_matrix()
    np.testing.assert_allclose(pose_errors(pred[:1], gt[:1])["rra_rad"], np.pi - 1e-6, atol=1e-9)


def test_summarize_means_groups_and_valid():
    errors = {
        "dT": np.array([1.0, 2.0, 3.0, 10.0]),
        "dx": np.array([0.1, 0.2, 0.3, 1.0]),
        "dy": np.array([0.0, 1.0, 2.0, 1.0]),
        "dz": np.array([1.0, 1.0, 1.0, 1.0]),
        "rra_rad": np.array([0.0, np.pi / 2, np.pi, 0.0]),
    }
    s = summarize(errors, groups=["u_turn", "straight", "u_turn", "straight"], valid=[True, True, True, False])
    np.testing.assert_allclose(s["dT"], 2.0)
    np.testing.assert_allclose(s["rra_rad"], np.pi / 2)
    np.testing.assert_allclose(s["rra_deg"], 90.0)
    assert s["n"] == 3
    assert list(s["groups"]) == ["u_turn", "straight"]
    np.testing.assert_allclose(s["groups"]["u_turn"]["dT"], 2.0)
    np.testing.assert_allclose(s["groups"]["u_turn"]["rra_deg"], 90.0)
    assert s["groups"]["straight"]["n"] == 1
    np.testing.assert_allclose(s["groups"]["straight"]["dy"], 1.0)
    with pytest.raises(ValueError, match="one label per frame"):
        summarize(errors, groups=["a"])


def test_format_pose_table_paper_column_order():
    rows = {"dCAP": {"dT": 0.4521, "dx": 0.061, "dy": 0.421, "dz": 0.085, "rra_rad": 0.042, "rra_deg": 2.406}}
    table = format_pose_table(rows)
    head, rule, row, _, note = table.splitlines()
    assert "Δx is lateral" in note and "Δy vertical" in note and "Δz longitudinal" in note
    assert len(format_pose_table(rows, axes_note=False).splitlines()) == 3
    assert [c.strip() for c in head.strip("|").split("|")] == ["Method", "ΔT (m)", "Δx (m)", "Δy (m)", "Δz (m)",
                                                               "RRA (rad)"]
    assert rule.count("---") == 6
    assert [c.strip() for c in row.strip("|").split("|")] == ["dCAP", "0.452", "0.061", "0.421", "0.085", "0.042"]
    assert "2.406" in format_pose_table(rows, rra_unit="deg")
    with pytest.raises(ValueError, match="lacks"):
        format_pose_table({"x": {"dT": 1.0}})


def test_scale_align_recovers_metric_scale_for_all_rig_cameras():
    rig = np.stack([np.eye(4), _T([0, 0, 0.4], [1.2, 0, 0]), _T([0, 0, -0.4], [-1.2, 0, 0])])
    gt_rear = np.stack([T_REAR, _T([0.0, 2.9, 0.1], [4.0, 0.2, -14.0])])
    gt_rig = np.asarray(geometry.propagate_rig(jnp.asarray(gt_rear), jnp.asarray(rig), 0), np.float64)
    pred = gt_rig.copy()
    pred[0, :, :3, 3] *= 0.25
    pred[1, :, :3, 3] *= 3.0
    aligned, s, valid = scale_align(pred, gt_rear, rear_index=0)
    np.testing.assert_allclose(s, [4.0, 1 / 3], rtol=1e-5)
    assert valid.all()
    np.testing.assert_allclose(aligned, gt_rig, atol=1e-4)


def test_scale_align_least_squares_and_discard():
    gt = np.stack([T_REAR, T_REAR])
    pred = gt[:, None].copy()
    pred[0, 0, :3, :3] = gt[0, :3, :3] @ Rotation.from_rotvec([0.05, 0.0, 0.0]).as_matrix()
    pred[0, 0, :3, 3] = [0.1, 0.0, -2.0]
    pred[1, 0, :3, 3] = [1e-5, 0.0, 0.0]  # unreliable baseline
    aligned, s, valid = scale_align(pred, gt, min_norm_sq=1e-6)
    # The appendix's fit on T_rear_front = inv(T_front_rear) translations.
    t_hat = np.linalg.inv(pred[0, 0])[:3, 3]
    t_star = np.linalg.inv(gt[0])[:3, 3]
    np.testing.assert_allclose(s[0], t_star @ t_hat / (t_hat @ t_hat), rtol=1e-10)
    np.testing.assert_allclose(aligned[0, 0, :3, 3], s[0] * pred[0, 0, :3, 3])
    np.testing.assert_array_equal(aligned[0, 0, :3, :3], pred[0, 0, :3, :3])
    assert valid.tolist() == [True, False] and s[1] == 1.0
    with pytest.raises(ValueError, match="rear_index"):
        scale_align(pred, gt, rear_index=2)


def test_clip_time_groups_bucket_frames_by_time_since_the_clip_start():
    labels = metrics.clip_time_groups(np.array([0, 1, 2, 3, 5, 6, 11, 12, 23]))
    assert labels.tolist() == ["frame 0", "frames 1-2", "frames 1-2", "frames 3-5", "frames 3-5",
                               "frames 6-11", "frames 6-11", "frames 12+", "frames 12+"]
    assert metrics.clip_time_labels() == ["frame 0", "frames 1-2", "frames 3-5", "frames 6-11", "frames 12+"]
    assert metrics.clip_time_groups(np.array([0, 4]), edges=(0, 4)).tolist() == ["frames 0-3", "frames 4+"]
    with pytest.raises(ValueError, match="start at 0"):
        metrics.clip_time_groups(np.array([0]), edges=(1, 3))


def test_clip_bootstrap_diff_resamples_whole_clips():
    rng = np.random.default_rng(0)
    clip = np.repeat(np.arange(20), 24)
    base = rng.gamma(2.0, 0.1, clip.shape)
    # B worse by 0.5 m on every clip: the interval excludes 0 and holds the true difference.
    worse = metrics.clip_bootstrap_diff(base, base + 0.5, clip, num=500)
    assert worse["clips"] == 20 and worse["diff"] == pytest.approx(-0.5)
    assert worse["lo"] <= -0.5 <= worse["hi"] < 0
    # B far worse on one clip only: the split mean says B is worse, the interval holds 0.
    one = base + np.where(clip == 3, 8.0, 0.0)
    lucky = metrics.clip_bootstrap_diff(base, one, clip, num=500)
    assert lucky["diff"] == pytest.approx(-8.0 / 20) and lucky["lo"] < lucky["diff"] < lucky["hi"] == 0.0
    with pytest.raises(ValueError, match="must all be"):
        metrics.clip_bootstrap_diff(base, base[:-1], clip)
