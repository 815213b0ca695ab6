"""The trailer cameras' yaw (two-view geometry) and the start articulation it implies."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcap_jax.baselines import hitch, trailer_vo

K = np.array([[78.4, 0.0, 112.0], [0.0, 78.4, 64.0], [0.0, 0.0, 1.0]])
# A camera looking back from a trailer (x forward, y left, z up): its optical axis is the trailer's -x,
# its image right the trailer's left (+y), its image down the trailer's -z.
R_TRAILER_BACK = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _views(yaw: float, forward: float, seed: int = 0, n: int = 300):
    """Keypoints of one scene seen by the rear camera before and after the trailer moves
    ``forward`` m and turns ``yaw`` rad (left, about its z axis); descriptors identify points."""
    rng = np.random.default_rng(seed)
    # Points behind the trailer, 5-60 m away, spread across the view.
    pts_t = np.c_[-rng.uniform(5, 60, n), rng.uniform(-25, 25, n), rng.uniform(-1.5, 8, n)]
    R_move = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    T_b = np.eye(4)
    T_b[:3, :3], T_b[:3, 3] = R_move, [forward, 0.0, 0.0]  # trailer pose b in trailer frame a

    def project(T_trailer_pose):
        T_cam = T_trailer_pose.copy()
        T_cam[:3, :3] = T_trailer_pose[:3, :3] @ R_TRAILER_BACK
        p = (np.c_[pts_t, np.ones(n)] @ np.linalg.inv(T_cam).T)[:, :3]
        uv = p[:, :2] / p[:, 2:3] * K[0, 0] + K[:2, 2]
        ok = (p[:, 2] > 0.5) & (uv[:, 0] > 0) & (uv[:, 0] < 224) & (uv[:, 1] > 0) & (uv[:, 1] < 128)
        return uv, ok

    uv_a, ok_a = project(np.eye(4))
    uv_b, ok_b = project(T_b)
    ok = ok_a & ok_b
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    noise = rng.normal(scale=0.05, size=uv_b.shape)
    return (uv_a[ok], desc[ok]), (uv_b[ok] + noise[ok], desc[ok])


@pytest.mark.parametrize("yaw", [0.02, -0.015, 0.0])
def test_relative_rotation_recovers_the_trailer_yaw(yaw):
    """Oracle: a known trailer motion projected through the pinhole model; the sign convention
    (left turn = positive yaw about z up) must come out of the camera-frame rotation."""
    a, b = _views(yaw, forward=0.6)
    rv, n = trailer_vo.relative_rotation(a, b, K)
    assert n >= trailer_vo.VOConfig().min_matches
    assert (R_TRAILER_BACK @ rv)[2] == pytest.approx(yaw, abs=1e-3)


@pytest.mark.parametrize("yaw,forward", [(0.02, 0.6), (-0.015, 1.5), (0.08, 0.6), (0.02, 0.0)])
def test_planar_yaw_recovers_the_trailer_yaw_and_a_pure_rotation(yaw, forward):
    """The same oracle for the 2-degree-of-freedom planar model; standing still (a pure rotation)
    leaves the essential matrix undetermined, not the planar yaw."""
    a, b = _views(yaw, forward=forward)
    cfg = trailer_vo.VOConfig(method="planar")
    theta, n = trailer_vo.planar_yaw(a, b, K, R_TRAILER_BACK, cfg)
    assert n >= cfg.min_matches and theta == pytest.approx(yaw, abs=1e-3)
    if forward == 0.0:
        assert np.isnan(trailer_vo.relative_rotation(a, b, K)[0]).all()
    with pytest.raises(ValueError, match="planar_yaw"):
        trailer_vo.relative_rotation(a, b, K, cfg)


def _arc_views(yaw: float, travel: float, o: np.ndarray, ground: bool, seed: int = 0, n: int = 400):
    """Keypoints seen by a rear camera mounted at ``o`` (trailer frame, origin the axle) before and
    after the axle travels ``travel`` m along a circular arc turning ``yaw`` rad; ``ground``: every
    point on the road (z = 0), the near-planar scene behind a trailer in an open town."""
    rng = np.random.default_rng(seed)
    z = np.zeros(n) if ground else rng.uniform(-1.0, 8.0, n)
    pts = np.c_[o[0] - rng.uniform(4, 60, n), rng.uniform(-20, 20, n), z]
    T_cam = np.eye(4)
    T_cam[:3, :3], T_cam[:3, 3] = R_TRAILER_BACK, o
    T_b = np.eye(4)
    T_b[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    T_b[:3, 3] = travel * np.cos(yaw / 2), travel * np.sin(yaw / 2), 0.0

    def project(T_trailer_pose):
        p = (np.c_[pts, np.ones(n)] @ np.linalg.inv(T_trailer_pose @ T_cam).T)[:, :3]
        uv = p[:, :2] / p[:, 2:3] * K[0, 0] + K[:2, 2]
        return uv, (p[:, 2] > 0.5) & (uv[:, 0] > 0) & (uv[:, 0] < 224) & (uv[:, 1] > 0) & (uv[:, 1] < 128)

    (uv_a, ok_a), (uv_b, ok_b) = project(np.eye(4)), project(T_b)
    ok = ok_a & ok_b
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    noise = rng.normal(scale=0.05, size=uv_b.shape)
    return (uv_a[ok], desc[ok]), (uv_b[ok] + noise[ok], desc[ok]), T_cam


@pytest.mark.parametrize("yaw,travel,ground", [(0.02, 0.5, False), (-0.03, 0.8, True), (0.015, 0.0, False)])
def test_nonholonomic_yaw_recovers_the_yaw_of_a_trailer_on_its_arc(yaw, travel, ground):
    """Oracle: the camera 3 m behind the axle and 1 m to its side swings sideways as the trailer
    turns; the wheel constraint gives that translation from the yaw, on a road-only scene and
    standing still (turning in place) too."""
    a, b, T_cam = _arc_views(yaw, travel, np.array([-3.0, 1.0, 2.5]), ground)
    cfg = trailer_vo.VOConfig(method="nonholonomic")
    theta, n = trailer_vo.nonholonomic_yaw(a, b, K, T_cam, travel, cfg)
    assert n >= cfg.min_matches and theta == pytest.approx(yaw, abs=5e-4)
    with pytest.raises(ValueError, match="nonholonomic_yaw"):
        trailer_vo.relative_rotation(a, b, K, cfg)


def test_rig_yaw_pools_the_cameras_of_one_body():
    """Oracle: two cameras on either side of the trailer see its arc; pooled, their matches give
    the trailer's yaw; one camera alone gives that camera's own yaw, and none gives NaN."""
    yaw, travel = 0.02, 0.6
    a0, b0, T0 = _arc_views(yaw, travel, np.array([-3.0, 1.0, 2.5]), ground=False, seed=1)
    a1, b1, T1 = _arc_views(yaw, travel, np.array([-3.0, -1.0, 2.5]), ground=True, seed=2)
    cfg = trailer_vo.VOConfig()
    Ks, Ts = np.stack([K] * 2), np.stack([T0, T1])
    theta, n = trailer_vo.rig_nonholonomic_yaw([a0, a1], [b0, b1], Ks, Ts, travel, cfg)
    assert theta == pytest.approx(yaw, abs=5e-4) and n >= 2 * cfg.min_matches
    theta1, _ = trailer_vo.rig_nonholonomic_yaw([a0, None], [b0, None], Ks, Ts, travel, cfg)
    assert theta1 == pytest.approx(trailer_vo.nonholonomic_yaw(a0, b0, K, T0, travel, cfg)[0], abs=1e-9)
    assert np.isnan(trailer_vo.rig_nonholonomic_yaw([None] * 2, [None] * 2, Ks, Ts, travel, cfg)[0])


def test_arc_displacement_is_the_swung_lever_arm_plus_the_chord():
    o = np.array([-3.0, 1.0, 2.5])
    d = trailer_vo.arc_displacement(np.array([0.0, 0.1]), 0.5, o)
    np.testing.assert_allclose(d[0], [0.5, 0.0, 0.0])  # straight on: the axle's travel
    R = np.array([[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])
    np.testing.assert_allclose(d[1], np.r_[0.5 * np.array([np.cos(0.05), np.sin(0.05)]) + R @ o[:2] - o[:2], 0.0],
                               atol=1e-12)


def test_camera_yaw_increments_refuses_a_nonholonomic_run_without_travel():
    frames = [np.zeros((16, 16), np.uint8)] * 3
    cfg = trailer_vo.VOConfig(method="nonholonomic")
    with pytest.raises(ValueError, match=r"needs travel \(2,\)"):
        trailer_vo.camera_yaw_increments(frames, K, np.eye(4), cfg)
    with pytest.raises(ValueError, match=r"T_body_cam \(4, 4\)"):
        trailer_vo.camera_yaw_increments(frames, K, np.eye(3), cfg, travel=np.ones(2))


def test_above_horizon_keeps_only_matches_above_the_principal_row():
    a, b = _views(0.02, forward=0.6)
    cfg = trailer_vo.VOConfig(method="usac_accurate", above_horizon_px=2.0)
    kept = trailer_vo._matches(a, b, cfg, K)
    assert kept is not None and np.all(kept[0][:, 1] < K[1, 2] - 2.0) and np.all(kept[1][:, 1] < K[1, 2] - 2.0)
    assert len(kept[0]) < len(trailer_vo._matches(a, b, trailer_vo.VOConfig(), K)[0])
    rv, _ = trailer_vo.relative_rotation(a, b, K, cfg)
    assert (R_TRAILER_BACK @ rv)[2] == pytest.approx(0.02, abs=2e-3)


def test_relative_rotation_fails_softly_without_matches():
    a, _ = _views(0.01, 0.5)
    rv, n = trailer_vo.relative_rotation(a, (a[0][:3], a[1][:3]), K)
    assert n == 0 and np.isnan(rv).all()


def test_trailer_yaw_increments_take_the_median_of_the_cameras_that_measured():
    per = np.array([[0.01, np.nan, 0.03, np.nan], [0.02, 0.5, 0.01, np.nan], [0.03, 0.1, np.nan, np.nan]])
    np.testing.assert_allclose(trailer_vo.trailer_yaw_increments(per), [0.02, 0.3, 0.02, np.nan])
    with pytest.raises(ValueError, match=r"\(C, T - 1\)"):
        trailer_vo.trailer_yaw_increments(np.zeros(3))


def test_keypoints_of_a_textured_image_and_bad_input():
    rng = np.random.default_rng(0)
    image = (rng.uniform(size=(128, 224)) * 255).astype(np.uint8)
    pts, desc = trailer_vo.keypoints(image)
    assert len(pts) > 50 and desc.shape == (len(pts), 128)
    assert pts[:, 0].max() < 224 and pts[:, 1].max() < 128  # in the original image's pixels
    with pytest.raises(ValueError, match="grayscale"):
        trailer_vo.keypoints(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="ratio"):
        trailer_vo.VOConfig(ratio=1.5).validate()


GEOM = hitch.HitchGeometry(hitch_in_tractor=jnp.array([0.3, 0.0, 1.2]), kingpin_in_trailer=jnp.array([12.3, 0.0, 1.2]),
                           T_tractor_front=jnp.eye(4), T_trailer_rear=jnp.eye(4), T_tractor_gnss=jnp.eye(4),
                           T_trailer_gnss=jnp.eye(4))


def _clip(beta0=0.3, T=24):
    v = jnp.linspace(4.0, 6.0, T)
    w = jnp.full(T, 0.12)
    beta = hitch.hitch_kinematics(v, w, GEOM, beta0=beta0)
    dyaw = 0.5 * (w[1:] + w[:-1]) * 0.1 - jnp.diff(beta)
    return v, w, dyaw, beta


def test_start_from_trailer_yaw_finds_the_start_online():
    v, w, dyaw, beta = _clip(0.3)
    est, start = hitch.start_from_trailer_yaw(v, w, dyaw, GEOM, prior_mean=0.0, prior_std=0.3, meas_std=0.002)
    assert float(start[0]) == pytest.approx(0.0, abs=1e-3)  # frame 0 knows only the prior
    assert float(start[-1]) == pytest.approx(0.3, abs=2e-3)
    np.testing.assert_allclose(est[5:], beta[5:], atol=5e-3)
    # Causal: what frame t outputs does not change when later measurements do.
    later = dyaw.at[12:].set(-0.05)
    est2, _ = hitch.start_from_trailer_yaw(v, w, later, GEOM, 0.0, 0.3, 0.002)
    np.testing.assert_array_equal(est2[:13], est[:13])


def test_start_fit_steps_are_the_batch_fit():
    """The streaming cue's steps (init, then one per frame) give the batch fit's numbers exactly."""
    v, w, dyaw, _ = _clip(0.3)
    dyaw = dyaw.at[4].set(jnp.nan)
    std = jnp.linspace(0.001, 0.003, dyaw.shape[0])
    est, start = hitch.start_from_trailer_yaw(v, w, dyaw, GEOM, 0.05, 0.3, std)
    state, beta = hitch.start_fit_init(0.05, 0.3)
    online, starts = [beta], [beta]
    step = jax.jit(hitch.start_fit_step)
    for t in range(1, v.shape[0]):
        state, beta, s = step(state, jnp.stack([v[t - 1], w[t - 1], v[t], w[t]]), dyaw[t - 1], std[t - 1], GEOM)
        online.append(beta)
        starts.append(s)
    np.testing.assert_array_equal(jnp.stack(online), est)
    np.testing.assert_array_equal(jnp.stack(starts), start)


def test_start_from_trailer_yaw_holds_the_prior_without_measurements():
    v, w, dyaw, _ = _clip(0.3)
    gaps = jnp.full_like(dyaw, jnp.nan)
    _, start = hitch.start_from_trailer_yaw(v, w, gaps, GEOM, prior_mean=0.1, prior_std=0.3, meas_std=0.002)
    np.testing.assert_allclose(start, 0.1, atol=1e-3)
    # A gross outlier costs linearly under the Huber loss: it moves the start far less than squares.
    bad = dyaw.at[3].set(0.2)
    _, s_huber = hitch.start_from_trailer_yaw(v, w, bad, GEOM, 0.0, 0.3, 0.002)
    _, s_square = hitch.start_from_trailer_yaw(v, w, bad, GEOM, 0.0, 0.3, 0.002, huber=1e6)
    assert abs(float(s_huber[-1]) - 0.3) < 0.5 * abs(float(s_square[-1]) - 0.3)
    with pytest.raises(ValueError, match=r"dyaw_trailer \(T - 1,\)"):
        hitch.start_from_trailer_yaw(v, w, dyaw[:-1], GEOM, 0.0, 0.3, 0.002)


def test_increment_noise_fit_recovers_a_floor_and_a_gain_on_the_cameras_range():
    """Oracle: residuals drawn with std sqrt(floor^2 + (gain x range)^2); the Huber likelihood's grid
    maximum lands next to the truth, and the per-frame std follows the cameras' disagreement."""
    from dcap_jax.baselines import runner

    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.0, 8e-3, 20000)
    floor, gain = 5e-4, 0.5
    res = rng.normal(size=ranges.size) * np.sqrt(floor**2 + (gain * ranges) ** 2)
    f, g = runner.fit_increment_noise(res, ranges)
    assert f == pytest.approx(floor, rel=0.15) and g == pytest.approx(gain, abs=0.1)
    per = np.array([[0.010, 0.010, np.nan], [0.011, 0.016, 0.012], [np.nan, 0.013, np.nan]])
    np.testing.assert_allclose(runner.camera_range(per), [0.001, 0.006, 0.0])
    fit = runner.TrailerVOFit(shrink=0.3, prior_std=0.1, meas_std=7e-4, spread_floor=f, spread_gain=g)
    std = runner.increment_std(per, fit)
    assert std[1] > std[0] > std[2] == pytest.approx(f)  # a lone camera gets the floor
    one = runner.TrailerVOFit(shrink=0.3, prior_std=0.1, meas_std=7e-4)
    np.testing.assert_allclose(runner.increment_std(per, one), 7e-4)
