"""Two GNSS-IMU units, one on the tractor and one on the trailer, read at the frame rate (10 Hz).

    readings = gnss.simulate_gnss_imu(traj, key)            # GnssImuPair(tractor=..., trailer=...)
    readings.tractor.position, .heading, .gyro, .accel        # (T, 3), (T,), (T, 3), (T, 3)
    readings.wheel_speed                                      # (T,) tractor wheel odometry, m/s
    lead = gnss.simulate_lead_in(rollout_traj, start, readings, key2)  # the frames before a clip

Each unit is rigidly mounted on its body (``GnssImuConfig.tractor_mount`` in the tractor frame,
``trailer_mount`` in the trailer frame; unit axes = body axes: x forward, y left, z up). Per frame:

* ``position`` (T, 3): world position of the antenna + white noise, ``position_std`` per axis
  (paper: 20 mm).
* ``heading`` (T,): world yaw of the unit's x axis + white noise ``heading_std`` (paper: 2 deg),
  wrapped to [-pi, pi).
* ``gyro`` (T, 3): angular velocity of the body in the unit frame (rad/s; the rollout's
  ``*_angular_velocity``) + bias + white noise. Bias: initial draw ``gyro_bias_std``, then a random
  walk ``gyro_bias_walk`` (rad/s per sqrt(s)).
* ``accel`` (T, 3): specific force in the unit frame, ``R^T (a_world + g z)`` (at rest: +9.81 on z),
  with ``a_world`` the second central difference of the antenna's world position (so lever-arm
  centripetal and tangential terms are included), + bias (``accel_bias_std``, random walk
  ``accel_bias_walk`` m/s^2 per sqrt(s)) + white noise ``accel_std``.

Wheel odometry (the tractor's, next to its gyro): ``wheel_speed`` (T,) is the rear axle's forward
speed (the rollout's ``tractor_velocity[:, 0]``) times a per-scene scale error ``1 + s``,
``s ~ N(0, wheel_speed_scale_std)`` (default 1 %: tyre radius, load, wear), plus white noise
``wheel_speed_std`` (default 0.05 m/s per 10 Hz sample). The scale drawn is ``wheel_speed_scale``.

The lead-in (:func:`simulate_lead_in`): an exported clip is rollout frames ``[start, start + T)``;
the tractor's odometry over the frames before it is what a truck's CAN bus held before the clip
began (the export writes it as nuScenes CAN bus messages), drawn so that it joins the clip's
readings without a step.

Field names match ``dcap_jax.baselines.kalman.GnssImu`` (position, heading, gyro), so the GNSS-IMU
Kalman baseline reads these directly; ``unit_mounts(config)`` gives its ``T_tractor_gnss`` /
``T_trailer_gnss``. Pure JAX, jit/vmap friendly; seeded.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from articulated_sim.types import FRAME_RATE_HZ, Trajectory
from dcap_jax.stt4at.geometry import planar_pose, wrap_angle, yaw_of

GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class GnssImuConfig:
    """Noise (standard deviations) and mounts. Defaults: the paper's GNSS accuracy and an
    automotive-grade MEMS IMU."""

    position_std: float = 0.02  # m per axis
    heading_std: float = math.radians(2.0)  # rad
    gyro_std: float = 0.005  # rad/s white noise per 10 Hz sample
    gyro_bias_std: float = 0.002  # rad/s initial bias
    gyro_bias_walk: float = 2e-4  # rad/s per sqrt(s)
    accel_std: float = 0.05  # m/s^2 white noise per sample
    accel_bias_std: float = 0.03  # m/s^2 initial bias
    accel_bias_walk: float = 2e-3  # m/s^2 per sqrt(s)
    wheel_speed_std: float = 0.05  # m/s white noise per sample
    wheel_speed_scale_std: float = 0.01  # relative, one draw per scene (tyre radius)
    tractor_mount: tuple[float, float, float] = (2.0, 0.0, 3.5)  # cab roof, tractor frame
    trailer_mount: tuple[float, float, float] = (2.0, 0.0, 4.0)  # trailer roof over the axle, trailer frame

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("mount"):
                if len(v) != 3 or not all(np.isfinite(v)):
                    raise ValueError(f"GnssImuConfig.{f.name} must be 3 finite numbers, got {v}")
            elif not (np.isfinite(v) and v >= 0):
                raise ValueError(f"GnssImuConfig.{f.name} must be a finite non-negative std, got {v}")

    def noiseless(self) -> "GnssImuConfig":
        """The same mounts with every noise and bias set to zero (ground-truth readings)."""
        zero = {f.name: 0.0 for f in dataclasses.fields(self) if not f.name.endswith("mount")}
        return dataclasses.replace(self, **zero)


@struct.dataclass
class GnssImuReading:
    """One unit's readings over T frames (see the module docstring)."""

    position: jax.Array  # (T, 3) world m
    heading: jax.Array  # (T,) rad
    gyro: jax.Array  # (T, 3) rad/s, unit frame
    accel: jax.Array  # (T, 3) m/s^2 specific force, unit frame
    gyro_bias: jax.Array  # (T, 3) the bias that was added (ground truth for filter studies)
    accel_bias: jax.Array  # (T, 3)


@struct.dataclass
class GnssImuPair:
    tractor: GnssImuReading
    trailer: GnssImuReading
    wheel_speed: jax.Array  # (T,) m/s tractor wheel odometry (see the module docstring)
    wheel_speed_scale: jax.Array  # () the scale factor that was applied (ground truth)


def unit_mounts(config: GnssImuConfig = GnssImuConfig()) -> tuple[jax.Array, jax.Array]:
    """``(T_tractor_unit, T_trailer_unit)``, each (4, 4)."""
    return (planar_pose(*config.tractor_mount[:2], 0.0, config.tractor_mount[2]),
            planar_pose(*config.trailer_mount[:2], 0.0, config.trailer_mount[2]))


def _second_derivative(p: jax.Array, dt: float) -> jax.Array:
    """Central differences of central differences along axis 0. (T, 3) -> (T, 3)."""
    v = jnp.gradient(p, dt, axis=0)
    return jnp.gradient(v, dt, axis=0)


def _true_imu(T_world_body, omega_body, T_body_unit, dt: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A unit's noise-free ``(T_world_unit (T, 4, 4), gyro (T, 3), specific force (T, 3))``."""
    T_world_unit = T_world_body @ T_body_unit
    R = T_world_unit[:, :3, :3]
    a_world = _second_derivative(T_world_unit[:, :3, 3], dt)
    f_world = a_world + jnp.array([0.0, 0.0, GRAVITY], a_world.dtype)
    f_unit = jnp.einsum("tji,tj->ti", R, f_world)
    return T_world_unit, omega_body @ T_body_unit[:3, :3], f_unit  # body-frame rates rotated into the unit frame


def _unit(T_world_body, omega_body, T_body_unit, key, config: GnssImuConfig, dt: float) -> GnssImuReading:
    T = T_world_body.shape[0]
    T_world_unit, gyro_true, f_unit = _true_imu(T_world_body, omega_body, T_body_unit, dt)
    R = T_world_unit[:, :3, :3]
    p = T_world_unit[:, :3, 3]
    kp, kh, kg0, kgw, kgn, ka0, kaw, kan = jax.random.split(key, 8)
    n = lambda k, shape: jax.random.normal(k, shape, p.dtype)  # noqa: E731
    gyro_bias = config.gyro_bias_std * n(kg0, (1, 3)) + config.gyro_bias_walk * math.sqrt(dt) * jnp.cumsum(
        n(kgw, (T, 3)), axis=0)
    accel_bias = config.accel_bias_std * n(ka0, (1, 3)) + config.accel_bias_walk * math.sqrt(dt) * jnp.cumsum(
        n(kaw, (T, 3)), axis=0)
    return GnssImuReading(
        position=p + config.position_std * n(kp, (T, 3)),
        heading=wrap_angle(yaw_of(R) + config.heading_std * n(kh, (T,))),
        gyro=gyro_true + gyro_bias + config.gyro_std * n(kgn, (T, 3)),
        accel=f_unit + accel_bias + config.accel_std * n(kan, (T, 3)),
        gyro_bias=gyro_bias,
        accel_bias=accel_bias,
    )


def simulate_gnss_imu(trajectory: Trajectory, key: jax.Array, config: GnssImuConfig = GnssImuConfig()) -> GnssImuPair:
    """Readings of both units for one rollout ``(T, ...)`` (T >= 3, frames at FRAME_RATE_HZ).

    Uses ``T_world_tractor``, ``T_world_trailer``, ``tractor_velocity``, ``tractor_angular_velocity``,
    ``trailer_angular_velocity`` and ``time``. Raises ValueError on bad config or shapes.
    """
    config.validate()
    shape = np.shape(trajectory.T_world_tractor)
    if len(shape) != 3 or shape[1:] != (4, 4):
        raise ValueError(f"simulate_gnss_imu takes one scene: T_world_tractor (T, 4, 4), got {shape}; vmap for batches")
    if shape[0] < 3:
        raise ValueError(f"need at least 3 frames to differentiate positions, got {shape[0]}")
    dt = 1.0 / FRAME_RATE_HZ
    k_tr, k_tl = jax.random.split(key)
    # Its own stream: adding odometry left the GNSS-IMU draws of a key unchanged.
    k_scale, k_noise = jax.random.split(jax.random.fold_in(key, 2))
    T_tr_unit, T_tl_unit = unit_mounts(config)
    v = jnp.asarray(trajectory.tractor_velocity)[:, 0]
    scale = 1.0 + config.wheel_speed_scale_std * jax.random.normal(k_scale, (), v.dtype)
    return GnssImuPair(
        tractor=_unit(trajectory.T_world_tractor, trajectory.tractor_angular_velocity, T_tr_unit, k_tr, config, dt),
        trailer=_unit(trajectory.T_world_trailer, trajectory.trailer_angular_velocity, T_tl_unit, k_tl, config, dt),
        wheel_speed=scale * v + config.wheel_speed_std * jax.random.normal(k_noise, v.shape, v.dtype),
        wheel_speed_scale=scale,
    )


@struct.dataclass
class OdometryLeadIn:
    """The tractor's odometry over the rollout frames before an exported clip (its CAN bus lead-in)."""

    wheel_speed: jax.Array  # (L,) m/s
    gyro: jax.Array  # (L, 3) rad/s, tractor unit frame
    accel: jax.Array  # (L, 3) m/s^2 specific force, tractor unit frame


def simulate_lead_in(trajectory: Trajectory, start: int, clip: GnssImuPair, key: jax.Array,
                     config: GnssImuConfig = GnssImuConfig()) -> OdometryLeadIn:
    """The tractor's wheel odometry, gyro and accelerometer over rollout frames ``[0, start)``, the
    ``L = start`` frames before a clip whose readings ``clip`` (:func:`simulate_gnss_imu` of frames
    ``[start, ...)``) already are.

    ``trajectory``: the rollout from frame 0 through at least ``start + 2`` (the accelerations'
    central differences reach across the join). The lead-in joins the clip without a step: the
    same wheel-speed scale, and the IMU biases walk backwards in time from the clip's first-frame
    biases (a random walk read backwards is one as well), with fresh white noise from ``key``. So
    the clip's own readings stay exactly those of :func:`simulate_gnss_imu`.
    """
    config.validate()
    n = int(np.shape(trajectory.T_world_tractor)[0])
    if not (0 <= start and start + 2 <= n and n >= 3):
        raise ValueError(f"simulate_lead_in: start={start} needs a trajectory of at least max(start + 2, 3) frames, "
                         f"got {n}")
    dt = 1.0 / FRAME_RATE_HZ
    T_tr_unit, _ = unit_mounts(config)
    _, gyro_true, f_unit = _true_imu(jnp.asarray(trajectory.T_world_tractor),
                                     jnp.asarray(trajectory.tractor_angular_velocity), T_tr_unit, dt)
    v = jnp.asarray(trajectory.tractor_velocity)[:start, 0]
    k_v, k_gw, k_gn, k_aw, k_an = jax.random.split(key, 5)
    n_ = lambda k, shape: jax.random.normal(k, shape, gyro_true.dtype)  # noqa: E731

    def backwards(bias0, walk, k):
        steps = walk * math.sqrt(dt) * n_(k, (start, 3))
        return bias0[None] - jnp.cumsum(steps, axis=0)[::-1]

    gyro_bias = backwards(jnp.asarray(clip.tractor.gyro_bias)[0], config.gyro_bias_walk, k_gw)
    accel_bias = backwards(jnp.asarray(clip.tractor.accel_bias)[0], config.accel_bias_walk, k_aw)
    return OdometryLeadIn(
        wheel_speed=jnp.asarray(clip.wheel_speed_scale) * v + config.wheel_speed_std * n_(k_v, (start,)),
        gyro=gyro_true[:start] + gyro_bias + config.gyro_std * n_(k_gn, (start, 3)),
        accel=f_unit[:start] + accel_bias + config.accel_std * n_(k_an, (start, 3)),
    )
