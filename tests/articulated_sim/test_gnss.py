"""GNSS-IMU: noiseless readings follow the kinematics (incl. lever arm), noise has the stated size."""

import math

import jax
import numpy as np
import pytest
from world_helpers import circle_path, kinematic_trajectory

from articulated_sim import gnss

R, V = 30.0, 6.0
# One compiled function per config, shared by the tests.
simulate = jax.jit(gnss.simulate_gnss_imu, static_argnames="config")


@pytest.fixture(scope="module", autouse=True)
def _rolled_threefry():
    """JAX's own threefry lowering for this file: ``simulate_gnss_imu`` compiles in 7.5 s with it,
    16 s with the suite's unrolled one (fast_compile); the file's compile 17-19 s against 23 s."""
    from fast_compile import roll_cpu_threefry, unroll_cpu_threefry

    roll_cpu_threefry()
    yield
    unroll_cpu_threefry()


@pytest.fixture(scope="module")
def circle():
    # Steady left turn; after ~60 frames the trailer has settled to a constant articulation.
    return kinematic_trajectory(circle_path(R, n=1500), speed=V, frames=250)


def test_noiseless_readings_match_circular_motion(circle):
    cfg = gnss.GnssImuConfig().noiseless()
    out = simulate(circle, jax.random.key(0), config=cfg)
    w = V / R
    sl = slice(20, -20)  # away from the differentiation edges and the start
    tr = out.tractor
    np.testing.assert_allclose(np.asarray(tr.gyro)[sl, 2], w, rtol=0.02)
    np.testing.assert_allclose(np.asarray(tr.gyro)[sl, :2], 0.0, atol=1e-6)
    # Antenna 2 m ahead of the rear axle on a circle about a center at (0, R) in the tractor frame:
    # a = w^2 (center - antenna) = w^2 (-2, R), plus the reaction to gravity.
    f = np.asarray(tr.accel)[sl]
    np.testing.assert_allclose(f[:, 0], -2.0 * w * w, atol=0.01)
    np.testing.assert_allclose(f[:, 1], R * w * w, rtol=0.03)
    np.testing.assert_allclose(f[:, 2], gnss.GRAVITY, atol=1e-3)
    T_unit, _ = gnss.unit_mounts(cfg)
    want = np.asarray(circle.T_world_tractor @ T_unit)[:, :3, 3]
    np.testing.assert_allclose(np.asarray(tr.position), want, atol=1e-5)
    yaw = np.arctan2(np.asarray(circle.T_world_tractor)[:, 1, 0], np.asarray(circle.T_world_tractor)[:, 0, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (np.asarray(tr.heading) - yaw))), 0.0, atol=1e-5)
    # The trailer unit turns with the trailer: same yaw rate once settled, its own heading.
    tl = out.trailer
    np.testing.assert_allclose(np.asarray(tl.gyro)[80:-20, 2], w, rtol=0.05)
    tyaw = np.arctan2(np.asarray(circle.T_world_trailer)[:, 1, 0], np.asarray(circle.T_world_trailer)[:, 0, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (np.asarray(tl.heading) - tyaw))), 0.0, atol=1e-5)
    assert np.abs(np.asarray(tl.heading - tr.heading)[100]) > 0.1  # articulated: headings differ


def test_noise_magnitudes_and_seeding(circle):
    cfg = gnss.GnssImuConfig()
    truth = simulate(circle, jax.random.key(0), config=cfg.noiseless())
    a = simulate(circle, jax.random.key(1), config=cfg)
    b = simulate(circle, jax.random.key(1), config=cfg)
    c = simulate(circle, jax.random.key(2), config=cfg)
    np.testing.assert_array_equal(np.asarray(a.tractor.position), np.asarray(b.tractor.position))
    assert not np.array_equal(np.asarray(a.tractor.position), np.asarray(c.tractor.position))
    for unit in ("tractor", "trailer"):
        n, t = getattr(a, unit), getattr(truth, unit)
        dp = np.asarray(n.position - t.position)
        assert 0.016 < dp.std() < 0.024
        dh = np.angle(np.exp(1j * np.asarray(n.heading - t.heading)))
        assert math.radians(1.6) < dh.std() < math.radians(2.4)
        # Gyro error = recorded bias + white noise of the stated size.
        dg = np.asarray(n.gyro - t.gyro - n.gyro_bias)
        assert 0.004 < dg.std() < 0.006
        da = np.asarray(n.accel - t.accel - n.accel_bias)
        assert 0.04 < da.std() < 0.06
    assert not np.allclose(np.asarray(a.tractor.position - truth.tractor.position),
                           np.asarray(a.trailer.position - truth.trailer.position))


def test_biases_have_the_configured_size(circle):
    """Over 1000 seeds: the initial bias has std ``*_bias_std``, its random walk grows the variance by
    ``*_bias_walk**2`` per second, and the odometry's scale error has std ``wheel_speed_scale_std``."""
    cfg = gnss.GnssImuConfig(gyro_bias_std=0.004, gyro_bias_walk=1e-3, accel_bias_std=0.05, accel_bias_walk=4e-3)
    keys = jax.random.split(jax.random.key(7), 1000)
    out = jax.jit(jax.vmap(lambda k: gnss.simulate_gnss_imu(circle, k, cfg)))(keys)
    T = circle.time.shape[0]
    span = (T - 1) / 10.0  # s between the first and last frame at 10 Hz
    for unit in ("tractor", "trailer"):
        r = getattr(out, unit)
        for bias, std0, walk in ((r.gyro_bias, cfg.gyro_bias_std, cfg.gyro_bias_walk),
                                 (r.accel_bias, cfg.accel_bias_std, cfg.accel_bias_walk)):
            b = np.asarray(bias)  # (seeds, T, 3)
            # Frame 0 holds the initial draw plus one 0.1 s walk step.
            assert np.std(b[:, 0]) == pytest.approx(math.hypot(std0, walk * math.sqrt(0.1)), rel=0.1)
            assert np.std(b[:, -1] - b[:, 0]) == pytest.approx(walk * math.sqrt(span), rel=0.1)
            assert abs(np.mean(b[:, -1])) < 4 * math.hypot(std0, walk * math.sqrt(span)) / math.sqrt(b[:, -1].size)
    scale = np.asarray(out.wheel_speed_scale)
    assert np.std(scale) == pytest.approx(cfg.wheel_speed_scale_std, rel=0.1) and abs(np.mean(scale) - 1) < 0.002
    v = np.asarray(circle.tractor_velocity)[:, 0]
    resid = np.asarray(out.wheel_speed) - scale[:, None] * v
    assert np.std(resid) == pytest.approx(cfg.wheel_speed_std, rel=0.05)


def test_jit_and_bad_input(circle):
    out = simulate(circle, jax.random.key(0), config=gnss.GnssImuConfig())
    assert out.tractor.accel.shape == (250, 3) and np.all(np.isfinite(np.asarray(out.trailer.accel)))
    with pytest.raises(ValueError, match="heading_std"):
        gnss.simulate_gnss_imu(circle, jax.random.key(0), gnss.GnssImuConfig(heading_std=-1.0))
    with pytest.raises(ValueError, match="3 frames"):
        gnss.simulate_gnss_imu(jax.tree.map(lambda x: x[:2], circle), jax.random.key(0))


def test_lead_in_joins_the_clip_and_leaves_its_readings_alone(circle):
    """The lead-in before a clip: noise-free it is the true odometry; noisy, its biases walk back
    from the clip's first-frame biases (no step at the join, the walk's size per second) and its
    wheel speed carries the clip's scale error. The clip's readings are what they were."""
    start, key = 120, jax.random.key(3)
    clip_traj = jax.tree.map(lambda x: x[start:], circle)
    quiet = gnss.GnssImuConfig().noiseless()
    clip = gnss.simulate_gnss_imu(clip_traj, key, quiet)
    lead = gnss.simulate_lead_in(circle, start, clip, jax.random.key(4), quiet)
    assert lead.wheel_speed.shape == (start,) and lead.gyro.shape == lead.accel.shape == (start, 3)
    np.testing.assert_allclose(np.asarray(lead.wheel_speed), np.asarray(circle.tractor_velocity)[:start, 0], atol=1e-6)
    full = gnss.simulate_gnss_imu(circle, key, quiet)
    np.testing.assert_allclose(np.asarray(lead.gyro), np.asarray(full.tractor.gyro)[:start], atol=1e-6)
    # Central differences across the join: the lead-in's last accelerations are interior ones.
    np.testing.assert_allclose(np.asarray(lead.accel)[1:], np.asarray(full.tractor.accel)[1:start], atol=1e-4)

    cfg = gnss.GnssImuConfig(gyro_bias_walk=1e-3)
    keys = jax.random.split(jax.random.key(5), 300)
    clips = jax.vmap(lambda k: gnss.simulate_gnss_imu(clip_traj, k, cfg))(keys)
    leads = [gnss.simulate_lead_in(circle, start, jax.tree.map(lambda x: x[i], clips), jax.random.fold_in(k, 1), cfg)
             for i, k in enumerate(keys[:60])]
    true_w = np.asarray(full.tractor.gyro)[:start, 2]
    bias = np.stack([np.asarray(ld.gyro)[:, 2] - true_w for ld in leads])  # (seeds, start) bias + white noise
    b0 = np.asarray(clips.tractor.gyro_bias)[:60, 0, 2]
    span = start / 10.0
    assert np.std(bias[:, -1] - b0) == pytest.approx(math.hypot(cfg.gyro_bias_walk * math.sqrt(0.1), cfg.gyro_std),
                                                     rel=0.3)
    assert np.std(bias[:, 0] - b0) == pytest.approx(math.hypot(cfg.gyro_bias_walk * math.sqrt(span), cfg.gyro_std),
                                                    rel=0.3)
    scale = np.asarray(clips.wheel_speed_scale)[:60]
    v = np.asarray(circle.tractor_velocity)[:start, 0]
    resid = np.stack([np.asarray(ld.wheel_speed) for ld in leads]) - scale[:, None] * v
    assert np.std(resid) == pytest.approx(cfg.wheel_speed_std, rel=0.1)

    empty = gnss.simulate_lead_in(circle, 0, clip, jax.random.key(4), quiet)
    assert empty.wheel_speed.shape == (0,) and empty.gyro.shape == (0, 3)
    with pytest.raises(ValueError, match="start=249"):
        gnss.simulate_lead_in(circle, 249, clip, jax.random.key(4))
