"""The mirror rig (the paper's six cameras + two cab-mounted mirror-replacement cameras): mounts,
what the mirror cameras see, and its nuScenes export read back with eight cameras."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from articulated_sim import raster, sensors, truck, types
from articulated_sim.nuscenes import export, synthetic
from articulated_sim.types import SEG_ID, Geoms
from dcap_jax.stt4at import reader, rig

W, H = 48, 32
ARTICULATION = (0.0, 0.35, 0.7, -0.7)  # rad, hitch yaw (trailer relative to tractor), one frame each


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """The mirror-rig truck driving straight while its hitch bends, rendered (truck only) and exported."""
    cam = dataclasses.replace(truck.TruckConfig().camera, width=W, height=H, rig="mirror")
    model = truck.make_model(truck.TruckConfig(camera=cam))
    m, ix = model.mj_model, model.index
    d = mujoco.MjData(m)
    ids = np.array(ix.truck_geoms)
    n = ids.size
    dyn, T_wt, T_wr = [], [], []
    for t, beta in enumerate(ARTICULATION):
        qpos = m.qpos0.copy()
        qpos[list(ix.base)] = (0.5 * t, 0.0, 0.0)
        qpos[ix.hitch[0]] = beta
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)  # C MuJoCo: no MJX compile
        dyn.append(Geoms(type=m.geom_type[ids].astype(np.int32), size=m.geom_size[ids].astype(np.float32),
                         pos=d.geom_xpos[ids].astype(np.float32),
                         mat=d.geom_xmat[ids].reshape(n, 3, 3).astype(np.float32),
                         rgba=m.geom_rgba[ids].astype(np.float32), seg=np.asarray(model.geom_seg)[ids],
                         instance=np.full(n, -1, np.int32), texture=np.zeros(n, np.int32)))
        for site, out in ((ix.tractor_site, T_wt), (ix.trailer_site, T_wr)):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
            out.append(T)
    T_wt, T_wr = np.stack(T_wt), np.stack(T_wr)
    dyn = Geoms(*(np.stack([getattr(g, f.name) for g in dyn]) for f in dataclasses.fields(Geoms)))
    T_world_cam = np.asarray(sensors.camera_poses(model.rig, T_wt, T_wr), np.float64)
    out = raster.render_clip(None, dyn, T_world_cam, np.asarray(model.rig.K, np.float64), W, H)

    F = len(ARTICULATION)
    zeros3 = np.zeros((F, 3))
    traj = types.Trajectory(
        time=np.arange(F) / types.FRAME_RATE_HZ, T_world_tractor=T_wt, T_world_trailer=T_wr,
        # hitch_yaw is the trailer's yaw relative to the tractor; the articulation its negative.
        articulation=-np.array(ARTICULATION), hitch_rpy=zeros3 + np.outer(ARTICULATION, [0.0, 0.0, 1.0]),
        tractor_velocity=zeros3, tractor_angular_velocity=zeros3, trailer_velocity=zeros3,
        trailer_angular_velocity=zeros3, T_world_cam=T_world_cam,
        T_tractor_cam=np.linalg.inv(T_wt)[:, None] @ T_world_cam,
        T_front_rear=np.linalg.inv(T_world_cam[:, 0]) @ T_world_cam[:, 3],
        maneuver=np.zeros(F, np.int32), jackknife=np.zeros(F, bool))
    root = str(tmp_path_factory.mktemp("mirror_export"))
    export.write_town_map(root, synthetic.synthetic_map("scene-0000", traj))
    scene = export.scene_from_trajectory(
        name="scene-0000", index=0, town="Synthetic", trailer_type="53ft", traj=traj, rig=model.rig,
        images=out["rgb"], lidar=[np.zeros((0, 4), np.float32)] * F, T_tractor_lidar=np.eye(4),
        gnss={u: {"position": (T_wt if u == "tractor" else T_wr)[:, :3, 3]} for u in ("tractor", "trailer")},
        maneuver_names=("straight",), map_name="scene-0000")
    export.write_scene(root, scene)
    export.finalize(root, "v1.0-mini", split_seed=0, manifest={"maneuvers": ["straight"]})
    return model, T_world_cam, out, root


def test_rig_preset_names():
    assert rig.MIRROR_RIG.cameras[:6] == rig.CAMERA_NAMES  # the paper's six first: FRONT 0, BACK 3
    assert rig.MIRROR_RIG.cameras[6:] == ("CAM_MIRROR_LEFT", "CAM_MIRROR_RIGHT")
    assert rig.rig_of_cameras(reversed(rig.MIRROR_RIG.cameras)) is rig.MIRROR_RIG
    assert rig.rig_of_cameras(rig.CAMERA_NAMES) is rig.PAPER_RIG
    with pytest.raises(ValueError, match="match no rig preset"):
        rig.rig_of_cameras(rig.CAMERA_NAMES[:5])
    with pytest.raises(ValueError, match="unknown rig 'fisheye'"):
        truck.make_model(truck.TruckConfig(camera=sensors.CameraConfig(rig="fisheye")))


def test_mirror_mounts(clip):
    model, _, _, _ = clip
    r, cfg = model.rig, model.cfg
    assert r.layout == "mirror" and r.K.shape == (8, 3, 3)
    T = np.asarray(r.T_tractor_cam, np.float64)
    left, right = T[6], T[7]
    # High on the cab's front corners, outside the cab walls, looking back (camera z along -x),
    # turned slightly outwards, pitched down; image down is world down.
    for M, side in ((left, 1.0), (right, -1.0)):
        assert M[0, 3] > cfg.cab_front - 1.0 and side * M[1, 3] > 0.5 * cfg.cab_width and M[2, 3] > 2.5
        assert M[0, 2] < -0.9 and side * M[1, 2] > 0.05 and M[2, 2] < 0 and M[2, 1] < -0.9
    fx = float(r.K[6, 0, 0])
    assert np.degrees(2 * np.arctan(0.5 * W / fx)) == pytest.approx(model.cfg.camera.mirror_hfov_deg, abs=1e-3)
    np.testing.assert_allclose(r.K[:6], np.broadcast_to(r.K[0], (6, 3, 3)))
    # MuJoCo's own cameras (by name) sit where the rig says.
    d = mujoco.MjData(model.mj_model)
    mujoco.mj_forward(model.mj_model, d)
    for c in rig.MIRROR_RIG.tractor_cams:
        i = mujoco.mj_name2id(model.mj_model, mujoco.mjtObj.mjOBJ_CAMERA, rig.MIRROR_RIG.cameras[c])
        np.testing.assert_allclose(d.cam_xpos[i], T[c, :3, 3], atol=1e-4)
        np.testing.assert_allclose(d.cam_xmat[i].reshape(3, 3) @ np.diag([1, -1, -1]), T[c, :3, :3], atol=1e-4)


def test_mirror_cameras_see_the_trailer_flank(clip):
    _, _, out, _ = clip
    seg = out["seg"]  # (T, 8, H, W)
    trailer = (seg == SEG_ID["trailer"]).mean(axis=(-1, -2))
    # Each mirror camera sees the trailer straight and when the trailer swings to its side.
    assert np.all(trailer[0, 6:] > 0.01), trailer[0]
    assert trailer[2, 6] > trailer[0, 6] and trailer[3, 7] > trailer[0, 7], trailer[:, 6:]
    # The paper's cab side cameras see no trailer with the hitch straight (the mirrors add that view).
    assert np.all(trailer[0, 1:3] == 0.0)


def test_export_round_trips_with_eight_cameras(clip):
    model, T_world_cam, out, root = clip
    fi = reader.load_frame_index(root, check=True)
    assert fi.cameras == rig.MIRROR_RIG.cameras
    assert fi.image_paths.shape == (4, 8) and fi.K.shape == (4, 8, 3, 3) and fi.T_tractor_cam.shape == (4, 8, 4, 4)
    np.testing.assert_allclose(fi.K[0], np.asarray(model.rig.K, np.float64), atol=1e-4)
    # calibrated_sensor extrinsics: the cab cameras (mirrors included) are the fixed mounts, the
    # trailer cameras the per-frame pose in the tractor frame.
    for c in rig.MIRROR_RIG.tractor_cams:
        np.testing.assert_allclose(fi.T_tractor_cam[:, c], np.broadcast_to(model.rig.T_tractor_cam[c], (4, 4, 4)),
                                   atol=1e-5)
    T_wt = T_world_cam[:, 0] @ np.linalg.inv(np.asarray(model.rig.T_tractor_cam[0], np.float64))
    np.testing.assert_allclose(fi.T_tractor_cam[:, 3:6], np.linalg.inv(T_wt)[:, None] @ T_world_cam[:, 3:6], atol=1e-5)
    np.testing.assert_allclose(fi.T_front_rear, np.linalg.inv(T_world_cam[:, 0]) @ T_world_cam[:, 3], atol=1e-5)
    # The JPEG of each camera is its own render.
    from PIL import Image

    for c in (0, 6, 7):
        img = np.asarray(Image.open(fi.image_paths[2, c]), np.float64)
        assert np.abs(img - out["rgb"][2, c]).mean() < 6.0
    tables = reader.load_tables(root)
    mounts = {s["channel"]: s["mount"] for s in tables["sensor"]}
    assert mounts["CAM_MIRROR_LEFT"] == mounts["CAM_MIRROR_RIGHT"] == "tractor" and mounts["CAM_BACK"] == "trailer"


def test_pipeline_feeds_eight_cameras_and_refuses_a_six_camera_model(clip):
    from dcap_jax import data
    from dcap_jax.models import dcap

    _, _, _, root = clip
    src = data.make_source(root, "all", (16, 24))
    s = src[3]
    assert s["images"].shape == (3, 8, 16, 24, 3) and s["intrinsics"].shape == (8, 3, 3)
    assert s["T_tractor_cam"].shape == (3, 8, 4, 4) and src.cameras == rig.MIRROR_RIG.cameras
    data.check_cameras(src, dcap.get_config("tiny", num_cams=8), root)
    with pytest.raises(ValueError, match=r"8 cameras .*CAM_MIRROR_RIGHT.* num_cams=6; set model.num_cams=8"):
        data.check_cameras(src, dcap.get_config("tiny"), root)
