"""Training-time image augmentation for dCAP: colour jitter (hue too), small crops/scales, camera dropout.

Pure jnp functions of a PRNG key, applied inside the jitted train step to a batch
``images (B, Q, S, H, W, 3)`` float in [0, 1]::

    images, mask, K = augment_batch(key, images, camera_mask, aug_cfg, intrinsics=K)

Choices:

* One draw per (sample, camera), shared by the Q frames of the queue: a camera's exposure and
  mount do not change within 0.2 s, and CTA compares the frames of one camera.
* Crops zoom in by up to ``1 / (1 - crop)`` about a random centre and resize back to (H, W), so
  shapes never change; the pinhole intrinsics, where given, are updated to the crop (dCAP itself
  does not read intrinsics, the returned ``K`` is for models that do).
* Camera dropout blacks out a camera and clears its ``camera_mask`` entry, never every camera
  of a sample (the model rejects a sample with no camera).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Strengths of each augmentation; all zero = identity."""

    brightness: float = 0.0  # additive, uniform in [-b, b]
    contrast: float = 0.0  # factor about the image mean, uniform in [1 - c, 1 + c]
    saturation: float = 0.0  # factor about the grey value, uniform in [1 - s, 1 + s]
    crop: float = 0.0  # largest fraction of each side cropped away (then resized back)
    camera_dropout: float = 0.0  # probability that a camera of a training sample is dropped
    # Largest hue rotation, a fraction of half the colour circle: uniform in [-hue, hue] * 180 deg
    # about the grey axis (grey and each pixel's mean intensity stay). A town's palette then
    # carries no label: the test towns' colours are never seen in training.
    hue: float = 0.0

    def validate(self) -> None:
        for name in ("brightness", "contrast", "saturation", "crop", "camera_dropout", "hue"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1), got {v}")

    @property
    def active(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in dataclasses.fields(self))


def colour_jitter(key: jax.Array, images: jax.Array, cfg: AugmentConfig) -> jax.Array:
    """``images (B, Q, S, H, W, 3)`` in [0, 1] -> same shape, clipped to [0, 1]."""
    b, _, s = images.shape[:3]
    kb, kc, ks = jax.random.split(key, 3)
    shape = (b, 1, s, 1, 1, 1)
    bright = jax.random.uniform(kb, shape, minval=-cfg.brightness, maxval=cfg.brightness)
    contrast = jax.random.uniform(kc, shape, minval=1 - cfg.contrast, maxval=1 + cfg.contrast)
    sat = jax.random.uniform(ks, shape, minval=1 - cfg.saturation, maxval=1 + cfg.saturation)
    grey = images.mean(axis=-1, keepdims=True)
    x = grey + sat * (images - grey)
    if cfg.hue > 0:
        # Its own key (fold_in, not a fourth split): with hue off the draws stay those of before.
        theta = jax.random.uniform(jax.random.fold_in(key, 3), (b, s), minval=-jnp.pi * cfg.hue,
                                   maxval=jnp.pi * cfg.hue)
        x = rotate_hue(x, theta)
    mean = x.mean(axis=(-3, -2, -1), keepdims=True)
    x = mean + contrast * (x - mean) + bright
    return jnp.clip(x, 0.0, 1.0)


def rotate_hue(images: jax.Array, theta: jax.Array) -> jax.Array:
    """``images (B, Q, S, H, W, 3)`` with each (sample, camera)'s colours rotated by ``theta (B, S)``
    rad about the grey axis (Rodrigues' formula; 2 pi / 3 takes red to green, green to blue)."""
    k = jnp.full((3,), 1.0 / jnp.sqrt(3.0), images.dtype)
    cross = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], images.dtype)
    c, s = jnp.cos(theta)[..., None, None], jnp.sin(theta)[..., None, None]
    rot = c * jnp.eye(3, dtype=images.dtype) + s * cross + (1 - c) * jnp.outer(k, k)  # (B, S, 3, 3)
    return jnp.einsum("bsij,bqshwj->bqshwi", rot, images)


def random_crop(key: jax.Array, images: jax.Array, cfg: AugmentConfig,
                intrinsics: jax.Array | None = None) -> tuple[jax.Array, jax.Array | None]:
    """Zoom into a random window of every (sample, camera) and resize back.

    ``images (B, Q, S, H, W, 3)``, ``intrinsics (B, S, 3, 3)`` or None -> the same shapes.
    A window of side ``z * (H, W)`` (``z`` uniform in ``[1 - crop, 1]``) at a random offset inside
    the image maps to the full image: pixel ``u`` becomes ``(u - u0) / z``, so ``fx, fy`` scale
    by ``1 / z`` and ``cx, cy`` move to ``(c - offset) / z``.
    """
    b, q, s, h, w, c = images.shape
    kz, kx, ky = jax.random.split(key, 3)
    z = jax.random.uniform(kz, (b, s), minval=1.0 - cfg.crop, maxval=1.0)
    ox = jax.random.uniform(kx, (b, s)) * (1.0 - z) * w
    oy = jax.random.uniform(ky, (b, s)) * (1.0 - z) * h

    def one(img, zz, x0, y0):  # img (Q, H, W, 3)
        scale = jnp.stack([1.0 / zz, 1.0 / zz])
        translation = jnp.stack([-y0 / zz, -x0 / zz])
        return jax.image.scale_and_translate(img, (q, h, w, c), (1, 2), scale, translation, "linear",
                                             antialias=False)

    per_cam = jnp.moveaxis(images, 2, 1).reshape(b * s, q, h, w, c)
    out = jax.vmap(one)(per_cam, z.reshape(-1), ox.reshape(-1), oy.reshape(-1))
    out = jnp.moveaxis(out.reshape(b, s, q, h, w, c), 1, 2)
    if intrinsics is None:
        return out, None
    K = intrinsics
    inv = (1.0 / z)[..., None]
    row0 = jnp.stack([K[..., 0, 0], K[..., 0, 1], K[..., 0, 2] - ox], -1) * inv
    row1 = jnp.stack([K[..., 1, 0], K[..., 1, 1], K[..., 1, 2] - oy], -1) * inv
    return out, jnp.stack([row0, row1, K[..., 2, :]], axis=-2)


def camera_dropout(key: jax.Array, images: jax.Array, camera_mask: jax.Array | None,
                   cfg: AugmentConfig) -> tuple[jax.Array, jax.Array]:
    """Drop each camera with probability ``cfg.camera_dropout`` (at least one stays per sample).

    ``images (B, Q, S, H, W, 3)``, ``camera_mask (B, S)`` bool or None -> ``(images, mask (B, S))``.
    """
    b, s = images.shape[0], images.shape[2]
    mask = jnp.ones((b, s), bool) if camera_mask is None else camera_mask
    kd, kk = jax.random.split(key)
    keep = mask & (jax.random.uniform(kd, (b, s)) >= cfg.camera_dropout)
    # A sample left with no camera keeps one of its originally present cameras at random.
    score = jnp.where(mask, jax.random.uniform(kk, (b, s)), -1.0)
    rescue = jax.nn.one_hot(jnp.argmax(score, axis=1), s, dtype=bool)
    keep = jnp.where(keep.any(axis=1, keepdims=True), keep, rescue)
    images = jnp.where(keep[:, None, :, None, None, None], images, 0.0)
    return images, keep


def augment_batch(key: jax.Array, images: jax.Array, camera_mask: jax.Array | None, cfg: AugmentConfig,
                  intrinsics: jax.Array | None = None) -> tuple[jax.Array, jax.Array | None, jax.Array | None]:
    """Every augmentation of ``cfg`` in turn -> ``(images, camera_mask, intrinsics)``, shapes kept.

    ``camera_mask`` stays None when no camera dropout is configured and none was given.
    """
    k_col, k_crop, k_drop = jax.random.split(key, 3)
    if cfg.brightness or cfg.contrast or cfg.saturation:
        images = colour_jitter(k_col, images, cfg)
    if cfg.crop:
        images, intrinsics = random_crop(k_crop, images, cfg, intrinsics)
    if cfg.camera_dropout:
        images, camera_mask = camera_dropout(k_drop, images, camera_mask, cfg)
    return images, camera_mask, intrinsics


def class_recolour(key: jax.Array, images: jax.Array, seg: jax.Array, strength: float, num_classes: int) -> jax.Array:
    """Every class of every image tinted by its own random RGB gain, uniform in ``[1 - strength,
    1 + strength]`` per channel: ``images (N, S, H, W, 3)`` in [0, 1], ``seg (N, S, H, W)`` class
    ids -> same shape, clipped to [0, 1].

    For pretraining on simulator labels only (it needs each pixel's class): a town's palette, and
    the trailer's paint, then say nothing about the class, so a segmenter has to read shape,
    texture and where a surface sits, which carry over to towns it has never seen. Shading and
    texture within a class are kept (one gain per class and image).
    """
    n, s = images.shape[:2]
    gains = jax.random.uniform(key, (n, s, num_classes, 3), minval=1 - strength, maxval=1 + strength)
    per_pixel = jax.vmap(jax.vmap(lambda g, c: g[c]))(gains, seg)
    return jnp.clip(images * per_pixel, 0.0, 1.0)

