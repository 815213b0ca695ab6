"""Pose head: an MLP from the refined token to a pose-encoding delta, and the output activation."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from dcap_jax.models.layers import Dtype, Mlp
from dcap_jax.stt4at import geometry

POSE_DIM = 7  # [tx, ty, tz, qw, qx, qy, qz], see dcap_jax.stt4at.geometry


HITCH_DIM = 3  # (roll, pitch, yaw) of R_hitch, the trailer's axes in the tractor's
SCALE_DIM = 6  # Laplace scales of [t error (3), rotation-vector error (3)], fusion.pose_residual's order
# Start of the predicted scales: the order of the default run's errors (decimetres, centiradians),
# so the first steps do not spend the NLL on moving log b by several units.
LOG_SCALE_INIT = (-2.3, -2.3, -2.3, -4.6, -4.6, -4.6)  # log(0.1 m), log(0.01 rad)
LOG_SCALE_RANGE = (-9.2, 2.3)  # b in [1e-4, 10]: keeps 1 / b finite on frames the model fits exactly


class PoseHead(nn.Module):
    """``(..., C) -> (..., out_dim)`` raw delta (VGGT's ``pose_branch``: C -> C/2 -> 7), always float32."""

    dtype: Dtype = jnp.float32
    out_dim: int = POSE_DIM

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        return Mlp(c // 2, self.out_dim, self.dtype, name="mlp")(x).astype(jnp.float32)


class ScaleHead(nn.Module):
    """``(..., C) -> (..., 6)`` log Laplace scales of the pose error, clipped to ``LOG_SCALE_RANGE``.

    An MLP like :class:`PoseHead` whose output layer starts at zero, so every scale starts at
    ``LOG_SCALE_INIT``; always float32.
    """

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        h = nn.gelu(nn.Dense(c // 2, dtype=self.dtype, name="fc1")(x), approximate=False)
        raw = nn.Dense(SCALE_DIM, dtype=self.dtype, kernel_init=nn.initializers.zeros, name="fc2")(h)
        log_b = raw.astype(jnp.float32) + jnp.asarray(LOG_SCALE_INIT, jnp.float32)
        return jnp.clip(log_b, *LOG_SCALE_RANGE)


def _axis_quat(angle: jax.Array, axis: int) -> jax.Array:
    half = 0.5 * angle
    parts = [jnp.cos(half)] + [jnp.sin(half) if i == axis else jnp.zeros_like(half) for i in range(3)]
    return jnp.stack(parts, axis=-1)


def hitch_pose(rpy: jax.Array, arms: jax.Array) -> jax.Array:
    """Pose encoding of ``T_front_kingpin @ R_hitch(rpy) @ T_kingpin_rear``. ``(..., 3), (..., 2, 4, 4) -> (..., 7)``.

    The same transform as :func:`dcap_jax.baselines.hitch.front_rear_from_hitch`, composed in
    quaternions (``R_hitch = Rz(yaw) Ry(pitch) Rx(roll)``) so that the gradient never passes
    through a matrix-to-quaternion branch. The translation follows from the rotation alone.
    """
    q_hitch = geometry.quat_mul(
        geometry.quat_mul(_axis_quat(rpy[..., 2], 2), _axis_quat(rpy[..., 1], 1)), _axis_quat(rpy[..., 0], 0)
    )
    arms = jax.lax.stop_gradient(arms)
    front, rear = arms[..., 0, :, :], arms[..., 1, :, :]
    q_front, q_rear = geometry.mat_to_quat(front[..., :3, :3]), geometry.mat_to_quat(rear[..., :3, :3])
    q = geometry.quat_mul(geometry.quat_mul(q_front, q_hitch), q_rear)
    R_front_hitch = geometry.quat_to_mat(geometry.quat_mul(q_front, q_hitch))
    t = front[..., :3, 3] + jnp.einsum("...ij,...j->...i", R_front_hitch, rear[..., :3, 3])
    return jnp.concatenate([t, q], axis=-1)


def activate_pose(raw: jax.Array) -> jax.Array:
    """Metric translation unchanged, quaternion scaled to unit norm. ``(..., 7) -> (..., 7)``.

    The quaternion's sign is left free (no ``w >= 0`` canonicalisation): CAM_BACK looks backwards,
    so the target rotation sits near 180 degrees where ``w`` crosses zero and a sign flip would
    make the output discontinuous. Losses and metrics treat ``q`` and ``-q`` as equal.
    """
    q = raw[..., 3:7]
    q = q / jnp.maximum(geometry.safe_norm(q, keepdims=True), 1e-6)
    return jnp.concatenate([raw[..., :3], q], axis=-1)
