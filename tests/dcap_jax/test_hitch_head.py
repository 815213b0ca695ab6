"""The hitch-constrained pose head, the kinematic prior and the calibrator that carries it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcap_jax import losses
from dcap_jax.baselines import hitch
from dcap_jax.calibrator import DynamicCalibrator
from dcap_jax.models.dcap import DCAP, get_config
from dcap_jax.models.head import hitch_pose
from dcap_jax.stt4at import geometry as geo

DT = 0.1


def _geom() -> hitch.HitchGeometry:
    cam_front = geo.look_at_cv(jnp.array([5.5, 0.0, 2.8]), jnp.array([20.0, 0.0, 2.0]))
    cam_rear = geo.look_at_cv(jnp.array([-1.5, 0.2, 3.0]), jnp.array([-20.0, 0.0, 2.0]))
    return hitch.HitchGeometry(
        hitch_in_tractor=jnp.array([0.3, 0.0, 1.2]),
        kingpin_in_trailer=jnp.array([12.3, 0.0, 1.2]),
        T_tractor_front=cam_front,
        T_trailer_rear=cam_rear,
        T_tractor_gnss=jnp.eye(4),
        T_trailer_gnss=jnp.eye(4),
    )


def test_hitch_pose_obeys_the_lever_arms():
    geom = _geom()
    arms = hitch.lever_arms(geom)
    rpy = jax.random.uniform(jax.random.key(0), (64, 3), minval=-1.0, maxval=1.0) * jnp.array([0.05, 0.05, 1.2])
    enc = hitch_pose(rpy, jnp.broadcast_to(arms, (64, 2, 4, 4)))
    T = geo.encoding_to_pose(enc)
    np.testing.assert_allclose(T, hitch.front_rear_from_hitch(hitch.hitch_rotation(rpy), arms), atol=2e-5)
    # The pivot sits where the front lever arm puts it, at a fixed distance from CAM_BACK.
    pivot = arms[0, :3, 3]
    dist = jnp.linalg.norm(T[:, :3, 3] - pivot, axis=-1)
    np.testing.assert_allclose(dist, jnp.linalg.norm(arms[1, :3, 3]), rtol=1e-5)
    # inv(T_front_kingpin) T inv(T_kingpin_rear) is a pure rotation about the pivot.
    R_hitch = geo.se3_inverse(arms[0]) @ T @ geo.se3_inverse(arms[1])
    np.testing.assert_allclose(R_hitch[:, :3, 3], 0.0, atol=2e-5)
    # Zero roll and pitch: the same pose as the baselines' planar articulation model.
    planar = rpy.at[:, :2].set(0.0)
    np.testing.assert_allclose(geo.encoding_to_pose(hitch_pose(planar, jnp.broadcast_to(arms, (64, 2, 4, 4)))),
                               hitch.front_rear_from_articulation(-planar[:, 2], geom), atol=2e-5)


@pytest.fixture(scope="module")
def hitch_model():
    cfg = get_config("tiny", image_size=(32, 48), pose_head="hitch", kinematic_prior=True)
    h, w = cfg.image_size
    k1, k2, k3 = jax.random.split(jax.random.key(3), 3)
    b = 3
    images = jax.random.uniform(k1, (b, cfg.queue_len, cfg.num_cams, h, w, 3))
    ego = jax.random.normal(k2, (b, cfg.queue_len, 3)) * jnp.array([1.0, 0.05, 0.03])
    valid = jnp.ones((b, cfg.queue_len), bool)
    arms = jnp.broadcast_to(hitch.lever_arms(_geom()), (b, 2, 4, 4))
    kin = jnp.array([[0.0, 1.0], [0.3, 0.5], [-0.6, 0.1]])
    params = jax.jit(lambda k: DCAP(cfg).init(k, images, ego, valid, arms=arms, kin=kin))(k3)
    return cfg, params, (images, ego, valid), arms, kin


def test_model_output_obeys_the_hitch_and_gradient_flows(hitch_model):
    cfg, params, (images, ego, valid), arms, kin = hitch_model
    model = DCAP(cfg)
    T_target = hitch.front_rear_from_articulation(jnp.array([0.1, 0.2, -0.3]), _geom())

    def loss(p):
        pose = model.apply(p, images, ego, valid, arms=arms, kin=kin)["pose_enc"]
        return losses.pose_loss(pose, T_target)[0], pose

    (_, out), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    assert out.shape == (3, cfg.iterations, 7)
    T = geo.encoding_to_pose(out)
    rel = geo.se3_inverse(arms[:, None, 0]) @ T @ geo.se3_inverse(arms[:, None, 1])
    np.testing.assert_allclose(rel[..., :3, 3], 0.0, atol=5e-5)
    # The start is the prior: yaw of R_hitch near -beta_kin (the deltas start small).
    yaw = geo.mat_to_rpy(rel[:, 0, :3, :3])[:, 2]
    np.testing.assert_allclose(yaw, -kin[:, 0], atol=0.3)
    grads = grads["params"]
    for name in ("head", "trunk_0", "embed_pose", "empty_hitch"):
        g = jax.tree_util.tree_leaves(grads["refine"][name])
        assert sum(float(jnp.abs(x).sum()) for x in g) > 0, f"no gradient reaches refine/{name}"
    assert sum(float(jnp.abs(x).sum()) for x in jax.tree_util.tree_leaves(grads["cta"])) > 0


def test_model_rejects_missing_hitch_inputs(hitch_model):
    cfg, params, (images, ego, valid), arms, kin = hitch_model
    with pytest.raises(ValueError, match="arms"):
        DCAP(cfg).apply(params, images, ego, valid, kin=kin)
    with pytest.raises(ValueError, match="kin"):
        DCAP(cfg).apply(params, images, ego, valid, arms=arms)


def test_cold_start_prior_gives_a_frame_without_history_the_straight_truck(hitch_model):
    import dataclasses

    cfg, params, (_, ego, _), arms, kin = hitch_model
    # Sample 0 is a clip's first frame (no history), 1 has one earlier frame, 2 a full queue. The
    # rule sits after CTA and the refinement, so the decoder alone (on random rear tokens) shows it.
    valid = jnp.array([[False, False, True], [False, True, True], [True, True, True]])
    k1, k2 = jax.random.split(jax.random.key(5))
    rear = jax.random.normal(k1, (3, cfg.queue_len, cfg.token_dim))
    context = jax.random.normal(k2, (3, cfg.num_cams, cfg.token_dim))

    cold_cfg = dataclasses.replace(cfg, cold_start="prior")

    @jax.jit
    def both(p):  # one program for the two rules
        return [DCAP(c).apply(p, rear, ego, valid, context, arms=arms, kin=kin, method=DCAP.decode)["pose_enc"]
                for c in (cfg, cold_cfg)]

    net, cold = both(params)
    straight = geo.encoding_to_pose(hitch_pose(jnp.zeros((1, 3)), arms[:1]))[0]
    np.testing.assert_allclose(geo.encoding_to_pose(cold[0]), np.broadcast_to(straight, (cfg.iterations, 4, 4)),
                               atol=1e-5)
    assert not np.allclose(geo.encoding_to_pose(net[0]), geo.encoding_to_pose(cold[0]), atol=1e-3)
    np.testing.assert_array_equal(cold[1:], net[1:])
    for bad, match in ((dict(cold_start="prior", pose_head="free", kinematic_prior=False), "lever arms"),
                       (dict(cold_start="prior", queue_len=1), "queue_len"), (dict(cold_start="warm"), "cold_start")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(cfg, **bad).validate()


def _drive(T=120):
    """A tractor at 5 m/s through a lane change and a turn; truth from a fine integration."""
    geom = _geom()
    M, L2 = float(geom.hitch_offset), float(geom.trailer_wheelbase)
    t = np.arange(T) * DT
    speed = np.full((T,), 5.0)
    yaw_rate = 0.2 * np.sin(2 * np.pi * t / 8.0) + 0.3 / (1 + np.exp(-2.0 * (t - 7.0)))
    fine, beta, betas, poses = 20, 0.15, [], []
    x = y = yaw = 0.0
    for k in range(T):
        betas.append(beta)
        poses.append((x, y, yaw))
        for j in range(fine):
            a = j / fine
            w = (1 - a) * yaw_rate[k] + a * yaw_rate[min(k + 1, T - 1)]
            v, h = speed[k], DT / fine
            beta += h * (w - (v * np.sin(beta) - M * w * np.cos(beta)) / L2)
            x, y, yaw = x + h * v * np.cos(yaw), y + h * v * np.sin(yaw), yaw + h * w
    px, py, pyaw = (jnp.asarray(v, jnp.float32) for v in zip(*poses))
    T_world = geo.planar_pose(px, py, pyaw)
    ego = jnp.concatenate([jnp.zeros((1, 3)), geo.ego_motion(T_world[:-1], T_world[1:])])
    return (geom, jnp.asarray(speed, jnp.float32), jnp.asarray(yaw_rate, jnp.float32), ego,
            jnp.asarray(betas, jnp.float32))


def test_kinematic_prior_online_equals_batch_and_matches_the_baseline():
    geom, speed, yaw_rate, ego, beta_true = _drive()
    M, L2 = geom.hitch_offset, geom.trailer_wheelbase
    batch = hitch.kinematic_prior(ego, M, L2, beta0=beta_true[0])
    kin, online = jnp.array([beta_true[0], 1.0]), [jnp.array([beta_true[0], 1.0])]
    step = jax.jit(hitch.kinematic_prior_step)
    for t in range(1, ego.shape[0]):
        kin = step(kin, ego[t], M, L2)
        online.append(kin)
    np.testing.assert_allclose(jnp.stack(online), batch, atol=1e-6)
    baseline = hitch.hitch_kinematics(speed, yaw_rate, geom, DT, beta0=beta_true[0])
    np.testing.assert_allclose(batch[:, 0], baseline, atol=3e-3)
    np.testing.assert_allclose(batch[:, 0], beta_true, atol=3e-3)
    # The sensitivity is d beta_t / d beta_0, and the start is forgotten as the truck drives.
    eps = 1e-2
    bumped = hitch.kinematic_prior(ego, M, L2, beta0=beta_true[0] + eps)[:, 0]
    np.testing.assert_allclose((bumped - batch[:, 0]) / eps, batch[:, 1], atol=2e-2)
    assert float(batch[-1, 1]) < 0.05 and float(batch[0, 1]) == 1.0


def test_calibrator_carries_the_prior_like_the_batch(hitch_model):
    cfg, params, _, _, _ = hitch_model
    geom, _, _, ego_seq, _ = _drive(T=6)
    h, w = cfg.image_size
    seq_images = jax.random.uniform(jax.random.key(5), (6, cfg.num_cams, h, w, 3))
    kin_seq = hitch.kinematic_prior(ego_seq, geom.hitch_offset, geom.trailer_wheelbase)
    idx = np.arange(6)[:, None] + np.arange(-cfg.queue_len + 1, 1)[None]
    valid = jnp.asarray(idx >= 0)
    idx = np.clip(idx, 0, None)
    # The batch contract of the loader: motions of padded slots and of a clip's first frame are zero.
    ego_win = jnp.where((valid & jnp.roll(valid, 1, axis=1).at[:, 0].set(False))[..., None], ego_seq[idx], 0.0)
    arms = jnp.broadcast_to(hitch.lever_arms(geom), (6, 2, 4, 4))
    apply = jax.jit(DCAP(cfg).apply)
    batched = apply(params, seq_images[idx], ego_win, valid, arms=arms, kin=kin_seq)["pose_enc"]
    calib = DynamicCalibrator(cfg, params, geom)
    for t in range(6):
        calib.step(np.asarray(seq_images[t]), np.asarray(ego_seq[t]))
        np.testing.assert_allclose(calib.last_pose_enc, batched[t], atol=5e-5)
    with pytest.raises(ValueError, match="HitchGeometry"):
        DynamicCalibrator(cfg, params)

    # With the trailer cameras' cue the network sees the cue's articulation and the sensitivity of
    # the prior from zero, as the loader gives a data.kinematic_start="trailer_vo" run.
    class Cue:  # stands in for trailer_vo.TrailerYawCue: the calibrator's side of its contract
        needs_images = True

        def __init__(self):
            self.seen, self.resets = [], 0

        def reset(self):
            self.seen, self.resets = [], self.resets + 1

        def step(self, images, speed, yaw_rate):
            self.seen.append((len(images), speed, yaw_rate))
            return 0.05 * len(self.seen)

    cue_beta = 0.05 * np.arange(1, 7)
    batched_cue = apply(params, seq_images[idx], ego_win, valid, arms=arms,
                        kin=kin_seq.at[:, 0].set(cue_beta))["pose_enc"]
    assert float(jnp.abs(batched_cue - batched).max()) > 1e-3  # the prior's articulation matters
    cue = Cue()
    calib = DynamicCalibrator(cfg, params, geom, trailer_cue=cue)
    gray = [np.zeros((8, 8), np.uint8)] * 3
    for t in range(6):
        calib.step(np.asarray(seq_images[t]), np.asarray(ego_seq[t]), trailer_images_t=gray, odometry_t=(5.0, 0.1 * t))
        np.testing.assert_allclose(calib.last_pose_enc, batched_cue[t], atol=5e-5)
    assert cue.seen[-1] == (3, 5.0, pytest.approx(0.5))
    calib.reset()
    assert cue.resets == 2 and cue.seen == []  # a new stream restarts the cue's start fit too
    with pytest.raises(ValueError, match="trailer_images_t"):
        calib.step(np.asarray(seq_images[0]), np.asarray(ego_seq[0]))
    no_prior = dataclasses.replace(cfg, kinematic_prior=False)
    with pytest.raises(ValueError, match="kinematic_prior=False"):
        DynamicCalibrator(no_prior, params, geom, trailer_cue=cue)

    # The odometry's own cue (a data.kinematic_start="lead_in" run): no trailer images, the
    # articulation of the hitch model over the lead-in fed before the first frame and each frame's.
    odo = hitch.OdometryCue(geom, shrink=0.5)
    calib = DynamicCalibrator(cfg, params, geom, trailer_cue=odo)
    lead_v, lead_w = np.full(20, 5.0), np.where(np.arange(20) < 10, 0.2, 0.0)
    for v, w in zip(lead_v, lead_w):
        odo.feed(v, w)
    speeds, rates = np.full(6, 5.0), 0.1 * np.arange(6)
    beta = np.asarray(hitch.hitch_kinematics(jnp.asarray(np.r_[lead_v, speeds], jnp.float32),
                                             jnp.asarray(np.r_[lead_w, rates], jnp.float32), geom, dt=0.1,
                                             beta0=hitch.steady_state_start(jnp.float32(5.0), jnp.float32(0.2), geom,
                                                                            0.5)))[20:]
    batched_odo = apply(params, seq_images[idx], ego_win, valid, arms=arms, kin=kin_seq.at[:, 0].set(beta))["pose_enc"]
    for t in range(6):
        calib.step(np.asarray(seq_images[t]), np.asarray(ego_seq[t]), odometry_t=(speeds[t], rates[t]))
        np.testing.assert_allclose(calib.last_pose_enc, batched_odo[t], atol=5e-5)
    with pytest.raises(ValueError, match="odometry_t"):
        calib.step(np.asarray(seq_images[0]), np.asarray(ego_seq[0]))
    with pytest.raises(ValueError, match="finite"):
        odo.feed(float("nan"), 0.0)

    # The inference rule straight_prior: the first two frames (cue 0.05 and 0.10 rad) are within
    # 0.12 rad of straight and get the prior's own pose; the later ones stay the network's.
    near_cfg = dataclasses.replace(cfg, straight_prior=0.12)
    calib = DynamicCalibrator(near_cfg, params, geom, trailer_cue=Cue())
    for t in range(6):
        calib.step(np.asarray(seq_images[t]), np.asarray(ego_seq[t]), trailer_images_t=gray, odometry_t=(5.0, 0.1 * t))
        if t < 2:
            prior = hitch_pose(jnp.array([[0.0, 0.0, -cue_beta[t]]], jnp.float32), arms[:1])[0]
            np.testing.assert_allclose(calib.last_pose_enc, np.broadcast_to(prior, batched_cue[t].shape), atol=1e-6)
        else:
            np.testing.assert_allclose(calib.last_pose_enc, batched_cue[t], atol=5e-5)


def test_prediction_applies_the_straight_prior_rule(hitch_model):
    """The batch prediction (experiments.eval, per-epoch validation) takes the rule: the sample at
    zero articulation gets the straight truck, the bent ones stay the network's."""
    from dcap_jax import train as tr

    cfg, params, (images, ego, valid), arms, kin = hitch_model
    batch = {"images": images, "ego_motion": ego, "history_valid": valid, "arms": arms, "kin": kin}
    off = tr.predict_step(params, batch, cfg)["T_pred"]
    on = tr.predict_step(params, batch, dataclasses.replace(cfg, straight_prior=0.1))["T_pred"]
    straight = geo.encoding_to_pose(hitch_pose(jnp.zeros((1, 3)), arms[:1])[0])
    np.testing.assert_allclose(on[0], straight, atol=1e-6)
    assert float(jnp.abs(off[0] - straight).max()) > 1e-4  # the network's own pose differs there
    np.testing.assert_array_equal(on[1:], off[1:])


def test_straight_prior_rule_takes_the_prior_near_straight_only():
    from dcap_jax.models.dcap import apply_inference_rules

    cfg = get_config("tiny", pose_head="hitch", kinematic_prior=True, straight_prior=0.05)
    arms = jnp.broadcast_to(hitch.lever_arms(_geom()), (3, 2, 4, 4))
    kin = jnp.array([[0.01, 1.0], [-0.04, 0.5], [0.3, 0.1]], jnp.float32)
    net = jax.random.normal(jax.random.key(0), (3, 2, 7))
    out = apply_inference_rules(cfg, net, kin, arms)
    prior = hitch_pose(jnp.stack([jnp.zeros(3), jnp.zeros(3), -kin[:, 0]], -1), arms)
    for i in (0, 1):  # every refinement iteration of a near-straight sample
        np.testing.assert_array_equal(out[i], np.broadcast_to(prior[i], (2, 7)))
    np.testing.assert_array_equal(out[2], net[2])
    # The prior's pose is the straight truck's at zero articulation and bends with it.
    T0 = geo.encoding_to_pose(hitch_pose(jnp.zeros((1, 3)), arms[:1])[0])
    np.testing.assert_allclose(T0, hitch.front_rear_from_articulation(jnp.zeros(()), _geom()), atol=1e-5)
    off = dataclasses.replace(cfg, straight_prior=0.0)
    np.testing.assert_array_equal(apply_inference_rules(off, net, kin, arms), net)
    with pytest.raises(ValueError, match="straight_prior must be >= 0"):
        get_config("tiny", kinematic_prior=True, straight_prior=-0.1).validate()
    with pytest.raises(ValueError, match="needs kinematic_prior=True"):
        get_config("tiny", straight_prior=0.1).validate()



def test_prior_yaw_rule_keeps_the_networks_pitch_and_roll():
    from dcap_jax.models.dcap import apply_inference_rules

    cfg = get_config("tiny", pose_head="hitch", kinematic_prior=True, prior_yaw=True)
    arms = jnp.broadcast_to(hitch.lever_arms(_geom()), (2, 2, 4, 4))
    rpy = jnp.array([[[0.01, 0.03, 0.4], [-0.02, 0.01, -0.2]], [[0.0, -0.04, 0.1], [0.005, 0.02, 0.6]]], jnp.float32)
    net = hitch_pose(rpy, jnp.broadcast_to(arms[:, None], (2, 2, 2, 4, 4)))  # (B, I, 7)
    kin = jnp.array([[0.25, 1.0], [-0.1, 0.5]], jnp.float32)
    out = apply_inference_rules(cfg, net, kin, arms)
    want = hitch_pose(rpy.at[..., 2].set(-kin[:, :1]), jnp.broadcast_to(arms[:, None], (2, 2, 2, 4, 4)))
    for b in range(2):
        for i in range(2):
            np.testing.assert_allclose(geo.encoding_to_pose(out[b, i]), geo.encoding_to_pose(want[b, i]), atol=1e-5)
    # With the network's own yaw equal to the prior's, nothing changes.
    same = hitch_pose(rpy.at[..., 2].set(-kin[:, :1]), jnp.broadcast_to(arms[:, None], (2, 2, 2, 4, 4)))
    np.testing.assert_allclose(geo.encoding_to_pose(apply_inference_rules(cfg, same, kin, arms)),
                               geo.encoding_to_pose(same), atol=1e-5)
    with pytest.raises(ValueError, match="prior_yaw .* needs kinematic_prior=True"):
        get_config("tiny", prior_yaw=True).validate()
