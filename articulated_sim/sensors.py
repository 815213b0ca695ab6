"""The camera rig: intrinsics and the fixed mounts on the cab and on the trailer rear.

Usage::

    from articulated_sim.sensors import CameraConfig, make_camera_rig, camera_poses
    rig = make_camera_rig(camera_cfg, T_tractor_cab, T_trailer_rear)   # types.CameraRig
    T_world_cam = camera_poses(rig, T_world_tractor, T_world_trailer)   # (..., S, 4, 4)
    T_back_backleft, T_back_backright = rear_rig_transforms(rig)        # (4, 4) each

Cameras follow the OpenCV convention (x right, y down, z forward). A mount is described by a
position in its vehicle frame, a heading (0 = looking along the vehicle's +x, positive to the
left) and a downward pitch (:func:`mount_pose`); where they sit on the truck is the truck's
business (``truck.camera_mounts``). The paper's sensor table: 1600x900 px, 110 deg horizontal
FOV; the default here is a small 112x64 image so that CPU rendering stays cheap. ``rig`` picks
the layout (``dcap_jax.stt4at.rig.RIGS``): the paper's six cameras, or ``"mirror"``, which adds
two mirror-replacement cameras on the cab (``mirror_*`` fields) with their own field of view.
LiDAR and GNSS-IMU live in ``lidar.py`` / ``gnss.py``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from articulated_sim import types
from dcap_jax.stt4at import geometry

MIN_RESOLUTION = 16
MAX_RESOLUTION = 4096

# Vehicle-frame axes of a level OpenCV camera looking along +x: x_cam = -y, y_cam = -z, z_cam = +x.
_R_FORWARD_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Image size, field of view, rig preset and mount layout of the cameras.

    Heights are above the ground; ``side_yaw_deg`` is the heading of the front-left camera
    (front-right mirrors it) and ``rear_side_yaw_deg`` that of the rear-left camera. The
    ``mirror_*`` fields place the mirror rig's two extra cameras: ``mirror_yaw_out_deg`` turns the
    left one from straight back towards the left (the right one mirrors it).
    """

    width: int = 112
    height: int = 64
    hfov_deg: float = 110.0
    cab_height: float = 3.25
    cab_pitch_deg: float = 10.0
    # 80 deg rather than nuScenes' 55: with a 110 deg FOV the cab side views then reach 25 deg
    # behind abeam, so the trailer's front corners enter them once the hitch bends (from ~30 deg
    # articulation), as on mirror-mounted truck cameras.
    side_yaw_deg: float = 80.0
    rear_height: float = 3.9
    rear_pitch_deg: float = 10.0
    rear_side_yaw_deg: float = 110.0
    rig: str = "paper"
    # Mirror-replacement cameras (MAN OptiView, Mercedes-Benz MirrorCam): on arms at the top of the
    # cab's front corners, 30 cm outside the cab and so ~25 cm outside the trailer's flank, looking
    # back along it with a wide-angle lens (their class IV "wide-angle mirror" view).
    mirror_height: float = 2.95
    mirror_setback: float = 0.35  # behind the cab front
    mirror_arm: float = 0.3  # outside the cab wall
    mirror_yaw_out_deg: float = 20.0
    mirror_pitch_deg: float = 12.0
    mirror_hfov_deg: float = 90.0

    def validate(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not MIN_RESOLUTION <= v <= MAX_RESOLUTION:
                raise ValueError(
                    f"camera {name}={v!r} out of range: need an int in [{MIN_RESOLUTION}, {MAX_RESOLUTION}]"
                )
        for name in ("hfov_deg", "mirror_hfov_deg"):
            if not 10.0 <= getattr(self, name) <= 170.0:
                raise ValueError(f"camera {name}={getattr(self, name)} out of range [10, 170]")
        types.get_rig(self.rig)


def mount_pose(pos, yaw: float, pitch_down: float) -> np.ndarray:
    """``T_vehicle_cam`` (4, 4) of an OpenCV camera at ``pos`` (3,) with heading and downward pitch (rad)."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch_down), math.sin(pitch_down)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ _R_FORWARD_CV
    T[:3, 3] = pos
    return T


def make_camera_rig(c: CameraConfig, T_tractor_cab: np.ndarray, T_trailer_rear: np.ndarray) -> types.CameraRig:
    """The :class:`types.CameraRig` of cameras ``c`` at the given mounts (intrinsics at ``c`` size).

    ``T_tractor_cab (len(tractor_cams), 4, 4)``: the cab cameras in the tractor frame;
    ``T_trailer_rear (3, 4, 4)``: the rear cameras in the trailer frame, both in the order of the
    rig's ``tractor_cams`` / ``trailer_cams``. Cameras outside the paper's six (the mirror rig's)
    get ``c.mirror_hfov_deg``, the others ``c.hfov_deg``.
    """
    c.validate()
    layout = types.get_rig(c.rig)
    cab, rear = np.asarray(T_tractor_cab), np.asarray(T_trailer_rear)
    want = ((len(layout.tractor_cams), 4, 4), (len(layout.trailer_cams), 4, 4))
    if (cab.shape, rear.shape) != want:
        raise ValueError(f"camera mounts of the {layout.name!r} rig must be {want[0]} and {want[1]}, "
                         f"got {cab.shape} and {rear.shape}")
    S = layout.num_cams
    T_tractor_cam = np.tile(np.eye(4), (S, 1, 1))
    T_trailer_cam = np.tile(np.eye(4), (S, 1, 1))
    T_tractor_cam[list(layout.tractor_cams)] = cab
    T_trailer_cam[list(layout.trailer_cams)] = rear
    K = np.stack([np.asarray(geometry.intrinsics_from_fov(
        c.width, c.height, math.radians(c.hfov_deg if name in types.CAMERA_NAMES else c.mirror_hfov_deg)))
        for name in layout.cameras])
    return types.CameraRig(
        K=jnp.asarray(K, jnp.float32),
        T_tractor_cam=jnp.asarray(T_tractor_cam, jnp.float32),
        T_trailer_cam=jnp.asarray(T_trailer_cam, jnp.float32),
        width=c.width,
        height=c.height,
        layout=layout.name,
    )


def with_resolution(rig: types.CameraRig, width: int, height: int) -> types.CameraRig:
    """The same rig at another image size (intrinsics rescaled, mounts unchanged), e.g. 1600x900."""
    CameraConfig(width=width, height=height).validate()
    scale = jnp.array([width / rig.width, height / rig.height, 1.0], rig.K.dtype)
    return rig.replace(K=rig.K * scale[:, None], width=width, height=height)


def camera_poses(rig: types.CameraRig, T_world_tractor: jax.Array, T_world_trailer: jax.Array) -> jax.Array:
    """World poses of the rig's S cameras, in its camera order. ``(..., 4, 4) x2 -> (..., S, 4, 4)``."""
    layout = types.get_rig(rig.layout)
    on_trailer = np.zeros(layout.num_cams, bool)
    on_trailer[list(layout.trailer_cams)] = True
    cab = T_world_tractor[..., None, :, :] @ rig.T_tractor_cam
    rear = T_world_trailer[..., None, :, :] @ rig.T_trailer_cam
    return jnp.where(on_trailer[:, None, None], rear, cab)


def rear_rig_transforms(rig: types.CameraRig) -> tuple[jax.Array, jax.Array]:
    """Fixed intra-trailer transforms ``(T_back_backleft, T_back_backright)``, (..., 4, 4) each.

    These carry a predicted CAM_BACK pose to the two other trailer cameras (paper, Sec. 4).
    """
    T = rig.T_trailer_cam
    back = T[..., types.REAR_CAM, :, :]
    return geometry.relative(back, T[..., 4, :, :]), geometry.relative(back, T[..., 5, :, :])
