"""AdaLN-guided iterative pose refinement (VGGT's camera-head pattern, 3 iterations in dCAP)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from dcap_jax.models.config import DCAPConfig
from dcap_jax.models.head import POSE_DIM, PoseHead, activate_pose
from dcap_jax.models.layers import LN_EPS, Block, dtype_of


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
    """

    cfg: DCAPConfig

    @nn.compact
    def __call__(
        self, token: jax.Array, context: jax.Array | None = None, context_mask: jax.Array | None = None
    ) -> jax.Array:
        """``token (B, C)``; ``context (B, S, C)`` the current camera tokens (used with
        ``cfg.refine_context``), ``context_mask (B, S)`` bool or None -> ``(B, I, 7)``."""
        cfg = self.cfg
        dt = dtype_of(cfg.dtype)
        b, c = token.shape
        token_norm = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name="token_norm")
        tok = token_norm(token)[:, None]  # (B, 1, C)
        key_mask = None
        if cfg.refine_context:
            if context is None:
                raise ValueError("refine_context=True needs the current camera tokens as context")
            tok = jnp.concatenate([tok, token_norm(context)], axis=1)  # (B, 1 + S, C)
            if context_mask is not None:
                key_mask = jnp.concatenate([jnp.ones((b, 1), bool), context_mask], axis=1)
        prior = jnp.asarray(cfg.pose_prior, jnp.float32)
        empty = self.param("empty_pose", lambda _key, shape: prior.reshape(shape), (POSE_DIM,))
        embed = nn.Dense(c, dtype=dt, name="embed_pose")
        modulation = nn.Dense(3 * c, dtype=dt, name="pose_modulation")
        adaln_norm = nn.LayerNorm(epsilon=LN_EPS, use_bias=False, use_scale=False, dtype=dt, name="adaln_norm")
        trunk = [
            Block(cfg.dec_heads, cfg.refine_mlp_ratio, False, cfg.ls_init, dt, cfg.attention_impl, name=f"trunk_{i}")
            for i in range(cfg.refine_depth)
        ]
        trunk_norm = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name="trunk_norm")
        head = PoseHead(dt, name="head")

        pose = jnp.broadcast_to(empty, (b, POSE_DIM))
        outputs = []
        for _ in range(cfg.iterations):
            cond = embed(jax.lax.stop_gradient(pose)[:, None].astype(dt))
            shift, scale, gate = jnp.split(modulation(nn.silu(cond)), 3, axis=-1)
            x = gate * (adaln_norm(tok) * (1 + scale) + shift) + tok
            for blk in trunk:
                x = blk(x, key_mask=key_mask)
            pose = pose + head(trunk_norm(x[:, 0]))
            outputs.append(activate_pose(pose))
        return jnp.stack(outputs, axis=1)
