"""dcap_jax.stt4at.geometry against independent oracles (scipy.spatial.transform, MuJoCo's mju_ functions)
plus round-trip, composition and gradient properties."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dcap_jax.stt4at import geometry as g

N = 256
RNG = np.random.default_rng(1234)
ATOL = 2e-5  # float32 arithmetic

# Jitted once: hypothesis then calls them with fixed shapes, without retracing.
quat_to_mat = jax.jit(g.quat_to_mat)
mat_to_quat = jax.jit(g.mat_to_quat)
rotation_angle = jax.jit(g.rotation_angle)


def wxyz(q_xyzw):
    return np.concatenate([q_xyzw[..., 3:], q_xyzw[..., :3]], axis=-1)


def same_quat(a, b, atol=ATOL):
    """Quaternions equal up to sign."""
    a, b = np.asarray(a), np.asarray(b)
    err = np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))
    return np.all(err < atol), err.max()


def random_rigid(n, rng=RNG):
    R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    return np.asarray(g.se3(jnp.asarray(R, jnp.float32), jnp.asarray(rng.normal(size=(n, 3)) * 5, jnp.float32)))


def near_pi_rotations(n, rng=RNG):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.pi - 10.0 ** rng.uniform(-6, -1, size=(n, 1))
    angles[:8] = np.pi
    return Rotation.from_rotvec(axes * angles).as_matrix()


def test_quat_to_mat_matches_scipy_and_mujoco():
    q = RNG.normal(size=(N, 4))  # deliberately not unit: the function normalizes
    ours = np.asarray(quat_to_mat(jnp.asarray(q, jnp.float32)))
    np.testing.assert_allclose(ours, Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), atol=ATOL)
    for i in range(8):
        res = np.zeros(9)
        mujoco.mju_quat2Mat(res, q[i] / np.linalg.norm(q[i]))
        np.testing.assert_allclose(ours[i], res.reshape(3, 3), atol=ATOL)


@pytest.mark.parametrize("kind", ["random", "near_pi", "axis_aligned_pi"])
def test_mat_to_quat_matches_scipy_and_round_trips(kind):
    if kind == "random":
        R = Rotation.random(N, random_state=2).as_matrix()
    elif kind == "near_pi":
        R = near_pi_rotations(N)
    else:  # 180 degrees about x, y, z: the Shepperd branches other than the trace one
        R = Rotation.from_rotvec(np.pi * np.eye(3)).as_matrix()
    q = np.asarray(mat_to_quat(jnp.asarray(R, jnp.float32)))
    ok, err = same_quat(q, wxyz(Rotation.from_matrix(R).as_quat()))
    assert ok, err
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(quat_to_mat(jnp.asarray(q))), R, atol=ATOL)
    for i in range(min(4, len(R))):
        ref = np.zeros(4)
        mujoco.mju_mat2Quat(ref, R[i].reshape(-1))
        assert same_quat(q[i], ref)[0]


def test_quat_mul_matches_mujoco_and_composes_matrices():
    a = Rotation.random(N, random_state=3).as_quat()[:, [3, 0, 1, 2]]
    b = Rotation.random(N, random_state=4).as_quat()[:, [3, 0, 1, 2]]
    ab = np.asarray(g.quat_mul(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    for i in range(8):
        ref = np.zeros(4)
        mujoco.mju_mulQuat(ref, a[i], b[i])
        np.testing.assert_allclose(ab[i], ref, atol=ATOL)
    Ra, Rb = quat_to_mat(jnp.asarray(a, jnp.float32)), quat_to_mat(jnp.asarray(b, jnp.float32))
    np.testing.assert_allclose(np.asarray(quat_to_mat(jnp.asarray(ab))), np.asarray(Ra @ Rb), atol=ATOL)
    ident = np.asarray(g.quat_mul(jnp.asarray(a), g.quat_conj(jnp.asarray(a))))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (N, 1)), atol=ATOL)


def test_axis_angle_conversions_match_scipy():
    rv = RNG.normal(size=(N, 3))
    rv *= (RNG.uniform(0, np.pi - 1e-3, size=(N, 1)) / np.linalg.norm(rv, axis=-1, keepdims=True))
    q = np.asarray(g.axis_angle_to_quat(jnp.asarray(rv, jnp.float32)))
    np.testing.assert_allclose(q, wxyz(Rotation.from_rotvec(rv).as_quat(canonical=True)), atol=ATOL)
    ref = np.zeros(4)
    mujoco.mju_axisAngle2Quat(ref, rv[0] / np.linalg.norm(rv[0]), np.linalg.norm(rv[0]))
    np.testing.assert_allclose(q[0], ref, atol=ATOL)
    np.testing.assert_allclose(np.asarray(g.quat_to_axis_angle(jnp.asarray(q))), rv, atol=1e-4)
    np.testing.assert_allclose(np.asarray(g.axis_angle_to_quat(jnp.zeros(3))), [1.0, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(g.quat_to_axis_angle(jnp.array([1.0, 0, 0, 0]))), [0.0, 0, 0])


@pytest.mark.parametrize(
    "fn, x",
    [
        (lambda v: g.axis_angle_to_quat(v).sum(), jnp.zeros(3)),
        (lambda q: g.quat_to_axis_angle(q).sum(), jnp.array([1.0, 0.0, 0.0, 0.0])),
        (lambda r: g.rotation_angle(g.quat_to_mat(g.axis_angle_to_quat(r)), jnp.eye(3)), jnp.zeros(3)),
        (lambda r: g.rotation_angle(g.quat_to_mat(g.axis_angle_to_quat(r)), jnp.eye(3)), jnp.array([0.1, 0.0, 0.0])),
    ],
    ids=["axis_angle_to_quat@0", "quat_to_axis_angle@identity", "rotation_angle@identity", "rotation_angle@0.1"],
)
def test_gradients_are_finite_at_singular_points(fn, x):
    grad = np.asarray(jax.jit(jax.grad(fn))(x))
    assert np.all(np.isfinite(grad)), grad


def test_axis_angle_gradient_at_zero_is_the_small_angle_limit():
    # d q_xyz / d v = I / 2 at v = 0; d w / d v = 0.
    jac = np.asarray(jax.jit(jax.jacfwd(g.axis_angle_to_quat))(jnp.zeros(3)))
    np.testing.assert_allclose(jac, np.concatenate([np.zeros((1, 3)), 0.5 * np.eye(3)]), atol=1e-6)


def test_rpy_matches_scipy_intrinsic_zyx_and_round_trips():
    rpy = RNG.uniform(-1, 1, size=(N, 3)) * np.array([np.pi, np.pi / 2 - 1e-3, np.pi])
    R = np.asarray(g.rpy_to_mat(jnp.asarray(rpy, jnp.float32)))
    np.testing.assert_allclose(R, Rotation.from_euler("ZYX", rpy[:, ::-1]).as_matrix(), atol=ATOL)
    np.testing.assert_allclose(np.asarray(g.mat_to_rpy(jnp.asarray(R))), rpy, atol=5e-4)
    np.testing.assert_allclose(np.asarray(g.yaw_of(jnp.asarray(R))), rpy[:, 2], atol=5e-4)


@given(st.floats(-50.0, 50.0, allow_nan=False))
@settings(max_examples=50, deadline=None)
def test_wrap_angle_range_and_equivalence(a):
    w = float(g.wrap_angle(jnp.float32(a)))
    assert -np.pi - 1e-6 <= w < np.pi + 1e-6
    assert abs(np.sin(w) - np.sin(a)) < 1e-4 and abs(np.cos(w) - np.cos(a)) < 1e-4


def test_se3_inverse_relative_and_transform_points():
    Ta, Tb, Tc = random_rigid(N), random_rigid(N), random_rigid(N)
    np.testing.assert_allclose(np.asarray(g.se3_inverse(jnp.asarray(Ta))), np.linalg.inv(Ta), atol=1e-4)
    T_a_b = np.asarray(g.relative(jnp.asarray(Ta), jnp.asarray(Tb)))  # Ta, Tb are T_w_a, T_w_b
    p_b = RNG.normal(size=(N, 5, 3))
    p_w = np.asarray(g.transform_points(jnp.asarray(Tb), jnp.asarray(p_b, jnp.float32)))
    p_a = np.asarray(g.transform_points(jnp.asarray(T_a_b), jnp.asarray(p_b, jnp.float32)))
    p_a_ref = np.einsum("nij,nkj->nki", np.linalg.inv(Ta)[:, :3, :3], p_w) + np.linalg.inv(Ta)[:, None, :3, 3]
    np.testing.assert_allclose(p_a, p_a_ref, atol=1e-3)
    # T_a_c = T_a_b @ T_b_c
    T_b_c = np.asarray(g.relative(jnp.asarray(Tb), jnp.asarray(Tc)))
    np.testing.assert_allclose(T_a_b @ T_b_c, np.asarray(g.relative(jnp.asarray(Ta), jnp.asarray(Tc))), atol=1e-3)
    assert np.all(np.asarray(g.is_rigid(jnp.asarray(T_a_b))))


def test_pose_encoding_round_trip_including_rear_camera_rotations():
    T = random_rigid(N).copy()
    T[: N // 2, :3, :3] = near_pi_rotations(N // 2)
    enc = g.pose_to_encoding(jnp.asarray(T))
    assert enc.shape == (N, 7)
    np.testing.assert_allclose(np.asarray(g.encoding_to_pose(enc)), T, atol=ATOL)
    # Unnormalized quaternions are accepted by encoding_to_pose.
    scaled = enc.at[:, 3:].multiply(3.0)
    np.testing.assert_allclose(np.asarray(g.encoding_to_pose(scaled)), T, atol=ATOL)


def test_rotation_angle_matches_scipy_and_is_precise_near_zero():
    Ra = Rotation.random(N, random_state=5)
    Rb = Rotation.random(N, random_state=6)
    ours = np.asarray(rotation_angle(jnp.asarray(Ra.as_matrix(), jnp.float32),
                                     jnp.asarray(Rb.as_matrix(), jnp.float32)))
    np.testing.assert_allclose(ours, (Ra.inv() * Rb).magnitude(), atol=1e-4)
    small = Rotation.from_rotvec([[1e-3, 0, 0], [0, 2e-3, 0], [0, 0, np.pi - 1e-3]]).as_matrix()
    got = np.asarray(rotation_angle(jnp.broadcast_to(jnp.eye(3), (3, 3, 3)), jnp.asarray(small, jnp.float32)))
    np.testing.assert_allclose(got, [1e-3, 2e-3, np.pi - 1e-3], rtol=2e-3)


def test_ego_motion_hand_computed():
    prev = g.planar_pose(0.0, 0.0, jnp.pi / 2)
    cur = g.planar_pose(-1.0, 1.0, jnp.pi)
    # Facing +y, moving to (-1, 1) world = 1 m forward, 1 m to the left, turning left 90 degrees.
    np.testing.assert_allclose(np.asarray(g.ego_motion(prev, cur)), [1.0, 1.0, np.pi / 2], atol=1e-6)


def test_se2_round_trip_and_planar_motion_to_last_matches_poses():
    dp = RNG.uniform(-3, 3, size=(N, 3))
    np.testing.assert_allclose(np.asarray(g.se2_to_planar(g.se2(jnp.asarray(dp, jnp.float32)))), dp, atol=1e-5)
    # A random planar trajectory of 4 frames for 8 tractors.
    x, y, yaw = (jnp.asarray(RNG.normal(size=(8, 4)) * s, jnp.float32) for s in (5.0, 5.0, 1.0))
    T = g.planar_pose(x, y, yaw)  # (8, 4, 4, 4)
    ego_motion = jax.jit(g.ego_motion)
    ego = jnp.concatenate([jnp.zeros((8, 1, 3)), ego_motion(T[:, :-1], T[:, 1:])], axis=1)
    got = np.asarray(jax.jit(g.planar_motion_to_last)(ego))
    want = np.asarray(ego_motion(T, jnp.broadcast_to(T[:, -1:], T.shape)))
    np.testing.assert_allclose(got, want, atol=1e-4)
    np.testing.assert_array_equal(got[:, -1], 0.0)


def test_propagate_rig_matches_world_composition():
    T_world_front = random_rigid(4)
    T_world_trailer = random_rigid(4)
    rig = random_rigid(3)  # trailer-frame mounts of CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT
    T_front_cams = np.linalg.inv(T_world_front)[:, None] @ T_world_trailer[:, None] @ rig[None]
    got = np.asarray(g.propagate_rig(jnp.asarray(T_front_cams[:, 0]), jnp.asarray(rig), rear_index=0))
    np.testing.assert_allclose(got, T_front_cams, atol=1e-3)


def test_look_at_cv_axes():
    T = np.asarray(g.look_at_cv(jnp.array([0.0, 0.0, 2.0]), jnp.array([10.0, 0.0, 2.0])))
    # Looking along world +x: camera x = world right (-y), camera y = world down (-z).
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-6)
    eye = jnp.asarray(RNG.normal(size=(N, 3)), jnp.float32)
    target = jnp.asarray(RNG.normal(size=(N, 3)) * 10, jnp.float32)
    T = np.asarray(g.look_at_cv(eye, target))
    d = np.asarray(target - eye)
    np.testing.assert_allclose(T[:, :3, 2], d / np.linalg.norm(d, axis=-1, keepdims=True), atol=1e-5)
    assert np.all(T[:, 2, 1] <= 1e-6), "camera y must not point up"
    assert np.all(np.asarray(g.is_rigid(jnp.asarray(T))))


def test_intrinsics_from_fov_projects_the_fov_edge_to_the_image_edge():
    K = np.asarray(g.intrinsics_from_fov(112, 64, np.deg2rad(90.0)))
    p = np.array([np.tan(np.deg2rad(45.0)), 0.0, 1.0])
    u, v, w = K @ p
    np.testing.assert_allclose([u / w, v / w], [112.0, 32.0], atol=1e-4)


def test_mujoco_to_opencv_camera_axes():
    # An unrotated MuJoCo camera looks along world -z with +y up.
    R_cv = np.asarray(jnp.eye(3) @ g.MJ_TO_CV)
    np.testing.assert_allclose(R_cv[:, 2], [0, 0, -1])
    np.testing.assert_allclose(R_cv[:, 1], [0, -1, 0])


def test_is_rigid_rejects_non_rigid():
    T = random_rigid(4).copy()
    assert np.all(np.asarray(g.is_rigid(jnp.asarray(T))))
    scaled, mirrored, nan, last = T.copy(), T.copy(), T.copy(), T.copy()
    scaled[:, :3, :3] *= 1.1
    mirrored[:, :3, 0] *= -1
    nan[:, 0, 3] = np.nan
    last[:, 3, 0] = 0.5
    for bad in (scaled, mirrored, nan, last):
        assert not np.any(np.asarray(g.is_rigid(jnp.asarray(bad))))


@given(st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4)
       .filter(lambda v: np.linalg.norm(v) > 1e-3))
@settings(max_examples=50, deadline=None)
def test_quat_normalize_and_matrix_round_trip_property(v):
    q = g.quat_normalize(jnp.asarray(v, jnp.float32))
    assert float(q[0]) >= 0 and abs(float(jnp.linalg.norm(q)) - 1) < 1e-5
    back = mat_to_quat(quat_to_mat(q))
    assert same_quat(back, q, atol=1e-4)[0]


def test_mean_pose_matches_scipy_rotation_mean_and_averages_translations():
    rng = np.random.default_rng(3)
    base = Rotation.from_rotvec([0.2, -0.4, 1.1])
    spread = Rotation.from_rotvec(rng.normal(scale=0.05, size=(7, 3))) * base
    t = rng.normal(size=(7, 3))
    T = np.asarray(g.se3(jnp.asarray(spread.as_matrix(), jnp.float32), jnp.asarray(t, jnp.float32)))
    M = np.asarray(g.mean_pose(T))
    # scipy's mean is the quaternion-chordal one; both agree closely for rotations this close.
    np.testing.assert_allclose(M[:3, :3], spread.mean().as_matrix(), atol=2e-4)
    np.testing.assert_allclose(M[:3, 3], t.mean(0), atol=1e-5)
    assert np.asarray(g.is_rigid(jnp.asarray(M)))
    # Symmetric about one axis, the mean is exact; the axis may be a batch axis other than the first.
    pair = Rotation.from_rotvec([[0, 0, 0.3], [0, 0, -0.3]]) * base
    Tp = np.asarray(g.se3(jnp.asarray(pair.as_matrix(), jnp.float32), jnp.zeros((2, 3))))
    np.testing.assert_allclose(np.asarray(g.mean_pose(Tp[None], axis=1))[0, :3, :3], base.as_matrix(), atol=1e-5)
