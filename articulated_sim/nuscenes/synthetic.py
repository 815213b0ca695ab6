"""A tiny analytic scene (no physics, no renderer) that obeys the simulator's contracts.

It drives the exporter, the schema check and the loaders in tests, and lets a user try the
pipeline in seconds. The tractor follows a constant-curvature arc; the trailer follows the
off-axle-hitch kinematic model and rolls slightly, so the trailer cameras move in 6 DoF; three
agents (a car driving, a parked truck, a walking pedestrian) stand behind the trailer, where the
rear cameras see them. Images are flat colors that encode the camera and the frame
(red = 40 * camera, green = 255 - 30 * camera, blue = 10 * frame), so a loader test can check
that it decoded the right file. Everything is float64 so exported poses are exact.
"""

from __future__ import annotations

import math

import numpy as np

from articulated_sim import types
from articulated_sim.nuscenes import export
from articulated_sim.sensors import mount_pose

L2 = 12.3  # kingpin to trailer axle, m
HITCH_X = 0.3  # fifth wheel ahead of the tractor rear axle, m
MANEUVER_NAMES = ("straight", "single_turn")
T_TRACTOR_LIDAR = np.array([[1.0, 0, 0, 1.5], [0, 1.0, 0, 0], [0, 0, 1.0, 3.6], [0, 0, 0, 1.0]])


def _planar(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, roll: np.ndarray | None = None) -> np.ndarray:
    """``(T,)`` -> ``(T, 4, 4)`` poses on the ground (Rz(yaw) Rx(roll))."""
    T = np.tile(np.eye(4), (x.shape[0], 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros_like(yaw) if roll is None else roll
    cr, sr = np.cos(r), np.sin(r)
    Rz = np.stack([np.stack([c, -s, 0 * c], -1), np.stack([s, c, 0 * c], -1),
                   np.stack([0 * c, 0 * c, 1 + 0 * c], -1)], -2)
    Rx = np.stack([np.stack([1 + 0 * r, 0 * r, 0 * r], -1), np.stack([0 * r, cr, -sr], -1),
                   np.stack([0 * r, sr, cr], -1)], -2)
    T[:, :3, :3] = Rz @ Rx
    T[:, 0, 3], T[:, 1, 3] = x, y
    return T


def synthetic_trajectory(num_frames: int = 10, speed: float = 5.0, yaw_rate: float = 0.12,
                         width: int = 32, height: int = 24) -> tuple[types.Trajectory, types.CameraRig]:
    """A :class:`types.Trajectory` (numpy float64 leaves) and its :class:`types.CameraRig`."""
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    dt = 1.0 / types.FRAME_RATE_HZ
    time = np.arange(num_frames) * dt
    psi = 0.3 + yaw_rate * time
    # Exact arc of the rear-axle center.
    R = speed / yaw_rate
    x = 20.0 + R * (np.sin(psi) - np.sin(psi[0]))
    y = 30.0 - R * (np.cos(psi) - np.cos(psi[0]))
    beta, psi_tr = np.zeros(num_frames), np.zeros(num_frames)
    b, sub = 0.0, 20
    for i in range(num_frames):
        beta[i] = b
        for _ in range(sub):
            # Off-axle hitch: d(psi_trailer) = v sin(beta) / L2 - (M / L2) psi_dot cos(beta), M = -HITCH_X.
            b += (yaw_rate - (speed * math.sin(b) / L2 + (HITCH_X / L2) * yaw_rate * math.cos(b))) * dt / sub
    psi_tr = psi - beta
    roll = 0.01 * np.sin(2 * math.pi * time)
    hitch_xy = np.stack([x + HITCH_X * np.cos(psi), y + HITCH_X * np.sin(psi)], -1)
    tx = hitch_xy[:, 0] - L2 * np.cos(psi_tr)
    ty = hitch_xy[:, 1] - L2 * np.sin(psi_tr)
    T_world_tractor = _planar(x, y, psi)
    T_world_trailer = _planar(tx, ty, psi_tr, roll)

    cab = [mount_pose([5.8, 0.0, 3.2], 0.0, 0.17), mount_pose([5.7, 1.2, 3.1], 0.96, 0.17),
           mount_pose([5.7, -1.2, 3.1], -0.96, 0.17)]
    rear = [mount_pose([-3.05, 0.0, 3.9], math.pi, 0.17), mount_pose([-2.7, 1.38, 3.8], 1.92, 0.17),
            mount_pose([-2.7, -1.38, 3.8], -1.92, 0.17)]
    T_tractor_mount = np.tile(np.eye(4), (6, 1, 1))
    T_trailer_mount = np.tile(np.eye(4), (6, 1, 1))
    T_tractor_mount[:3] = cab
    T_trailer_mount[3:] = rear
    T_world_cam = np.concatenate(
        [T_world_tractor[:, None] @ T_tractor_mount[None, :3], T_world_trailer[:, None] @ T_trailer_mount[None, 3:]],
        axis=1
    )
    T_tractor_cam = np.linalg.inv(T_world_tractor)[:, None] @ T_world_cam
    T_front_rear = np.linalg.inv(T_world_cam[:, 0]) @ T_world_cam[:, 3]
    fx = 0.5 * width / math.tan(math.radians(55.0))
    K = np.array([[fx, 0.0, 0.5 * width], [0.0, fx, 0.5 * height], [0.0, 0.0, 1.0]])
    zeros3 = np.zeros((num_frames, 3))
    traj = types.Trajectory(
        time=time,
        T_world_tractor=T_world_tractor,
        T_world_trailer=T_world_trailer,
        articulation=beta,
        hitch_rpy=np.stack([roll, np.zeros(num_frames), -beta], -1),
        tractor_velocity=zeros3 + [speed, 0.0, 0.0],
        tractor_angular_velocity=zeros3 + [0.0, 0.0, yaw_rate],
        trailer_velocity=zeros3 + [speed, 0.0, 0.0],
        trailer_angular_velocity=zeros3,
        T_world_cam=T_world_cam,
        T_tractor_cam=T_tractor_cam,
        T_front_rear=T_front_rear,
        maneuver=(time > 0.5 * time[-1]).astype(np.int32),
        jackknife=np.zeros(num_frames, bool),
    )
    rig = types.CameraRig(K=np.broadcast_to(K, (6, 3, 3)).copy(), T_tractor_cam=T_tractor_mount,
                          T_trailer_cam=T_trailer_mount, width=width, height=height)
    return traj, rig


def synthetic_images(num_frames: int, width: int, height: int) -> np.ndarray:
    """Flat-color images encoding (camera, frame). ``-> (T, 6, H, W, 3) uint8``."""
    img = np.zeros((num_frames, 6, height, width, 3), np.uint8)
    for c in range(6):
        img[:, c, ..., 0] = 40 * c
        img[:, c, ..., 1] = 255 - 30 * c
    img[..., 2] = (10 * np.arange(num_frames) % 250)[:, None, None, None]
    return img


def synthetic_agents(traj: types.Trajectory) -> export.AgentTracks:
    """A car driving, a parked truck and a walking pedestrian behind the trailer's start pose."""
    T = traj.time.shape[0]
    start = np.asarray(traj.T_world_trailer[0])
    heading = start[:3, 0]
    left = start[:3, 1]
    base = start[:3, 3]
    size = np.array([[1.9, 4.5, 1.6], [2.5, 9.0, 3.4], [0.6, 0.7, 1.75]])  # wlh
    offsets = [(-14.0, 1.5), (-22.0, -4.0), (-10.0, 5.0)]
    vel = [np.array([3.0, 0.0]), np.zeros(2), np.array([0.0, -1.2])]
    T_world_box = np.tile(np.eye(4), (T, 3, 1, 1))
    yaw0 = math.atan2(heading[1], heading[0])
    for a, ((along, across), v) in enumerate(zip(offsets, vel)):
        yaw = yaw0 + (0.0 if a < 2 else -math.pi / 2)
        c, s = math.cos(yaw), math.sin(yaw)
        for f in range(T):
            t = float(traj.time[f])
            p = base + along * heading + across * left + t * (v[0] * heading + v[1] * left)
            T_world_box[f, a, :3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
            T_world_box[f, a, :3, 3] = [p[0], p[1], 0.5 * size[a, 2]]
    present = np.ones((T, 3), bool)
    present[: T // 3, 2] = False  # the pedestrian appears later: instances need not start at frame 0
    return export.AgentTracks(
        category=("vehicle.car", "vehicle.truck", "human.pedestrian.adult"), size=size,
        T_world_box=T_world_box, present=present,
    )


def synthetic_lidar(traj: types.Trajectory, agents: export.AgentTracks, T_tractor_lidar: np.ndarray,
                    seed: int = 0) -> list[np.ndarray]:
    """Ground points plus points inside every agent box, in the LIDAR_TOP frame. T arrays ``(N, 4)``."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(traj.time.shape[0]):
        pts = [np.concatenate([rng.uniform(-40, 40, (200, 2)), np.zeros((200, 1))], 1)]
        for a in range(len(agents.category)):
            if agents.present[f, a]:
                local = rng.uniform(-0.45, 0.45, (5 + 3 * a, 3)) * agents.size[a, [1, 0, 2]]
                pts.append(local @ agents.T_world_box[f, a, :3, :3].T + agents.T_world_box[f, a, :3, 3])
        world = np.concatenate(pts)
        T_lidar_world = np.linalg.inv(np.asarray(traj.T_world_tractor[f]) @ T_tractor_lidar)
        local = world @ T_lidar_world[:3, :3].T + T_lidar_world[:3, 3]
        out.append(np.concatenate([local, rng.uniform(0, 1, (local.shape[0], 1))], 1))
    return out


def synthetic_map(name: str, traj: types.Trajectory, margin: float = 20.0,
                  resolution: float = export.MAP_RESOLUTION) -> export.TownMap:
    """A drivable band around the trajectory's bounding box, other layers as simple stripes."""
    xy = np.concatenate([np.asarray(traj.T_world_tractor)[:, :2, 3], np.asarray(traj.T_world_trailer)[:, :2, 3]])
    x0, y0 = xy.min(0) - margin
    x1, y1 = xy.max(0) + margin
    W, H = int(math.ceil((x1 - x0) / resolution)), int(math.ceil((y1 - y0) / resolution))
    drivable = np.zeros((H, W), bool)
    drivable[H // 4 : 3 * H // 4] = True
    layers = {
        "drivable_area": drivable,
        "lane_divider": np.zeros((H, W), bool),
        "road_divider": np.zeros((H, W), bool),
        "walkway": np.zeros((H, W), bool),
        "ped_crossing": np.zeros((H, W), bool),
    }
    layers["lane_divider"][H // 2] = True
    layers["walkway"][H // 4 - 4 : H // 4] = True
    return export.TownMap(name=name, location="Synthetic", layers=layers, origin=(float(x0), float(y0)),
                          resolution=resolution)


def synthetic_dense(num_frames: int, width: int, height: int) -> dict[str, np.ndarray]:
    """Dense labels ``(T, 6, H, W)`` of :data:`export.DENSE_FIELDS`: the top quarter sky (class 0,
    no depth), below it ground (class 1) whose depth falls from 40 m to 4 m towards the bottom row."""
    rows = np.arange(height)
    sky = rows < height // 4
    depth = np.where(sky, 0.0, 40.0 - 36.0 * (rows - height // 4) / max(height - height // 4 - 1, 1))
    shape = (num_frames, 6, height, width)
    return {"depth": np.broadcast_to(depth[:, None], shape).astype(np.float32),
            "seg": np.broadcast_to(np.where(sky, 0, 1)[:, None], shape).astype(np.int32),
            "instance": np.full(shape, -1, np.int32)}


def write_synthetic_dataset(root: str, num_scenes: int = 3, num_frames: int = 7, version: str = "v1.0-mini",
                            dense: bool = False) -> dict:
    """Export ``num_scenes`` synthetic scenes (yaw rates 0.08, 0.12, ... rad/s) and finalize
    (``dense``: with :func:`synthetic_dense` labels).

    Returns the ground truth per scene name: ``(Trajectory, CameraRig, AgentTracks)``.
    """
    truth = {}
    for i in range(num_scenes):
        name = f"scene-{i:04d}"
        traj, rig = synthetic_trajectory(num_frames=num_frames, yaw_rate=0.08 + 0.04 * i)
        agents = synthetic_agents(traj)
        lidar = synthetic_lidar(traj, agents, T_TRACTOR_LIDAR, seed=i)
        town_map = synthetic_map(name, traj)
        export.write_town_map(root, town_map)
        scene = export.scene_from_trajectory(
            name=name, index=i, town="Synthetic", trailer_type="dry_van", traj=traj, rig=rig,
            images=synthetic_images(num_frames, rig.width, rig.height), lidar=lidar,
            T_tractor_lidar=T_TRACTOR_LIDAR,
            gnss={u: {"position": np.asarray(getattr(traj, f"T_world_{u}"))[:, :3, 3]} for u in ("tractor", "trailer")},
            maneuver_names=MANEUVER_NAMES, agents=agents, map_name=name,
            world_offset=np.array([-town_map.origin[0], -town_map.origin[1], 0.0]),
            dense=synthetic_dense(num_frames, rig.width, rig.height) if dense else None,
        )
        export.write_scene(root, scene)
        truth[name] = (traj, rig, agents)
    export.finalize(root, version, split_seed=0, manifest={"maneuvers": list(MANEUVER_NAMES)})
    return truth
