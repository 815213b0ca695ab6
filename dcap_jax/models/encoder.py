"""A VGGT-shaped backbone stub and the file format for precomputed backbone tokens.

The paper freezes VGGT's aggregator and reads its camera tokens. This module reproduces the
aggregator's structure so that shapes, parameter counts, latency and memory are honest at VGGT's
sizes, without VGGT's weights:

* per image: patch embedding (conv p x p, stride p) + learned position embedding, then
  ``enc_patch_depth`` ViT blocks (VGGT runs a DINOv2 ViT-L here);
* one camera token and ``num_register_tokens`` register tokens are prepended to every image; as in
  VGGT there are two sets, one for the reference camera (index 0, CAM_FRONT, the frame poses are
  expressed in) and one shared by the other cameras;
* ``enc_depth`` alternating pairs of frame attention (within one image) and global attention
  (across all S images of one time step, missing cameras masked out as keys);
* the camera token of the last frame block and of the last global block are concatenated: the
  output token width is C = 2 * enc_width (2048 for VGGT-Large), as VGGT's heads receive it.

Not reproduced (no effect on shapes or parameter count beyond 0.1 %): VGGT's 2D RoPE, DINOv2's
class token and position-embedding interpolation. At ``vggt_large`` the stub has 908.4 M
parameters against VGGT's 909.1 M; its weights are random, so it is a stand-in for timing,
memory and end-to-end training on the simulator, not a pretrained backbone.

Users who run the real VGGT elsewhere store its camera tokens with :func:`save_tokens` and feed
them with ``DCAPConfig.token_input=True`` (see :func:`load_tokens`). With the official PyTorch
code those tokens are ``aggregated_tokens_list[-1][:, :, 0]`` of ``model.aggregator(images)``
(shape ``(1, S, 2048)`` for the S = 6 images of one time step in CAMERA_NAMES order, CAM_FRONT
first so that it is VGGT's reference frame); stack the frames of a sequence to ``(T, 6, 2048)``.
"""

from __future__ import annotations

import os
import tempfile

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dcap_jax.models.config import DCAPConfig
from dcap_jax.models.layers import Block, dtype_of

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Encoder(nn.Module):
    """``images (N, S, H, W, 3)`` in [0, 1], ``camera_mask (N, S)`` bool or None -> tokens ``(N, S, C)``.

    With ``features=True`` it returns ``(tokens, levels)`` as well: the patch tokens the dense
    heads of :mod:`dcap_jax.models.geometry_heads` read, ``levels[0]`` the patch embedding
    ``(N, S, P, D)`` and ``levels[1 + i]`` pair i's frame and global outputs concatenated
    ``(N, S, P, 2 D)`` (as VGGT's DPT head reads its aggregator's layers). The parameters do not
    depend on ``features``.
    """

    cfg: DCAPConfig

    @nn.compact
    def __call__(self, images: jax.Array, camera_mask: jax.Array | None = None, features: bool = False):
        cfg = self.cfg
        dt = dtype_of(cfg.dtype)
        n, s, h, w, _ = images.shape
        d = cfg.enc_width

        def block(name: str) -> Block:
            return Block(cfg.enc_heads, cfg.enc_mlp_ratio, cfg.enc_qk_norm, cfg.ls_init, dt, cfg.attention_impl,
                         name=name)

        x = (images - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        x = x.reshape(n * s, h, w, 3).astype(dt)
        p = cfg.patch_size
        x = nn.Conv(d, (p, p), strides=(p, p), padding="VALID", dtype=dt, name="patch_embed")(x)
        x = x.reshape(n * s, -1, d)
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, x.shape[1], d))
        x = x + pos.astype(dt)
        for i in range(cfg.enc_patch_depth):
            x = block(f"patch_block_{i}")(x)
        levels = [x.reshape(n, s, -1, d)]

        # Index 0 of each special-token table is for the reference camera, index 1 for the others.
        cam_tok = self.param("camera_token", nn.initializers.normal(1e-6), (2, 1, d))
        reg_tok = self.param("register_token", nn.initializers.normal(1e-6), (2, cfg.num_register_tokens, d))
        special = jnp.concatenate([cam_tok, reg_tok], axis=1)  # (2, 1 + R, d)
        special = jnp.concatenate([special[:1], jnp.broadcast_to(special[1:], (s - 1,) + special.shape[1:])])
        special = jnp.broadcast_to(special[None], (n,) + special.shape).astype(dt)  # (N, S, 1 + R, d)
        x = jnp.concatenate([special, x.reshape(n, s, -1, d)], axis=2)
        t = x.shape[2]

        global_mask = None
        if camera_mask is not None:
            global_mask = jnp.repeat(camera_mask, t, axis=1)  # (N, S * T)
        frame_out = global_out = None
        for i in range(cfg.enc_depth):
            x = block(f"frame_block_{i}")(x.reshape(n * s, t, d)).reshape(n, s, t, d)
            frame_out = x
            x = block(f"global_block_{i}")(x.reshape(n, s * t, d), key_mask=global_mask).reshape(n, s, t, d)
            global_out = x
            if features:
                levels.append(jnp.concatenate([frame_out, global_out], axis=-1)[:, :, t - levels[0].shape[2]:])
        tokens = jnp.concatenate([frame_out[:, :, 0], global_out[:, :, 0]], axis=-1).astype(jnp.float32)
        if features:
            return tokens, [lv.astype(jnp.float32) for lv in levels]
        return tokens


def save_tokens(path: str | os.PathLike, tokens: np.ndarray) -> None:
    """Write backbone camera tokens of one sequence, ``(T, S, C)`` float, as ``.npy`` (atomically).

    Frame t of the sequence is row t; cameras follow ``dcap_jax.stt4at.rig.CAMERA_NAMES``.
    """
    tokens = np.asarray(tokens)
    if tokens.ndim != 3:
        raise ValueError(f"tokens must be (T, S, C), got shape {tokens.shape}")
    if not np.all(np.isfinite(tokens)):
        raise ValueError("tokens contain NaN or Inf")
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path) or ".", suffix=".npy.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, tokens.astype(np.float32))
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def load_tokens(path: str | os.PathLike, cfg: DCAPConfig) -> np.ndarray:
    """Read a ``(T, S, C)`` token file written by :func:`save_tokens` and check it against ``cfg``."""
    tokens = np.load(os.fspath(path), mmap_mode="r")
    if tokens.ndim != 3 or tokens.shape[1:] != (cfg.num_cams, cfg.token_dim):
        raise ValueError(
            f"{path}: token file has shape {tokens.shape}, expected (T, {cfg.num_cams}, {cfg.token_dim})"
        )
    return tokens
