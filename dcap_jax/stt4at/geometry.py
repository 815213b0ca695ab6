"""The project's one set of geometric conventions, and the pure functions that use them.

Conventions (everything in ``dcap_jax`` and ``articulated_sim`` follows them):

* Units: meters, radians, seconds.
* Quaternions are scalar-first ``(w, x, y, z)``, as in nuScenes and pyquaternion. (VGGT's pose
  encoding is scalar-last; convert at that boundary only.) Functions return unit quaternions with
  ``w >= 0`` where they produce a canonical form.
* Vehicle frames (tractor, trailer, world): x forward, y left, z up.
* Camera frames: OpenCV, x right, y down, z forward (optical axis). MuJoCo cameras look along their
  local -z with +y up; ``R_cv = R_mj @ MJ_TO_CV``.
* ``T_a_b`` is a 4x4 homogeneous transform that maps points from frame b to frame a:
  ``p_a = T_a_b @ p_b``. Hence ``T_a_c = T_a_b @ T_b_c`` and ``T_b_a = inv(T_a_b)``. A camera's pose
  in the world is ``T_world_cam``; its extrinsic (world-to-camera) matrix is ``T_cam_world``.
* The dCAP target is ``T_front_rear``: the trailer rear camera (CAM_BACK) expressed in the tractor
  front camera (CAM_FRONT) frame, ``inv(T_world_front) @ T_world_rear``.
* Pose encoding (network output): ``(..., 7) = [tx, ty, tz, qw, qx, qy, qz]``.
* Planar ego motion ``(dx, dy, dyaw)``: the tractor's motion from frame t-1 to t, expressed in the
  tractor frame at t-1.

All functions accept arbitrary leading batch dimensions and work under ``jit``/``vmap``/``grad``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MJ_TO_CV = jnp.diag(jnp.array([1.0, -1.0, -1.0]))
"""Right-multiply a MuJoCo camera rotation by this to get the OpenCV camera rotation."""

_EPS = 1e-12


def safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm whose gradient at the zero vector is zero instead of NaN.

    ``jnp.linalg.norm`` differentiates to ``x / |x| = 0 / 0`` at the origin, and the NaN survives
    any later ``maximum``/``where`` (``0 * NaN = NaN``). Identity rotations sit exactly there.
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def quat_normalize(q: jax.Array) -> jax.Array:
    """Unit quaternion with non-negative w. ``(..., 4) -> (..., 4)``."""
    q = q / jnp.maximum(safe_norm(q, keepdims=True), _EPS)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product ``a * b`` (rotate by b, then by a). ``(..., 4), (..., 4) -> (..., 4)``."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate (the inverse of a unit quaternion). ``(..., 4) -> (..., 4)``."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix of a (not necessarily unit) quaternion. ``(..., 4) -> (..., 3, 3)``."""
    q = q / jnp.maximum(safe_norm(q, keepdims=True), _EPS)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(R: jax.Array) -> jax.Array:
    """Unit quaternion (w >= 0) of a rotation matrix. ``(..., 3, 3) -> (..., 4)``.

    Branch-free Shepperd method: the four candidate solutions are computed and the numerically
    best-conditioned one (largest denominator) is selected, so it is stable near 180 degrees.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, m21 - m12, m02 - m20, m10 - m01], -1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    diag = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    idx = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(q)


def axis_angle_to_quat(axis_angle: jax.Array) -> jax.Array:
    """Quaternion of a rotation vector (axis * angle). ``(..., 3) -> (..., 4)``."""
    angle = safe_norm(axis_angle, keepdims=True)
    # sinc keeps the small-angle limit exact and differentiable at zero.
    half = 0.5 * angle
    xyz = axis_angle * 0.5 * jnp.sinc(half / jnp.pi)
    return jnp.concatenate([jnp.cos(half), xyz], axis=-1)


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """Rotation vector of a quaternion, angle in [0, pi]. ``(..., 4) -> (..., 3)``."""
    q = quat_normalize(q)
    s = safe_norm(q[..., 1:], keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    scale = jnp.where(s > 1e-9, angle / jnp.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * scale


def rpy_to_mat(rpy: jax.Array) -> jax.Array:
    """Rotation from roll, pitch, yaw (intrinsic z-y'-x'', i.e. ``Rz(yaw) Ry(pitch) Rx(roll)``).

    ``(..., 3) -> (..., 3, 3)``; the vehicle convention (x forward, y left, z up).
    """
    r, p, y = jnp.moveaxis(rpy, -1, 0)
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    return jnp.stack(
        [
            jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            jnp.stack([-sp, cp * sr, cp * cr], -1),
        ],
        axis=-2,
    )


def mat_to_rpy(R: jax.Array) -> jax.Array:
    """Inverse of :func:`rpy_to_mat` (pitch in [-pi/2, pi/2]). ``(..., 3, 3) -> (..., 3)``."""
    roll = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = jnp.arcsin(jnp.clip(-R[..., 2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return jnp.stack([roll, pitch, yaw], axis=-1)


def yaw_of(R: jax.Array) -> jax.Array:
    """Heading of a vehicle rotation (angle of its x axis in the world xy plane). ``(..., 3, 3) -> (...)``."""
    return jnp.arctan2(R[..., 1, 0], R[..., 0, 0])


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap an angle to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def se3(R: jax.Array, t: jax.Array) -> jax.Array:
    """Homogeneous transform from rotation and translation. ``(..., 3, 3), (..., 3) -> (..., 4, 4)``."""
    batch = jnp.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = jnp.broadcast_to(R, batch + (3, 3))
    t = jnp.broadcast_to(t, batch + (3,))
    top = jnp.concatenate([R, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), batch + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def se3_from_quat(q: jax.Array, t: jax.Array) -> jax.Array:
    """Homogeneous transform from a (w, x, y, z) quaternion and a translation."""
    return se3(quat_to_mat(q), t)


def se3_inverse(T: jax.Array) -> jax.Array:
    """Inverse of a rigid transform, without a general matrix inverse. ``(..., 4, 4) -> (..., 4, 4)``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    return se3(Rt, -jnp.einsum("...ij,...j->...i", Rt, t))


def mean_pose(T: jax.Array, axis: int = 0) -> jax.Array:
    """Chordal mean of rigid transforms ``(..., 4, 4)`` along ``axis``: the mean translation and the
    rotation nearest (Frobenius) to the mean rotation matrix, its SVD projection onto SO(3). For
    rotations within a few degrees of each other it agrees with the geodesic (Karcher) mean to
    second order, without iterating."""
    T = jnp.asarray(T)
    axis = axis % (T.ndim - 2)
    t = jnp.mean(T[..., :3, 3], axis=axis)
    U, _, Vt = jnp.linalg.svd(jnp.mean(T[..., :3, :3], axis=axis))
    # det(U Vt) = -1 would be a reflection: flip the last singular direction instead.
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    U = U.at[..., :, 2].multiply(d[..., None])
    return se3(U @ Vt, t)


def relative(T_w_a: jax.Array, T_w_b: jax.Array) -> jax.Array:
    """``T_a_b = inv(T_w_a) @ T_w_b``: frame b expressed in frame a."""
    return se3_inverse(T_w_a) @ T_w_b


def pose_error(T_pred: jax.Array, T_ref: jax.Array) -> jax.Array:
    """``[t_pred - t_ref, log(R_ref^T R_pred)]``: the 6-D error of poses ``(..., 4, 4)`` against
    reference poses, ``-> (..., 6)``. Translation in the poses' parent frame (m), then the rotation
    vector of the predicted rotation in the reference's frame (rad, angle in [0, pi]). The one
    convention of dCAP's predicted error scales and of the fusion estimator's dCAP measurement."""
    dR = jnp.swapaxes(T_ref[..., :3, :3], -1, -2) @ T_pred[..., :3, :3]
    return jnp.concatenate([T_pred[..., :3, 3] - T_ref[..., :3, 3], quat_to_axis_angle(mat_to_quat(dR))], -1)


def transform_points(T_a_b: jax.Array, p_b: jax.Array) -> jax.Array:
    """Map points from frame b to frame a. ``(..., 4, 4), (..., N, 3) -> (..., N, 3)``."""
    return jnp.einsum("...ij,...nj->...ni", T_a_b[..., :3, :3], p_b) + T_a_b[..., None, :3, 3]


def pose_to_encoding(T: jax.Array) -> jax.Array:
    """``(..., 4, 4) -> (..., 7)`` as ``[tx, ty, tz, qw, qx, qy, qz]`` (w >= 0)."""
    return jnp.concatenate([T[..., :3, 3], mat_to_quat(T[..., :3, :3])], axis=-1)


def encoding_to_pose(enc: jax.Array) -> jax.Array:
    """``(..., 7) -> (..., 4, 4)``; the quaternion part need not be normalized."""
    return se3_from_quat(enc[..., 3:7], enc[..., :3])


def rotation_angle(R_a: jax.Array, R_b: jax.Array) -> jax.Array:
    """Geodesic angle between rotations, ``arccos((tr(R_a^T R_b) - 1) / 2)`` in [0, pi].

    Computed through the quaternion of the relative rotation (atan2 form) because arccos loses all
    precision near zero, which is exactly where good calibrations live. ``(..., 3, 3) x2 -> (...)``.
    """
    q = mat_to_quat(jnp.swapaxes(R_a, -1, -2) @ R_b)
    return 2.0 * jnp.arctan2(safe_norm(q[..., 1:]), jnp.abs(q[..., 0]))


def planar_pose(x: jax.Array, y: jax.Array, yaw: jax.Array, z: jax.Array | float = 0.0) -> jax.Array:
    """A vehicle pose in the world from position and heading. Scalars or ``(...)`` -> ``(..., 4, 4)``."""
    x, y, yaw = jnp.broadcast_arrays(jnp.asarray(x), jnp.asarray(y), jnp.asarray(yaw))
    z = jnp.broadcast_to(jnp.asarray(z, dtype=x.dtype), x.shape)
    zeros = jnp.zeros_like(yaw)
    return se3(rpy_to_mat(jnp.stack([zeros, zeros, yaw], -1)), jnp.stack([x, y, z], -1))


def ego_motion(T_world_prev: jax.Array, T_world_cur: jax.Array) -> jax.Array:
    """Planar ego motion ``(dx, dy, dyaw)`` from prev to cur, in the prev vehicle frame.

    ``(..., 4, 4) x2 -> (..., 3)``. This is the ``Δp`` that CTA's ego-motion alignment consumes.
    """
    T = relative(T_world_prev, T_world_cur)
    return jnp.stack([T[..., 0, 3], T[..., 1, 3], yaw_of(T[..., :3, :3])], axis=-1)


def look_at_cv(eye: jax.Array, target: jax.Array, up: jax.Array = jnp.array([0.0, 0.0, 1.0])) -> jax.Array:
    """``T_world_cam`` of an OpenCV camera at ``eye`` looking at ``target``. ``(..., 3) -> (..., 4, 4)``."""
    z = target - eye
    z = z / jnp.linalg.norm(z, axis=-1, keepdims=True)
    x = jnp.cross(z, up)
    x = x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), _EPS)
    y = jnp.cross(z, x)
    return se3(jnp.stack([x, y, z], axis=-1), eye)


def intrinsics_from_fov(width: int, height: int, hfov: float) -> jax.Array:
    """Pinhole intrinsics for a horizontal field of view (square pixels, centered). ``-> (3, 3)``."""
    fx = 0.5 * width / jnp.tan(0.5 * hfov)
    return jnp.array([[fx, 0.0, 0.5 * width], [0.0, fx, 0.5 * height], [0.0, 0.0, 1.0]])


def is_rigid(T: jax.Array, atol: float = 1e-4) -> jax.Array:
    """Whether each ``(..., 4, 4)`` is a proper rigid transform (orthonormal, det +1, last row 0001)."""
    R = T[..., :3, :3]
    eye = jnp.eye(3, dtype=T.dtype)
    ortho = jnp.all(jnp.abs(jnp.swapaxes(R, -1, -2) @ R - eye) < atol, axis=(-1, -2))
    det = jnp.abs(jnp.linalg.det(R) - 1.0) < atol
    last = jnp.all(jnp.abs(T[..., 3, :] - jnp.array([0.0, 0.0, 0.0, 1.0], dtype=T.dtype)) < atol, axis=-1)
    finite = jnp.all(jnp.isfinite(T), axis=(-1, -2))
    return ortho & det & last & finite


def se2(dp: jax.Array) -> jax.Array:
    """Homogeneous 2D transform of a planar pose ``(x, y, yaw)``. ``(..., 3) -> (..., 3, 3)``."""
    x, y, yaw = jnp.moveaxis(dp, -1, 0)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    one, zero = jnp.ones_like(x), jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([c, -s, x], -1), jnp.stack([s, c, y], -1), jnp.stack([zero, zero, one], -1)], axis=-2
    )


def se2_to_planar(M: jax.Array) -> jax.Array:
    """Inverse of :func:`se2`. ``(..., 3, 3) -> (..., 3)`` as ``(x, y, yaw)``, yaw in (-pi, pi]."""
    return jnp.stack([M[..., 0, 2], M[..., 1, 2], jnp.arctan2(M[..., 1, 0], M[..., 0, 0])], axis=-1)


def planar_motion_to_last(ego: jax.Array) -> jax.Array:
    """Motion from every frame of a queue to its last frame, each in its own frame.

    ``ego (..., Q, 3)``: ``ego[..., q, :]`` is the planar motion from frame q-1 to q in frame q-1
    (``ego[..., 0, :]`` is unused). Returns ``(..., Q, 3)`` whose row q is the pose of frame Q-1 in
    frame q, i.e. ``se2(ego[q+1]) @ ... @ se2(ego[Q-1])``; the last row is zero.
    """
    q_len = ego.shape[-2]
    acc = jnp.broadcast_to(jnp.eye(3, dtype=ego.dtype), ego.shape[:-2] + (3, 3))
    rows = [acc]
    for q in range(q_len - 1, 0, -1):
        acc = se2(ego[..., q, :]) @ acc
        rows.append(acc)
    return se2_to_planar(jnp.stack(rows[::-1], axis=-3))


def propagate_rig(T_front_rear: jax.Array, T_trailer_cam: jax.Array, rear_index: int) -> jax.Array:
    """Poses of all trailer-rig cameras in the front-camera frame from the rear camera's pose.

    ``T_front_rear (..., 4, 4)``, ``T_trailer_cam (K, 4, 4)`` the fixed mounts of the rig's cameras
    in the trailer frame, ``rear_index`` the row of CAM_BACK in it -> ``(..., K, 4, 4)`` with
    ``T_front_k = T_front_rear @ inv(T_trailer_rear) @ T_trailer_k``.
    """
    T_rear_cam = se3_inverse(T_trailer_cam[rear_index]) @ T_trailer_cam  # (K, 4, 4)
    return T_front_rear[..., None, :, :] @ T_rear_cam
