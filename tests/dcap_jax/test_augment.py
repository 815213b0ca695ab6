"""Training augmentations: shapes and masks kept, crops move pixels as the intrinsics say."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcap_jax import augment

B, Q, S, H, W = 2, 3, 6, 16, 24


def _images(key=0):
    return jax.random.uniform(jax.random.key(key), (B, Q, S, H, W, 3))


def test_identity_when_off():
    images = _images()
    out, mask, K = augment.augment_batch(jax.random.key(1), images, None, augment.AugmentConfig())
    np.testing.assert_array_equal(out, images)
    assert mask is None and K is None


def test_shapes_and_masks_are_kept():
    cfg = augment.AugmentConfig(brightness=0.2, contrast=0.3, saturation=0.3, crop=0.2, camera_dropout=0.5)
    images = _images()
    given = jnp.ones((B, S), bool).at[0, 1:].set(False)  # sample 0 has only CAM_FRONT
    K = jnp.tile(jnp.array([[20.0, 0.0, 12.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]]), (B, S, 1, 1))
    out, mask, K2 = jax.jit(lambda k: augment.augment_batch(k, images, given, cfg, K))(jax.random.key(2))
    assert out.shape == images.shape and out.dtype == images.dtype
    assert mask.shape == (B, S) and mask.dtype == jnp.bool_ and K2.shape == K.shape
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    assert bool(mask.any(axis=1).all()), "every sample keeps a camera"
    assert not bool((mask & ~given).any()), "dropout never revives a missing camera"
    np.testing.assert_array_equal(mask[0], given[0])  # its only camera cannot be dropped
    np.testing.assert_array_equal(out[~mask[:, None].repeat(Q, 1)], 0.0)
    # One draw per camera, shared over the queue: the jitter is the same for identical frames.
    same = jnp.broadcast_to(images[:, :1], images.shape)
    jit = augment.colour_jitter(jax.random.key(3), same, cfg)
    np.testing.assert_allclose(jit[:, 0], jit[:, 2], atol=1e-6)


def test_dropout_rate():
    cfg = augment.AugmentConfig(camera_dropout=0.25)
    images = jnp.ones((64, 1, S, 2, 2, 3))
    _, mask = augment.camera_dropout(jax.random.key(4), images, None, cfg)
    assert 0.6 < float(mask.mean()) < 0.9


def test_crop_moves_a_pixel_where_the_new_intrinsics_project_it():
    cfg = augment.AugmentConfig(crop=0.3)
    img = jnp.zeros((1, 1, 1, 64, 112, 3)).at[0, 0, 0, 20, 30].set(1.0)
    K = jnp.array([[[[50.0, 0.0, 56.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]]]])
    ray = jnp.linalg.solve(K[0, 0], jnp.array([30.5, 20.5, 1.0]))  # pixel centre (corner convention)
    for seed in range(3):
        out, K2 = augment.random_crop(jax.random.key(seed), img, cfg, K)
        u, v, _ = K2[0, 0] @ ray
        y, x = np.unravel_index(int(jnp.argmax(out[0, 0, 0, ..., 0])), (64, 112))
        assert abs(x + 0.5 - float(u)) <= 1.0 and abs(y + 0.5 - float(v)) <= 1.0


def test_bad_strength_is_refused():
    with pytest.raises(ValueError, match="augment.crop"):
        augment.AugmentConfig(crop=1.5).validate()


def test_class_recolour_tints_each_class_of_each_image_by_one_gain():
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(0.2, 0.6, (2, 3, 8, 10, 3)), jnp.float32)
    seg = jnp.asarray(rng.integers(0, 4, (2, 3, 8, 10)), jnp.int32)
    out = np.asarray(augment.class_recolour(jax.random.key(1), images, seg, 0.5, num_classes=4))
    ratio = out / np.asarray(images)  # no clipping: 0.6 * 1.5 < 1
    for n in range(2):
        for s in range(3):
            gains = []
            for c in range(4):
                r = ratio[n, s][np.asarray(seg[n, s]) == c]
                np.testing.assert_allclose(r, np.broadcast_to(r[0], r.shape), rtol=1e-5)  # one gain per class
                assert np.all((r >= 0.5 - 1e-6) & (r <= 1.5 + 1e-6))
                gains.append(r[0])
            assert len({tuple(np.round(g, 4)) for g in gains}) == 4  # classes differ
    # another image, same class: another gain
    assert not np.allclose(ratio[0, 0][np.asarray(seg[0, 0]) == 1][0], ratio[0, 1][np.asarray(seg[0, 1]) == 1][0])
    np.testing.assert_allclose(augment.class_recolour(jax.random.key(1), images, seg, 0.0, 4), images)


def test_hue_turns_colours_about_the_grey_axis_and_leaves_the_other_draws():
    rgb = jnp.zeros((1, 1, 2, 1, 2, 3)).at[0, 0, 0, 0, 0].set(jnp.array([1.0, 0.0, 0.0]))
    rgb = rgb.at[0, 0, :, 0, 1].set(0.4)  # a grey pixel in both cameras
    out = augment.rotate_hue(rgb, jnp.array([[2 * jnp.pi / 3, 0.3]]))
    np.testing.assert_allclose(out[0, 0, 0, 0, 0], [0.0, 1.0, 0.0], atol=1e-6)  # red -> green
    np.testing.assert_allclose(out[0, 0, :, 0, 1], 0.4, atol=1e-6)  # grey stays grey
    images = _images()
    turned = augment.rotate_hue(images, jax.random.uniform(jax.random.key(5), (B, S), minval=-3.0, maxval=3.0))
    np.testing.assert_allclose(turned.mean(-1), images.mean(-1), atol=1e-6)  # each pixel's intensity
    # With hue on, brightness, contrast and saturation draw as they did without it.
    base = augment.AugmentConfig(brightness=0.2, contrast=0.2, saturation=0.2)
    key = jax.random.key(6)
    grey = jnp.broadcast_to(images.mean(-1, keepdims=True), images.shape)  # hue does nothing to grey
    np.testing.assert_allclose(augment.colour_jitter(key, grey, dataclasses.replace(base, hue=0.5)),
                               augment.colour_jitter(key, grey, base), atol=1e-6)
    assert float(jnp.abs(augment.colour_jitter(key, images, dataclasses.replace(base, hue=0.5))
                         - augment.colour_jitter(key, images, base)).max()) > 0.05
    with pytest.raises(ValueError, match="augment.hue"):
        augment.AugmentConfig(hue=1.0).validate()
