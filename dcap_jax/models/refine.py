"""AdaLN-guided iterative pose refinement (VGGT's camera-head pattern, 3 iterations in dCAP)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from dcap_jax.models.config import DCAPConfig
from dcap_jax.models.head import HITCH_DIM, POSE_DIM, PoseHead, ScaleHead, activate_pose, hitch_pose
from dcap_jax.models.layers import LN_EPS, Block, dtype_of

# The hitch head's angle deltas are scaled down: 0.1 rad of yaw already swings CAM_BACK by
# ~1.5 m, so unscaled deltas of the freshly initialised MLP (order 1) would start far off.
HITCH_DELTA_SCALE = 0.1


class PoseRefiner(nn.Module):
    """``token (B, C) -> pose_enc (B, iterations, 7)``, one activated pose per iteration.

    The trunk runs on the fused rear token, followed (``cfg.refine_context``) by the current
    frame's camera tokens as context; the pose is read from the first position. Each iteration
    embeds the current (gradient-stopped) pose, predicts per-channel shift, scale and gate
    ``(α, β, γ)`` from it (SiLU + Linear), modulates every position of the layer-normalised
    sequence as ``x̂ = γ ⊙ (LN(x) ⊙ (1 + β) + α) + x``, runs the ``refine_depth`` trunk blocks
    and adds the pose head's delta to the pose.

    Difference from VGGT: the pose starts from a learned ``empty_pose`` initialised to
    ``cfg.pose_prior`` and the first delta is added to it (VGGT's first prediction is the delta
    alone), so the quaternion never starts at zero norm.

    ``cfg.pose_head == "hitch"``: the refined state is the hitch rotation ``(roll, pitch, yaw)``
    instead of a free 7-D pose; each iteration adds a 3-D delta and the pose is derived through
    the rigid lever arms ``arms (B, 2, 4, 4)`` (``head.hitch_pose``), so translation and rotation
    can never disagree. ``cfg.kinematic_prior``: the start is the articulation integrated from
    ego motion, ``kin (B, 2)`` = (beta_kin, its sensitivity to the unknown start articulation,
    1 at the clip start and decaying as the truck drives), plus a learned offset; the
    sensitivity also enters the pose conditioning, so the network can tell a fresh prior from a
    settled one.

    ``cfg.uncertainty``: a :class:`ScaleHead` on the last iteration's refined token adds the log
    Laplace scales of the final pose's error; the call then returns ``(poses, log_scale (B, 6))``.
    Its input is gradient-stopped unless ``cfg.uncertainty_joint``.
    """

    cfg: DCAPConfig

    @nn.compact
    def __call__(
        self,
        token: jax.Array,
        context: jax.Array | None = None,
        context_mask: jax.Array | None = None,
        arms: jax.Array | None = None,
        kin: jax.Array | None = None,
    ) -> jax.Array | tuple[jax.Array, jax.Array]:
        """``token (B, C)``; ``context (B, S, C)`` the current camera tokens (used with
        ``cfg.refine_context``), ``context_mask (B, S)`` bool or None; ``arms (B, 2, 4, 4)`` (hitch
        head or kinematic prior), ``kin (B, 2)`` (kinematic prior) -> ``(B, I, 7)`` (and ``(B, 6)``
        with ``cfg.uncertainty``)."""
        cfg = self.cfg
        dt = dtype_of(cfg.dtype)
        b, c = token.shape
        hitch = cfg.pose_head == "hitch"
        if (hitch or cfg.kinematic_prior) and arms is None:
            raise ValueError("pose_head='hitch' and kinematic_prior need the lever arms (B, 2, 4, 4)")
        if cfg.kinematic_prior and kin is None:
            raise ValueError("kinematic_prior=True needs kin (B, 2) = (beta_kin, sensitivity)")
        token_norm = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name="token_norm")
        tok = token_norm(token)[:, None]  # (B, 1, C)
        key_mask = None
        if cfg.refine_context:
            if context is None:
                raise ValueError("refine_context=True needs the current camera tokens as context")
            tok = jnp.concatenate([tok, token_norm(context)], axis=1)  # (B, 1 + S, C)
            if context_mask is not None:
                key_mask = jnp.concatenate([jnp.ones((b, 1), bool), context_mask], axis=1)
        embed = nn.Dense(c, dtype=dt, name="embed_pose")
        modulation = nn.Dense(3 * c, dtype=dt, name="pose_modulation")
        adaln_norm = nn.LayerNorm(epsilon=LN_EPS, use_bias=False, use_scale=False, dtype=dt, name="adaln_norm")
        trunk = [
            Block(cfg.dec_heads, cfg.refine_mlp_ratio, False, cfg.ls_init, dt, cfg.attention_impl, name=f"trunk_{i}")
            for i in range(cfg.refine_depth)
        ]
        trunk_norm = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name="trunk_norm")
        head = PoseHead(dt, HITCH_DIM if hitch else POSE_DIM, name="head")

        if hitch:
            state = jnp.broadcast_to(self.param("empty_hitch", nn.initializers.zeros, (HITCH_DIM,)), (b, HITCH_DIM))
            if cfg.kinematic_prior:
                state = state.at[:, 2].add(-kin[:, 0])  # yaw of R_hitch is -beta
        elif cfg.kinematic_prior:
            prior = hitch_pose(jnp.stack([jnp.zeros(b), jnp.zeros(b), -kin[:, 0]], -1), arms)
            # pose_to_encoding's w >= 0 flips sign near 180 degrees; keep the static prior's sign.
            q_ref = jnp.asarray(cfg.pose_prior[3:], jnp.float32)
            sign = jnp.where(prior[:, 3:] @ q_ref < 0, -1.0, 1.0)[:, None]
            prior = jnp.concatenate([prior[:, :3], sign * prior[:, 3:]], axis=-1)
            state = prior + self.param("prior_offset", nn.initializers.zeros, (POSE_DIM,))
        else:
            prior = jnp.asarray(cfg.pose_prior, jnp.float32)
            empty = self.param("empty_pose", lambda _key, shape: prior.reshape(shape), (POSE_DIM,))
            state = jnp.broadcast_to(empty, (b, POSE_DIM))
        outputs = []
        for _ in range(cfg.iterations):
            cond_in = jax.lax.stop_gradient(state)
            if cfg.kinematic_prior:
                cond_in = jnp.concatenate([cond_in, kin[:, 1:2]], axis=-1)
            cond = embed(cond_in[:, None].astype(dt))
            shift, scale, gate = jnp.split(modulation(nn.silu(cond)), 3, axis=-1)
            x = gate * (adaln_norm(tok) * (1 + scale) + shift) + tok
            for blk in trunk:
                x = blk(x, key_mask=key_mask)
            feat = trunk_norm(x[:, 0])
            delta = head(feat)
            if hitch:
                state = state + HITCH_DELTA_SCALE * delta
                outputs.append(hitch_pose(state, arms))
            else:
                state = state + delta
                outputs.append(activate_pose(state))
        poses = jnp.stack(outputs, axis=1)
        if cfg.uncertainty:
            feat = feat if cfg.uncertainty_joint else jax.lax.stop_gradient(feat)
            return poses, ScaleHead(dt, name="scale_head")(feat)
        return poses
