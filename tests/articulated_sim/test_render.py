"""Renderer: MuJoCo-exact ray casting, OpenCV camera conventions, textures, batching, montage."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from articulated_sim import render as R
from articulated_sim import viz
from articulated_sim.types import SEG_CLASSES, SEG_ID, Geoms, GeomType, Texture
from dcap_jax.stt4at import geometry as geo

_SCENE = """
<mujoco>
  <asset><material name="m" rgba="0.2 0.6 0.9 1"/></asset>
  <worldbody>
    <geom type="plane" size="0 0 1" rgba="0.4 0.4 0.4 1"/>
    <geom type="sphere" size="0.7" pos="3 1 1" rgba="1 0 0 1"/>
    <geom type="capsule" size="0.3 0.8" pos="-2 2 1" euler="30 40 10" rgba="0 1 0 1"/>
    <geom type="ellipsoid" size="0.5 0.9 0.3" pos="1 -3 1.2" euler="10 20 30" rgba="0 0 1 1"/>
    <geom type="box" size="0.6 0.4 0.9" pos="-1 -2 0.9" euler="0 0 35" rgba="1 1 0 1"/>
    <geom type="box" size="0.3 0.3 0.3" pos="0 0 2.5" euler="45 30 0" material="m"/>
    <geom type="box" size="0.5 0.5 0.5" pos="2 2 0.5" rgba="1 1 1 0"/>
    <geom type="plane" size="1 1 1" pos="-3 -3 0.3" euler="0 10 0" rgba="1 0 1 1"/>
    {extra}
  </worldbody>
</mujoco>"""
_CYLINDER = '<geom type="cylinder" size="0.4 0.6" pos="4 -2 0.8" euler="20 0 0" rgba="0 1 1 1"/>'
_INVISIBLE = 6


def _random_rays(n, seed):
    rng = np.random.default_rng(seed)
    o = rng.uniform([-6, -6, 0.2], [6, 6, 4], (n, 3))
    tgt = rng.uniform([-4, -4, 0], [5, 4, 2.5], (n, 3))
    d = tgt - o
    return o.astype(np.float32), (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def _scene(extra=""):
    m = mujoco.MjModel.from_xml_string(_SCENE.format(extra=extra))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mm, md = mjx.put_model(m), mjx.put_data(m, d)
    geoms = R.geoms_from_mjx(mm, md, np.arange(m.ngeom) % len(SEG_CLASSES), np.zeros(m.ngeom, int))
    return m, d, mm, md, geoms


@pytest.fixture(scope="module")
def mjx_scene():
    return _scene()


def _assert_same_hits(idx, dist, ref_idx, ref_dist):
    np.testing.assert_array_equal(idx, ref_idx)
    hit = ref_idx >= 0
    err = np.abs(dist[hit] - ref_dist[hit]) / np.maximum(1.0, ref_dist[hit])
    # float32 conditioning of grazing hits allows rare larger relative errors.
    assert np.mean(err <= 1e-4) >= 0.995, np.sort(err)[-10:]
    assert err.max() <= 2e-3
    assert np.all(dist[~hit] == -1)


def test_cast_rays_matches_mjx_ray(mjx_scene):
    m, _, mm, md, geoms = mjx_scene
    o, d = _random_rays(2048, 0)
    ref_dist, ref_idx = jax.jit(jax.vmap(lambda p, v: mjx.ray(mm, md, p, v)))(o, d)
    ref_dist, ref_idx = np.asarray(ref_dist), np.asarray(ref_idx)
    assert 0.3 < np.mean(ref_idx >= 0) < 0.95 and len(set(ref_idx.tolist())) >= 7

    dist, idx, normal = (np.asarray(x) for x in R.cast_rays(geoms, o, d, bundle=128))
    _assert_same_hits(idx, dist, ref_idx, ref_dist)
    assert not np.any(idx == _INVISIBLE)

    accel = R.build_accel(geoms)
    dist_a, idx_a, normal_a = (np.asarray(x) for x in R.cast_rays(None, o, d, accel=accel, bundle=128))
    np.testing.assert_array_equal(idx_a, idx)
    # The two traversals are separate XLA programs: float32 rounding, a few ulps of a 10 m distance,
    # and a curved surface's normal from the hit point carries that point's error (2.5e-5 seen).
    np.testing.assert_allclose(dist_a, dist, rtol=4e-6, atol=1e-6)
    np.testing.assert_allclose(normal_a, normal, atol=1e-4)

    hit = idx >= 0
    np.testing.assert_allclose(np.linalg.norm(normal[hit], axis=1), 1.0, atol=1e-5)
    assert np.all(np.sum(normal[hit] * d[hit], axis=1) <= 1e-6)
    sphere = (idx == 1) & (np.linalg.norm(o - np.array([3, 1, 1]), axis=1) > 0.7)  # hit from outside
    p = o[sphere] + dist[sphere, None] * d[sphere]
    np.testing.assert_allclose(normal[sphere], (p - np.array([3, 1, 1])) / 0.7, atol=2e-3)
    ground = idx == 0
    np.testing.assert_allclose(normal[ground], np.tile([0, 0, 1.0], (ground.sum(), 1)), atol=1e-6)


def test_cylinder_matches_mujoco_c_ray():
    m, d, _, _, geoms = _scene(_CYLINDER)
    o, dirs = _random_rays(512, 1)
    dist, idx, _ = (np.asarray(x) for x in R.cast_rays(geoms, o, dirs, bundle=128))
    ref_idx = np.zeros(len(o), int)
    ref_dist = np.zeros(len(o))
    gid = np.zeros(1, np.int32)
    for i in range(len(o)):
        ref_dist[i] = mujoco.mj_ray(m, d, o[i].astype(float), dirs[i].astype(float), None, 1, -1, gid)
        ref_idx[i] = gid[0]
    assert np.sum(ref_idx == m.ngeom - 1) >= 10
    _assert_same_hits(idx, dist, ref_idx, ref_dist)


def test_geoms_from_mjx_colors_and_validation(mjx_scene):
    m, _, mm, md, geoms = mjx_scene
    np.testing.assert_allclose(np.asarray(geoms.rgba[5]), [0.2, 0.6, 0.9, 1.0])
    np.testing.assert_allclose(np.asarray(geoms.rgba[1]), [1, 0, 0, 1])
    assert geoms.type.dtype == np.int32 and isinstance(geoms.type, np.ndarray)
    with pytest.raises(ValueError, match="seg_of_geom"):
        R.geoms_from_mjx(mm, md, np.zeros(3, int), np.zeros(m.ngeom, int))


def test_geom_types_are_mujoco_codes():
    for t in GeomType:
        assert t == getattr(mujoco.mjtGeom, f"mjGEOM_{t.name}")
    assert R.TEXTURE_IDS == {t.name.lower(): int(t) for t in Texture}


# --------------------------------------------------------------------------------------------
# Rendering a small hand-made world: two scenes in one batch (one compile)
# --------------------------------------------------------------------------------------------

W, H = 40, 24


def _world(ground_texture: Texture) -> Geoms:
    """Ground plane, a wall whose face is the plane x = 10, a red ball, a dashed marking."""
    rows = [
        (GeomType.PLANE, (0, 0, 1), (0, 0, 0), (0.5, 0.5, 0.5, 1), SEG_ID["ground"], -1, ground_texture),
        (GeomType.BOX, (1, 30, 8), (11, 0, 4), (0.8, 0.7, 0.6, 1), SEG_ID["building"], -1, Texture.PLAIN),
        (GeomType.SPHERE, (0.5, 0, 0), (6, -2.0, 1.5), (1, 0, 0, 1), SEG_ID["car"], 7, Texture.PLAIN),
        (GeomType.BOX, (6, 1.0, 0.01), (2, 3, 0.01), (0.95, 0.95, 0.9, 1), SEG_ID["lane_marking"], -1,
         Texture.DASHED_MARKING),
    ]
    t, size, pos, rgba, seg, inst, tex = (np.array(c) for c in zip(*rows))
    return Geoms(
        type=t.astype(np.int32), size=size.astype(np.float32), pos=pos.astype(np.float32),
        mat=np.tile(np.eye(3, dtype=np.float32), (len(t), 1, 1)), rgba=rgba.astype(np.float32),
        seg=seg.astype(np.int32), instance=inst.astype(np.int32), texture=tex.astype(np.int32),
    )


def _cams():
    """Camera 0 level at 1.5 m looking +x at the wall; camera 1 looking straight down at the marking."""
    eye = jnp.array([[0.0, 0.0, 1.5], [-1.5, 3.0, 6.0]])
    target = jnp.array([[10.0, 0.0, 1.5], [-1.5, 3.0, 0.0]])
    up = jnp.array([0.0, 0.0, 1.0])
    T0 = geo.look_at_cv(eye[0], target[0], up)
    T1 = geo.look_at_cv(eye[1], target[1], jnp.array([1.0, 0.0, 0.0]))
    K = geo.intrinsics_from_fov(W, H, np.radians(90.0))
    return jnp.stack([T0, T1]), jnp.stack([K, K])


@pytest.fixture(scope="module")
def world_images():
    g_plain, g_tex = _world(Texture.PLAIN), _world(Texture.ASPHALT)
    geoms = jax.tree.map(lambda a, b: np.stack([a, b]), g_plain, g_tex)
    T, K = _cams()
    T = jnp.stack([T, T])
    out = R.render(geoms, T, K, W, H, config=R.RenderConfig(fog_distance=0.0))
    return {k: np.asarray(v) for k, v in out.items()}


def test_render_shapes(world_images):
    out = world_images
    assert out["rgb"].shape == (2, 2, H, W, 3) and out["rgb"].dtype == np.uint8
    assert out["depth"].shape == (2, 2, H, W) and out["depth"].dtype == np.float32
    assert out["seg"].shape == out["instance"].shape == (2, 2, H, W)


def test_depth_is_along_optical_axis(world_images):
    depth, seg = world_images["depth"][0, 0], world_images["seg"][0, 0]
    wall = seg == SEG_ID["building"]
    assert wall.sum() > 0.2 * W * H
    # The wall face is a fronto-parallel plane 10 m ahead: z-depth is 10 at every pixel of it.
    np.testing.assert_allclose(depth[wall], 10.0, atol=1e-4)
    ground = seg == SEG_ID["ground"]
    # Flat ground seen by a level camera at height h: depth = h * fy / (v + 0.5 - cy).
    K = np.asarray(_cams()[1][0])
    rows = np.nonzero(ground.any(axis=1))[0]
    r = rows[-1]
    expect = 1.5 * K[1, 1] / (r + 0.5 - K[1, 2])
    np.testing.assert_allclose(depth[r][ground[r]], expect, rtol=1e-4)


def test_opencv_camera_convention(world_images):
    seg, inst = world_images["seg"][0, 0], world_images["instance"][0, 0]
    # Bottom row (y down) sees the ground (and, left, the marking at world y = +3).
    assert np.all(seg[-1, W // 2 :] == SEG_ID["ground"])
    assert np.all(np.isin(seg[-1, : W // 2], [SEG_ID["ground"], SEG_ID["road"], SEG_ID["lane_marking"]]))
    assert np.any(seg[-1, : W // 4] != SEG_ID["ground"])
    # Top row above the wall's 8 m top at 10 m sees sky.
    assert np.all(seg[0] == SEG_ID["void"]) or np.all(seg[0] == SEG_ID["building"])
    car = np.argwhere(seg == SEG_ID["car"])
    assert len(car) > 0
    # The ball sits at world y = -2 (right of a camera looking +x) and 0 m above the camera height:
    # it shows right of the image center and straddles the middle rows.
    assert car[:, 1].mean() > W / 2
    assert car[:, 0].min() < H / 2 < car[:, 0].max()
    assert np.all(inst[seg == SEG_ID["car"]] == 7)
    assert np.all(inst[seg != SEG_ID["car"]] == -1)
    sky_or_miss = world_images["depth"][0, 0] == 0
    np.testing.assert_array_equal(sky_or_miss, seg == SEG_ID["void"])


def test_ground_texture_and_texture_poor_option(world_images):
    rgb, seg = world_images["rgb"][:, 0].astype(float), world_images["seg"][:, 0]
    ground = (seg[0] == SEG_ID["ground"]) & (seg[1] == SEG_ID["ground"])
    plain_std = rgb[0][ground].std(axis=0).max()
    tex_std = rgb[1][ground].std(axis=0).max()
    assert plain_std < 0.6  # flat plain ground under a directional sun: uniform color
    assert tex_std > 4.0 * max(plain_std, 1.0)


def test_dashed_marking_paints_dashes_and_segments_gaps_as_road(world_images):
    seg = world_images["seg"][0, 1]
    rgb = world_images["rgb"][0, 1].astype(float)
    paint, gap = seg == SEG_ID["lane_marking"], seg == SEG_ID["road"]
    assert paint.sum() > 0 and gap.sum() > 0
    assert rgb[paint].mean() > rgb[gap].mean() + 80


def test_batch_matches_single_scene(world_images):
    T, K = _cams()
    # Several tiles per lax.map step: the vmapped-bundle path that accelerators take by default.
    single = R.render(_world(Texture.ASPHALT), T, K, W, H, config=R.RenderConfig(fog_distance=0.0, tiles_per_step=3))
    for k in ("seg", "instance"):
        np.testing.assert_array_equal(np.asarray(single[k]), world_images[k][1])
    np.testing.assert_allclose(np.asarray(single["depth"]), world_images["depth"][1], rtol=1e-6)
    diff = np.abs(np.asarray(single["rgb"]).astype(int) - world_images["rgb"][1].astype(int))
    assert diff.max() <= 1


def test_shadows_darken_ground_under_the_ball():
    g = _world(Texture.PLAIN)
    g = g.replace(pos=g.pos.copy())
    g.pos[2] = (3.0, 0.0, 1.2)
    eye, target = jnp.array([3.0, 0.0, 8.0]), jnp.array([3.0, 0.0, 0.0])
    T = geo.look_at_cv(eye, target, jnp.array([1.0, 0.0, 0.0]))[None]
    K = geo.intrinsics_from_fov(16, 16, np.radians(60.0))[None]
    cfg = R.RenderConfig(sun_dir=(-1.0, 0.0, 1.0), shadows=True, fog_distance=0.0)
    lit = R.render(g, T, K, 16, 16, config=dataclasses.replace(cfg, shadows=False))
    shaded = R.render(g, T, K, 16, 16, config=cfg)
    seg = np.asarray(lit["seg"][0])
    ground = seg == SEG_ID["ground"]
    diff = np.asarray(lit["rgb"][0]).astype(int).sum(-1) - np.asarray(shaded["rgb"][0]).astype(int).sum(-1)
    assert np.all(diff[ground] >= 0)
    # The sun is low in -x (the wall at +x casts nothing here): the shadow falls 1.2 m towards +x.
    assert np.sum(diff[ground] > 50) >= 1
    assert np.mean(diff[ground] > 50) < 0.5


# --------------------------------------------------------------------------------------------
# Accelerated town: identical to the plain path and to mjx.ray
# --------------------------------------------------------------------------------------------


def test_accelerated_town_matches_plain_render_and_mjx():
    town = viz.demo_town(blocks=1, seed=3)
    town = town.replace(texture=np.zeros_like(town.texture))  # no texture seg overrides: seg = geom seg
    accel = R.build_accel(town)
    Wt, Ht = 48, 32
    yaws = np.radians([10.0, 100.0, 200.0])
    eye = np.array([-20.0, -26.0, 2.0])
    T = geo.look_at_cv(jnp.asarray(np.tile(eye, (3, 1))),
                       jnp.asarray(eye + np.stack([np.cos(yaws), np.sin(yaws), -0.1 + 0 * yaws], -1)))
    K = jnp.broadcast_to(geo.intrinsics_from_fov(Wt, Ht, np.radians(100.0)), (3, 3, 3))
    plain = {k: np.asarray(v) for k, v in R.render(town, T, K, Wt, Ht).items()}
    fast = {k: np.asarray(v) for k, v in R.render(None, T, K, Wt, Ht, accel=accel).items()}
    no_dynamic = jax.tree.map(lambda a: a[:0], town)  # an empty dynamic list is allowed with an accel
    fast_empty = {k: np.asarray(v) for k, v in R.render(no_dynamic, T, K, Wt, Ht, accel=accel).items()}
    for k in plain:
        np.testing.assert_array_equal(fast[k], plain[k])
        np.testing.assert_array_equal(fast_empty[k], plain[k])
    assert len(np.unique(plain["seg"])) >= 5

    m = mujoco.MjModel.from_xml_string(viz.geoms_to_mjcf(town))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mm, md = mjx.put_model(m), mjx.put_data(m, d)
    u, v = np.meshgrid(np.arange(Wt) + 0.5, np.arange(Ht) + 0.5)
    dc = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(np.asarray(K[0])).T
    Tn = np.asarray(T)
    dirs = np.einsum("cij,rj->cri", Tn[:, :3, :3], dc)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    origins = np.broadcast_to(Tn[:, None, :3, 3], dirs.shape)
    ref_d, ref_i = jax.jit(jax.vmap(lambda p, q: mjx.ray(mm, md, p, q)))(
        jnp.asarray(origins.reshape(-1, 3), jnp.float32), jnp.asarray(dirs.reshape(-1, 3), jnp.float32)
    )
    ref_i = np.asarray(ref_i).reshape(3, Ht, Wt)
    ref_seg = np.where(ref_i >= 0, town.seg[np.maximum(ref_i, 0)], SEG_ID["void"])
    np.testing.assert_array_equal(fast["seg"], ref_seg)
    z = np.asarray(ref_d).reshape(3, Ht, Wt) / np.linalg.norm(dc, axis=-1).reshape(Ht, Wt)
    hit = ref_i >= 0
    np.testing.assert_allclose(fast["depth"][hit], z[hit], rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------------------------
# Bad input and pictures
# --------------------------------------------------------------------------------------------


def test_bad_input_raises_before_compiling():
    g = _world(Texture.PLAIN)
    T, K = _cams()
    with pytest.raises(ValueError, match="width"):
        R.render(g, T, K, 4, 16)
    with pytest.raises(ValueError, match="height"):
        R.render(g, T, K, 16, 5000)
    with pytest.raises(ValueError, match="T_world_cam"):
        R.render(g, T[:, :3], K, 16, 16)
    with pytest.raises(ValueError, match="K must"):
        R.render(g, T, K[:1], 16, 16)
    with pytest.raises(ValueError, match="leading shape"):
        R.render(g, T[None], K, 16, 16)
    with pytest.raises(ValueError, match="Geoms.pos"):
        R.render(g.replace(pos=g.pos[:2]), T, K, 16, 16)
    with pytest.raises(ValueError, match="unsupported geom types"):
        R.build_accel(g.replace(type=np.full_like(g.type, int(mujoco.mjtGeom.mjGEOM_MESH))))
    with pytest.raises(ValueError, match="origins and dirs"):
        R.cast_rays(g, np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="tile"):
        R.RenderConfig(tile=0)


def test_montage_and_writers(tmp_path):
    imgs = np.zeros((6, 10, 12, 3), np.uint8)
    for c in range(6):
        imgs[c] = 40 * c
    grid = viz.montage(imgs)
    assert grid.shape[1] == 3 * 12 + 4 and grid.shape[0] > 20
    # Slot order: the first slot shows MONTAGE_ORDER[0].
    assert np.all(grid[14 + 2, 2] == 40 * viz.MONTAGE_ORDER[0])
    assert viz.colorize_seg(np.arange(len(SEG_CLASSES))).shape == (len(SEG_CLASSES), 3)
    assert len({tuple(c) for c in viz.colorize_seg(np.arange(len(SEG_CLASSES)))}) == len(SEG_CLASSES)
    p = viz.save_png(tmp_path / "a" / "m.png", grid)
    assert p.exists() and not list(p.parent.glob("*.png.*"))
    q = viz.save_gif(tmp_path / "s.gif", [grid, 255 - grid])
    assert q.stat().st_size > 0
    with pytest.raises(ValueError, match="montage"):
        viz.montage(imgs[:5])
