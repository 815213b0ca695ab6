"""Hitch geometry and the off-axle-hitch kinematic baseline (one the paper does not have).

A tractor-trailer whose geometry is known needs one number per frame, the articulation angle
``beta = yaw_tractor - yaw_trailer``, to place the trailer: :func:`front_rear_from_articulation`
rebuilds ``T_front_rear`` from it (planar: pitch, roll and bounce of the sprung hitch are the
residual this model cannot see). :func:`hitch_kinematics` integrates the off-axle-hitch model from
the tractor's own odometry,

    yaw_rate_trailer = (v sin(beta) - M yaw_rate_tractor cos(beta)) / L2,

with ``M`` the hitch offset behind the tractor rear axle (negative when the fifth wheel sits ahead
of it) and ``L2`` the kingpin-to-trailer-axle distance. :func:`hitch_kinematics_corrected` adds
articulation measurements (e.g. from GNSS, :mod:`dcap_jax.baselines.kalman`) through a scalar
extended Kalman filter.

dCAP uses the same two pieces (``DCAPConfig.pose_head="hitch"``, ``kinematic_prior``):
:func:`lever_arms` splits ``T_front_rear`` at the pivot into two rigid lever arms,
``T_front_rear = T_front_kingpin @ R_hitch @ T_kingpin_rear`` (:func:`front_rear_from_hitch`), and
:func:`kinematic_prior_step` / :func:`kinematic_prior` integrate the model from per-frame ego
motion ``(dx, dy, dyaw)``, online one frame at a time or over a whole clip, with the same result.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcap_jax.stt4at import geometry as geo


@struct.dataclass
class HitchGeometry:
    """What a calibration baseline is allowed to know: the rigid parts of the truck.

    Tractor frame origin at the rear-axle center on the ground, trailer frame origin at the
    trailer axle center on the ground (see ``articulated_sim.types``).
    """

    hitch_in_tractor: jax.Array  # (3,) fifth-wheel pivot in the tractor frame
    kingpin_in_trailer: jax.Array  # (3,) the same pivot in the trailer frame
    T_tractor_front: jax.Array  # (4, 4) CAM_FRONT mount
    T_trailer_rear: jax.Array  # (4, 4) CAM_BACK mount
    T_tractor_gnss: jax.Array  # (4, 4) tractor GNSS-IMU unit mount
    T_trailer_gnss: jax.Array  # (4, 4) trailer GNSS-IMU unit mount

    @property
    def hitch_offset(self) -> jax.Array:
        """M: hitch distance behind the tractor rear axle (negative = ahead)."""
        return -self.hitch_in_tractor[0]

    @property
    def trailer_wheelbase(self) -> jax.Array:
        """L2: kingpin to trailer axle."""
        return self.kingpin_in_trailer[0]


def tractor_trailer_from_articulation(beta: jax.Array, geom: HitchGeometry) -> jax.Array:
    """``T_tractor_trailer`` for articulation ``beta`` (rotation about the vertical hitch axis).

    ``(...) -> (..., 4, 4)``.
    """
    zeros = jnp.zeros_like(beta)
    R = geo.rpy_to_mat(jnp.stack([zeros, zeros, -beta], axis=-1))
    t = geom.hitch_in_tractor - jnp.einsum("...ij,j->...i", R, geom.kingpin_in_trailer)
    return geo.se3(R, t)


def lever_arms(geom: HitchGeometry) -> jax.Array:
    """The two rigid halves of ``T_front_rear``: ``(2, 4, 4)`` = ``[T_front_kingpin, T_kingpin_rear]``.

    The kingpin frame sits at the pivot with the tractor's axes on the front side and the
    trailer's axes on the rear side, so that ``T_front_kingpin @ R_hitch @ T_kingpin_rear`` is
    ``T_front_rear`` for the hitch rotation ``R_hitch`` (trailer axes in tractor axes).
    """
    eye = jnp.eye(3, dtype=geom.T_tractor_front.dtype)
    T_front_kingpin = geo.se3_inverse(geom.T_tractor_front) @ geo.se3(eye, geom.hitch_in_tractor)
    T_kingpin_rear = geo.se3(eye, -geom.kingpin_in_trailer) @ geom.T_trailer_rear
    return jnp.stack([T_front_kingpin, T_kingpin_rear])


def hitch_rotation(rpy: jax.Array) -> jax.Array:
    """``R_hitch`` from (roll, pitch, -beta) of the trailer relative to the tractor. ``(..., 3) -> (..., 3, 3)``.

    Yaw is ``-beta`` because ``beta = yaw_tractor - yaw_trailer``.
    """
    return geo.rpy_to_mat(rpy)


def front_rear_from_hitch(R_hitch: jax.Array, arms: jax.Array) -> jax.Array:
    """``T_front_rear = T_front_kingpin @ R_hitch @ T_kingpin_rear``.

    ``R_hitch (..., 3, 3)``, ``arms (..., 2, 4, 4)`` from :func:`lever_arms` -> ``(..., 4, 4)``.
    The translation is a function of the rotation alone: ``t = t_fk + R_fk R_hitch t_kr``.
    """
    zero = jnp.zeros(R_hitch.shape[:-2] + (3,), R_hitch.dtype)
    return arms[..., 0, :, :] @ geo.se3(R_hitch, zero) @ arms[..., 1, :, :]


def front_rear_from_articulation(beta: jax.Array, geom: HitchGeometry) -> jax.Array:
    """``T_front_rear`` for articulation ``beta`` (no pitch, no roll). ``(...) -> (..., 4, 4)``."""
    zeros = jnp.zeros_like(beta)
    return front_rear_from_hitch(hitch_rotation(jnp.stack([zeros, zeros, -beta], -1)), lever_arms(geom))


def _rate(beta, v, yaw_rate, M, L2):
    trailer_rate = (v * jnp.sin(beta) - M * yaw_rate * jnp.cos(beta)) / L2
    return yaw_rate - trailer_rate


def articulation_rate(beta: jax.Array, v: jax.Array, yaw_rate: jax.Array, geom: HitchGeometry) -> jax.Array:
    """d(beta)/dt of the off-axle-hitch model."""
    return _rate(beta, v, yaw_rate, geom.hitch_offset, geom.trailer_wheelbase)


def trailer_axle_speed(beta: jax.Array, v: jax.Array, yaw_rate: jax.Array, geom: HitchGeometry) -> jax.Array:
    """The trailer axle's forward speed: the kingpin's velocity ``(v, -M w)`` in the tractor frame
    along the trailer's heading, ``v cos b + M w sin b`` (its sideways part turns the trailer,
    :func:`articulation_rate`)."""
    return v * jnp.cos(beta) + geom.hitch_offset * yaw_rate * jnp.sin(beta)


def steady_state_articulation(v: jax.Array, yaw_rate: jax.Array, geom: HitchGeometry) -> jax.Array:
    """The articulation at which the hitch model holds still on a curve of curvature ``yaw_rate / v``:
    ``v sin b - M w cos b = L2 w`` (:func:`articulation_rate` = 0), i.e.
    ``b = atan(M k) + asin(L2 k / sqrt(1 + M^2 k^2))``. NaN where ``|v| < 0.5`` m/s or the curve is
    too tight for a steady state."""
    k = yaw_rate / jnp.where(jnp.abs(v) < 0.5, jnp.nan, v)
    M, L2 = geom.hitch_offset, geom.trailer_wheelbase
    arg = L2 * k / jnp.sqrt(1.0 + (M * k) ** 2)
    return jnp.where(jnp.abs(arg) <= 1.0, jnp.arctan(M * k) + jnp.arcsin(jnp.clip(arg, -1.0, 1.0)), jnp.nan)


def fit_start_shrink(beta_ss: np.ndarray, beta0: np.ndarray) -> float:
    """The factor ``k`` of the start guess ``beta0 ~ k * beta_ss`` by least squares over clips.

    ``beta_ss (N,)``: the steady-state articulation of each clip's first odometry sample
    (:func:`steady_state_articulation`, NaN where there is none), ``beta0 (N,)`` the clip's true
    start. Most clips start on their curve's steady state, but a clip that starts as the tractor
    turns in finds the trailer still straight, far from it: the full steady state (``k = 1``)
    then misses by the whole articulation, zero (``k = 0``) misses every clip on a curve, and the
    least-squares ``k`` weighs the two. Fit it on training clips only. 0 (start from zero) if no
    clip has a nonzero steady state: nothing then says how far to trust one.
    """
    ss, b0 = np.asarray(beta_ss, np.float64), np.asarray(beta0, np.float64)
    if ss.shape != b0.shape or ss.ndim != 1:
        raise ValueError(f"fit_start_shrink: beta_ss and beta0 must both be (N,), got {ss.shape} and {b0.shape}")
    ok = np.isfinite(ss) & np.isfinite(b0)
    den = float(ss[ok] @ ss[ok])
    if den <= 0.0:
        return 0.0
    return float(ss[ok] @ b0[ok]) / den


def steady_state_start(speed0: jax.Array, yaw_rate0: jax.Array, geom: HitchGeometry, shrink: float | jax.Array
                       ) -> jax.Array:
    """A clip's start articulation from its first odometry sample alone: ``shrink`` times the
    steady state (:func:`fit_start_shrink`), zero where the sample has no steady state."""
    ss = steady_state_articulation(speed0, yaw_rate0, geom)
    return shrink * jnp.where(jnp.isfinite(ss), ss, 0.0)


def lead_in_start(speed: jax.Array, yaw_rate: jax.Array, geom: HitchGeometry, shrink: float | jax.Array,
                  dt: float = 0.1) -> jax.Array:
    """A clip's start articulation from the odometry before it: the hitch model integrated over
    ``speed (L + 1,)`` and ``yaw_rate (L + 1,)``, the ``L`` lead-in samples (a CAN bus's records
    before the clip) and the clip's first, from :func:`steady_state_start` at the lead-in's first
    sample. The trailer forgets that start over about ``L2`` of travel, so a lead-in of a few
    trailer lengths gives the start the odometry's errors allow (``L = 0``: the steady-state
    start of the clip's first sample)."""
    beta0 = steady_state_start(speed[0], yaw_rate[0], geom, shrink)
    return hitch_kinematics(speed, yaw_rate, geom, dt=dt, beta0=beta0)[-1]


def articulation_step(beta: jax.Array, ego_motion: jax.Array, hitch_offset: jax.Array,
                      trailer_wheelbase: jax.Array) -> jax.Array:
    """Articulation one frame later, given the tractor's motion over that frame.

    ``beta (...)``, ``ego_motion (..., 3)`` = (dx, dy, dyaw) of the tractor rear axle from the
    previous frame (in its frame), ``hitch_offset`` M and ``trailer_wheelbase`` L2 broadcastable
    to ``(...)`` -> ``(...)``. One RK4 step with the speed and yaw rate constant over the frame,
    written per frame (time unit = one frame, so ``v = dx`` and ``yaw_rate = dyaw``): no ``dt``
    is needed. ``dy`` is ignored (the rear axle does not slip sideways).
    """
    v, w = ego_motion[..., 0], ego_motion[..., 2]
    k1 = _rate(beta, v, w, hitch_offset, trailer_wheelbase)
    k2 = _rate(beta + 0.5 * k1, v, w, hitch_offset, trailer_wheelbase)
    k3 = _rate(beta + 0.5 * k2, v, w, hitch_offset, trailer_wheelbase)
    k4 = _rate(beta + k3, v, w, hitch_offset, trailer_wheelbase)
    return beta + (k1 + 2 * k2 + 2 * k3 + k4) / 6.0


def kinematic_prior_step(kin: jax.Array, ego_motion: jax.Array, hitch_offset: jax.Array,
                         trailer_wheelbase: jax.Array) -> jax.Array:
    """One frame of the kinematic prior carried as a recurrent state.

    ``kin (..., 2)`` = (beta, sensitivity) -> ``(..., 2)``. The sensitivity is
    d beta_t / d beta_0, the factor by which an error in the start articulation survives to
    frame t (1 at the start, decaying as the truck drives forward: the trailer forgets its start
    over ~L2 of travel); it is propagated with the step's derivative, as an EKF propagates its
    covariance.
    """
    beta, sens = kin[..., 0], kin[..., 1]
    nxt, d = jax.jvp(lambda b: articulation_step(b, ego_motion, hitch_offset, trailer_wheelbase), (beta,),
                     (jnp.ones_like(beta),))
    return jnp.stack([nxt, d * sens], axis=-1)


def kinematic_prior(ego_motion: jax.Array, hitch_offset: jax.Array, trailer_wheelbase: jax.Array,
                    beta0: jax.Array | float = 0.0) -> jax.Array:
    """:func:`kinematic_prior_step` over a clip: ``ego_motion (..., T, 3)`` -> ``kin (..., T, 2)``.

    ``ego_motion[..., t, :]`` is the motion from frame t-1 to t (row 0 is unused); frame 0 is
    ``(beta0, 1)``. ``hitch_offset``, ``trailer_wheelbase`` and ``beta0`` broadcast to the leading
    axes ``(...)``. The streaming calibrator runs the same step online, frame by frame.
    """
    ego_motion = jnp.asarray(ego_motion)
    lead = ego_motion.shape[:-2]
    M = jnp.broadcast_to(jnp.asarray(hitch_offset, ego_motion.dtype), lead)
    L2 = jnp.broadcast_to(jnp.asarray(trailer_wheelbase, ego_motion.dtype), lead)
    beta0 = jnp.broadcast_to(jnp.asarray(beta0, ego_motion.dtype), lead)
    kin0 = jnp.stack([beta0, jnp.ones_like(beta0)], axis=-1)

    def step(kin, ego):
        nxt = kinematic_prior_step(kin, ego, M, L2)
        return nxt, nxt

    _, rest = jax.lax.scan(step, kin0, jnp.moveaxis(ego_motion[..., 1:, :], -2, 0))
    return jnp.concatenate([kin0[..., None, :], jnp.moveaxis(rest, 0, -2)], axis=-2)


def _rk4(beta, v0, w0, v1, w1, geom, dt):
    """One RK4 step with the odometry linearly interpolated between two frames."""
    vm, wm = 0.5 * (v0 + v1), 0.5 * (w0 + w1)
    k1 = articulation_rate(beta, v0, w0, geom)
    k2 = articulation_rate(beta + 0.5 * dt * k1, vm, wm, geom)
    k3 = articulation_rate(beta + 0.5 * dt * k2, vm, wm, geom)
    k4 = articulation_rate(beta + dt * k3, v1, w1, geom)
    return beta + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def hitch_kinematics_step(beta: jax.Array, v0: jax.Array, w0: jax.Array, v1: jax.Array, w1: jax.Array,
                          geom: HitchGeometry, dt: float = 0.1) -> jax.Array:
    """One frame of :func:`hitch_kinematics`: the articulation at the next frame from ``beta`` and
    the odometry (speed, yaw rate) at both frames, interpolated linearly between them."""
    return _rk4(beta, v0, w0, v1, w1, geom, dt)


def hitch_kinematics(speed: jax.Array, yaw_rate: jax.Array, geom: HitchGeometry, dt: float = 0.1,
                     beta0: jax.Array | float = 0.0) -> jax.Array:
    """Articulation ``(T,)`` integrated from tractor odometry ``speed (T,)``, ``yaw_rate (T,)``.

    Odometry is interpolated linearly between frames; ``beta[0] = beta0``.
    """
    if speed.shape != yaw_rate.shape or speed.ndim != 1:
        raise ValueError(f"speed and yaw_rate must both be (T,), got {speed.shape} and {yaw_rate.shape}")

    def step(beta, inputs):
        v0, w0, v1, w1 = inputs
        nxt = _rk4(beta, v0, w0, v1, w1, geom, dt)
        return nxt, nxt

    beta0 = jnp.asarray(beta0, dtype=speed.dtype)
    _, rest = jax.lax.scan(step, beta0, (speed[:-1], yaw_rate[:-1], speed[1:], yaw_rate[1:]))
    return jnp.concatenate([beta0[None], rest])


def hitch_kinematics_corrected(speed: jax.Array, yaw_rate: jax.Array, beta_meas: jax.Array,
                               meas_std: jax.Array | float, geom: HitchGeometry, dt: float = 0.1,
                               process_std: float = 0.003) -> jax.Array:
    """Kinematic prediction corrected by articulation measurements (scalar EKF). ``-> (T,)``.

    ``beta_meas (T,)`` may hold NaN where no measurement exists (e.g. GNSS outage): those frames
    are prediction only.
    """
    meas_std = jnp.broadcast_to(jnp.asarray(meas_std, dtype=speed.dtype), beta_meas.shape)

    def update(beta, P, z, r):
        have = jnp.isfinite(z)
        K = P / (P + r**2)
        innov = geo.wrap_angle(jnp.where(have, z, beta) - beta)
        return beta + jnp.where(have, K * innov, 0.0), jnp.where(have, (1 - K) * P, P)

    beta0 = jnp.where(jnp.isfinite(beta_meas[0]), beta_meas[0], 0.0)
    P0 = jnp.where(jnp.isfinite(beta_meas[0]), meas_std[0] ** 2, 0.1)

    def step(carry, inputs):
        beta, P = carry
        v0, w0, v1, w1, z, r = inputs
        # Prediction through the kinematic model, linearized for the covariance.
        Fk = jax.grad(lambda b: _rk4(b, v0, w0, v1, w1, geom, dt))(beta)
        beta = _rk4(beta, v0, w0, v1, w1, geom, dt)
        P = Fk * P * Fk + process_std**2
        beta, P = update(beta, P, z, r)
        return (beta, P), beta

    _, rest = jax.lax.scan(step, (beta0, P0), (speed[:-1], yaw_rate[:-1], speed[1:], yaw_rate[1:],
                                                beta_meas[1:], meas_std[1:]))
    return jnp.concatenate([beta0[None], rest])



def trailer_yaw_change(yaw_rate: jax.Array, beta: jax.Array, dt: float = 0.1) -> jax.Array:
    """The trailer's yaw change from frame t to t + 1 given the articulation ``beta (..., T)``: the
    tractor's (its gyro ``yaw_rate (T,)``, trapezoid) minus the articulation's. ``-> (..., T - 1)``."""
    return 0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * dt - jnp.diff(beta, axis=-1)


START_GRID = np.linspace(-1.5, 1.5, 3001)
"""Candidate start articulations of :func:`start_from_trailer_yaw` (rad, 1 mrad apart)."""


@struct.dataclass
class StartFit:
    """The state of :func:`start_fit_step`: every candidate start carried to the last frame."""

    starts: jax.Array  # (G,) rad, the candidate start articulations
    beta: jax.Array  # (G,) rad, each candidate's articulation at the last frame
    prior: jax.Array  # (G,) the Gaussian prior's cost of each start
    misfit: jax.Array  # (G,) the Huber loss of the increments so far


def start_fit_init(prior_mean: jax.Array | float, prior_std: jax.Array | float, grid: np.ndarray = START_GRID,
                   dtype=jnp.float32) -> tuple[StartFit, jax.Array]:
    """Frame 0 of :func:`start_from_trailer_yaw`: ``(state, beta_0)``, the start the prior alone picks."""
    starts = jnp.asarray(grid, dtype)
    prior = 0.5 * ((starts - prior_mean) / prior_std) ** 2
    state = StartFit(starts=starts, beta=starts, prior=prior, misfit=jnp.zeros_like(starts))
    return state, starts[jnp.argmin(prior)]


def start_fit_step(state: StartFit, odometry: jax.Array, dyaw_trailer: jax.Array, meas_std: jax.Array | float,
                   geom: HitchGeometry, dt: float = 0.1, huber: float = 3.0) -> tuple[StartFit, jax.Array, jax.Array]:
    """One frame of :func:`start_from_trailer_yaw`, online: ``odometry (4,)`` = (v0, w0, v1, w1), the
    tractor's speed and yaw rate at the previous frame and this one; ``dyaw_trailer ()`` the
    trailer's measured yaw change between them (NaN: none) with its std ``meas_std``.
    -> ``(state, beta_t, start_t)``."""
    v0, w0, v1, w1 = odometry
    beta = _rk4(state.beta, v0, w0, v1, w1, geom, dt)
    r = (dyaw_trailer - (0.5 * (w1 + w0) * dt - (beta - state.beta))) / meas_std
    a = jnp.abs(r)
    loss = jnp.where(a <= huber, 0.5 * r**2, huber * (a - 0.5 * huber))
    misfit = state.misfit + jnp.where(jnp.isfinite(dyaw_trailer), loss, 0.0)
    best = jnp.argmin(state.prior + misfit)
    return state.replace(beta=beta, misfit=misfit), beta[best], state.starts[best]


def start_from_trailer_yaw(speed: jax.Array, yaw_rate: jax.Array, dyaw_trailer: jax.Array, geom: HitchGeometry,
                           prior_mean: jax.Array | float, prior_std: float | jax.Array,
                           meas_std: float | jax.Array, dt: float = 0.1, huber: float = 3.0,
                           grid: np.ndarray = START_GRID) -> tuple[jax.Array, jax.Array]:
    """Online articulation from odometry and the trailer's measured yaw increments.

    ``speed (T,)``, ``yaw_rate (T,)``: the tractor's odometry; ``dyaw_trailer (T - 1,)``: the
    trailer's yaw change from frame t to t + 1 (:mod:`dcap_jax.baselines.trailer_vo`; NaN where
    none was measured); ``meas_std`` its std, scalar or ``(T - 1,)``. For every candidate start
    ``b`` of ``grid`` the hitch model gives the articulation ``beta(t; b)`` (:func:`hitch_kinematics`'
    RK4) and so the trailer's yaw change ``dyaw_tractor(t) - (beta(t + 1; b) - beta(t; b))``
    (:func:`trailer_yaw_change`). The start at frame t minimizes, over the increments up to t, the
    Huber loss (``huber`` in units of ``meas_std``) of the misfit plus a Gaussian prior
    ``N(prior_mean, prior_std^2)`` (e.g. :func:`steady_state_start`); the articulation at t is
    ``beta(t; start_t)``. Causal: :func:`start_fit_init` and a scan of :func:`start_fit_step`, the
    steps a streaming calibrator takes frame by frame (:class:`dcap_jax.baselines.trailer_vo.TrailerYawCue`).
    Returns ``(beta (T,), start (T,))``. Pure and jit-able (``dt``, ``grid`` static).
    """
    if speed.shape != yaw_rate.shape or speed.ndim != 1 or dyaw_trailer.shape != (speed.shape[0] - 1,):
        raise ValueError(f"start_from_trailer_yaw: speed, yaw_rate (T,) and dyaw_trailer (T - 1,) required, got "
                         f"{speed.shape}, {yaw_rate.shape} and {dyaw_trailer.shape}")
    state, beta0 = start_fit_init(prior_mean, prior_std, grid, speed.dtype)
    odometry = jnp.stack([speed[:-1], yaw_rate[:-1], speed[1:], yaw_rate[1:]], -1)
    meas_std = jnp.broadcast_to(jnp.asarray(meas_std, speed.dtype), dyaw_trailer.shape)

    def step(s, inputs):
        s, beta, start = start_fit_step(s, *inputs, geom, dt=dt, huber=huber)
        return s, (beta, start)

    _, (beta, start) = jax.lax.scan(step, state, (odometry, dyaw_trailer, meas_std))
    # Frame 0's start is the articulation the prior picks: every candidate is still at its start.
    return jnp.concatenate([beta0[None], beta]), jnp.concatenate([beta0[None], start])


_steady_state_start_jit = jax.jit(steady_state_start)
_kinematics_step_jit = jax.jit(hitch_kinematics_step, static_argnames="dt")


class OdometryCue:
    """The GNSS-free hitch kinematics online, over every odometry sample since the truck set off:
    the streaming form of :func:`dcap_jax.baselines.runner.lead_in_kinematics` (the row "Hitch
    kinematics over the lead-in"), step for step the same computation. :meth:`feed` each CAN bus
    record before the first image (the lead-in), then :meth:`step` each frame; the first sample
    starts at ``shrink`` times its steady state (:func:`steady_state_start`), each further one is
    one step of :func:`hitch_kinematics_step`. A cue for
    :class:`dcap_jax.calibrator.DynamicCalibrator` (``trailer_cue``) that reads no image
    (``needs_images`` False). Build one from an export with
    :func:`dcap_jax.baselines.runner.lead_in_cue`."""

    needs_images = False

    def __init__(self, geometry: HitchGeometry, shrink: float = 0.0, dt: float = 0.1):
        if not (np.isfinite(shrink) and np.isfinite(dt) and dt > 0):
            raise ValueError(f"OdometryCue: shrink must be finite and dt > 0, got {shrink!r} and {dt!r}")
        self.geometry, self.shrink, self.dt = geometry, float(shrink), float(dt)
        self.reset()

    def reset(self) -> None:
        """Forget the drive (the truck set off again, or the trailer was re-hitched)."""
        self._prev: tuple[jax.Array, jax.Array, jax.Array] | None = None  # (beta, speed, yaw rate)

    def feed(self, speed: float, yaw_rate: float) -> float:
        """One odometry sample (wheel speed m/s, gyro yaw rate rad/s, at ``dt`` after the last) ->
        the articulation (rad) at it."""
        if not (np.isfinite(speed) and np.isfinite(yaw_rate)):
            raise ValueError(f"OdometryCue: speed and yaw_rate must be finite, got {speed!r} and {yaw_rate!r}")
        v, w = jnp.float32(speed), jnp.float32(yaw_rate)
        if self._prev is None:
            beta = _steady_state_start_jit(v, w, self.geometry, jnp.float32(self.shrink))
        else:
            b, v0, w0 = self._prev
            beta = _kinematics_step_jit(b, v0, w0, v, w, self.geometry, dt=self.dt)
        self._prev = (beta, v, w)
        return float(beta)

    def step(self, images, speed: float, yaw_rate: float) -> float:
        """A frame: ``images`` is ignored (this cue reads none), the odometry as in :meth:`feed`."""
        return self.feed(speed, yaw_rate)
