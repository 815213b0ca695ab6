"""Geometry heads on the VGGT-shaped encoder, for pretraining it on simulator supervision.

VGGT trains its aggregator with a camera head on the camera tokens and DPT heads on the patch
tokens. :class:`GeometryNet` does the same with the encoder stub of :mod:`dcap_jax.models.encoder`
(one set of parameters under ``encoder``, exactly the tree dCAP's ``DCAP.encoder`` has), so that
after pretraining ``params["encoder"]`` drops into a dCAP model:

* :class:`CameraPoseHead`: every view's camera token -> that camera's pose in CAM_FRONT's frame,
  ``[tx, ty, tz, qw, qx, qy, qz]`` with the translation in units of ``pose_scale`` meters (VGGT
  normalises its scenes; ours have a metric scale, so a fixed one). A LayerNorm and a two-layer
  MLP: kept small on purpose, so the geometry has to be in the token dCAP reads.
* :class:`DPTHead` (twice, as VGGT's depth and point heads are separate): the encoder's levels
  (patch embedding and every frame/global pair) are projected to ``features`` channels on the
  patch grid, fused coarse to fine with residual conv units (DPT's ``FeatureFusionBlock``), then
  upsampled 2x ``upsample`` times (bilinear + 3x3 conv). DPT's reassembly to four resolutions
  (4x, 2x, 1x, 0.5x) is left out: the stub's levels all live on one patch grid of a few cells.
  The depth head outputs ``(depth, conf)`` with VGGT's activations (``exp`` and ``1 + exp``), in
  units of ``pose_scale`` meters; the segmentation head ``SEG_CLASSES`` logits.

Shapes: N frames, S cameras, H x W images, p patch size, (h, w) = (H / p, W / p) the patch grid,
output maps at ``(h 2^u, w 2^u)`` with u = ``upsample``.
"""

from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp

from dcap_jax.models.config import DCAPConfig
from dcap_jax.models.encoder import Encoder
from dcap_jax.models.layers import LN_EPS


@dataclass(frozen=True)
class HeadsConfig:
    """Sizes of the pretraining heads (they are dropped after pretraining; only the encoder stays)."""

    num_classes: int = 17  # len(articulated_sim.types.SEG_CLASSES): the truck's tractor and trailer included
    features: int = 32  # DPT channels
    upsample: int = 2  # output maps at 2^upsample x the patch grid
    pose_hidden: int = 128
    # The camera head learns a bias per camera index: which camera a token belongs to is then not
    # the token's job (views of the same street look alike), only the pose that varies, so the
    # trailer cameras' tokens must carry the articulation. Off: the checkpoints made before it.
    camera_bias: bool = False

    def validate(self) -> None:
        if self.num_classes < 2 or self.features < 1 or self.upsample < 0 or self.pose_hidden < 1:
            raise ValueError(f"bad HeadsConfig {self}: need num_classes >= 2, features >= 1, upsample >= 0, "
                             "pose_hidden >= 1")


class CameraPoseHead(nn.Module):
    """``tokens (N, S, C)`` -> ``pose_enc (N, S, 7)``: translation (scaled) and a unit quaternion.

    ``camera_bias``: a learned ``(S, hidden)`` bias per camera index after the first layer."""

    hidden: int
    camera_bias: bool = False

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        x = nn.LayerNorm(epsilon=LN_EPS, name="norm")(tokens)
        x = nn.Dense(self.hidden, name="fc1")(x)
        if self.camera_bias:
            x = x + self.param("camera_bias", nn.initializers.zeros, (tokens.shape[-2], self.hidden))
        x = nn.gelu(x, approximate=False)
        # Starts at the identity rotation, so the first steps do not fight a random quaternion.
        out = nn.Dense(7, kernel_init=nn.initializers.zeros, name="fc2")(x)
        q = out[..., 3:] + jnp.array([1.0, 0.0, 0.0, 0.0])
        q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-6)
        return jnp.concatenate([out[..., :3], q], axis=-1)


class ResidualConvUnit(nn.Module):
    """DPT's residual unit: x + conv3x3(relu(conv3x3(relu(x)))). ``(M, h, w, F)``."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.Conv(self.features, (3, 3), name="conv1")(nn.relu(x))
        h = nn.Conv(self.features, (3, 3), name="conv2")(nn.relu(h))
        return x + h


class DPTHead(nn.Module):
    """``levels``: list of ``(M, h, w, C_l)`` patch-token grids, finest semantic level last ->
    ``(M, h 2^u, w 2^u, out_channels)`` raw outputs."""

    features: int
    out_channels: int
    upsample: int

    @nn.compact
    def __call__(self, levels: list[jax.Array]) -> jax.Array:
        proj = [nn.Conv(self.features, (1, 1), name=f"proj_{i}")(lv) for i, lv in enumerate(levels)]
        x = ResidualConvUnit(self.features, name="fuse_0")(proj[-1])
        for i, lv in enumerate(reversed(proj[:-1])):
            x = ResidualConvUnit(self.features, name=f"fuse_{i + 1}")(x + ResidualConvUnit(self.features,
                                                                                             name=f"skip_{i + 1}")(lv))
        for i in range(self.upsample):
            m, h, w, f = x.shape
            x = jax.image.resize(x, (m, 2 * h, 2 * w, f), "bilinear")
            x = nn.relu(nn.Conv(self.features, (3, 3), name=f"up_{i}")(x))
        return nn.Conv(self.out_channels, (1, 1), name="out")(x)


class GeometryNet(nn.Module):
    """Encoder + camera, depth and segmentation heads. Top-level keys ``encoder``, ``camera``,
    ``depth``, ``seg``.

    ``images (N, S, H, W, 3)`` in [0, 1] -> ``{"pose_enc": (N, S, 7), "depth": (N, S, h', w'),
    "depth_conf": (N, S, h', w'), "seg_logits": (N, S, h', w', K)}``.
    """

    cfg: DCAPConfig
    heads: HeadsConfig

    def setup(self):
        self.encoder = Encoder(self.cfg)
        self.camera = CameraPoseHead(self.heads.pose_hidden, self.heads.camera_bias)
        self.depth = DPTHead(self.heads.features, 2, self.heads.upsample)
        self.seg = DPTHead(self.heads.features, self.heads.num_classes, self.heads.upsample)

    def __call__(self, images: jax.Array) -> dict[str, jax.Array]:
        n, s, h, w, _ = images.shape
        p = self.cfg.patch_size
        tokens, levels = self.encoder(images, None, features=True)
        grids = [lv.reshape(n * s, h // p, w // p, lv.shape[-1]) for lv in levels]
        d = self.depth(grids)
        seg = self.seg(grids)
        out_hw = d.shape[1:3]
        # Clipped so a bad early step cannot overflow exp (e^12 scale units is far beyond any scene).
        d = jnp.clip(d, -12.0, 12.0)
        return {
            "pose_enc": self.camera(tokens),
            "depth": jnp.exp(d[..., 0]).reshape((n, s) + out_hw),
            "depth_conf": (1.0 + jnp.exp(d[..., 1])).reshape((n, s) + out_hw),
            "seg_logits": seg.reshape((n, s) + out_hw + (seg.shape[-1],)),
        }


def output_size(cfg: DCAPConfig, heads: HeadsConfig) -> tuple[int, int]:
    """``(h', w')`` of the dense maps for the config's image size."""
    h, w = cfg.image_size
    return (h // cfg.patch_size) * 2 ** heads.upsample, (w // cfg.patch_size) * 2 ** heads.upsample
