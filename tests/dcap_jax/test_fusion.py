"""The fused estimator (dcap_jax.baselines.fusion) on hand-made trajectories."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcap_jax.baselines import fusion, hitch
from dcap_jax.baselines.kalman import GnssImu
from dcap_jax.stt4at import geometry as geo

DT = 0.1


def _geometry() -> hitch.HitchGeometry:
    def f32(a):
        return jnp.asarray(a, jnp.float32)

    return hitch.HitchGeometry(
        hitch_in_tractor=f32([0.3, 0.0, 1.2]), kingpin_in_trailer=f32([12.3, 0.0, 1.2]),
        T_tractor_front=f32(geo.planar_pose(4.0, 0.0, 0.0, 2.5)),
        T_trailer_rear=f32(geo.planar_pose(-1.0, 0.0, np.pi, 3.0)),
        T_tractor_gnss=f32(geo.planar_pose(2.0, 0.0, 0.0, 3.5)),
        T_trailer_gnss=f32(geo.planar_pose(2.0, 0.0, 0.0, 4.0)))


SCALE, BIAS = 1.04, 0.003  # true speed / wheel speed; tractor gyro bias (rad/s)


def _scene(T: int = 60, seed: int = 0, turn: float = 0.15, beta0: float = 0.1):
    """Truth and sensors of a truck on a slalom, starting articulated:
    ``(geometry, truth dict, speed, yaw_rate, tractor, trailer)``.

    The truth integrates the exact off-axle-hitch ODE with 20 sub-steps (not the filter's RK4
    step); the wheel odometry has a scale error and the gyro a bias, both as in the simulator.
    """
    geom = _geometry()
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    v = 6.0 + np.sin(0.3 * t)
    w = turn * np.sin(0.25 * t + seed)
    M, L2 = float(geom.hitch_offset), float(geom.trailer_wheelbase)
    px, py, yaw, beta = np.zeros(T), np.zeros(T), np.zeros(T), np.zeros(T)
    x = np.array([0.0, 0.0, 0.3, beta0])
    sub = 20
    for k in range(T):
        px[k], py[k], yaw[k], beta[k] = x
        for j in range(sub):
            tau = t[k] + j * DT / sub
            vv, ww = 6.0 + np.sin(0.3 * tau), turn * np.sin(0.25 * tau + seed)
            tr = (vv * np.sin(x[3]) - M * ww * np.cos(x[3])) / L2
            x = x + DT / sub * np.array([vv * np.cos(x[2]), vv * np.sin(x[2]), ww, ww - tr])
    truth = {"px": px, "py": py, "yaw": yaw, "beta": beta,
             "T_front_rear": np.asarray(hitch.front_rear_from_articulation(jnp.asarray(beta, jnp.float32), geom))}
    xs = jnp.asarray(np.stack([px, py, yaw, beta, 0 * t, 0 * t, 1 + 0 * t, 0 * t], -1), jnp.float32)
    ant_tr = np.asarray(jax.vmap(fusion.gnss_tractor_model, in_axes=(0, None))(xs, geom))
    ant_tl = np.asarray(jax.vmap(fusion.gnss_trailer_model, in_axes=(0, None))(xs, geom))

    def unit(z):
        pos = np.concatenate([z[:, :2] + 0.02 * rng.standard_normal((T, 2)), np.full((T, 1), 3.5)], -1)
        return GnssImu(position=jnp.asarray(pos, jnp.float32),
                       heading=jnp.asarray(z[:, 2] + np.deg2rad(2.0) * rng.standard_normal(T), jnp.float32),
                       gyro=jnp.zeros((T, 3), jnp.float32))

    speed = jnp.asarray(v / SCALE + 0.05 * rng.standard_normal(T), jnp.float32)
    yaw_rate = jnp.asarray(w + BIAS + 0.005 * rng.standard_normal(T), jnp.float32)
    return geom, truth, speed, yaw_rate, unit(ant_tr), unit(ant_tl)


def _dT(T_pred, T_gt):
    return np.linalg.norm(np.asarray(T_pred)[:, :3, 3] - np.asarray(T_gt)[:, :3, 3], axis=-1)


def _no_unit(T: int) -> GnssImu:
    """A GNSS-IMU unit without a single fix (NaN rows are no fix, as in ``fuse``'s docstring)."""
    return GnssImu(position=jnp.full((T, 3), jnp.nan, jnp.float32), heading=jnp.full(T, jnp.nan, jnp.float32),
                   gyro=jnp.zeros((T, 3), jnp.float32))


def _sources(T: int, noise=None, *, tractor=None, trailer=None, dcap_pose=None, dcap_cov=None, trailer_yaw=None,
             trailer_yaw_std=None):
    """``fusion.fuse``'s keyword arguments with every source passed, a missing one as NaN (no report),
    and the noise explicit: one compiled program for nearly every test here (jit keys on which
    arguments are None and on whether the noise is passed; a default is baked in). Odometry alone
    runs the None path, and the trailer-yaw test checks that it is the filter NaN sources give (the
    per-frame increment std, left out, is the noise's own everywhere)."""
    noise = fusion.FusionNoise() if noise is None else noise
    return dict(noise=noise,
                tractor=_no_unit(T) if tractor is None else tractor,
                trailer=_no_unit(T) if trailer is None else trailer,
                dcap_pose=jnp.full((T, 4, 4), jnp.nan, jnp.float32) if dcap_pose is None else dcap_pose,
                dcap_cov=jnp.full((T, 6), jnp.nan, jnp.float32) if dcap_cov is None else dcap_cov,
                trailer_yaw=jnp.full(T, jnp.nan, jnp.float32) if trailer_yaw is None else trailer_yaw,
                trailer_yaw_std=(jnp.full(T, noise.trailer_yaw, jnp.float32) if trailer_yaw_std is None
                                 else trailer_yaw_std))


def _fuse(speed, yaw_rate, geom, noise=None, **sources):
    return fusion.fuse_jit(speed, yaw_rate, geom, **_sources(speed.shape[0], noise, **sources), dt=DT)


def test_gated_ekf_matches_filterpy_sequential_updates():
    filterpy = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(3)
    n, m, T = 4, 1, 30
    F = np.eye(n) + 0.1 * np.eye(n, k=1)
    B = rng.standard_normal((n, m)) * 0.1
    Q = np.diag(rng.uniform(0.01, 0.1, n))
    H1, H2 = rng.standard_normal((2, n)), rng.standard_normal((1, n))
    R1, R2 = np.diag([0.3, 0.2]), np.array([[0.5]])
    us = rng.standard_normal((T, m))
    z1, z2 = rng.standard_normal((T, 2)), rng.standard_normal((T, 1))
    x0, P0 = rng.standard_normal(n), np.eye(n)

    def f32(a):
        return jnp.asarray(a, jnp.float32)

    xs, Ps, acc, _ = fusion.gated_ekf(
        lambda x, u: f32(F) @ x + f32(B) @ u, (lambda x, z: z - f32(H1) @ x, lambda x, z: z - f32(H2) @ x),
        f32(x0), f32(P0), f32(Q), (f32(R1), f32(R2)), f32(us), (f32(z1), f32(z2)),
        (jnp.ones(T, bool), jnp.ones(T, bool)), (jnp.inf, jnp.inf))
    kf = filterpy.KalmanFilter(dim_x=n, dim_z=2, dim_u=m)
    kf.x, kf.P, kf.F, kf.B, kf.Q = x0.copy(), P0.copy(), F, B, Q
    ref_x, ref_P = [], []
    for k in range(T):
        kf.predict(u=us[k])
        kf.update(z1[k], R=R1, H=H1)
        kf.update(z2[k], R=R2, H=H2)
        ref_x.append(kf.x.copy())
        ref_P.append(kf.P.copy())
    assert bool(jnp.all(acc))
    np.testing.assert_allclose(np.asarray(xs), np.stack(ref_x), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(np.asarray(Ps), np.stack(ref_P), rtol=1e-3, atol=1e-5)


def test_fused_tracks_truth_better_than_odometry_alone():
    geom, truth, speed, yaw_rate, tractor, trailer = _scene()
    out = _fuse(speed, yaw_rate, geom, tractor=tractor, trailer=trailer)
    odo = fusion.fuse_jit(speed, yaw_rate, geom, dt=DT)  # the None path (every source left out)
    settled = slice(20, None)
    err = _dT(out.T_front_rear, truth["T_front_rear"])[settled]
    assert err.mean() < 0.05, err.mean()
    assert err.mean() < 0.5 * _dT(odo.T_front_rear, truth["T_front_rear"])[settled].mean()
    assert bool(jnp.all(out.used[:, 0])) and not bool(jnp.any(out.held))
    # GNSS makes the odometry's scale error and the gyro bias observable.
    assert abs(float(out.x[-1, fusion.SCALE]) - SCALE) < 0.01
    assert abs(float(out.x[-1, fusion.BIAS]) - BIAS) < 0.002
    # The gate rejects few clean fixes (99.9 % gate; allow linearization during the first frames).
    assert float(jnp.mean(out.rejected[settled, :2])) < 0.02


def test_gate_rejects_planted_multipath_jump():
    geom, truth, speed, yaw_rate, tractor, trailer = _scene(seed=1)
    jump = slice(30, 42)
    pos = trailer.position.at[jump, 0].add(3.0).at[jump, 1].add(-2.0)
    bad = GnssImu(position=pos, heading=trailer.heading, gyro=trailer.gyro)
    out = _fuse(speed, yaw_rate, geom, tractor=tractor, trailer=bad)
    ungated = _fuse(speed, yaw_rate, geom, fusion.FusionNoise(gate_gnss=jnp.inf), tractor=tractor, trailer=bad)
    assert bool(jnp.all(out.rejected[jump, 1]))
    assert not bool(jnp.any(out.rejected[jump, 0]))
    err = _dT(out.T_front_rear, truth["T_front_rear"])[jump]
    err_ungated = _dT(ungated.T_front_rear, truth["T_front_rear"])[jump]
    assert err.max() < 0.1 and err_ungated.max() > 3 * err.max()


def test_outage_grows_covariance_and_sets_held_flag():
    geom, truth, speed, yaw_rate, tractor, trailer = _scene(seed=2)
    out_win = slice(25, 40)

    def nan_unit(u):
        return GnssImu(position=u.position.at[out_win].set(jnp.nan),
                       heading=u.heading.at[out_win].set(jnp.nan), gyro=u.gyro)

    # GNSS out: odometry carries the estimate; the trace of P grows during the outage.
    out = _fuse(speed, yaw_rate, geom, tractor=nan_unit(tractor), trailer=nan_unit(trailer))
    trace = np.trace(np.asarray(out.P)[:, :2, :2], axis1=1, axis2=2)
    assert np.all(np.diff(trace[out_win]) > 0)
    assert not bool(jnp.any(out.held)) and not bool(jnp.any(out.used[out_win, 1:]))
    assert bool(jnp.all(jnp.isfinite(out.T_front_rear)))
    # Odometry out as well: nothing valid, the estimate is held and flagged, P(beta) keeps growing.
    held = _fuse(speed.at[out_win].set(jnp.nan), yaw_rate, geom, tractor=nan_unit(tractor), trailer=nan_unit(trailer))
    assert bool(jnp.all(held.held[out_win])) and not bool(jnp.any(held.held[:25]))
    x = np.asarray(held.x)
    np.testing.assert_allclose(x[out_win][1:, fusion.BETA], x[24, fusion.BETA], atol=1e-6)
    assert np.all(np.diff(np.asarray(held.P)[out_win, fusion.BETA, fusion.BETA]) > 0)
    assert bool(jnp.all(jnp.isfinite(held.x)))
    # After the outage the first fixes are accepted again and the estimate re-converges.
    assert bool(jnp.all(held.used[40:, 1]))
    assert _dT(held.T_front_rear, truth["T_front_rear"])[50:].mean() < 0.05


def test_dcap_update_uses_its_covariance_and_pitch():
    geom, truth, speed, yaw_rate, _, _ = _scene(seed=3)
    T = speed.shape[0]
    rng = np.random.default_rng(0)
    # A dCAP stand-in: the truth with a 3 deg hitch pitch, 5 cm / 5 mrad noise, and a stated covariance.
    x_true = jnp.asarray(np.stack([truth["px"], truth["py"], truth["yaw"], truth["beta"], np.full(T, 0.05),
                                   np.zeros(T), np.ones(T), np.zeros(T)], -1), jnp.float32)
    T_gt = jax.vmap(fusion.front_rear_of_state, in_axes=(0, None))(x_true, geom)
    noise = np.concatenate([0.05 * rng.standard_normal((T, 3)), 0.005 * rng.standard_normal((T, 3))], -1)
    T_meas = jax.vmap(lambda Tg, e: Tg @ geo.se3(geo.quat_to_mat(geo.axis_angle_to_quat(e[3:])), jnp.zeros(3))
                      .at[:3, 3].add(e[:3]))(T_gt, jnp.asarray(noise, jnp.float32))
    var = jnp.broadcast_to(jnp.asarray([0.05**2] * 3 + [0.005**2] * 3, jnp.float32), (T, 6))
    out = _fuse(speed, yaw_rate, geom, dcap_pose=T_meas, dcap_cov=var)
    err = _dT(out.T_front_rear, T_gt)[20:]
    assert err.mean() < 0.6 * _dT(T_meas, T_gt)[20:].mean()
    assert abs(float(out.x[-1, fusion.PITCH]) - 0.05) < 0.01
    # Its reported covariance is consistent: each translation component's squared error over its
    # variance averages near 1 (the 3-parameter hitch makes the 6x6 covariance rank 3).
    res = jax.vmap(fusion.pose_residual)(T_gt, out.T_front_rear)[20:, :3]
    var_out = jnp.diagonal(out.cov_front_rear[20:, :3, :3], axis1=1, axis2=2)
    z2 = np.asarray(jnp.mean(res**2 / var_out, axis=0))
    assert np.all((z2 > 0.2) & (z2 < 5.0)), z2


def test_vmap_over_scenes_equals_loop():
    scenes = [_scene(seed=s) for s in range(3)]
    geom = scenes[0][0]

    def stack(*a):
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *a)

    speed, yaw_rate = stack(*[s[2] for s in scenes]), stack(*[s[3] for s in scenes])
    tractor, trailer = stack(*[s[4] for s in scenes]), stack(*[s[5] for s in scenes])
    T = speed.shape[1]
    batched = jax.jit(jax.vmap(
        lambda v, w, a, b: fusion.fuse(v, w, geom, **_sources(T, tractor=a, trailer=b), dt=DT)))(
        speed, yaw_rate, tractor, trailer)
    for i, s in enumerate(scenes):
        one = _fuse(s[2], s[3], geom, tractor=s[4], trailer=s[5])
        np.testing.assert_allclose(np.asarray(batched.x[i]), np.asarray(one.x), rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(batched.used[i]), np.asarray(one.used))


def test_bad_input_is_a_clear_error():
    geom, _, speed, yaw_rate, _, _ = _scene(T=10)
    with pytest.raises(ValueError, match="yaw_rate"):
        fusion.fuse(speed, yaw_rate[:5], geom)
    with pytest.raises(ValueError, match="trailer_yaw"):
        fusion.fuse(speed, yaw_rate, geom, trailer_yaw=jnp.zeros(9))
    with pytest.raises(ValueError, match="dcap_cov"):
        fusion.fuse(speed, yaw_rate, geom, dcap_pose=jnp.broadcast_to(jnp.eye(4), (10, 4, 4)))


def test_camera_health_flags_dark_and_frozen_and_downweights():
    rng = np.random.default_rng(0)
    T, C = 8, 6
    grey = rng.uniform(30, 220, (T, C, 16, 24)).astype(np.float32)
    grey[3:6, 3] = rng.normal(6, 2, (3, 16, 24)).clip(0, 255)  # rear camera covered
    grey[4:7, 1] = grey[3, 1]  # front-left frozen from frame 3
    h = fusion.camera_health(jnp.asarray(grey), speed=jnp.full(T, 5.0))
    dark, frozen = np.asarray(h["dark"]), np.asarray(h["frozen"])
    expect_dark = np.zeros((T, C), bool)
    expect_dark[3:6, 3] = True
    expect_frozen = np.zeros((T, C), bool)
    expect_frozen[4:7, 1] = True
    np.testing.assert_array_equal(dark, expect_dark)
    np.testing.assert_array_equal(frozen, expect_frozen)
    # A parked truck's still images are not a frozen camera.
    assert not bool(jnp.any(fusion.camera_health(jnp.asarray(grey), speed=jnp.zeros(T))["frozen"]))
    w = np.asarray(fusion.dcap_covariance_weight(h["ok"]))
    assert w[0] == 1.0 and w[4] == 100.0 * 2.0 and w[3] == 100.0 and w[6] == 2.0


def test_first_fix_far_from_the_prior_is_accepted():
    # Mid U-turn at the first frame: 0.8 rad of articulation against the prior's 0 +- 0.4. The
    # antenna's arc is far from its tangent there; the iterated update must still take the fix.
    geom, _, speed, yaw_rate, tractor, trailer = _scene(seed=4, beta0=0.8, turn=0.3)
    out = _fuse(speed, yaw_rate, geom, fusion.FusionNoise(beta_std=0.4), tractor=tractor, trailer=trailer)
    assert not bool(jnp.any(out.rejected))
    assert abs(float(out.x[0, fusion.BETA]) - 0.8) < 0.1
    # The plain EKF (one linearization) calls the same fix an outlier.
    noise = fusion.FusionNoise(beta_std=0.4)
    R = jnp.diag(jnp.array([noise.gnss_pos**2, noise.gnss_pos**2, noise.gnss_heading**2]))

    def z(u):
        return jnp.concatenate([u.position[0, :2], u.heading[:1]])

    x, P = fusion.initial_state(noise)
    x, P, ok, _ = fusion.gated_update(x, P, lambda s: z(tractor) - fusion.gnss_tractor_model(s, geom), R, True, 16.27)
    assert bool(ok)

    def trailer_res(s):
        return z(trailer) - fusion.gnss_trailer_model(s, geom)

    assert not bool(fusion.gated_update(x, P, trailer_res, R, True, 16.27, iterations=1)[2])
    assert bool(fusion.gated_update(x, P, trailer_res, R, True, 16.27)[2])


def test_dcap_outlier_is_gated_and_a_dark_rear_camera_downweights_it():
    geom, truth, speed, yaw_rate, tractor, trailer = _scene(seed=5)
    T = speed.shape[0]
    T_gt = jnp.asarray(truth["T_front_rear"], jnp.float32)
    var = jnp.broadcast_to(jnp.asarray([0.03**2] * 3 + [0.003**2] * 3, jnp.float32), (T, 6))
    bad = slice(40, 45)
    T_meas = T_gt.at[bad, :3, 3].add(jnp.array([1.5, 0.0, 0.5]))  # what a blinded rear camera might give
    out = _fuse(speed, yaw_rate, geom, tractor=tractor, trailer=trailer, dcap_pose=T_meas, dcap_cov=var)
    assert bool(jnp.all(out.rejected[bad, 2])) and not bool(jnp.any(out.rejected[20:40, 2]))
    assert _dT(out.T_front_rear, truth["T_front_rear"])[bad].max() < 0.1
    # Without the gate, the down-weighting from camera_health alone keeps the estimate near the truth.
    ok = jnp.ones((T, 6), bool).at[bad, 3].set(False)
    weighted = var * fusion.dcap_covariance_weight(ok)[:, None]
    no_gate = fusion.FusionNoise(gate_dcap=jnp.inf)
    down = _fuse(speed, yaw_rate, geom, no_gate, tractor=tractor, trailer=trailer, dcap_pose=T_meas,
                 dcap_cov=weighted)
    raw = _fuse(speed, yaw_rate, geom, no_gate, tractor=tractor, trailer=trailer, dcap_pose=T_meas, dcap_cov=var)
    e_down = _dT(down.T_front_rear, truth["T_front_rear"])[bad].max()
    e_raw = _dT(raw.T_front_rear, truth["T_front_rear"])[bad].max()
    assert e_down < 0.25 * e_raw, (e_down, e_raw)


def test_huber_dcap_limits_the_pull_of_a_biased_dcap_inside_the_gate():
    """A dCAP whose articulation is off by 0.01 rad for 3 s (0.13 m at the rear camera; a few of its
    own sigma, inside the gate, as on an unseen town): with GNSS reporting, the plain update follows
    it most of the way, the robust one (huber_dcap 1) a third less; unbiased, both agree."""
    geom, truth, speed, yaw_rate, tractor, trailer = _scene(seed=5)
    T = speed.shape[0]
    var = jnp.broadcast_to(jnp.asarray([0.03**2] * 3 + [0.003**2] * 3, jnp.float32), (T, 6))
    bad = np.zeros(T, bool)
    bad[20:50] = True
    off = hitch.front_rear_from_articulation(jnp.asarray(truth["beta"] + 0.01 * bad, jnp.float32), geom)
    plain, robust = fusion.FusionNoise(), fusion.FusionNoise(huber_dcap=1.0)
    e = {}
    for name, noise in (("plain", plain), ("robust", robust)):
        out = _fuse(speed, yaw_rate, geom, noise, tractor=tractor, trailer=trailer, dcap_pose=off, dcap_cov=var)
        assert not bool(jnp.any(out.rejected[bad, 2]))  # inside the gate: only the update's weight differs
        e[name] = _dT(out.T_front_rear, truth["T_front_rear"])[bad].mean()
    assert e["robust"] < 0.75 * e["plain"], e
    T_gt = jnp.asarray(truth["T_front_rear"], jnp.float32)
    clean = [_dT(_fuse(speed, yaw_rate, geom, noise, tractor=tractor, trailer=trailer, dcap_pose=T_gt,
                       dcap_cov=var).T_front_rear, truth["T_front_rear"]).mean() for noise in (plain, robust)]
    assert abs(clean[0] - clean[1]) < 0.01, clean


def test_fit_gauss_markov_recovers_known_time_constant():
    rng = np.random.default_rng(0)
    S, T, tau, rho = 400, 24, 1.0, 0.7
    phi = np.exp(-DT / tau)
    c = np.zeros((S, T, 2))
    c[:, 0] = rng.standard_normal((S, 2))
    for k in range(1, T):
        c[:, k] = phi * c[:, k - 1] + np.sqrt(1 - phi**2) * rng.standard_normal((S, 2))
    u = np.sqrt(rho) * c + np.sqrt(1 - rho) * rng.standard_normal((S, T, 2))
    u[:, 5, 1] = np.nan  # a missing prediction is skipped, not a zero
    tau_fit, rho_fit = fusion.fit_gauss_markov(u, DT)
    np.testing.assert_allclose(tau_fit, tau, rtol=0.3)
    np.testing.assert_allclose(rho_fit, rho, atol=0.1)
    # White residuals: no correlated share.
    _, rho_white = fusion.fit_gauss_markov(rng.standard_normal((S, T, 1)), DT)
    assert rho_white[0] < 0.05


def test_dcap_error_state_absorbs_a_constant_offset():
    """dCAP off by a constant 0.6 m sideways (3 times its stated sigma, as on unseen towns): the
    white-noise filter averages it into the articulation on every frame; with the error state,
    GNSS pins the hitch and the offset goes into e_tx."""
    geom, truth, speed, yaw_rate, tractor, trailer = _scene(seed=1)
    T = speed.shape[0]
    rng = np.random.default_rng(2)
    T_gt = jnp.asarray(truth["T_front_rear"])
    T_meas = T_gt.at[:, 0, 3].add(0.6 + 0.02 * rng.standard_normal(T).astype(np.float32))
    var = jnp.broadcast_to(jnp.asarray([0.2**2] * 3 + [0.01**2] * 3, jnp.float32), (T, 6))
    white = fusion.FusionNoise(gate_dcap=jnp.inf)
    gm = white.replace(dcap_corr=(0.95,) * 6, dcap_tau=(100.0,) * 6)
    kw = dict(tractor=tractor, trailer=trailer, dcap_pose=T_meas, dcap_cov=var)

    def lateral_err(out):  # CAM_BACK's sideways error in CAM_FRONT, where the offset was planted
        return float(np.mean(np.abs(np.asarray(out.T_front_rear[20:, 0, 3] - T_gt[20:, 0, 3]))))

    out = _fuse(speed, yaw_rate, geom, gm, **kw)
    plain = _fuse(speed, yaw_rate, geom, white, **kw)
    gnss_only = lateral_err(_fuse(speed, yaw_rate, geom, white, tractor=tractor, trailer=trailer))
    assert lateral_err(out) < 0.8 * lateral_err(plain), (lateral_err(out), lateral_err(plain))
    assert lateral_err(out) < 1.5 * gnss_only, (lateral_err(out), gnss_only)
    np.testing.assert_allclose(np.asarray(out.x[20:, fusion.DCAP_ERR][:, 0]), 0.6, atol=0.05)
    assert float(jnp.max(jnp.abs(plain.x[:, fusion.DCAP_ERR]))) == 0.0  # white model: the state stays 0


def test_steady_state_articulation_holds_the_hitch_still():
    geom = _geometry()
    v = jnp.array([8.0, 8.0, 3.0, -4.0, 0.1, 3.0])
    w = jnp.array([0.0, 0.2, -0.12, 0.1, 0.1, -0.3])
    beta = hitch.steady_state_articulation(v, w, geom)
    # No curvature from a standing truck; no steady state on a curve tighter than the trailer.
    assert np.isnan(float(beta[4])) and np.isnan(float(beta[5]))
    np.testing.assert_allclose(np.asarray(hitch.articulation_rate(beta[:4], v[:4], w[:4], geom)), 0.0, atol=1e-5)
    assert float(beta[0]) == 0.0 and float(beta[1]) > 0.05 and float(beta[2]) < -0.05
    # The GNSS-free start guess: the least-squares share of the steady state, zero without one.
    k = hitch.fit_start_shrink(np.array([0.2, -0.1, np.nan, 0.3]), np.array([0.1, -0.05, 0.4, 0.15]))
    assert k == pytest.approx(0.5)
    start = hitch.steady_state_start(v, w, geom, k)
    np.testing.assert_allclose(np.asarray(start[:4]), 0.5 * np.asarray(beta[:4]), rtol=1e-6)
    assert float(start[4]) == 0.0 and float(start[5]) == 0.0
    assert hitch.fit_start_shrink(np.array([0.0, np.nan]), np.array([0.1, 0.2])) == 0.0
    with pytest.raises(ValueError, match=r"must both be \(N,\)"):
        hitch.fit_start_shrink(np.zeros(3), np.zeros(2))


def _trailer_yaw(truth, sigma: float, seed: int = 0) -> jax.Array:
    """The trailer's true yaw change from frame k-1 to k (NaN at frame 0) plus white noise."""
    inc = np.diff(truth["yaw"] - truth["beta"])
    inc = inc + sigma * np.random.default_rng(seed).standard_normal(len(inc))
    return jnp.asarray(np.concatenate([[np.nan], inc]), jnp.float32)


def test_trailer_yaw_pins_the_articulation_without_gnss():
    """No GNSS, a start 0.3 rad off the prior: odometry alone carries the wrong start for the whole
    clip; the trailer cameras' yaw increments (0.5 mrad noise) pull it to the truth in a few frames."""
    geom, truth, speed, yaw_rate, _, _ = _scene(seed=6, beta0=0.3)
    T = speed.shape[0]
    out = _fuse(speed, yaw_rate, geom, trailer_yaw=_trailer_yaw(truth, 5e-4))
    odo = fusion.fuse_jit(speed, yaw_rate, geom, dt=DT)  # the None path (every source left out)
    settled = slice(10, None)

    def beta_err(o):
        return np.abs(np.asarray(o.x[settled, fusion.BETA]) - truth["beta"][settled])

    assert beta_err(out).mean() < 0.01 and beta_err(out).mean() < 0.2 * beta_err(odo).mean(), (
        beta_err(out).mean(), beta_err(odo).mean())
    err, err_odo = _dT(out.T_front_rear, truth["T_front_rear"]), _dT(odo.T_front_rear, truth["T_front_rear"])
    assert err[settled].mean() < 0.3 * err_odo[settled].mean(), (err[settled].mean(), err_odo[settled].mean())
    # Frame 0 has no interval to measure; every later increment is used.
    assert not bool(out.used[0, 4]) and bool(jnp.all(out.used[1:, 4])) and not bool(jnp.any(out.rejected[:, 3]))
    # NaN increments (and NaN for every other source) are no report: the same filter as without them.
    nan = _fuse(speed, yaw_rate, geom, trailer_yaw=jnp.full(T, jnp.nan, jnp.float32))
    np.testing.assert_allclose(np.asarray(nan.x), np.asarray(odo.x), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(nan.P), np.asarray(odo.P), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(nan.used), np.asarray(odo.used))
    np.testing.assert_array_equal(np.asarray(nan.rejected), np.asarray(odo.rejected))
    assert not bool(jnp.any(nan.used[:, 4])) and not bool(jnp.any(nan.rejected[:, 3]))
    assert bool(jnp.all(jnp.isnan(nan.nis[:, 3])))


def test_trailer_yaw_outlier_is_gated():
    geom, truth, speed, yaw_rate, _, _ = _scene(seed=6, beta0=0.3)
    bad = slice(30, 33)
    planted = _trailer_yaw(truth, 5e-4).at[bad].add(0.05)  # a mismatched image pair: 50 sigma
    out = _fuse(speed, yaw_rate, geom, trailer_yaw=planted)
    ungated = _fuse(speed, yaw_rate, geom, fusion.FusionNoise(gate_trailer_yaw=jnp.inf), trailer_yaw=planted)
    rejected = np.asarray(out.rejected[:, 3])
    assert rejected[bad].all() and rejected.sum() == 3, np.flatnonzero(rejected)
    assert not bool(jnp.any(out.used[bad, 4])) and bool(jnp.all(out.used[bad, 0]))
    after = slice(30, 36)
    err = np.abs(np.asarray(out.x[after, fusion.BETA]) - truth["beta"][after]).max()
    err_ungated = np.abs(np.asarray(ungated.x[after, fusion.BETA]) - truth["beta"][after]).max()
    assert err < 0.01 and err_ungated > 3 * err, (err, err_ungated)


def test_trailer_yaw_std_weighs_each_increment():
    """Increments the cameras disagree on (a per-frame std 50x the noise's) are weighed at that std:
    the same planted error that the gate rejects at the noise's std is then used, and barely moves
    the articulation; a std of the wrong shape is refused."""
    geom, truth, speed, yaw_rate, _, _ = _scene(seed=6, beta0=0.3)
    T = speed.shape[0]
    bad = slice(30, 33)
    planted = _trailer_yaw(truth, 5e-4).at[bad].add(0.05)
    std = jnp.full(T, fusion.FusionNoise().trailer_yaw, jnp.float32).at[bad].set(0.05)
    out = _fuse(speed, yaw_rate, geom, trailer_yaw=planted, trailer_yaw_std=std)
    assert not bool(jnp.any(out.rejected[:, 3])) and bool(jnp.all(out.used[bad, 4]))
    after = slice(30, 36)
    assert np.abs(np.asarray(out.x[after, fusion.BETA]) - truth["beta"][after]).max() < 0.01
    with pytest.raises(ValueError, match="trailer_yaw_std"):
        fusion.fuse(speed, yaw_rate, geom, trailer_yaw=planted, trailer_yaw_std=std[:-1])


def test_gated_update_likelihood_beyond_the_gate():
    """nis 12.5 against a gate of 10.83: bounded at the gate, Huber's linear tail, or (no gate) Gaussian."""
    x, P, R = jnp.zeros(2), jnp.eye(2), jnp.eye(1)

    def res(s):
        return jnp.array([5.0]) - s[:1]  # S = 2, nis = 12.5

    def ll(gate, tail):
        return float(fusion.gated_update(x, P, res, R, True, gate, with_loglik=True, tail=tail)[4])

    log_s = np.log(2.0)
    assert ll(10.83, 0.0) == pytest.approx(-(10.83 + log_s) / 2, rel=1e-5)
    huber = 10.83 + 2 * np.sqrt(10.83) * (np.sqrt(12.5) - np.sqrt(10.83))
    assert ll(10.83, 1.0) == pytest.approx(-(huber + log_s) / 2, rel=1e-5)
    assert ll(jnp.inf, 1.0) == pytest.approx(-(12.5 + log_s) / 2, rel=1e-5)
    # Inside the gate the tail changes nothing.
    assert ll(25.0, 1.0) == pytest.approx(ll(25.0, 0.0)) == pytest.approx(-(12.5 + log_s) / 2, rel=1e-5)


def _steady_turn(v: float, w: float, beta0: float, T: int = 60):
    """A truck on a constant curve (speed ``v``, yaw rate ``w``), its trailer starting at ``beta0``:
    ``(geometry, speed, yaw_rate, true articulation, true trailer yaw increments)``, the exact ODE in
    20 sub-steps, the odometry exact; 60 frames, as :func:`_scene` (one compiled program)."""
    geom = _geometry()
    M, L2 = float(geom.hitch_offset), float(geom.trailer_wheelbase)
    yaw, beta = np.zeros(T), np.zeros(T)
    x = np.array([0.0, beta0])
    for k in range(T):
        yaw[k], beta[k] = x
        for _ in range(20):
            x = x + DT / 20 * np.array([w, w - (v * np.sin(x[1]) - M * w * np.cos(x[1])) / L2])
    return (geom, jnp.full(T, v, jnp.float32), jnp.full(T, w, jnp.float32), beta,
            np.concatenate([[np.nan], np.diff(yaw - beta)]))


def test_steady_state_start_held_only_on_gentle_curves():
    """A clip that starts in a sharp turn (steady state 1.15 rad) with the trailer still swinging in
    (0.6 rad), GNSS out, increments weak (8 mrad noise, 16 mrad std): with the steady-state
    hypothesis on every clip (share 0.8, 5 mrad) its small spread outscores the vague prior on such
    weak evidence and the filter stays on the steady state; bounded to gentle curves the
    hypothesis is dropped, the prior moves a share of the way to the steady state, and the
    increments pull the articulation to the truth. On a gentle curve the hypothesis is kept."""
    every = fusion.FusionNoise(beta_std=0.2, beta_ss_share=0.8, beta_ss_std=0.005)
    gentle = every.replace(beta_ss_max=0.11, beta_ss_gain=0.36)
    geom, speed, yaw_rate, beta, inc = _steady_turn(4.0, 0.3, 0.6)
    ss = float(hitch.steady_state_articulation(speed[0], yaw_rate[0], geom))
    assert ss > 1.0
    T = speed.shape[0]
    meas = jnp.asarray(inc + 0.008 * np.random.default_rng(0).standard_normal(T), jnp.float32)
    std = jnp.full(T, 0.016, jnp.float32)
    old, new = (_fuse(speed, yaw_rate, geom, nz, trailer_yaw=meas, trailer_yaw_std=std) for nz in (every, gentle))
    # Frame 0 has no report: the mixture of the hypotheses (each one step along the hitch model) at
    # their prior shares; bounded, the shifted prior alone (a one-hypothesis filter starting there).
    def beta_0(mean):
        return float(_fuse(speed, yaw_rate, geom, fusion.FusionNoise(beta_mean=mean)).x[0, fusion.BETA])

    assert float(old.x[0, fusion.BETA]) == pytest.approx(0.8 * ss + 0.2 * beta_0(0.0), rel=1e-4)
    assert float(new.x[0, fusion.BETA]) == pytest.approx(beta_0(0.36 * ss), rel=1e-4)
    settled = slice(10, None)
    err_old = np.abs(np.asarray(old.x[settled, fusion.BETA]) - beta[settled]).mean()
    err_new = np.abs(np.asarray(new.x[settled, fusion.BETA]) - beta[settled]).mean()
    assert err_old > 0.12 and err_new < 0.5 * err_old, (err_old, err_new)
    # A gentle curve (steady state under the bound): both hypotheses, shares 0.8 / 0.2.
    geom, speed, yaw_rate, _, _ = _steady_turn(8.0, 0.04, 0.0)
    ss = float(hitch.steady_state_articulation(speed[0], yaw_rate[0], geom))
    assert 0.02 < ss < 0.11
    out = _fuse(speed, yaw_rate, geom, gentle)
    assert float(out.x[0, fusion.BETA]) == pytest.approx(0.8 * ss + 0.2 * beta_0(0.36 * ss), rel=1e-4)


def test_steady_state_bound_separates_gentle_from_sharp_starts():
    size = np.array([0.0, 0.0, 0.01, 0.05, 0.06, 0.2, 0.5, np.nan])
    near = np.array([True, False, True, True, True, False, False, False])
    # The middle of the gap between the largest near start and the smallest far one beyond it;
    # a far clip on a straight road (its trailer swinging from a lane change) does not move it.
    assert fusion.steady_state_bound(size, near) == pytest.approx(0.13)
    assert fusion.steady_state_bound(size[:5], near[:5]) == np.inf
    assert fusion.steady_state_bound(size[5:7], near[5:7]) == 0.0
    # Ties keep the hypothesis on more clips: one near and one far clip at 0.3 and 0.4.
    assert fusion.steady_state_bound(np.array([0.1, 0.3, 0.4]), np.array([True, False, True])) == np.inf


def test_gated_update_huber_weighs_a_report_beyond_it_as_one_at_huber_sigma():
    """nis 12.5 (distance 3.54) inside the gate: the Huber update moves the state as far as an
    innovation of 3 sigma would, shrinks P by 3 / 3.54 of the full update, and its likelihood is
    Huber's; within the threshold it is the plain update."""
    x, P, R = jnp.zeros(2), jnp.eye(2), jnp.eye(1)

    def res(s):
        return jnp.array([5.0]) - s[:1]  # S = 2, nis = 12.5

    plain = fusion.gated_update(x, P, res, R, True, 25.0, with_loglik=True)
    robust = fusion.gated_update(x, P, res, R, True, 25.0, with_loglik=True, huber=3.0)
    m = 5.0 / np.sqrt(2.0)
    assert float(plain[0][0]) == pytest.approx(2.5, rel=1e-5)
    assert float(robust[0][0]) == pytest.approx(3.0 * np.sqrt(2.0) / 2.0, rel=1e-5)
    assert float(robust[1][0, 0]) == pytest.approx(1.0 - 0.5 * 3.0 / m, rel=1e-5)
    assert float(robust[1][1, 1]) == 1.0 and bool(robust[2]) and float(robust[3]) == pytest.approx(12.5, rel=1e-5)
    c = 9.0 + 2.0 * 3.0 * (m - 3.0)
    assert float(robust[4]) == pytest.approx(-(c + np.log(2.0)) / 2, rel=1e-5)
    wide = fusion.gated_update(x, P, res, R, True, 25.0, with_loglik=True, huber=4.0)
    for a, b in zip(wide, plain):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def test_a_confident_wrong_first_dcap_frame_locks_the_filter_out_unless_skipped():
    # What dCAP with the trailer cameras' prior does at a clip's first frame (val, 2026-12-24): its
    # prior holds only the start guess there, 6 predicted sigma off, and a filter that takes it
    # locks onto it and gates out the right frames that follow.
    from experiments.fusion_table import skip_clip_start

    geom, truth, speed, yaw_rate, _, _ = _scene(seed=2)
    T = speed.shape[0]
    rng = np.random.default_rng(2)
    beta = truth["beta"] + 0.003 * rng.standard_normal(T)
    beta[0] += 0.4
    T_meas = np.asarray(hitch.front_rear_from_articulation(jnp.asarray(beta, jnp.float32), geom), np.float64)
    var = jnp.broadcast_to(jnp.asarray([0.03**2] * 3 + [0.003**2] * 3, jnp.float32), (T, 6))
    taken = _fuse(speed, yaw_rate, geom, dcap_pose=jnp.asarray(T_meas, jnp.float32), dcap_cov=var)
    skipped = _fuse(speed, yaw_rate, geom, dcap_pose=jnp.asarray(skip_clip_start(T_meas, 1), jnp.float32),
                    dcap_cov=var)
    assert np.isnan(skip_clip_start(T_meas, 1)[0]).all() and np.array_equal(skip_clip_start(T_meas, 1)[1:], T_meas[1:])
    assert bool(jnp.all(taken.rejected[1:10, 2])) and not bool(jnp.any(skipped.rejected[:, 2]))
    e_taken = _dT(taken.T_front_rear, truth["T_front_rear"])[1:10].mean()
    e_skipped = _dT(skipped.T_front_rear, truth["T_front_rear"])[1:10].mean()
    assert e_skipped < 0.1 < e_taken, (e_skipped, e_taken)
    # dCAP's covariance grown by the frame's place in the clip (fusion_table --dcap-frame-fit) keeps
    # the first frame and does not lock out where its factor covers the error (100x the std there:
    # 0.3 rad against 0.4 off; train's fit on data/default is 15-19x in tx and ry), the rest as predicted.
    factors = np.ones((len(fusion.DCAP_FRAME_EDGES), 6))
    factors[0] = 1e4
    grown = fusion.inflate_dcap_by_frame(np.asarray(jax.vmap(jnp.diag)(var)), np.arange(T), factors)
    inflated = _fuse(speed, yaw_rate, geom, dcap_pose=jnp.asarray(T_meas, jnp.float32),
                     dcap_cov=jnp.asarray(grown, jnp.float32))
    assert not bool(jnp.any(inflated.rejected[:, 2])) and bool(inflated.used[0, 3])
    assert _dT(inflated.T_front_rear, truth["T_front_rear"])[1:10].mean() < 0.1


def test_dcap_frame_scale_fits_the_clip_start_shape_on_training_predictions():
    """Errors 5 predicted sigma at a clip's first frame, 2 sigma on frames 1-3 in tx only, 1 after:
    variance factors 25 and 4 against the settled frames, 1 where dCAP is no worse there;
    the growth multiplies each component's variance and keeps the correlations."""
    import types

    rng = np.random.default_rng(0)
    S, T = 40, 24
    frame = np.tile(np.arange(T), S)
    sd = np.full((S * T, 6), 0.01)
    k = np.where(frame == 0, 5.0, 1.0)[:, None] * np.ones(6)
    k[(frame >= 1) & (frame < 4), 0] = 2.0
    e = rng.choice([-1.0, 1.0], (S * T, 6)) * sd * k  # |e| / s = k exactly
    T_gt = np.broadcast_to(np.eye(4), (S * T, 4, 4)).copy()
    T_gt[:, :3, 3] = rng.normal(0, 1, (S * T, 3))
    R = np.asarray(geo.quat_to_mat(geo.axis_angle_to_quat(jnp.asarray(e[:, 3:], jnp.float32))), np.float64)
    T_d = T_gt.copy()
    T_d[:, :3, :3] = R
    T_d[:, :3, 3] += e[:, :3]
    split = types.SimpleNamespace(T_front_rear=T_gt, frame_index=frame)
    f = fusion.fit_dcap_frame_scale(split, T_d, sd**2)
    assert f.shape == (len(fusion.DCAP_FRAME_EDGES), 6)
    np.testing.assert_allclose(f[0], 25.0, rtol=1e-3)
    np.testing.assert_allclose(f[1:3, 0], 4.0, rtol=1e-3)
    np.testing.assert_allclose(f[1:3, 1:], 1.0, rtol=1e-3)
    np.testing.assert_allclose(f[3:], 1.0, rtol=1e-3)
    cov = np.broadcast_to(np.eye(6) * 1e-4 + 5e-5, (3, 6, 6))
    out = fusion.inflate_dcap_by_frame(cov, np.array([0, 2, 23]), f)
    np.testing.assert_allclose(np.diagonal(out[0]), np.diagonal(cov[0]) * f[0])
    np.testing.assert_allclose(out[1, 0, 1], cov[1, 0, 1] * np.sqrt(f[2, 0] * f[2, 1]))
    np.testing.assert_allclose(out[2], cov[2])


def test_lead_in_start_recovers_a_start_the_steady_state_misses():
    """A clip that begins 0.6 s into a turn, the trailer still swinging in: the steady state of its
    first odometry sample is far off; the hitch model over the 4.6 s of biased, scaled, noisy
    odometry before it (straight, then the turn) finds the start within 0.01 rad. No lead-in:
    the steady-state start."""
    geom = _geometry()
    T, k = 80, 46  # frames of lead-in + clip; the clip starts at frame k
    v = np.full(T, 6.0)
    w = np.where(np.arange(T) >= 40, 0.25, 0.0)
    beta = np.asarray(hitch.hitch_kinematics(jnp.asarray(v, jnp.float32), jnp.asarray(w, jnp.float32), geom, dt=DT))
    rng = np.random.default_rng(0)
    v_meas = jnp.asarray(1.01 * v + 0.05 * rng.standard_normal(T), jnp.float32)
    w_meas = jnp.asarray(w + 0.002 + 0.005 * rng.standard_normal(T), jnp.float32)
    start = float(hitch.lead_in_start(v_meas[: k + 1], w_meas[: k + 1], geom, 1.0, dt=DT))
    ss = float(hitch.steady_state_start(v_meas[k], w_meas[k], geom, 1.0))
    assert abs(ss - beta[k]) > 0.1
    assert start == pytest.approx(beta[k], abs=0.01)
    assert float(hitch.lead_in_start(v_meas[k : k + 1], w_meas[k : k + 1], geom, 1.0, dt=DT)) == pytest.approx(ss)


def test_the_filter_starts_where_the_lead_in_puts_the_trailer():
    """Odometry alone from a clip that starts swinging out of a turn (0.3 rad): started at the
    articulation the lead-in gives the frame before (``beta_start``, spread 5 mrad) the filter
    follows the truth from frame 0; from the training prior (zero, 0.4 rad) it is off by the
    unforgotten start."""
    geom, speed, yaw_rate, beta, _ = _steady_turn(6.0, 0.0, 0.3, T=61)
    speed, yaw_rate = speed[1:], yaw_rate[1:]  # the clip is frames 1-60, frame 0 the lead-in
    noise = fusion.FusionNoise(beta_std=0.005)
    src = _sources(speed.shape[0], noise)
    lead = fusion.fuse_jit(speed, yaw_rate, geom, **src, beta_start=jnp.float32(beta[0]), dt=DT)
    beta = beta[1:]
    cold = fusion.fuse_jit(speed, yaw_rate, geom, **src, dt=DT)
    err_lead = np.abs(np.asarray(lead.x[:, fusion.BETA]) - beta)
    err_cold = np.abs(np.asarray(cold.x[:, fusion.BETA]) - beta)
    assert err_lead.max() < 0.01 and err_cold[:10].min() > 0.1, (err_lead.max(), err_cold[:10].min())


def test_body_roll_model_takes_the_antennas_sideways_shift_out_of_the_articulation():
    """The tractor's roof antenna shifted sideways by the body's roll in the slalom's curves
    (``gain`` m per m/s^2 of the measured lateral acceleration, wheel speed times gyro; the trailer
    rolls less, here not at all): with the roll gain the filter is back to the articulation a
    planar truck's fixes give; the planar model turns the shift into articulation."""
    gain = -0.1
    geom, truth, speed, yaw_rate, tractor, trailer = _scene(turn=0.3, seed=3)
    shift = gain * np.asarray(speed) * np.asarray(yaw_rate)
    yaw = truth["yaw"]
    pos = np.asarray(tractor.position) + np.stack([-np.sin(yaw) * shift, np.cos(yaw) * shift, 0 * yaw], -1)
    rolled = tractor.replace(position=jnp.asarray(pos, jnp.float32))
    planar = fusion.FusionNoise()
    roll = planar.replace(gnss_roll_tractor=gain)
    settled = slice(20, None)

    def err(noise, tr):
        out = _fuse(speed, yaw_rate, geom, noise, tractor=tr, trailer=trailer)
        return np.abs(np.asarray(out.x[:, fusion.BETA]) - truth["beta"])[settled].mean()

    assert np.abs(shift).max() > 0.15
    clean, with_roll, without = err(planar, tractor), err(roll, rolled), err(planar, rolled)
    assert with_roll == pytest.approx(clean, rel=0.05, abs=2e-4), (with_roll, clean)
    assert without > 2.0 * with_roll, (without, with_roll)


def test_keeping_dcaps_pitch_and_roll_only_leaves_the_articulation_to_gnss():
    """A dCAP whose articulation is off by 0.01 rad all clip long, its 3 deg hitch pitch right: fused
    whole, it drags the articulation; kept to its height, roll and pitch while GNSS reports, the
    articulation is GNSS's and odometry's, and the pitch still comes from dCAP. The cameras are mounted as the export's
    (OpenCV, the rear one looking back), tilted 10 deg down: the components are the vehicles' axes,
    not the cameras'. An unknown component name is refused."""
    geom, truth, speed, yaw_rate, tractor, trailer = _scene(seed=5)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    geom = geom.replace(T_tractor_front=f32(geo.look_at_cv(f32([4.0, 0.0, 2.5]), f32([10.0, 0.0, 1.44]))),
                        T_trailer_rear=f32(geo.look_at_cv(f32([-1.0, 0.0, 3.0]), f32([-10.0, 0.0, 1.41]))))
    T = speed.shape[0]
    x_bad = jnp.asarray(np.stack([truth["px"], truth["py"], truth["yaw"], truth["beta"] + 0.01, np.full(T, 0.05),
                                  np.zeros(T), np.ones(T), np.zeros(T)], -1), jnp.float32)
    T_dcap = jax.vmap(fusion.front_rear_of_state, in_axes=(0, None))(x_bad, geom)
    var = np.broadcast_to(np.asarray([0.01**2] * 3 + [0.001**2] * 3), (T, 6))
    whole = fusion.FusionNoise()
    pitch_roll = whole.replace(dcap_use=fusion.dcap_components(("z", "roll", "pitch")))
    assert pitch_roll.dcap_use == (0.0, 0.0, 1.0, 1.0, 1.0, 0.0)
    e = {}
    for name, noise in (("whole", whole), ("pitch_roll", pitch_roll)):
        out = _fuse(speed, yaw_rate, geom, noise, tractor=tractor, trailer=trailer, dcap_pose=T_dcap,
                    dcap_cov=jnp.asarray(var, jnp.float32))
        e[name] = float(np.mean(np.abs(np.asarray(out.x[20:, fusion.BETA]) - truth["beta"][20:])))
        assert abs(float(out.x[-1, fusion.PITCH]) - 0.05) < 0.005, name
    assert e["whole"] > 0.006 and e["pitch_roll"] < 0.3 * e["whole"], e
    # Without a fix, every component is dCAP's again: the same filter as taking it whole.
    out = [_fuse(speed, yaw_rate, geom, noise, dcap_pose=T_dcap, dcap_cov=jnp.asarray(var, jnp.float32))
           for noise in (whole, pitch_roll)]
    np.testing.assert_allclose(np.asarray(out[0].x), np.asarray(out[1].x), atol=1e-6)
    with pytest.raises(ValueError, match="subset"):
        fusion.dcap_components(("ty",))
