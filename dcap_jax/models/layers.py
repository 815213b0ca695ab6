"""Transformer building blocks shared by the encoder stub, CCA, CTA and the refinement trunk.

The layouts follow VGGT / DINOv2 (pre-norm blocks, LayerScale, GELU MLP, separate q/k/v
projections with biases) so that parameter counts at VGGT's sizes match the real model's.
All modules take a compute ``dtype`` (float32 or bfloat16) and keep parameters in float32.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

LN_EPS = 1e-6


def dtype_of(name: str) -> Dtype:
    """The compute dtype named by a config string ("float32" or "bfloat16")."""
    table = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
    if name not in table:
        raise ValueError(f"dtype must be one of {sorted(table)}, got {name!r}")
    return table[name]


class Attention(nn.Module):
    """Multi-head attention, ``(B, T, C)`` queries over ``(B, S, C)`` keys/values -> ``(B, T, C)``.

    Parameters: ``4 C^2 + 3 C`` (plus ``4 * head_dim`` with ``qk_norm``): PyTorch's
    ``nn.MultiheadAttention`` / timm's fused-qkv attention less the key bias, which cannot train.
    """

    num_heads: int
    qk_norm: bool = False
    dtype: Dtype = jnp.float32
    implementation: str | None = None

    @nn.compact
    def __call__(self, x_q: jax.Array, x_kv: jax.Array | None = None, key_mask: jax.Array | None = None) -> jax.Array:
        """``key_mask`` (B, S) bool: False keys receive no attention."""
        x_kv = x_q if x_kv is None else x_kv
        c = x_q.shape[-1]
        if c % self.num_heads:
            raise ValueError(f"width {c} is not divisible by {self.num_heads} heads")
        head_dim = c // self.num_heads
        def proj(name: str, use_bias: bool = True) -> nn.Module:
            return nn.DenseGeneral((self.num_heads, head_dim), use_bias=use_bias, dtype=self.dtype, name=name)

        # No key bias: softmax is invariant to it (q.(k + b) shifts every logit of a query
        # equally), so it would never receive a gradient.
        q, k, v = proj("query")(x_q), proj("key", use_bias=False)(x_kv), proj("value")(x_kv)
        if self.qk_norm:
            q = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name="q_norm")(q)
            k = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name="k_norm")(k)
        # The full (B, 1, T, S) mask, not a broadcastable (B, 1, 1, S) one: cuDNN's fused attention
        # refuses the latter ("Bias must have same seq length as QKV, got 1 and 4692", H100, 2026-12-22).
        mask = None if key_mask is None else jnp.broadcast_to(
            key_mask[:, None, None, :], (key_mask.shape[0], 1, x_q.shape[1], x_kv.shape[1]))
        out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=self.implementation)
        return nn.DenseGeneral(c, axis=(-2, -1), dtype=self.dtype, name="out")(out)


class Mlp(nn.Module):
    """Two-layer GELU MLP (exact GELU, as PyTorch's default). ``(..., C) -> (..., out)``."""

    hidden: int
    out: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x)
        x = nn.gelu(x, approximate=False)
        return nn.Dense(self.out, dtype=self.dtype, name="fc2")(x)


class LayerScale(nn.Module):
    """Per-channel residual scale, initialised small so deep stacks start near identity."""

    init_value: float = 0.01

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        gamma = self.param("gamma", nn.initializers.constant(self.init_value), (x.shape[-1],))
        return x * gamma.astype(x.dtype)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale (VGGT's / DINOv2's ``Block``). ``(B, T, C)``."""

    num_heads: int
    mlp_ratio: float = 4.0
    qk_norm: bool = False
    ls_init: float = 0.01
    dtype: Dtype = jnp.float32
    implementation: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, key_mask: jax.Array | None = None) -> jax.Array:
        c = x.shape[-1]
        h = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name="norm1")(x)
        h = Attention(self.num_heads, self.qk_norm, self.dtype, self.implementation, name="attn")(h, key_mask=key_mask)
        x = x + LayerScale(self.ls_init, name="ls1")(h)
        h = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name="norm2")(x)
        h = Mlp(int(c * self.mlp_ratio), c, self.dtype, name="mlp")(h)
        return x + LayerScale(self.ls_init, name="ls2")(h)
