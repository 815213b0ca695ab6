"""One estimator for every source of trailer pose: odometry, dCAP, both GNSS units and the trailer's
cameras' yaw, gated.

The state is the off-axle-hitch model of :mod:`dcap_jax.baselines.hitch` plus what the sensors
get wrong, ``x (14,)`` (see ``STATE``):

    [px, py, yaw, beta, pitch, roll, scale, gyro_bias, e_tx, e_ty, e_tz, e_rx, e_ry, e_rz]

``px, py, yaw``: the tractor's rear-axle pose in a local world frame (the caller's origin);
``beta``: articulation (tractor yaw minus trailer yaw); ``pitch, roll``: of the trailer about the
fifth wheel (random walks, seen only by dCAP; planar GNSS cannot see them); ``scale``: true speed
over wheel-odometry speed (tyre radius, load: the odometry-scale fault); ``gyro_bias``: tractor
yaw-gyro bias (rad/s); ``e_*``: the slowly varying part of dCAP's error, in
:func:`pose_residual`'s convention (below).

dCAP's error is not white: its pose comes from a network that sees a clip's frames through a
kinematic prior, and its error on one frame is mostly its error on the previous one. Its
predicted variance ``s_k^2`` is split into a correlated share ``rho`` and a white rest: the
correlated part, normalized by ``s_k``, is a first-order Gauss-Markov process of time constant
``tau`` (:class:`FusionNoise` ``dcap_corr``, ``dcap_tau``; :func:`fit_gauss_markov` fits both on
training-split residuals), so ``e_k = phi (s_k / s_{k-1}) e_{k-1} + w``, ``phi = exp(-dt / tau)``,
``var(w) = rho s_k^2 (1 - phi^2)``, and dCAP's measurement is ``pose + e`` with the white
variance ``(1 - rho) s_k^2``. ``rho = 0`` is the white-noise model (``e`` stays 0). Where GNSS pins
the hitch, the filter learns ``e`` and stops counting a clip-long offset as fresh evidence on
every frame; without GNSS it weighs dCAP's clip mean against the hitch kinematics.

Process noise is propagated, not guessed per state: the wheel-speed and gyro noise go through the
motion model's Jacobian in its inputs (so the gyro noise moves yaw and articulation together and
the wheel noise acts along the track), and what the odometry cannot explain is added on top:
lateral slip across the track (``pos_process``), the hitch model's own one-step error
(``beta_process``), the pitch/roll, scale and gyro-bias walks.

The start articulation is two hypotheses (a two-component Gaussian sum, both filters run side
by side): the training prior (``beta_mean`` plus ``beta_ss_gain`` times the steady state below:
a clip caught turning in has its trailer part of the way there; ``beta_std``), and the steady
state of the first odometry sample's curvature (:func:`dcap_jax.baselines.hitch.steady_state_articulation`;
``beta_ss_share`` of training clips start near it, spread ``beta_ss_std``), held only where that
steady state is at most ``beta_ss_max`` (a gentle curve: a clip that starts in a sharp turn has
caught the trailer swinging into it, :func:`steady_state_bound`). Each is weighed by how well it
explains the reports so far (the bounded likelihood of :func:`gated_update`); the output is the
moment-matched mixture. Given the articulation the odometry before the clip implies
(``fuse(beta_start=...)``: :func:`dcap_jax.baselines.runner.lead_in_kinematics` over the CAN bus
lead-in), the start is that one hypothesis instead, spread ``beta_std``
(:func:`tune_from_split` ``lead_in_starts``: the RMS of the training clips' lead-in starts).
A clip's first frame otherwise knows the tractor's yaw, and so the articulation, only from one
GNSS heading. With no report at all the weights stay at the prior shares.

Per frame, :func:`fuse` predicts the state from the interval's odometry (wheel speed and tractor
gyro, the same RK4 of the hitch model as :func:`hitch.hitch_kinematics`) and then updates it with
each source that reports, in order: the tractor GNSS unit (antenna xy, heading), the trailer unit
(antenna xy, heading), dCAP's ``T_front_rear`` with its covariance, and the trailer's yaw increment
from its own cameras (:mod:`dcap_jax.baselines.trailer_vo`, below). Every update is gated: its
innovation's squared Mahalanobis distance must stay under a chi-square quantile of its dimension
(:class:`FusionNoise`), so a multipath jump of a few metres, a dCAP frame far from the state or a
mismatched camera pair is rejected, not averaged in. NaN means "no report": a NaN GNSS fix, dCAP
pose or yaw increment is skipped, a NaN odometry sample turns the prediction into a hold (state
kept, covariance grown by ``FusionNoise.hold_*``). A frame on which nothing was used (no odometry
and no accepted update) is flagged ``held``.

The trailer-yaw measurement (:func:`trailer_yaw_residual`) is the trailer's yaw change over the
interval (k-1, k]: the tractor's, ``mean(w - gyro_bias) dt``, minus the articulation's. The state
holds frame k only, so the articulation at k-1 is recovered from ``x_k`` by stepping the same RK4
of the hitch model backwards over the interval's odometry (packed into the measurement vector):
the exact inverse of the prediction to RK4's order, and no extra state. Cloning the previous
articulation into the state (a stochastic clone) would make the increment exact for the linearized
filter but grows the state, every Jacobian and the compile; with the odometry shared by the
prediction and this model, the one approximation left is that the gyro noise of the interval is
counted in both as if independent, and the trailer's yaw change depends on the gyro only through
the hitch offset's term (``M w cos(beta) / L2``), so that shared noise is small. What the increment
sees is the articulation through ``v sin(beta) / L2`` (0.08 rad of increment per rad of
articulation over a 0.1-s frame at 10 m/s behind a 12-m trailer): with no GNSS at all it pins the
articulation, which odometry alone can only carry from a guessed start.

dCAP's pose enters as six components along the vehicles' axes (:data:`DCAP_COMPONENTS`: the
residual below rotated out of the cameras' axes); ``FusionNoise.dcap_use`` may leave some out on
frames where a GNSS unit reports (e.g. its articulation, which odometry and GNSS pin better on
unseen towns, keeping its height, pitch and roll, which planar GNSS cannot see).

dCAP pose measurement convention (:func:`pose_residual`, also that of the output covariance
``cov_front_rear``): the 6-vector ``[t_meas - t_model (3), log(R_model^T R_meas) (3)]``:
translation in CAM_FRONT axes (OpenCV, m), rotation as the rotation vector of the measured pose
relative to the model's, in CAM_BACK axes (rad). dCAP's predicted covariance is given in that
order, as ``(T, 6, 6)`` or per-component variances ``(T, 6)``.

Everything jits (``dt`` static) and vmaps over scenes (add a leading axis to every array input;
the geometry and noise may be shared with ``in_axes=None``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.linalg import block_diag

from dcap_jax.baselines import hitch
from dcap_jax.baselines.hitch import HitchGeometry
from dcap_jax.baselines.kalman import GnssImu
from dcap_jax.stt4at import geometry as geo

STATE = ("px", "py", "yaw", "beta", "pitch", "roll", "scale", "gyro_bias",
         "e_tx", "e_ty", "e_tz", "e_rx", "e_ry", "e_rz")
PX, PY, YAW, BETA, PITCH, ROLL, SCALE, BIAS = range(8)
DCAP_ERR = slice(8, 14)
"""The dCAP error states (:func:`pose_residual`'s order)."""
ODO = 4
"""Leading entries of the motion model's input: ``[v0, w0, v1, w1]``; then 6 dCAP-error factors and
6 dCAP-error process variances (:func:`predict_state`, :func:`process_cov`)."""
ITERATIONS = 3
"""Relinearizations of each update (:func:`gated_update`)."""
SOURCES = ("odometry", "gnss_tractor", "gnss_trailer", "dcap", "trailer_yaw")
"""Columns of :attr:`FusionOutput.used`; all but the first are also those of ``rejected`` and ``nis``."""


@struct.dataclass
class FusionNoise:
    """Noise model and gates (standard deviations unless named otherwise; traced, so retuning
    does not recompile). Defaults are the simulator's sensor specs; :func:`tune_from_scenes`
    measures them on training scenes instead."""

    gnss_pos: float = 0.02  # m per axis
    gnss_heading: float = 0.0349  # rad (2 deg)
    gyro: float = 0.005  # rad/s white noise of the tractor gyro, per sample
    gyro_bias_walk: float = 2e-4  # rad/s per sqrt(s)
    wheel_speed: float = 0.05  # m/s white noise of the wheel odometry, per sample
    scale_walk: float = 1e-4  # per sqrt(s): the odometry scale is near constant over a clip
    beta_process: float = 0.0005  # rad per step: the hitch model's own error (tyre slip, dynamics)
    pitch_roll_walk: float = 0.0005  # rad per step
    pos_process: float = 0.001  # m per step: lateral slip of the tractor across its track
    # Priors (articulation and hitch pitch/roll from training scenes; position and yaw unknown).
    beta_mean: float = 0.0
    beta_std: float = 0.4
    pitch_mean: float = 0.0
    roll_mean: float = 0.0
    pitch_roll_std: float = 0.02
    scale_std: float = 0.05
    gyro_bias_std: float = 0.005
    # Hold (no odometry): how fast the unknown motion spreads the state, per step.
    hold_pos: float = 2.0  # m (up to 20 m/s)
    hold_yaw: float = 0.05  # rad (0.5 rad/s)
    hold_beta: float = 0.03  # rad (0.3 rad/s)
    # The trailer cameras' yaw increment (rad per frame): the training split's spread about the
    # hitch model from the true start (runner.fit_trailer_vo; 0.9 mrad on data/default).
    trailer_yaw: float = 0.001
    # Body roll in curves (m of each antenna's sideways shift per m/s^2 of the tractor's lateral
    # acceleration, wheel speed times gyro; negative: a left turn rolls the body, and the antenna
    # on its roof, to the right): tune_from_split(body_roll=True) fits them on the training split's
    # poses. 0: the planar model (the default: on data/default_arc's val curves it misplaces both
    # antennas by 5-8 cm, yet the filter was 3 % better with it than with the fitted gains).
    gnss_roll_tractor: float = 0.0
    gnss_roll_trailer: float = 0.0
    # Gates: chi-square 99.9 % quantiles of 3 (each GNSS unit) and 6 (dCAP) degrees of freedom.
    gate_gnss: float = 16.27
    gate_dcap: float = 22.46
    # The trailer cameras' increment: a 5-sigma gate (1 dof; nis 25), and beyond it a likelihood
    # that keeps growing (gated_update's tail 1, Huber) in the start hypotheses' weights. Chosen on
    # val, GNSS out (docs/results.md): their shortfall on turns is a bias of several sigma that the
    # 99.9 % gate (10.83) rejected, leaving the articulation to the odometry on every turn, and the
    # bounded tail let a confidently wrong start hypothesis outscore the right one on frame 1.
    gate_trailer_yaw: float = 25.0
    tail_trailer_yaw: float = 1.0
    # gated_update's robust (Huber) update of the increment, in sigma; inf: the plain update. Huber
    # 3 tied the plain update on val with the start hypotheses below (0.085 m GNSS out) and lost on
    # the training split (0.127 against 0.124 m), so it stays off (experiments.fusion_vo_gate).
    huber_trailer_yaw: float = float("inf")
    # The same robust update for dCAP's pose, in sigma of its innovation; inf: the plain update. A
    # covariance fitted on val can be too small where dCAP meets towns it never saw: reports a few
    # sigma off then move the state only as far as one at huber sigma would (docs/results.md,
    # session 13).
    huber_dcap: float = float("inf")
    # Articulation prior from the first odometry sample (fuse): share of clips that start at the
    # hitch model's steady-state articulation for their curvature, and their spread about it (rad);
    # the largest |steady state| at which any does (tune_from_split: 0.11 rad on data/default, where
    # no clip in a sharper turn starts at it); the share of the steady state by which the training
    # prior's mean moves (the clips that do not start at it: 0.36 on data/default).
    beta_ss_share: float = 0.0
    beta_ss_std: float = 0.02
    beta_ss_max: float = float("inf")
    beta_ss_gain: float = 0.0
    # dCAP's correlated error (module docstring), per component in pose_residual's order:
    # share of its predicted variance that is correlated, and the time constant (s).
    dcap_corr: tuple = (0.0,) * 6
    dcap_tau: tuple = (1.0,) * 6
    # Which of dCAP's components the filter takes (1) or leaves out (0), along DCAP_COMPONENTS
    # (dcap_components), on frames where a GNSS unit reports; on frames without a fix every
    # component is taken (dCAP is then the only source of what GNSS would have given). A left-out
    # component is no measurement at all (its residual 0, its noise 1), not a huge variance, which
    # float32 cannot solve beside millimetre ones.
    dcap_use: tuple = (1.0,) * 6


@struct.dataclass
class FusionOutput:
    """Per-frame result of :func:`fuse` for T frames."""

    x: jax.Array  # (T, 14) filtered state (STATE order)
    P: jax.Array  # (T, 14, 14) its covariance
    T_front_rear: jax.Array  # (T, 4, 4) CAM_BACK in CAM_FRONT from the state
    cov_front_rear: jax.Array  # (T, 6, 6) covariance of T_front_rear in pose_residual's convention
    articulation_rate: jax.Array  # (T,) rad/s, d(beta)/dt of the hitch model at the state
    used: jax.Array  # (T, 5) bool, SOURCES order: the source reported and was accepted (odometry: valid)
    rejected: jax.Array  # (T, 4) bool: gnss_tractor, gnss_trailer, dcap, trailer_yaw reported but failed the gate
    nis: jax.Array  # (T, 4) squared Mahalanobis distance of each update's innovation (NaN: no report)
    held: jax.Array  # (T,) bool: no valid source this frame; the estimate is the last one, P grown


# ------------------------------------------------------------------------------------------------
# Models


def tractor_trailer_from_hitch(beta: jax.Array, pitch: jax.Array, roll: jax.Array, geom: HitchGeometry) -> jax.Array:
    """``T_tractor_trailer`` for a rotation ``Rz(-beta) Ry(pitch) Rx(roll)`` about the fifth wheel.

    :func:`hitch.tractor_trailer_from_articulation` is the case ``pitch = roll = 0``. ``() -> (4, 4)``.
    """
    R = geo.rpy_to_mat(jnp.stack([roll, pitch, -beta], axis=-1))
    return geo.se3(R, geom.hitch_in_tractor - R @ geom.kingpin_in_trailer)


def front_rear_of_state(x: jax.Array, geom: HitchGeometry) -> jax.Array:
    """``T_front_rear (4, 4)`` of a state ``x (8,)`` or ``(14,)`` (the hitch entries)."""
    T_tractor_trailer = tractor_trailer_from_hitch(x[BETA], x[PITCH], x[ROLL], geom)
    return geo.se3_inverse(geom.T_tractor_front) @ T_tractor_trailer @ geom.T_trailer_rear


pose_residual = geo.pose_error
"""``pose_residual(T_meas, T_model) -> (6,)``: the dCAP measurement convention, :func:`geo.pose_error`."""


def _rot2(a: jax.Array, v: jax.Array) -> jax.Array:
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def gnss_tractor_model(x: jax.Array, geom: HitchGeometry, shift: jax.Array | float = 0.0) -> jax.Array:
    """Tractor unit's expected ``[antenna x, antenna y, heading]`` ``(3,)``; ``shift`` (m): the
    antenna's sideways offset from its planar place (body roll in a curve, :func:`fuse`)."""
    ant = x[:2] + _rot2(x[YAW], geom.T_tractor_gnss[:2, 3] + jnp.stack([0.0, shift]))
    return jnp.concatenate([ant, (x[YAW] + geo.yaw_of(geom.T_tractor_gnss[:3, :3]))[None]])


def gnss_trailer_model(x: jax.Array, geom: HitchGeometry, shift: jax.Array | float = 0.0) -> jax.Array:
    """Trailer unit's expected ``[antenna x, antenna y, heading]`` ``(3,)`` (planar hitch); ``shift``
    as for :func:`gnss_tractor_model`, sideways in the trailer's frame."""
    yaw_tl = x[YAW] - x[BETA]
    hitch_xy = x[:2] + _rot2(x[YAW], geom.hitch_in_tractor[:2])
    ant = hitch_xy + _rot2(yaw_tl, geom.T_trailer_gnss[:2, 3] - geom.kingpin_in_trailer[:2] + jnp.stack([0.0, shift]))
    return jnp.concatenate([ant, (yaw_tl + geo.yaw_of(geom.T_trailer_gnss[:3, :3]))[None]])


def predict_state(x: jax.Array, u: jax.Array, geom: HitchGeometry, dt: float) -> jax.Array:
    """One step of the motion model. ``u (16,)``: ``[v0, w0, v1, w1]`` wheel speed and tractor gyro
    at the interval's two ends (linearly interpolated, as in :func:`hitch.hitch_kinematics`), then
    the 6 factors ``phi s_k / s_{k-1}`` of the dCAP error states (module docstring), then their 6
    process variances (read by :func:`process_cov` only). ``x (14,)``."""
    v0, w0, v1, w1 = x[SCALE] * u[0], u[1] - x[BIAS], x[SCALE] * u[2], u[3] - x[BIAS]
    vm, wm = 0.5 * (v0 + v1), 0.5 * (w0 + w1)
    # Midpoint heading: the path bends during the step (as kalman._tractor_track_filter).
    mid = x[YAW] + 0.5 * wm * dt
    beta = hitch._rk4(x[BETA], v0, w0, v1, w1, geom, dt)
    return (x.at[PX].add(vm * jnp.cos(mid) * dt).at[PY].add(vm * jnp.sin(mid) * dt).at[YAW].add(wm * dt)
            .at[BETA].set(beta).at[DCAP_ERR].multiply(u[ODO:ODO + 6]))


def trailer_yaw_residual(x: jax.Array, z: jax.Array, geom: HitchGeometry, dt: float) -> jax.Array:
    """Measured minus modelled trailer yaw change over the interval that ends at the state's frame.

    ``x (14,)``: the state at frame k; ``z (5,)``: ``[dyaw, v0, w0, v1, w1]``, the measured yaw
    change of the trailer from frame k-1 to k (rad) and the interval's wheel speed and gyro at its
    two ends (as :func:`predict_state`'s input), or ``z (6,)`` with the increment's std in units of
    ``FusionNoise.trailer_yaw`` last (the residual is divided by it, so the filter weighs the
    increment at that std). The model: the tractor's yaw change (trapezoid of the bias-corrected
    gyro, as :func:`hitch.trailer_yaw_change`) minus the articulation change, ``beta_k`` minus the
    articulation one RK4 step back from it (module docstring). ``-> (1,)``.
    """
    v0, w0, v1, w1 = x[SCALE] * z[1], z[2] - x[BIAS], x[SCALE] * z[3], z[4] - x[BIAS]
    beta_prev = hitch._rk4(x[BETA], v1, w1, v0, w0, geom, -dt)
    model = 0.5 * (w0 + w1) * dt - (x[BETA] - beta_prev)
    scale = z[5] if z.shape[0] > 5 else 1.0
    return (geo.wrap_angle(jnp.where(jnp.isfinite(z[0]), z[0], 0.0) - model) / scale)[None]


def process_cov(x: jax.Array, u: jax.Array, noise: FusionNoise, geom: HitchGeometry, dt: float) -> jax.Array:
    """``Q (14, 14)`` of one predicted step from ``x`` with input ``u`` (:func:`predict_state`).

    The odometry's white noise enters through the motion model's input Jacobian ``G Su G^T``. Each
    sample is shared by two intervals; giving each interval end twice the sample's variance makes
    the noise summed over a clip (the trapezoid of the samples) right, which is what the filter
    must not underestimate. On top: lateral slip across the track, the hitch model's own error,
    the pitch/roll, scale and gyro-bias walks, and the dCAP error states' Gauss-Markov noise.
    """
    G = jax.jacfwd(lambda o: predict_state(x, u.at[:ODO].set(o), geom, dt))(u[:ODO])
    su = 2.0 * jnp.stack([noise.wheel_speed, noise.gyro, noise.wheel_speed, noise.gyro]) ** 2
    Q = (G * su) @ G.T
    normal = jnp.stack([-jnp.sin(x[YAW]), jnp.cos(x[YAW])])
    Q = Q.at[:2, :2].add(noise.pos_process**2 * jnp.outer(normal, normal))
    walk = jnp.zeros(x.shape[0], x.dtype).at[BETA].set(noise.beta_process**2)
    walk = walk.at[PITCH].set(noise.pitch_roll_walk**2).at[ROLL].set(noise.pitch_roll_walk**2)
    walk = walk.at[SCALE].set(noise.scale_walk**2 * dt).at[BIAS].set(noise.gyro_bias_walk**2 * dt)
    walk = walk.at[DCAP_ERR].set(u[ODO + 6:ODO + 12])
    return Q + jnp.diag(walk)


def hold_noise(noise: FusionNoise) -> jax.Array:
    """``Q (14, 14)`` of a step without odometry (the state is held)."""
    # Scale and gyro bias are properties of the truck, not of its motion: they do not spread; nor
    # does dCAP's error model, which moves with dCAP's frames.
    return jnp.diag(jnp.array([noise.hold_pos**2, noise.hold_pos**2, noise.hold_yaw**2, noise.hold_beta**2,
                               noise.pitch_roll_walk**2, noise.pitch_roll_walk**2, 0.0, 0.0] + [0.0] * 6))


def initial_state(noise: FusionNoise, dtype=jnp.float32,
                  dcap_error_var: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Prior ``(x0 (14,), P0 (14, 14))``: pose unknown (the first GNSS fix pins it), articulation and
    hitch pitch/roll from the training prior, odometry scale 1, no gyro bias, dCAP error 0 with
    variance ``dcap_error_var (6,)`` (default 0: the white model)."""
    x0 = jnp.array([0.0, 0.0, 0.0, noise.beta_mean, noise.pitch_mean, noise.roll_mean, 1.0, 0.0] + [0.0] * 6, dtype)
    p_err = jnp.zeros(6, dtype) if dcap_error_var is None else jnp.asarray(dcap_error_var, dtype)
    P0 = jnp.diag(jnp.concatenate([jnp.array([1e4, 1e4, jnp.pi**2, noise.beta_std**2, noise.pitch_roll_std**2,
                                              noise.pitch_roll_std**2, noise.scale_std**2,
                                              noise.gyro_bias_std**2], dtype), p_err]))
    return x0, P0


# ------------------------------------------------------------------------------------------------
# The gated EKF


def gated_update(x: jax.Array, P: jax.Array, residual, R: jax.Array, valid: jax.Array, gate: jax.Array,
                 iterations: int = ITERATIONS, with_loglik: bool = False, tail: jax.Array | float = 0.0,
                 huber: jax.Array | float = jnp.inf):
    """One iterated-EKF update with a Mahalanobis gate. ``-> (x, P, accepted (), nis ())``, and with
    ``with_loglik`` a fifth ``loglik ()``: ``-(c(nis) + log det S) / 2`` where the source reported,
    else 0, with ``c(nis) = min(nis, gate)`` for ``tail = 0`` (a bounded likelihood: a gated-out
    report costs the gate, so hypotheses can be compared on the same reports, :func:`fuse`'s
    articulation prior) and, beyond the gate, ``gate + tail * 2 sqrt(gate) (sqrt(nis) - sqrt(gate))``
    (``tail = 1``: Huber's loss in the Mahalanobis distance, linear beyond the gate). The bound lets
    a hypothesis that is confidently wrong (small ``S``) outscore a vague right one on the first
    report, since the vague one pays ``log det S``; a linear tail still grows with the miss.

    ``residual(x) -> y (k,)`` is measurement minus model (angles already wrapped); its Jacobian
    from ``jax.jacfwd`` is ``-H``. ``R (k, k)``; ``valid ()`` bool: the source reported. The update
    relinearizes ``iterations`` times (Gauss-Newton; 1 = the plain EKF). The gate tests the
    innovation linearized at the last iterate, ``y~ = y(x_i) - H_i (x - x_i)``, with its ``S_i``:
    ``y~^T S_i^-1 y~ <= gate``. Why both: the first GNSS fix after a vague prior moves the
    articulation by tenths of a radian, where the antenna's 10 m arc is far from its tangent, so
    the prior linearization would both misplace the state and call a correct fix an outlier; a
    planted multipath jump stays an outlier at any linearization. ``nis`` is NaN when not valid.
    The covariance update is Joseph's form at the last linearization, as in
    :func:`kalman.extended_kalman_filter`.

    ``huber`` (Mahalanobis distance; ``inf``: off) makes the update robust inside the gate: a
    report whose distance ``m = sqrt(nis)`` exceeds it is weighed as if its noise were
    ``R + (m / huber - 1) S``, so the state moves as far as for an innovation of ``huber`` sigma
    along the same direction and ``P`` shrinks by ``huber / m`` of the full update (Huber's
    M-estimate, each Gauss-Newton iteration reweighted at its iterate: IRLS). A report a few sigma
    off, one that a gate would still take, then cannot drag the state and shrink ``P`` as if it
    were exact. The likelihood follows the same loss: ``c(nis)`` is quadratic up to ``huber^2`` and
    linear in ``m`` beyond it (up to the gate; beyond the gate ``tail`` as above).
    """
    eye_k = jnp.eye(jax.eval_shape(residual, x).shape[0], dtype=x.dtype)

    def relinearize(_, carry):
        xi = carry[0]
        y = residual(xi)
        H = -jax.jacfwd(residual)(xi)
        y_lin = jnp.where(jnp.isfinite(y), y, 0.0) - H @ (x - xi)
        S = H @ P @ H.T + R
        S = 0.5 * (S + S.T)
        m = jnp.sqrt(jnp.maximum(y_lin @ jnp.linalg.solve(S, y_lin), 0.0))
        # 1 / weight - 1 >= 0; exactly 0 (R untouched) within huber, and for huber = inf.
        extra = jnp.where(m > huber, m / jnp.minimum(huber, m) - 1.0, 0.0)
        R_eff = R + extra * S
        K = jnp.linalg.solve((1.0 + extra) * S, H @ P).T
        return x + K @ y_lin, y_lin, H, S, K, R_eff

    # A loop, not unrolled: the scene's scan holds one copy of each source's update (the unrolled
    # iterations tripled the program and its compile time).
    k, n = eye_k.shape[0], x.shape[0]
    zeros = (jnp.zeros((k,), x.dtype), jnp.zeros((k, n), x.dtype), eye_k, jnp.zeros((n, k), x.dtype), eye_k)
    xi, y_lin, H, S, K, R_eff = jax.lax.fori_loop(0, iterations, relinearize, (x,) + zeros)
    nis = y_lin @ jnp.linalg.solve(S, y_lin)
    ok = valid & jnp.isfinite(nis) & (nis <= gate)
    IKH = jnp.eye(x.shape[0], dtype=x.dtype) - K @ H
    P_new = IKH @ P @ IKH.T + K @ R_eff @ K.T
    out = (jnp.where(ok, xi, x), jnp.where(ok, P_new, P), ok, jnp.where(valid, nis, jnp.nan))
    if not with_loglik:
        return out
    d = jnp.where(jnp.isfinite(nis), nis, gate)
    # Written so that gate = inf and huber = inf give the plain Gaussian likelihood (no inf * 0):
    # quadratic up to q, linear in the distance from q to the gate, then tail times linear.
    q = jnp.minimum(huber**2, gate)

    def linear(a, b):  # 2 sqrt(a) (sqrt(d) - sqrt(a)) beyond a, up to b
        a_ = jnp.where(d > a, a, 0.0)
        return jnp.where(d > a, 2.0 * jnp.sqrt(a_) * (jnp.sqrt(jnp.minimum(d, b)) - jnp.sqrt(a_)), 0.0)

    beyond = jnp.where(d > gate, 2.0 * jnp.sqrt(q) * (jnp.sqrt(d) - jnp.sqrt(jnp.where(d > gate, gate, 0.0))), 0.0)
    ll = -0.5 * (jnp.minimum(d, q) + linear(q, gate) + tail * beyond + jnp.linalg.slogdet(S)[1])
    return out + (jnp.where(valid, ll, 0.0),)


def gated_ekf(f, residuals, x0: jax.Array, P0: jax.Array, Q: jax.Array, Rs, us: jax.Array, zs, valids, gates,
              hold_Q: jax.Array | None = None, u_valid: jax.Array | None = None, Q_fn=None,
              with_loglik: bool = False, tails=None, hubers=None):
    """Gated EKF over T steps with several measurement sources, updated in order each step.

    ``f(x, u) -> x'``; ``residuals``: a tuple of ``r_i(x, z_i) -> y_i (k_i,)``; ``Q (n, n)`` or
    ``(T, n, n)``; ``Rs``: per source ``(k_i, k_i)`` or ``(T, k_i, k_i)``; ``us (T, m)``; ``zs``:
    per source ``(T, ...)``; ``valids``: per source ``(T,)`` bool; ``gates``: per source scalars
    (``jnp.inf`` disables gating). Where ``u_valid (T,)`` is False the step holds ``x`` and adds
    ``hold_Q`` instead of predicting. ``Q_fn(x, u) -> (n, n)``, if given, is added to ``Q`` (process
    noise that depends on the state and input, e.g. :func:`process_cov`). With linear ``f``, ``r_i``,
    infinite gates and every source valid this is the Kalman filter with sequential updates (tests
    compare with filterpy).
    Returns ``(xs (T, n), Ps (T, n, n), accepted (T, S), nis (T, S))``, and with ``with_loglik`` a
    fifth ``loglik (T,)``: each step's summed :func:`gated_update` log-likelihoods, per source with
    its ``tails`` entry (default 0: bounded at the gate). ``hubers``: per source
    :func:`gated_update`'s ``huber`` (default ``inf``: the plain update).
    """
    tails = (0.0,) * len(residuals) if tails is None else tuple(tails)
    hubers = (jnp.inf,) * len(residuals) if hubers is None else tuple(hubers)
    T = us.shape[0]
    Qs = jnp.broadcast_to(Q, (T,) + Q.shape[-2:])
    Rs = tuple(jnp.broadcast_to(R, (T,) + R.shape[-2:]) for R in Rs)
    u_valid = jnp.ones(T, bool) if u_valid is None else u_valid
    hold_Q = jnp.zeros_like(Q[..., :, :]) if hold_Q is None else hold_Q

    def step(carry, inp):
        x, P = carry
        u, uv, Qk, zk, Rk, vk = inp
        Fk = jax.jacfwd(f)(x, u)
        if Q_fn is not None:
            Qk = Qk + Q_fn(x, u)
        x = jnp.where(uv, f(x, u), x)
        P = jnp.where(uv, Fk @ P @ Fk.T + Qk, P + hold_Q)
        acc, nis, ll = [], [], jnp.zeros((), x.dtype)
        for r, z, R, v, g, tl, hb in zip(residuals, zk, Rk, vk, gates, tails, hubers):
            x, P, a, d, *lk = gated_update(x, P, lambda s, z=z, r=r: r(s, z), R, v, g, with_loglik=with_loglik,
                                           tail=tl, huber=hb)
            acc.append(a)
            nis.append(d)
            ll = ll + sum(lk)
        return (x, P), (x, P, jnp.stack(acc), jnp.stack(nis), ll)

    _, (xs, Ps, acc, nis, ll) = jax.lax.scan(step, (x0, P0), (us, u_valid, Qs, tuple(zs), Rs, tuple(valids)))
    return (xs, Ps, acc, nis, ll) if with_loglik else (xs, Ps, acc, nis)


def _odometry_intervals(speed: jax.Array, yaw_rate: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(T,)`` samples -> per-frame interval ends ``(T, 4)`` and their validity ``(T,)``.

    Frame k is predicted over (k-1, k]; frame 0 over a zero-length interval (its odometry only)."""
    prev_v = jnp.concatenate([speed[:1], speed[:-1]])
    prev_w = jnp.concatenate([yaw_rate[:1], yaw_rate[:-1]])
    odo = jnp.stack([prev_v, prev_w, speed, yaw_rate], -1)
    return odo, jnp.all(jnp.isfinite(odo), -1)


def _unit_measurement(unit: GnssImu | None, lateral_accel: jax.Array, T: int, dtype) -> tuple[jax.Array, jax.Array]:
    """``z (T, 4)``: antenna x, y, heading, then the tractor's lateral acceleration (m/s^2, 0 where
    the odometry is missing) that the roll model reads; valid where the fix is finite."""
    if unit is None:
        return jnp.full((T, 4), jnp.nan, dtype), jnp.zeros(T, bool)
    z = jnp.concatenate([unit.position[:, :2], unit.heading[:, None]], -1).astype(dtype)
    return jnp.concatenate([z, lateral_accel[:, None]], -1), jnp.all(jnp.isfinite(z), -1)


def laplace_variance(log_scale: jax.Array, temperature: float = 1.0) -> jax.Array:
    """Variances ``(..., 6)`` for :func:`fuse`'s ``dcap_cov`` from dCAP's predicted log Laplace scales
    ``(..., 6)`` (``DCAPConfig.uncertainty``, same component order as :func:`pose_residual`).

    A Laplace(0, b) error has variance ``2 b^2``; ``temperature`` multiplies every scale (fitted on
    validation frames, :func:`dcap_jax.metrics.fit_temperature`). The EKF treats the components
    as independent Gaussians of that variance: the second moment is matched, and the
    Mahalanobis gate is what guards against the heavier Laplace tails.
    """
    return 2.0 * (temperature * jnp.exp(jnp.asarray(log_scale))) ** 2


def _as_cov6(cov: jax.Array) -> jax.Array:
    return jax.vmap(jnp.diag)(cov) if cov.ndim == 2 else cov


def fuse(speed: jax.Array, yaw_rate: jax.Array, geom: HitchGeometry, noise: FusionNoise = FusionNoise(),
         tractor: GnssImu | None = None, trailer: GnssImu | None = None,
         dcap_pose: jax.Array | None = None, dcap_cov: jax.Array | None = None,
         dcap_weight: jax.Array | None = None, trailer_yaw: jax.Array | None = None,
         trailer_yaw_std: jax.Array | None = None, beta_start: jax.Array | None = None,
         dt: float = 0.1) -> FusionOutput:
    """Fuse every available source over one scene of T frames. ``-> FusionOutput``.

    ``speed (T,)``: wheel odometry (m/s); ``yaw_rate (T,)``: tractor gyro z (rad/s); NaN =
    missing. ``tractor`` / ``trailer``: GNSS-IMU readings (``position (T, 3)`` in the local world
    frame, ``heading (T,)``; NaN rows = no fix; only position xy and heading are used) or None.
    ``dcap_pose (T, 4, 4)`` predicted ``T_front_rear`` (NaN = no prediction) with ``dcap_cov``
    ``(T, 6, 6)`` or ``(T, 6)`` variances (module docstring), or None. ``dcap_weight (T,)``
    (default 1) multiplies only the white part of dCAP's covariance: a frame-local fault (a
    camera failed, :func:`dcap_covariance_weight`), not a change of the correlated error's scale.
    ``trailer_yaw (T,)``: the trailer's yaw change from frame k-1 to k seen by its cameras (rad;
    :func:`dcap_jax.baselines.trailer_vo.trailer_yaw_increments` shifted by one frame, element 0
    and missing ones NaN), std ``noise.trailer_yaw`` or, per frame, ``trailer_yaw_std (T,)`` (e.g.
    :func:`dcap_jax.baselines.runner.increment_std` shifted alike), or None; used only where the
    interval's odometry is valid (the model needs it). ``beta_start ()``: the articulation the
    odometry before the clip gives the frame before frame 0 (its lead-in's last record,
    :func:`dcap_jax.baselines.runner.lead_in_before`; frame 0 is predicted from the prior over one
    interval, as from the training prior), or None: the start is then that one hypothesis, spread
    ``noise.beta_std`` (module docstring). Pure: jit with ``dt`` static.
    """
    speed = jnp.asarray(speed)
    dtype = speed.dtype
    T = speed.shape[0]
    if speed.shape != (T,) or jnp.shape(yaw_rate) != (T,):
        raise ValueError(f"speed and yaw_rate must both be (T,), got {speed.shape} and {jnp.shape(yaw_rate)}")
    odo, odo_ok = _odometry_intervals(speed, jnp.asarray(yaw_rate, dtype))
    # The lateral acceleration at each frame's own odometry sample (the interval's end).
    a_lat = jnp.where(odo_ok, odo[:, 2] * odo[:, 3], 0.0)
    z_tr, v_tr = _unit_measurement(tractor, a_lat, T, dtype)
    z_tl, v_tl = _unit_measurement(trailer, a_lat, T, dtype)
    if dcap_pose is None:
        dcap_pose, dcap_cov = jnp.full((T, 4, 4), jnp.nan, dtype), jnp.broadcast_to(jnp.eye(6, dtype=dtype), (T, 6, 6))
    elif dcap_cov is None:
        raise ValueError("dcap_pose needs its covariance dcap_cov, (T, 6, 6) or (T, 6)")
    dcap_cov = _as_cov6(jnp.asarray(dcap_cov, dtype))
    if dcap_pose.shape != (T, 4, 4) or dcap_cov.shape != (T, 6, 6):
        raise ValueError(f"dcap_pose must be ({T}, 4, 4) and dcap_cov ({T}, 6, 6) or ({T}, 6); got "
                         f"{dcap_pose.shape} and {dcap_cov.shape}")
    v_dc = jnp.all(jnp.isfinite(dcap_pose.reshape(T, -1)), -1) & jnp.all(jnp.isfinite(dcap_cov.reshape(T, -1)), -1)
    dcap_pose = jnp.where(v_dc[:, None, None], dcap_pose, jnp.eye(4, dtype=dtype)).astype(dtype)
    dcap_cov = jnp.where(v_dc[:, None, None], dcap_cov, jnp.eye(6, dtype=dtype))
    weight = jnp.ones(T, dtype) if dcap_weight is None else jnp.asarray(dcap_weight, dtype)
    if weight.shape != (T,):
        raise ValueError(f"dcap_weight must be ({T},), got {weight.shape}")
    dyaw = jnp.full(T, jnp.nan, dtype) if trailer_yaw is None else jnp.asarray(trailer_yaw, dtype)
    if dyaw.shape != (T,):
        raise ValueError(f"trailer_yaw must be ({T},) (the increment from frame k-1 to k, element 0 NaN), got "
                         f"{dyaw.shape}")
    # Frame 0 has no interval to measure a change over, whatever the caller put there.
    v_yaw = jnp.isfinite(dyaw) & odo_ok & (jnp.arange(T) > 0)
    yaw_scale = jnp.ones(T, dtype)
    if trailer_yaw_std is not None:
        yaw_std = jnp.asarray(trailer_yaw_std, dtype)
        if yaw_std.shape != (T,):
            raise ValueError(f"trailer_yaw_std must be ({T},) like trailer_yaw, got {yaw_std.shape}")
        v_yaw = v_yaw & jnp.isfinite(yaw_std) & (yaw_std > 0)
        yaw_scale = jnp.where(v_yaw, yaw_std / jnp.asarray(noise.trailer_yaw, dtype), 1.0)
    z_yaw = jnp.concatenate([jnp.where(v_yaw, dyaw, 0.0)[:, None], jnp.where(odo_ok[:, None], odo, 0.0),
                             yaw_scale[:, None]], -1)
    corr = jnp.clip(jnp.broadcast_to(jnp.asarray(noise.dcap_corr, dtype), (6,)), 0.0, 0.99)
    phi = jnp.exp(-dt / jnp.broadcast_to(jnp.asarray(noise.dcap_tau, dtype), (6,)))
    # The correlated error's scale s_k: dCAP's own, carried over frames without a prediction.
    last = jax.lax.cummax(jnp.where(v_dc, jnp.arange(T), -1))
    var = jnp.diagonal(dcap_cov, axis1=1, axis2=2)[jnp.where(last < 0, jnp.argmax(v_dc), last)]
    factor = jnp.concatenate([jnp.ones((1, 6), dtype), phi * jnp.sqrt(var[1:] / var[:-1])])
    q_err = jnp.concatenate([jnp.zeros((1, 6), dtype), corr * var[1:] * (1.0 - phi**2)])
    R_dcap = dcap_cov * ((1.0 - corr)[:, None] * (1.0 - corr)[None, :]) ** 0.5 * weight[:, None, None]
    # pose_residual's camera axes -> DCAP_COMPONENTS' vehicle axes (orthonormal: the same
    # information and gate, where every component is used).
    B = block_diag(geom.T_tractor_front[:3, :3], geom.T_trailer_rear[:3, :3]).astype(dtype)
    use = (jnp.broadcast_to(jnp.asarray(noise.dcap_use, dtype), (6,)) > 0.5)[None] | ~(v_tr | v_tl)[:, None]  # (T, 6)
    R_dcap = jnp.where(use[:, :, None] & use[:, None, :], B @ R_dcap @ B.T, jnp.eye(6, dtype=dtype))

    angle3 = jnp.array([False, False, True])

    def r_gnss(model, roll_gain):
        def r(x, z):
            y = jnp.where(jnp.isfinite(z[:3]), z[:3], 0.0) - model(x, geom, roll_gain * z[3])
            return jnp.where(angle3, geo.wrap_angle(y), y)
        return r

    def r_dcap(x, z):
        pose, used = z
        return jnp.where(used, B @ (pose_residual(pose, front_rear_of_state(x, geom)) - x[DCAP_ERR]), 0.0)

    R_gnss = jnp.diag(jnp.array([noise.gnss_pos**2, noise.gnss_pos**2, noise.gnss_heading**2], dtype))
    R_yaw = jnp.reshape(jnp.asarray(noise.trailer_yaw, dtype) ** 2, (1, 1))
    x0, P0 = initial_state(noise, dtype, corr * var[0])
    us = jnp.concatenate([jnp.where(odo_ok[:, None], odo, 0.0), factor, q_err], -1)
    n = x0.shape[0]
    # Two hypotheses on the start articulation (a Gaussian sum, weighted by how well each explains
    # the reports so far): the training prior moved a share of the way to the steady state of the
    # first odometry sample, and (on a gentle curve only) that steady state.
    beta_ss = hitch.steady_state_articulation(odo[0, 2], odo[0, 3], geom).astype(dtype)
    ok_ss = odo_ok[0] & (jnp.abs(beta_ss) <= noise.beta_ss_max) & (noise.beta_ss_share > 0)
    has_ss = odo_ok[0] & jnp.isfinite(beta_ss)
    x0_prior = x0.at[BETA].add(jnp.where(has_ss, noise.beta_ss_gain * beta_ss, 0.0))
    if beta_start is not None:
        x0_prior, ok_ss = x0.at[BETA].set(jnp.asarray(beta_start, dtype)), jnp.asarray(False)
    x0s = jnp.stack([x0_prior, x0.at[BETA].set(jnp.where(ok_ss, beta_ss, x0[BETA]))])
    P0s = jnp.stack([P0, P0.at[BETA, BETA].set(jnp.asarray(noise.beta_ss_std, dtype) ** 2)])
    share = jnp.where(ok_ss, jnp.clip(noise.beta_ss_share, 0.0, 1.0 - 1e-6), 0.0)
    log_prior = jnp.log(jnp.stack([1.0 - share, share]).astype(dtype))

    def run(x_init, P_init):
        return gated_ekf(
            lambda x, u: predict_state(x, u, geom, dt),
            (r_gnss(gnss_tractor_model, noise.gnss_roll_tractor), r_gnss(gnss_trailer_model, noise.gnss_roll_trailer),
             r_dcap,
             lambda x, z: trailer_yaw_residual(x, z, geom, dt)),
            x_init, P_init, jnp.zeros((n, n), dtype), (R_gnss, R_gnss, R_dcap, R_yaw), us,
            (z_tr, z_tl, (dcap_pose, use), z_yaw), (v_tr, v_tl, v_dc, v_yaw),
            (noise.gate_gnss, noise.gate_gnss, noise.gate_dcap, noise.gate_trailer_yaw),
            hold_Q=hold_noise(noise).astype(dtype), u_valid=odo_ok,
            Q_fn=lambda x, u: process_cov(x, u, noise, geom, dt), with_loglik=True,
            tails=(0.0, 0.0, 0.0, noise.tail_trailer_yaw),
            hubers=(jnp.inf, jnp.inf, noise.huber_dcap, noise.huber_trailer_yaw),
        )

    xs2, Ps2, acc2, nis2, ll2 = jax.vmap(run)(x0s, P0s)
    w = jax.nn.softmax(log_prior[:, None] + jnp.cumsum(ll2, axis=1), axis=0)  # (2, T)
    # Moment-matched mixture (yaw differences wrapped); a zero weight contributes nothing, NaN included.
    dx = (xs2 - xs2[:1]).at[..., YAW].set(geo.wrap_angle(xs2[..., YAW] - xs2[:1, :, YAW]))
    wx = jnp.where(w[..., None] > 0, w[..., None] * dx, 0.0)
    xs = xs2[0] + wx.sum(0)
    d = dx - wx.sum(0)[None]
    Ps = jnp.sum(jnp.where(w[..., None, None] > 0, w[..., None, None] * (Ps2 + d[..., :, None] * d[..., None, :]), 0.0),
                 0)
    best = jnp.argmax(w, 0)
    acc = jnp.take_along_axis(acc2, best[None, :, None], 0)[0]
    nis = jnp.take_along_axis(nis2, best[None, :, None], 0)[0]
    T_fr = jax.vmap(front_rear_of_state, in_axes=(0, None))(xs, geom)

    def pose_cov(x, P, T_model):
        J = jax.jacfwd(lambda s: pose_residual(front_rear_of_state(s, geom), T_model))(x)
        return J @ P @ J.T

    cov_fr = jax.vmap(pose_cov)(xs, Ps, T_fr)
    rate = jax.vmap(lambda x, o: hitch.articulation_rate(x[BETA], x[SCALE] * o[2], o[3] - x[BIAS], geom))(xs, odo)
    used = jnp.concatenate([odo_ok[:, None], acc], -1)
    rejected = jnp.stack([v_tr, v_tl, v_dc, v_yaw], -1) & ~acc
    return FusionOutput(x=xs, P=Ps, T_front_rear=T_fr, cov_front_rear=cov_fr,
                        articulation_rate=jnp.where(odo_ok, rate, jnp.nan), used=used, rejected=rejected,
                        nis=nis, held=~jnp.any(used, -1))


fuse_jit = jax.jit(fuse, static_argnames="dt")


# ------------------------------------------------------------------------------------------------
# Camera health: a blacked-out or frozen camera is detected from its images and dCAP down-weighted


@struct.dataclass
class CameraHealthConfig:
    """Thresholds of :func:`camera_health` (grey levels 0-255) and the down-weighting of dCAP."""

    dark_mean: float = 20.0  # a covered lens or a dropped stream (zeros) is darker than any scene here
    flat_std: float = 8.0  # ... and has almost no contrast
    frozen_diff: float = 0.05  # mean |frame - previous frame|: a repeated frame gives exactly 0
    moving_speed: float = 0.5  # m/s: a frozen test only while the truck moves (a parked truck sees a still scene)
    key_inflation: float = 100.0  # dCAP covariance factor per failed CAM_FRONT / CAM_BACK
    side_inflation: float = 2.0  # ... per failed side camera


def camera_health(grey: jax.Array, speed: jax.Array | None = None,
                  config: CameraHealthConfig = CameraHealthConfig()) -> dict[str, jax.Array]:
    """Per-frame, per-camera fault tests on grey images ``(T, C, H, W)`` (0-255, any float dtype).

    ``dark``: mean below ``dark_mean`` and std below ``flat_std`` (blackout, dropped stream);
    ``frozen``: the image equals the previous frame's to within ``frozen_diff`` (mean absolute
    difference) while the wheel speed ``(T,)`` exceeds ``moving_speed`` (no speed: always tested).
    Frame 0 has no previous frame and is never frozen. Returns ``{"dark", "frozen", "ok"}`` each
    ``(T, C)`` bool.
    """
    grey = jnp.asarray(grey, jnp.float32)
    if grey.ndim != 4:
        raise ValueError(f"camera_health takes grey images (T, C, H, W), got shape {grey.shape}")
    mean = grey.mean(axis=(-1, -2))
    std = grey.std(axis=(-1, -2))
    dark = (mean < config.dark_mean) & (std < config.flat_std)
    diff = jnp.abs(grey[1:] - grey[:-1]).mean(axis=(-1, -2))
    moving = jnp.ones(grey.shape[0], bool) if speed is None else jnp.nan_to_num(speed) > config.moving_speed
    frozen = jnp.concatenate([jnp.zeros((1, grey.shape[1]), bool), diff < config.frozen_diff], 0) & moving[:, None]
    frozen = frozen & ~dark
    return {"dark": dark, "frozen": frozen, "ok": ~(dark | frozen)}


def dcap_covariance_weight(ok: jax.Array, config: CameraHealthConfig = CameraHealthConfig(),
                           key_cams: tuple[int, ...] = (0, 3)) -> jax.Array:
    """Factor ``(T,)`` that multiplies dCAP's predicted covariance given camera health ``ok (T, C)``.

    A failed CAM_FRONT or CAM_BACK (whose relative pose dCAP predicts) multiplies it by
    ``key_inflation`` each; every other failed camera by ``side_inflation``. With the default
    factors a frame whose rear camera is black is still fused, but its 10x standard deviation
    makes its weight negligible and the gate rejects it when it disagrees with the odometry.
    """
    key = jnp.zeros(ok.shape[-1], bool).at[jnp.asarray(key_cams)].set(True)
    n_key = jnp.sum(~ok & key, -1)
    n_side = jnp.sum(~ok & ~key, -1)
    return config.key_inflation**n_key * config.side_inflation**n_side


# ------------------------------------------------------------------------------------------------
# Tuning on training scenes, and running on an exported scene


def tune_from_split(train, floor: FusionNoise | None = None, start_by_curve: bool = True,
                    lead_in_starts: dict[str, float] | None = None, body_roll: bool = False) -> FusionNoise:
    """:class:`FusionNoise` measured on a split's scenes (pass the TRAINING split only).

    ``train``: :class:`dcap_jax.baselines.runner.Split`. Per quantity, against the ground truth
    of those scenes: GNSS position and heading noise (antenna residuals), gyro noise and bias
    spread, wheel-speed noise and scale spread, the one-step error of the hitch model
    (``beta_process``: articulation predicted over one frame from the true speed and yaw rate minus
    the truth), the tractor's one-step lateral slip across its track, the articulation and hitch
    pitch/roll priors (pitch/roll: median), the start hypotheses (``start_by_curve``: the largest
    steady-state articulation of the first odometry sample at which clips start at it,
    :func:`steady_state_bound`, the share of the clips within it that do and their spread about
    it, and the share of the steady state the other clips start at, least squares about the
    articulation prior's mean, :func:`hitch.fit_start_shrink`; else, as until 2026-12-24, one
    share over all clips and no shift of the prior), the pitch/roll step and each GNSS antenna's
    sideways shift per m/s^2 of the tractor's lateral acceleration (``gnss_roll_*``: the body's
    roll in curves, least squares over the truth's 3-D antenna places; with ``body_roll``). Gates stay the
    chi-square quantiles. Each std is floored at ``floor``'s value / 4 (default
    :class:`FusionNoise`) so a noise-free export does not make a filter that trusts a source
    absolutely. ``lead_in_starts`` (``{scene: rad}``, every training scene's articulation at frame 0
    from its lead-in, what ``fuse(beta_start=...)`` takes): ``beta_std`` is then their RMS error,
    floored as the steady-state start's spread (the same kind of start; until 2026-12-25 it was
    floored at the wide prior's 0.1 rad, 37 times data/default_arc's 2.7 mrad, which let the
    GNSS headings pull an articulation the lead-in already knew), and the steady-state hypothesis
    is off. ``body_roll`` fits the antennas' sideways shift with the body's roll (``gnss_roll_*``);
    off by default: on data/default_arc's val split it takes the 5-8 cm misfit out of the curves'
    fixes at the truth, yet the filter is 3 % worse with it (runs/gnss_diag/RULE.md), so the planar
    model stays the default.
    """
    floor = floor or FusionNoise()
    idx = train.index
    acc: dict[str, list] = {k: [] for k in ("pos", "head", "gyro", "bias", "speed", "scale", "beta", "xy",
                                            "pr", "dpr", "art", "ss", "ss_at", "a_lat", "shift_tractor",
                                            "shift_trailer")}

    def f64(a):
        return np.asarray(a, np.float64)

    for s in train.scenes:
        g = s.geometry
        T_g_tr = idx.T_global_tractor[s.rows]
        T_tt = f64(g.T_tractor_front) @ s.T_front_rear @ np.linalg.inv(f64(g.T_trailer_rear))
        T_g_tl = T_g_tr @ T_tt
        yaw_tr = np.unwrap(np.arctan2(T_g_tr[:, 1, 0], T_g_tr[:, 0, 0]))
        acc["a_lat"].append(np.asarray(s.speed) * np.asarray(s.yaw_rate))
        for unit, T_body, T_mount, name in ((s.tractor, T_g_tr, g.T_tractor_gnss, "tractor"),
                                            (s.trailer, T_g_tl, g.T_trailer_gnss, "trailer")):
            T_ant = T_body @ f64(T_mount)
            # The antenna's sideways offset from where the planar model puts it (the body's roll).
            yaw_b = np.arctan2(T_body[:, 1, 0], T_body[:, 0, 0])
            off = T_ant[:, :2, 3] - T_body[:, :2, 3]
            acc["shift_" + name].append(-np.sin(yaw_b) * off[:, 0] + np.cos(yaw_b) * off[:, 1] - f64(T_mount)[1, 3])
            if unit is None:
                continue
            acc["pos"].append((np.asarray(unit.position)[:, :2] - T_ant[:, :2, 3]).ravel())
            acc["head"].append(np.asarray(geo.wrap_angle(np.asarray(unit.heading)
                                                         - np.arctan2(T_ant[:, 1, 0], T_ant[:, 0, 0]))))
        rate = np.gradient(yaw_tr, s.dt)
        r = np.asarray(s.yaw_rate) - rate
        acc["bias"].append(np.mean(r))
        acc["gyro"].append(r - np.mean(r))
        v_true = idx.prev_ego_motion[s.rows, 0] / s.dt
        v_true[0] = v_true[1]
        v = np.asarray(s.speed)
        scale = float(v_true @ v / max(v @ v, 1e-9))
        acc["scale"].append(scale - 1.0)
        acc["speed"].append(v_true - scale * v)
        beta = np.asarray(s.articulation)
        # The hitch model's own error: stepped from the true speed and yaw rate (the sensors' noise
        # reaches the articulation through process_cov's input Jacobian).
        step_fn = jax.vmap(hitch._rk4, in_axes=(0, 0, 0, 0, 0, None, None))
        w_true = np.asarray(s.yaw_rate_true)
        pred = np.asarray(step_fn(*(jnp.asarray(a, jnp.float32) for a in
                                    (beta[:-1], v_true[:-1], w_true[:-1], v_true[1:], w_true[1:])), g, s.dt))
        acc["beta"].append(np.asarray(geo.wrap_angle(beta[1:] - pred)))
        # Lateral slip: the rear axle's step across its midpoint heading (along the track, the
        # wheel-speed noise and the scale state account for it).
        mid = 0.5 * (yaw_tr[1:] + yaw_tr[:-1])
        step = T_g_tr[1:, :2, 3] - T_g_tr[:-1, :2, 3]
        acc["xy"].append(-step[:, 0] * np.sin(mid) + step[:, 1] * np.cos(mid))
        rpy = np.asarray(geo.mat_to_rpy(jnp.asarray(T_tt[:, :3, :3])))
        acc["pr"].append(rpy[:, :2])
        acc["dpr"].append(np.diff(rpy[:, :2], axis=0))
        acc["art"].append(beta)
        ss = hitch.steady_state_articulation(jnp.asarray(v[0]), jnp.asarray(s.yaw_rate[0]), g)
        acc["ss"].append(beta[0] - float(ss))
        acc["ss_at"].append(float(ss))
    cat = {k: np.concatenate([np.atleast_1d(np.asarray(x, np.float64)) for x in v]) if v else np.zeros(1)
           for k, v in acc.items()}

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a))))

    def at_least(value, name):
        return max(value, getattr(floor, name) / 4.0)

    pr = cat["pr"].reshape(-1, 2)
    a_lat = cat["a_lat"]
    ok_a = np.isfinite(a_lat)

    def roll_gain(shift):  # least squares through the origin: shift = gain * a_lat
        return float(a_lat[ok_a] @ shift[ok_a] / max(a_lat[ok_a] @ a_lat[ok_a], 1e-9))

    # Clips that start within 30 mrad of their steady state (turning into or out of a curve, or
    # reversing, do not): their share and spread (the rest fall back to the wide prior).
    ss = cat["ss"]
    near = np.isfinite(ss) & (np.abs(ss) < 0.03)
    size = np.abs(cat["ss_at"])
    ss_max = steady_state_bound(size, near) if start_by_curve else float("inf")
    # Unbounded, every clip counts (one without a steady state too: it starts at none).
    within = size <= ss_max if start_by_curve else np.ones(len(ss), bool)
    beta_mean = float(np.mean(cat["art"]))
    at_ss = near & within
    gain = (hitch.fit_start_shrink(cat["ss_at"][~at_ss], cat["ss_at"][~at_ss] + ss[~at_ss] - beta_mean)
            if start_by_curve else 0.0)
    beta_std = at_least(float(np.std(cat["art"])), "beta_std")
    if lead_in_starts is not None:
        missing = sorted({sc.name for sc in train.scenes} - set(lead_in_starts))
        if missing:
            raise ValueError(f"tune_from_split: lead_in_starts lacks the training scenes {missing[:5]}")
        beta_std = at_least(rms([lead_in_starts[sc.name] - sc.articulation[0] for sc in train.scenes]), "beta_ss_std")
        at_ss = np.zeros_like(at_ss)
    return floor.replace(
        beta_ss_max=ss_max, beta_ss_share=float(np.sum(at_ss) / max(np.sum(within), 1)), beta_ss_gain=gain,
        beta_ss_std=at_least(rms(ss[near]) if near.any() else floor.beta_ss_std, "beta_ss_std"),
        gnss_pos=at_least(float(np.std(cat["pos"])), "gnss_pos"),
        gnss_heading=at_least(float(np.std(cat["head"])), "gnss_heading"),
        gyro=at_least(float(np.std(cat["gyro"])), "gyro"),
        gyro_bias_std=at_least(rms(cat["bias"]), "gyro_bias_std"),
        wheel_speed=at_least(float(np.std(cat["speed"])), "wheel_speed"),
        scale_std=at_least(rms(cat["scale"]), "scale_std"),
        beta_process=at_least(rms(cat["beta"]), "beta_process"),
        pos_process=at_least(rms(cat["xy"]), "pos_process"),
        beta_mean=beta_mean, beta_std=beta_std,
        gnss_roll_tractor=roll_gain(cat["shift_tractor"]) if body_roll else 0.0,
        gnss_roll_trailer=roll_gain(cat["shift_trailer"]) if body_roll else 0.0,
        # Medians: GNSS cannot see pitch/roll, so without dCAP the estimate is this prior; most scenes
        # are flat (hitch pitch 0) and a few sloped ones drag the mean off all of them.
        pitch_mean=float(np.median(pr[:, 1])), roll_mean=float(np.median(pr[:, 0])),
        pitch_roll_std=at_least(float(np.max(np.std(pr, axis=0))), "pitch_roll_std"),
        pitch_roll_walk=at_least(rms(cat["dpr"]), "pitch_roll_walk"),
    )


def steady_state_bound(size: np.ndarray, near: np.ndarray) -> float:
    """The size of steady-state articulation ``|beta_ss|`` (rad) up to which clips start at it.

    ``size (N,)``: each training clip's ``|beta_ss|`` of its first odometry sample (NaN: none);
    ``near (N,)`` bool: the clip starts within 30 mrad of it. On data/default's training split 38
    of the 40 clips whose steady state is under 0.07 rad (straight road, long curves) start at it
    and none of the 8 over 0.15 (junction turns, roundabouts, U-turns: the clip catches the
    trailer swinging in), so one share over all clips overrates a sharp turn's steady state and
    underrates a gentle one's. The bound is the threshold that classifies the most clips right
    (``near`` iff ``size <= bound``), at the middle of the gap between the sizes on either side of
    it (ties: the larger); ``inf`` where the best is to keep every clip, 0 to keep none.
    ``-> float``.
    """
    size, near = np.asarray(size, np.float64), np.asarray(near, bool)
    ok = np.isfinite(size)
    size, near = size[ok], near[ok]
    order = np.argsort(size)
    size, near = size[order], near[order]
    # Keeping the first i clips (i = 0..N) is right for the near ones kept and the far ones beyond.
    kept_near = np.concatenate([[0], np.cumsum(near)])
    far_beyond = np.sum(~near) - np.concatenate([[0], np.cumsum(~near)])
    right = kept_near + far_beyond
    best = int(np.argmax(right[::-1]))  # the largest cut among the best: ties keep the hypothesis
    i = len(size) - best
    if i == len(size):
        return float("inf")
    return float(0.5 * (size[i - 1] + size[i])) if i else 0.0


def fit_gauss_markov(u: np.ndarray, dt: float, max_lag: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Time constant and correlated share of residuals ``u (S, T, C)`` (S clips of T frames, C
    components, NaN = missing; normalized, e.g. error over predicted std). ``-> (tau (C,) s, rho (C,))``.

    Model: ``u = c + w``, ``c`` a first-order Gauss-Markov process (``corr(c_k, c_{k+j}) = phi^j``,
    ``phi = exp(-dt / tau)``) holding the share ``rho`` of the variance, ``w`` white. Its
    autocorrelation at lag ``j >= 1`` is ``rho phi^j``: fitted by least squares to the pooled
    within-clip autocorrelation at lags 1..``max_lag`` (grid over ``tau``, ``rho`` in closed form
    for each). The per-clip mean is not removed: an offset that lasts a clip is exactly the
    correlated error the filter must know about.
    """
    u = np.asarray(u, np.float64)
    if u.ndim != 3 or u.shape[1] <= max_lag:
        raise ValueError(f"fit_gauss_markov takes residuals (S, T, C) with T > max_lag={max_lag}, got {u.shape}")
    ok = np.isfinite(u)
    z = np.where(ok, u, 0.0)
    lags = np.arange(max_lag + 1)
    acf = np.stack([np.sum(z[:, j:] * z[:, :u.shape[1] - j], (0, 1))
                    / np.maximum(np.sum(ok[:, j:] & ok[:, :u.shape[1] - j], (0, 1)), 1) for j in lags])
    a = acf[1:] / np.maximum(acf[:1], 1e-300)  # (L, C)
    taus = np.geomspace(0.2 * dt, 1000.0 * dt, 400)
    pw = np.exp(-dt / taus)[:, None] ** lags[1:][None, :]  # (G, L)
    rho = np.clip((pw @ a) / np.sum(pw**2, -1, keepdims=True), 0.0, 0.99)  # (G, C)
    loss = np.sum((a[None] - rho[:, None, :] * pw[:, :, None]) ** 2, 1)  # (G, C)
    best = np.argmin(loss, 0)
    cols = np.arange(u.shape[-1])
    return taus[best], rho[best, cols]


def tune_dcap_error(train, T_dcap: np.ndarray, var_dcap: np.ndarray, noise: FusionNoise,
                    max_lag: int = 10) -> FusionNoise:
    """``noise`` with dCAP's correlated-error model (``dcap_corr``, ``dcap_tau``) fitted on a split's
    dCAP predictions (pass the TRAINING split): :func:`fit_gauss_markov` on the errors
    ``pose_residual(T_dcap, T_true)`` over the predicted std, per component.

    ``train``: :class:`~dcap_jax.baselines.runner.Split` (equal-length clips); ``T_dcap (N, 4, 4)``
    and ``var_dcap (N, 6)`` or ``(N, 6, 6)`` in split order (NaN = no prediction).
    """
    var = np.asarray(var_dcap, np.float64)
    var = np.diagonal(var, axis1=1, axis2=2) if var.ndim == 3 else var
    T_gt = np.asarray(train.T_front_rear, np.float64)
    e = np.asarray(jax.vmap(pose_residual)(jnp.asarray(np.nan_to_num(T_dcap), jnp.float32),
                                           jnp.asarray(T_gt, jnp.float32)), np.float64)
    u = np.where(np.all(np.isfinite(T_dcap.reshape(len(e), -1)), -1)[:, None], e / np.sqrt(var), np.nan)
    lengths = {len(s.rows) for s in train.scenes}
    if len(lengths) != 1:
        raise ValueError(f"tune_dcap_error needs clips of one length, got {sorted(lengths)}")
    tau, rho = fit_gauss_markov(u.reshape(len(train.scenes), lengths.pop(), 6), train.scenes[0].dt, max_lag)
    return noise.replace(dcap_corr=tuple(float(r) for r in rho), dcap_tau=tuple(float(t) for t in tau))


DCAP_FRAME_EDGES = (0, 1, 2, 4, 8, 16)
"""Bins of a frame's place in its clip (lower edges; the last bin runs to the clip's end) for
:func:`fit_dcap_frame_scale`: the first frame alone (dCAP's prior holds only the start guess), then
bins that double as the trailer cameras' increments accumulate."""


def fit_dcap_frame_scale(train, T_dcap: np.ndarray, var_dcap: np.ndarray,
                         edges: tuple[int, ...] = DCAP_FRAME_EDGES) -> np.ndarray:
    """How much dCAP's predicted variance undercounts its error by the frame's place in the clip, fitted
    on a split's dCAP predictions (pass the TRAINING split). ``-> (B, 6)`` variance factors, one row
    per bin of ``edges`` (:data:`DCAP_FRAME_EDGES`), :func:`pose_residual`'s order.

    Per bin and component: the mean squared normalized error ``(e / s)^2`` (``e`` the error
    ``pose_residual(T_dcap, T_true)``, ``s`` the predicted std) over that of the last bin (the
    settled frames), floored at 1. The curve's shape, not its level: the level of the settled frames
    is left to the caller's global inflation (chosen on val; the training split is the network's own
    data, where its errors are smallest). A bin without a prediction gets 1. ``train``:
    :class:`~dcap_jax.baselines.runner.Split` (its ``frame_index`` is the frame's place in its clip);
    ``T_dcap (N, 4, 4)``, ``var_dcap (N, 6)`` or ``(N, 6, 6)`` in split order (NaN = none).
    """
    var = np.asarray(var_dcap, np.float64)
    var = np.diagonal(var, axis1=1, axis2=2) if var.ndim == 3 else var
    e = np.asarray(jax.vmap(pose_residual)(jnp.asarray(np.nan_to_num(T_dcap), jnp.float32),
                                           jnp.asarray(np.asarray(train.T_front_rear), jnp.float32)), np.float64)
    ok = np.all(np.isfinite(np.asarray(T_dcap).reshape(len(e), -1)), -1) & np.all(np.isfinite(var), -1)
    u2 = (e / np.sqrt(np.where(ok[:, None], var, 1.0))) ** 2
    b = dcap_frame_bin(np.asarray(train.frame_index), edges)
    ms = np.stack([u2[ok & (b == k)].mean(0) if np.any(ok & (b == k)) else np.full(6, np.nan)
                   for k in range(len(edges))])
    ref = ms[-1] if np.all(np.isfinite(ms[-1])) else np.nanmean(ms, 0)
    return np.where(np.isfinite(ms), np.maximum(ms / ref, 1.0), 1.0)


def dcap_frame_bin(frame_index: np.ndarray, edges: tuple[int, ...] = DCAP_FRAME_EDGES) -> np.ndarray:
    """The bin of :func:`fit_dcap_frame_scale` of each frame's place in its clip ``(N,) -> (N,)``."""
    return np.clip(np.searchsorted(np.asarray(edges), np.asarray(frame_index), side="right") - 1, 0, len(edges) - 1)


def inflate_dcap_by_frame(cov: np.ndarray, frame_index: np.ndarray, factors: np.ndarray,
                          edges: tuple[int, ...] = DCAP_FRAME_EDGES) -> np.ndarray:
    """dCAP's covariance ``(N, 6, 6)`` with each component's variance multiplied by its bin's factor
    (:func:`fit_dcap_frame_scale`; the correlations kept: ``C_ij sqrt(f_i f_j)``). ``-> (N, 6, 6)``."""
    r = np.sqrt(np.asarray(factors, np.float64)[dcap_frame_bin(frame_index, edges)])  # (N, 6)
    return np.asarray(cov, np.float64) * r[:, :, None] * r[:, None, :]


DCAP_COMPONENTS = ("x", "y", "z", "roll", "pitch", "yaw")
"""The axes :class:`FusionNoise` ``dcap_use`` selects dCAP's pose components along: its
translation residual in the tractor's axes (x forward, y left, z up) and its rotation residual in
the trailer's (about x: the hitch's roll; y: its pitch; z: its yaw, the articulation), the
:func:`pose_residual` vector rotated out of the two cameras' axes (which are tilted: CAM_BACK's z
carries a sixth of the yaw on the export's rig)."""


def dcap_components(keep: tuple[str, ...]) -> tuple[float, ...]:
    """:class:`FusionNoise` ``dcap_use`` that takes only the components ``keep`` (names of
    :data:`DCAP_COMPONENTS`) of dCAP's pose, e.g. ``("z", "roll", "pitch")``: the hitch's pitch and
    roll and the height they give the rear camera, the articulation left to odometry and GNSS.
    Raises ValueError for an unknown or empty choice."""
    unknown = sorted(set(keep) - set(DCAP_COMPONENTS))
    if unknown or not keep:
        raise ValueError(f"dCAP components to keep must be a non-empty subset of {DCAP_COMPONENTS}, got {keep}")
    return tuple(float(c in keep) for c in DCAP_COMPONENTS)


def scene_inputs(scene, beta_start: float | None = None) -> dict:
    """:func:`fuse` keyword inputs of a :class:`~dcap_jax.baselines.runner.SceneData` (float32),
    with ``beta_start`` (rad, the articulation the lead-in gives the first frame) where given.

    GNSS positions are shifted to the scene's first finite antenna fix (float32 keeps millimetres
    near the origin only); a unit that never reports stays all-NaN.
    """
    units = [u for u in (scene.tractor, scene.trailer) if u is not None]
    fixes = np.concatenate([np.asarray(u.position) for u in units]) if units else np.zeros((0, 3))
    finite = fixes[np.all(np.isfinite(fixes), -1)]
    origin = finite[0] if len(finite) else np.zeros(3)

    def cast(u):
        if u is None:
            return None
        return GnssImu(position=jnp.asarray(np.asarray(u.position) - origin, jnp.float32),
                       heading=jnp.asarray(u.heading, jnp.float32), gyro=jnp.asarray(u.gyro, jnp.float32))

    out = {"speed": jnp.asarray(scene.speed, jnp.float32), "yaw_rate": jnp.asarray(scene.yaw_rate, jnp.float32),
           "geom": scene.geometry, "tractor": cast(scene.tractor), "trailer": cast(scene.trailer)}
    if beta_start is not None:
        out["beta_start"] = jnp.float32(beta_start)
    return out
