"""Training objective of dCAP: L = w_trans L_trans + w_rot L_rot, both L1, averaged over iterations.

* ``L_trans``: mean absolute error of the metric translation components (PyTorch ``l1_loss``
  reduction: mean over batch and the 3 axes), in meters.
* ``L_rot``: mean absolute error of the unit quaternion ``(w, x, y, z)`` components against the
  target quaternion, taking for each sample the sign of the target closer to the prediction
  (``q`` and ``-q`` are the same rotation; CAM_BACK's target sits near 180 degrees where the
  canonical ``w >= 0`` form flips).
* Every refinement iteration is supervised with equal weight (the paper does not state
  VGGT's geometric decay), and the result is the mean over iterations.

Beyond the paper (``DCAPConfig.uncertainty``): ``w_nll`` adds the Laplace negative log-likelihood
of the final pose's 6-D error (:func:`pose_error6`) under the predicted scales ``b`` (
:func:`laplace_nll`), so the scale head learns ``b_i = E|e_i|`` given the input; with
``nll_pose_grad=False`` (``DCAPConfig.uncertainty_joint=False``) the error is gradient-stopped in the
NLL and the pose learns from the L1 terms alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dcap_jax.stt4at import geometry


def quat_l1(q_pred: jax.Array, q_true: jax.Array) -> jax.Array:
    """Sign-invariant L1 between quaternions, mean over the 4 components. ``(..., 4) x2 -> (...)``."""
    plus = jnp.abs(q_pred - q_true).mean(-1)
    minus = jnp.abs(q_pred + q_true).mean(-1)
    return jnp.minimum(plus, minus)


def pose_error6(pose_enc: jax.Array, target_enc: jax.Array) -> jax.Array:
    """``[t_pred - t_true, log(R_true^T R_pred)]`` ``(..., 6)`` of pose encodings ``(..., 7)`` x2.

    The translation error in CAM_FRONT axes (m) and the rotation vector of the predicted rotation
    relative to the true one, in CAM_BACK axes (rad): exactly
    ``dcap_jax.baselines.fusion.pose_residual(T_pred, T_true)``, the dCAP measurement noise of the
    fusion estimator. Sign-invariant in both quaternions.
    """
    q_err = geometry.quat_mul(geometry.quat_conj(target_enc[..., 3:]), pose_enc[..., 3:])
    # q and -q are one rotation: take the short way round (w >= 0) so the angle stays in [0, pi].
    q_err = jnp.where(q_err[..., :1] < 0, -q_err, q_err)
    return jnp.concatenate([pose_enc[..., :3] - target_enc[..., :3], geometry.quat_to_axis_angle(q_err)], -1)


def laplace_nll(error: jax.Array, log_scale: jax.Array) -> jax.Array:
    """Laplace negative log-likelihood ``|e| / b + log b`` (the constant ``log 2`` dropped), per element.

    ``error`` and ``log_scale`` broadcast. For a fixed set of errors the mean over them is
    minimal at ``b = mean |e|``: the predicted scale is the expected absolute error.
    """
    return jnp.abs(error) * jnp.exp(-log_scale) + log_scale


def pose_loss(
    pose_enc: jax.Array,
    T_target: jax.Array,
    w_trans: float = 1.0,
    w_rot: float = 1.0,
    log_scale: jax.Array | None = None,
    w_nll: float = 0.0,
    nll_pose_grad: bool = True,
) -> tuple[jax.Array, dict]:
    """``pose_enc (B, I, 7)`` (one pose per refinement iteration), ``T_target (B, 4, 4)``;
    ``log_scale (B, 6)`` the predicted log Laplace scales of the final pose's error (needed when
    ``w_nll > 0``).

    Returns ``(loss, aux)`` with aux ``loss_trans`` and ``loss_rot`` (of the final iteration, for
    logging) and ``loss_trans_iters`` / ``loss_rot_iters`` ``(I,)``; with the NLL also
    ``loss_nll`` (mean over batch and the 6 components).
    """
    if pose_enc.ndim != 3 or pose_enc.shape[-1] != 7:
        raise ValueError(f"pose_enc must be (B, I, 7), got {pose_enc.shape}")
    if T_target.shape != (pose_enc.shape[0], 4, 4):
        raise ValueError(f"T_target must be ({pose_enc.shape[0]}, 4, 4), got {T_target.shape}")
    target = geometry.pose_to_encoding(T_target.astype(jnp.float32))[:, None]  # (B, 1, 7)
    pose_enc = pose_enc.astype(jnp.float32)
    trans = jnp.abs(pose_enc[..., :3] - target[..., :3]).mean(-1)  # (B, I)
    rot = quat_l1(pose_enc[..., 3:], target[..., 3:])  # (B, I)
    trans_iters, rot_iters = trans.mean(0), rot.mean(0)
    loss = (w_trans * trans_iters + w_rot * rot_iters).mean()
    aux = {
        "loss_trans": trans_iters[-1],
        "loss_rot": rot_iters[-1],
        "loss_trans_iters": trans_iters,
        "loss_rot_iters": rot_iters,
    }
    if w_nll:
        if log_scale is None or log_scale.shape != (pose_enc.shape[0], 6):
            raise ValueError(f"w_nll > 0 needs log_scale ({pose_enc.shape[0]}, 6), got "
                             f"{None if log_scale is None else log_scale.shape}")
        err = pose_error6(pose_enc[:, -1], target[:, 0])
        err = err if nll_pose_grad else jax.lax.stop_gradient(err)
        nll = laplace_nll(err, log_scale.astype(jnp.float32)).mean()
        loss = loss + w_nll * nll
        aux["loss_nll"] = nll
    return loss, aux
