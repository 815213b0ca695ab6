"""Camera rendering throughput on one synthetic town: MuJoCo's rasterizer, the jit ray caster, mjx.ray.

    python -m benchmarks.bench_render                                  # 64x112, 224x400, 450x800; N = 1
    python -m benchmarks.bench_render --res 64x112 --rounds 3          # quick look
    python -m benchmarks.bench_render --json                           # one JSON object per row
    python -m benchmarks.bench_render --blocks 10 --plain              # ~2700 geoms; also the jit renderer
                                                                       # without accel
    python -m benchmarks.bench_render --generator mini                 # camera rendering inside the generator,
                                                                       # both renderers

The town is :func:`articulated_sim.viz.demo_town` (``--blocks 6``: 1,005 static geoms, mostly
boxes). Each of N scenes holds a six-camera rig (110 deg HFOV, the truck's yaws) at a different
place on a street, so one call renders N x 6 images, the same rays for every method.

Methods: ``mujoco`` = :mod:`articulated_sim.raster` (MuJoCo's OpenGL renderer: rgb, depth and
segmentation, as the dataset generator uses it; scene build and GL start outside the clock);
``accel`` = :func:`render.render` with :func:`render.build_accel` (the jit ray caster's dataset
path); ``plain`` (``--plain``) = the same renderer given the town as per-scene geoms;
``mjx.ray`` = MuJoCo's brute-force ray caster on the same rays (only up to ``--mjx-max-rays``
rays per call: it is slow). Ratios are against ``mjx.ray`` and ``accel`` at the same resolution.

Timing on a shared machine. The methods are timed in interleaved rounds (one call of each per
round, median over ``--rounds``), so a change of load hits them all alike; besides wall time the
rows give process CPU time (all threads), which other jobs barely change, and the busiest
thread's share of it (100 %: one core's worth of work; 50 %: spread over two). ``images/s`` is
wall clock. The load average before and after is printed: with more runnable jobs than cores, wall
times stretch by the load factor, and the jit renderer (a long sequence of small XLA steps per
ray bundle) stretches more than ``mjx.ray`` (a few large vectorized ops), so its ratio over
``mjx.ray`` shrinks under load (docs/benchmarks.md, "Why the figures moved").

``--generator PRESET`` instead generates that dataset preset once per renderer (``--renderer
mujoco``, then ``jit``, into temporary folders) and times the camera rendering inside it
(``dataset._render_clip``): frames/s overall, after the first clip (compile or GL start) and per
CPU-second, and the whole generation's wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import math
import os
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from articulated_sim import dataset, raster, render, viz
from benchmarks import common
from dcap_jax.stt4at import geometry

# articulated_sim imported mujoco.mjx quietly; importing it here first printed mjx's "Failed to import
# warp" lines (on the GPU machine, 2026-12-22).
mjx = mujoco.mjx

_YAWS = (0.0, 55.0, -55.0, 180.0, 125.0, -125.0)


def camera_rigs(n: int, width: int, height: int, street_y: float, hfov_deg: float = 110.0):
    """N six-camera rigs 3 m above a street, 4 m apart: T_world_cam (N, 6, 4, 4), K (6, 3, 3)."""
    eyes, targets = [], []
    for i in range(n):
        eye = np.array([-40.0 + 4.0 * i, street_y, 3.0])
        for yaw in np.radians(_YAWS):
            eyes.append(eye)
            targets.append(eye + np.array([math.cos(yaw), math.sin(yaw), -0.15]))
    T = geometry.look_at_cv(jnp.asarray(np.array(eyes)), jnp.asarray(np.array(targets))).reshape(n, 6, 4, 4)
    K = jnp.broadcast_to(geometry.intrinsics_from_fov(width, height, math.radians(hfov_deg)), (6, 3, 3))
    return T, K


def _camera_rays(T, K, width, height):
    """World rays of every pixel, same order as the renderer's images: (N*6*H*W, 3) x2."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dc = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(np.asarray(K[0])).T
    Tn = np.asarray(T).reshape(-1, 4, 4)
    d = np.einsum("cij,rj->cri", Tn[:, :3, :3], dc)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(Tn[:, None, :3, 3], d.shape)
    return jnp.asarray(o.reshape(-1, 3), jnp.float32), jnp.asarray(d.reshape(-1, 3), jnp.float32)


def _mjx_caster(town, chunk: int = 2048):
    m = mujoco.MjModel.from_xml_string(viz.geoms_to_mjcf(town))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mm, md = mjx.put_model(m), mjx.put_data(m, d)

    @jax.jit
    def cast(o, v):
        n = o.shape[0] // chunk
        one = jax.vmap(lambda p, q: mjx.ray(mm, md, p, q))
        return jax.lax.map(lambda ov: one(*ov), (o.reshape(n, chunk, 3), v.reshape(n, chunk, 3)))

    return cast


def _raster_fn(renderer: raster.Renderer, T, K):
    T, K = np.asarray(T, np.float64), np.asarray(K, np.float64)

    def run():
        return [renderer.render(T[i], K) for i in range(T.shape[0])]

    return run


def _thread_cpu() -> dict[str, float]:
    """CPU seconds (user + system) of each thread of this process; empty where /proc is absent."""
    out = {}
    for stat in glob.glob(f"/proc/{os.getpid()}/task/*/stat"):
        try:
            with open(stat) as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended
            continue
        out[stat.split("/")[-2]] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def _measure(fns: dict, rounds: int) -> dict[str, dict]:
    """Interleaved timing: each round calls every method once. -> per method medians of wall and CPU
    seconds and of the busiest thread's share of the CPU time (how many cores a method can use)."""
    keys = ("wall", "cpu", "busiest")
    acc = {k: {q: [] for q in keys} for k in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t0, w0, c0 = _thread_cpu(), time.perf_counter(), time.process_time()
            jax.block_until_ready(fn())
            acc[name]["wall"].append(time.perf_counter() - w0)
            acc[name]["cpu"].append(time.process_time() - c0)
            per = [v - t0.get(t, 0.0) for t, v in _thread_cpu().items()]
            if sum(per) > 0:
                acc[name]["busiest"].append(max(per) / sum(per))
    return {k: {q: statistics.median(v[q]) if v[q] else None for q in keys} for k, v in acc.items()}


def time_generator(preset: str, renderer: str) -> dict:
    """Generate ``preset`` with ``renderer`` into a temporary folder, timing each ``_render_clip`` call."""
    cfg = dataclasses.replace(dataset.PRESETS[preset], renderer=renderer)
    calls = []
    inner = dataset._render_clip

    def timed(static, dyn, T_world_cam, K, width, height, which="mujoco"):
        w0, c0 = time.perf_counter(), time.process_time()
        out = inner(static, dyn, T_world_cam, K, width, height, which)
        calls.append((T_world_cam.shape[0], time.perf_counter() - w0, time.process_time() - c0))
        return out

    load0 = os.getloadavg()[0]
    dataset._render_clip = timed
    try:
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            dataset.generate(cfg, out, progress=False)
            total = time.perf_counter() - t0
    finally:
        dataset._render_clip = inner
    frames, wall, _ = (sum(c[i] for c in calls) for i in range(3))
    rest_frames, rest_wall, rest_cpu = (sum(c[i] for c in calls[1:]) for i in range(3))
    steady = len(calls) > 1  # after the first clip, which holds the compile or the GL start
    return {"preset": preset, "renderer": renderer, "clips": len(calls), "frames": frames,
            "hw": f"{cfg.height}x{cfg.width}", "total_s": total, "render_s": wall, "frames_per_s": frames / wall,
            "first_clip_s": calls[0][1], "steady_frames_per_s": rest_frames / rest_wall if steady else None,
            "steady_frames_per_cpu_s": rest_frames / rest_cpu if steady else None, "load_start": load0,
            "load_end": os.getloadavg()[0], "machine": common.machine()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--res", nargs="+", default=["64x112", "224x400", "450x800"], help="HxW")
    parser.add_argument("--n", type=int, default=1, help="scenes (six-camera rigs) per call")
    parser.add_argument("--blocks", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (median)")
    parser.add_argument("--mjx-max-rays", type=int, default=100_000)
    parser.add_argument("--plain", action="store_true", help="also the jit renderer with per-scene geoms")
    parser.add_argument("--json", action="store_true", help="print one JSON object per row instead of markdown")
    parser.add_argument("--generator", choices=sorted(dataset.PRESETS), help="time a preset's generation instead")
    args = parser.parse_args(argv)
    if args.generator:
        for renderer in dataset.RENDERERS:
            r = time_generator(args.generator, renderer)
            steady = ("" if r["steady_frames_per_s"] is None else
                      f"{r['steady_frames_per_s']:.2f} after the first clip, {r['steady_frames_per_cpu_s']:.2f} "
                      "per CPU-second; ")
            print(json.dumps(r) if args.json else
                  f"{args.generator} --renderer {renderer}: cameras {r['frames_per_s']:.2f} frames/s ({steady}first "
                  f"clip {r['first_clip_s']:.1f} s), {r['render_s']:.1f} s of {r['total_s']:.0f} s; load "
                  f"{r['load_start']:.1f} -> {r['load_end']:.1f}", flush=True)
        return

    town = viz.demo_town(blocks=args.blocks)
    G = int(town.type.shape[0])
    t0 = time.perf_counter()
    accel = render.build_accel(town)
    build_s = time.perf_counter() - t0
    street_y = -0.5 * args.blocks * 52.0 + 52.0  # on the second road along x
    cast = _mjx_caster(town)
    sizes = [tuple(int(x) for x in r.lower().split("x")) for r in args.res]
    t0 = time.perf_counter()
    scene = raster.build_scene(town, None, max(w for _, w in sizes), max(h for h, _ in sizes))
    raster_build_s = time.perf_counter() - t0
    try:
        gl = raster.gl_backend()
    except RuntimeError as e:  # e.g. a GPU machine without the GL loader: the other rows still run
        gl, scene = f"none ({e})", None
    load0 = os.getloadavg()
    if not args.json:
        print(common.header(f"Camera rendering, synthetic town of {G} geoms (build_accel {build_s:.2f} s, "
                            f"raster build_scene {raster_build_s:.2f} s)"))
        print(f"load average at start {load0[0]:.1f} on {os.cpu_count()} cores; GL {gl}, "
              f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '(unset: 1 once the rasterizer starts)')}\n")
        print("| method | HxW | N | images | setup s | wall s / call | images/s | CPU s / call | CPU images/s | "
              "busiest thread | vs mjx.ray | vs accel |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for H, W in sizes:
        res = f"{H}x{W}"
        n = args.n
        T, K = camera_rigs(n, W, H, street_y)
        rays = n * 6 * H * W
        fns, setup = {}, {}
        renderer = None
        if scene is not None:
            t0 = time.perf_counter()
            try:
                renderer = raster.Renderer(scene, W, H)
            except RuntimeError as e:  # MUJOCO_GL names a backend that cannot start here
                print(f"mujoco rows skipped: {e}", file=sys.stderr, flush=True)
                scene = None
        if renderer is not None:
            fns["mujoco"] = _raster_fn(renderer, T, K)
            fns["mujoco"]()
            setup["mujoco"] = time.perf_counter() - t0
        fns["accel"] = lambda T=T, K=K, W=W, H=H: render.render(None, T, K, W, H, accel=accel)
        if args.plain:
            batch = jax.tree.map(lambda a, n=n: np.broadcast_to(a, (n,) + a.shape), town)
            fns["plain"] = lambda T=T, K=K, W=W, H=H, b=batch: render.render(b, T, K, W, H)
        if rays <= args.mjx_max_rays and rays % 2048 == 0:
            o, d = _camera_rays(T, K, W, H)
            fns["mjx.ray"] = lambda o=o, d=d: cast(o, d)
        for name, fn in fns.items():
            if name != "mujoco":
                t0 = time.perf_counter()
                jax.block_until_ready(fn())  # compile + first run, outside the clock
                setup[name] = time.perf_counter() - t0
        times = _measure(fns, args.rounds)
        if renderer is not None:
            renderer.close()
        here = [dict(method=name, hw=res, n=n, images=6 * n, setup_s=setup[name], seconds=t["wall"],
                     cpu_seconds=t["cpu"], images_per_s=6 * n / t["wall"], cpu_images_per_s=6 * n / t["cpu"],
                     busiest_thread_share=t["busiest"], geoms=G, load_start=load0[0], machine=common.machine())
                for name, t in times.items()]
        ref = {r["method"]: r for r in here}
        for r in here:
            for other in ("mjx.ray", "accel"):
                key = "vs_" + other.replace(".", "_")
                r[key] = r["images_per_s"] / ref[other]["images_per_s"] if other in ref else None
                r[key + "_cpu"] = r["cpu_images_per_s"] / ref[other]["cpu_images_per_s"] if other in ref else None
            print(json.dumps(r) if args.json else _markdown_row(r), flush=True)
        rows += here
    if not args.json:
        print(f"\nload average at end {os.getloadavg()[0]:.1f}. Machine: {common.machine()}.")


def _markdown_row(r: dict) -> str:
    def ratio(key):
        return "-" if r[key] is None else f"{r[key]:.1f}x ({r[key + '_cpu']:.1f}x CPU)"

    share = "-" if r["busiest_thread_share"] is None else f"{100 * r['busiest_thread_share']:.0f} %"
    return (f"| {r['method']} | {r['hw']} | {r['n']} | {r['images']} | {r['setup_s']:.1f} | {r['seconds']:.3f} | "
            f"{r['images_per_s']:.1f} | {r['cpu_seconds']:.3f} | {r['cpu_images_per_s']:.1f} | {share} | "
            f"{ratio('vs_mjx_ray')} | {ratio('vs_accel')} |")


if __name__ == "__main__":
    main()
