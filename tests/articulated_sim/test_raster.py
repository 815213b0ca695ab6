"""The rasterizer (MuJoCo's OpenGL renderer) against the jit ray caster on one real scene, and its GL errors."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys

import jax
import mujoco
import numpy as np
import pytest

from articulated_sim import raster, render, scenarios, sensors, towns, truck, types
from articulated_sim.types import SEG_ID, Geoms, GeomType

W, H = 112, 64


def raster_scene(frames: int = 2, width: int = W, height: int = H):
    """Town01 around a right turn, the 53 ft truck on it (articulated), a car and a pedestrian ahead.

    Returns (static (G,), dyn (T, D), T_world_cam (T, 6, 4, 4), K (6, 3, 3)), all NumPy. Poses come
    from C MuJoCo kinematics (no MJX compile): the test stays fast.
    """
    sc = scenarios.make_scenario("single_turn", duration=15.0)
    path = scenarios.reference_path(sc)
    town = towns.build_town("Town01", jax.random.key(0), path)
    cam = dataclasses.replace(truck.TruckConfig().camera, width=width, height=height)
    model = truck.make_model(truck.TruckConfig(camera=cam))
    m, ix = model.mj_model, model.index
    d = mujoco.MjData(m)
    ids = np.array(ix.truck_geoms)
    seg = np.asarray(model.geom_seg)[ids]
    dyn, T_wt, T_wr = [], [], []
    for t in range(frames):
        s = 100 + 8 * t
        heading = math.atan2(*(path[s + 1] - path[s])[::-1])
        qpos = m.qpos0.copy()
        qpos[list(ix.base)] = (path[s, 0], path[s, 1], heading)
        qpos[ix.hitch[0]] = 0.02 + 0.03 * t
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        n = ids.size
        truck_g = Geoms(type=m.geom_type[ids].astype(np.int32), size=m.geom_size[ids].astype(np.float32),
                        pos=d.geom_xpos[ids].astype(np.float32),
                        mat=d.geom_xmat[ids].reshape(n, 3, 3).astype(np.float32),
                        rgba=m.geom_rgba[ids].astype(np.float32), seg=seg, instance=np.full(n, -1, np.int32),
                        texture=np.zeros(n, np.int32))
        for site, out in ((ix.tractor_site, T_wt), (ix.trailer_site, T_wr)):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
            out.append(T)
        # A car 20 m ahead on the path and a pedestrian beside the road, in view of the front camera.
        ahead = path[s + 80]
        c, sn = math.cos(heading), math.sin(heading)
        R = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1.0]], np.float32)
        side = np.array([-sn, c]) * 5.0
        agents_g = Geoms(
            type=np.array([GeomType.BOX, GeomType.BOX, GeomType.CAPSULE], np.int32),
            size=np.array([[2.2, 0.9, 0.4], [1.2, 0.8, 0.35], [0.25, 0.6, 0.0]], np.float32),
            pos=np.array([[*ahead, 0.5], [*(ahead - 0.1 * np.array([c, sn])), 1.25], [*(ahead + side), 0.9]],
                         np.float32),
            mat=np.stack([R, R, np.eye(3, dtype=np.float32)]),
            rgba=np.array([[0.1, 0.3, 0.8, 1], [0.03, 0.08, 0.2, 1], [0.85, 0.7, 0.55, 1]], np.float32),
            seg=np.array([SEG_ID["car"], SEG_ID["car"], SEG_ID["pedestrian"]], np.int32),
            instance=np.array([3, 3, 5], np.int32), texture=np.zeros(3, np.int32),
        )
        dyn.append(render.concat_geoms(truck_g, agents_g))
    dyn = jax.tree.map(lambda *x: np.stack(x), *dyn)
    T_world_cam = np.asarray(sensors.camera_poses(model.rig, np.stack(T_wt), np.stack(T_wr)), np.float64)
    return town.geoms, dyn, T_world_cam, np.asarray(model.rig.K, np.float64)


def jit_clip(static, dyn, T_world_cam, K, width=W, height=H):
    T = T_world_cam.shape[0]
    geoms = render.concat_geoms(jax.tree.map(lambda x: np.broadcast_to(x, (T,) + x.shape), static), dyn)
    out = render.render(geoms, T_world_cam.astype(np.float32), K.astype(np.float32), width, height)
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def both():
    """Two frames; the second with an off-centre principal point, fy != fx, and the pedestrian hidden."""
    static, dyn, T_world_cam, K = raster_scene()
    K2 = K.copy()
    K2[:, 0, 2] += 7.3
    K2[:, 1, 2] -= 4.1
    K2[:, 1, 1] *= 1.1
    K = np.stack([K, K2])
    dyn.rgba[1, -1, 3] = 0.0
    return jit_clip(static, dyn, T_world_cam, K), raster.render_clip(static, dyn, T_world_cam, K, W, H)


def test_output_contract(both):
    _, out = both
    assert out["rgb"].shape == (2, 6, H, W, 3) and out["rgb"].dtype == np.uint8
    for k, dt in (("depth", np.float32), ("seg", np.int32), ("instance", np.int32)):
        assert out[k].shape == (2, 6, H, W) and out[k].dtype == dt
    sky = out["seg"] == SEG_ID["void"]
    assert sky.any() and not sky.all()
    assert np.all(out["depth"][sky] == 0) and np.all(out["depth"][~sky] > 0)
    assert np.all(out["instance"][sky] == -1)


def test_agrees_with_the_jit_renderer(both):
    ref, out = both
    same = np.mean(out["seg"] == ref["seg"])
    assert same >= 0.95, f"only {same:.3f} of pixels have the same class"
    hit = (ref["depth"] > 0) & (out["depth"] > 0)
    rel = np.abs(out["depth"][hit] - ref["depth"][hit]) / ref["depth"][hit]
    assert np.median(rel) <= 0.02, f"median relative depth error {np.median(rel):.4f}"
    # Every class the jit renderer shows on more than a few pixels is there, mostly on the same pixels.
    for cls in np.unique(ref["seg"]):
        mask = ref["seg"] == cls
        if mask.sum() >= 50:
            assert np.mean(out["seg"][mask] == cls) > 0.8, f"class {types.SEG_CLASSES[cls]} differs"
    # Instances agree where both see an agent.
    agent = np.isin(ref["seg"], [SEG_ID["car"], SEG_ID["pedestrian"]]) & (ref["seg"] == out["seg"])
    assert agent.sum() > 20
    np.testing.assert_array_equal(out["instance"][agent], ref["instance"][agent])
    # The truck's own body shows in the same views; the hidden pedestrian in neither renderer.
    for cls in ("tractor", "trailer"):
        np.testing.assert_array_equal(np.any(out["seg"] == SEG_ID[cls], axis=(2, 3)),
                                      np.any(ref["seg"] == SEG_ID[cls], axis=(2, 3)))
    ped = SEG_ID["pedestrian"]
    assert np.any(ref["seg"][0] == ped) and np.any(out["seg"][0] == ped)
    assert not np.any(ref["seg"][1] == ped) and not np.any(out["seg"][1] == ped)


def test_hash_bakes_the_jit_renderers_noise():
    rng = np.random.default_rng(0)
    ix, iy = rng.integers(-2**31, 2**31 - 1, (2, 4096))
    np.testing.assert_array_equal(raster._hash2(ix, iy, 3), np.asarray(render._hash2(ix, iy, 3)))
    x, y = rng.uniform(0.0, 60.0, (2, 4096)).astype(np.float32)
    np.testing.assert_allclose(raster._vnoise_periodic(x, y, 4, 64), np.asarray(render._vnoise(x, y, 4)), atol=1e-6)


def test_dataset_renderer_option():
    from articulated_sim import dataset

    with pytest.raises(ValueError, match="renderer"):
        dataclasses.replace(dataset.PRESETS["mini"], renderer="vulkan").validate()
    args = dataset.argparse.Namespace(preset="mini", out="x", scenes=None, frames=None, width=None, height=None,
                                      seed=None, duration=None, towns=None, trailer_types=None, renderer="jit")
    assert dataset._config_from_args(args).renderer == "jit"
    assert dataset.PRESETS["mini"].renderer == "mujoco"


_TINY_RENDER = (
    "import numpy as np\n"
    "from articulated_sim import raster, render\n"
    "from articulated_sim.types import Geoms\n"
    "g = Geoms(type=np.array([6], np.int32), size=np.ones((1, 3), np.float32), pos=np.array([[5.0, 0, 0]], np.float32),"
    " mat=np.eye(3, dtype=np.float32)[None], rgba=np.ones((1, 4), np.float32), seg=np.array([7], np.int32),"
    " instance=np.array([-1], np.int32), texture=np.zeros(1, np.int32))\n"
    "T = np.eye(4)[None, None]\n"
    "T[0, 0, :3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]\n"
    "K = np.array([[[8.0, 0, 8], [0, 8, 8], [0, 0, 1]]])\n"
    "out = raster.render_clip(g, None, T, K, 16, 16)\n"
    "print('backend', raster.gl_backend(), 'seg', int(out['seg'][0, 0, 8, 8]))\n"
)


def _start(env_changes: dict[str, str | None]) -> subprocess.Popen:
    env = dict(os.environ)
    for k, v in env_changes.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    env.pop("PYOPENGL_PLATFORM", None)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return subprocess.Popen([sys.executable, "-c", _TINY_RENDER], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=root)


def _finish(proc: subprocess.Popen) -> subprocess.CompletedProcess:
    try:
        out, err = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _run(env_changes: dict[str, str | None]) -> subprocess.CompletedProcess:
    return _finish(_start(env_changes))


def test_bad_mujoco_gl_names_the_variable():
    """Each in a fresh process: a failed GL start leaves PyOpenGL unusable in the process that tried.
    The four run at once: each is mostly the interpreter's imports."""
    no_driver = "/nonexistent.json"  # a valid backend that cannot start here: an empty vendor list for libglvnd
    procs = [_start(env) for env in (
        {"MUJOCO_GL": "vulkan"},  # refused by `import mujoco` itself
        {"MUJOCO_GL": "off"},  # MuJoCo without GL: the rasterizer says what to set
        {"MUJOCO_GL": "egl", "__EGL_VENDOR_LIBRARY_FILENAMES": no_driver},
        {"MUJOCO_GL": None, "__EGL_VENDOR_LIBRARY_FILENAMES": no_driver},  # unset: egl is tried, then osmesa
    )]
    vulkan, off, egl, unset = [_finish(p) for p in procs]
    assert vulkan.returncode != 0 and "MUJOCO_GL" in vulkan.stderr and "vulkan" in vulkan.stderr
    assert off.returncode != 0 and "egl" in off.stderr
    assert "MUJOCO_GL='off' gives the rasterizer no OpenGL" in off.stderr
    assert egl.returncode != 0 and "MUJOCO_GL='egl': could not create an OpenGL context" in egl.stderr
    # Either osmesa renders, or the error names both.
    if unset.returncode == 0:
        assert "backend osmesa seg 7" in unset.stdout
    else:
        assert "MUJOCO_GL is unset" in unset.stderr and "egl:" in unset.stderr and "osmesa:" in unset.stderr


def test_tiny_scene_renders_in_a_fresh_process():
    r = _run({"MUJOCO_GL": None})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "seg 7" in r.stdout


def test_bad_input_is_refused_before_rendering():
    static, dyn, T_world_cam, K = raster_scene(frames=2)
    with pytest.raises(ValueError, match="width"):
        raster.render_clip(static, dyn, T_world_cam, K, 3, H)
    with pytest.raises(ValueError, match="shadows"):
        raster.render_clip(static, dyn, T_world_cam, K, W, H, render.RenderConfig(shadows=True))
    with pytest.raises(ValueError, match="K must have shape"):
        raster.render_clip(static, dyn, T_world_cam, K[:5], W, H)
    skew = K.copy()
    skew[:, 0, 1] = 0.5
    with pytest.raises(ValueError, match="skew"):
        raster.render_clip(static, dyn, T_world_cam, skew, W, H)
    grown = dataclasses.replace(dyn, size=dyn.size * np.array([1.0, 2.0])[:, None, None])
    with pytest.raises(ValueError, match="dyn.size changes"):
        raster.render_clip(static, grown, T_world_cam, K, W, H)
    with pytest.raises(ValueError, match="leading shape"):
        raster.render_clip(static, jax.tree.map(lambda x: x[:1], dyn), T_world_cam, K, W, H)


def _one_box(x: float, seg: str) -> Geoms:
    return Geoms(type=np.array([GeomType.BOX], np.int32), size=np.ones((1, 3), np.float32),
                 pos=np.array([[x, 0.0, 0.0]], np.float32), mat=np.eye(3, dtype=np.float32)[None],
                 rgba=np.ones((1, 4), np.float32), seg=np.array([SEG_ID[seg]], np.int32),
                 instance=np.array([-1], np.int32), texture=np.zeros(1, np.int32))


def test_renderers_of_two_scenes_interleave():
    """Each renderer draws its own scene into its own framebuffer, whichever was made last."""
    T = np.eye(4)[None]
    T[0, :3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # looking along +x
    K = np.array([[[8.0, 0, 8], [0, 8, 8], [0, 0, 1]]])
    a = raster.Renderer(raster.build_scene(_one_box(5.0, "building"), None, 16, 16), 16, 16)
    first = a.render(T, K)
    b = raster.Renderer(raster.build_scene(_one_box(9.0, "car"), None, 16, 16), 16, 16)
    other = b.render(T, K)
    again = a.render(T, K)
    a.close()
    b.close()
    assert first["seg"][0, 8, 8] == SEG_ID["building"] and other["seg"][0, 8, 8] == SEG_ID["car"]
    for k in first:
        np.testing.assert_array_equal(again[k], first[k])
    np.testing.assert_allclose(first["depth"][0, 8, 8], 4.0, rtol=1e-4)
    np.testing.assert_allclose(other["depth"][0, 8, 8], 8.0, rtol=1e-4)
