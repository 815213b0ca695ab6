"""dCAP's uncertainty head (issue 15): the Laplace NLL, the 6-D pose error, the head, the coverage
of its regions and the calibration table's record."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcap_jax import configs, data, losses, metrics
from dcap_jax import train as tr
from dcap_jax.baselines import fusion
from dcap_jax.models import dcap
from dcap_jax.models.head import LOG_SCALE_INIT
from dcap_jax.state import StepSpec
from dcap_jax.stt4at import geometry as geo
from experiments import results_doc
from experiments.pose_table import _MaskedSource


def _random_poses(rng, n, angle=0.3):
    q = geo.axis_angle_to_quat(jnp.asarray(rng.normal(size=(n, 3)) * angle))
    # A rear camera looks backwards: rotations near 180 degrees, where w crosses zero.
    q = geo.quat_mul(q, jnp.asarray([0.0, 0.0, 1.0, 0.0]))
    return np.asarray(geo.se3_from_quat(q, jnp.asarray(rng.normal(size=(n, 3)) * 5.0)), np.float64)


def test_laplace_nll_is_minimal_at_the_mean_absolute_error():
    err = jnp.asarray(np.random.default_rng(0).laplace(scale=0.3, size=200))
    mae = float(jnp.mean(jnp.abs(err)))
    grad = jax.grad(lambda log_b: losses.laplace_nll(err, log_b).mean())
    assert abs(float(grad(jnp.log(mae)))) < 1e-5
    assert float(grad(jnp.log(2 * mae))) > 0.3 and float(grad(jnp.log(0.5 * mae))) < -0.3
    # Gradient descent on log b lands on the mean absolute error.
    log_b = jnp.array(0.0)
    for _ in range(300):
        log_b = log_b - 0.1 * grad(log_b)
    np.testing.assert_allclose(float(jnp.exp(log_b)), mae, rtol=1e-3)


def test_pose_error6_is_the_fusion_measurement_residual():
    rng = np.random.default_rng(1)
    T_gt = _random_poses(rng, 16)
    dR = np.asarray(geo.quat_to_mat(geo.axis_angle_to_quat(jnp.asarray(rng.normal(size=(16, 3)) * 0.05))))
    T_pred = T_gt.copy()
    T_pred[:, :3, :3] = T_gt[:, :3, :3] @ dR
    T_pred[:, :3, 3] += rng.normal(size=(16, 3)) * 0.2
    enc_pred = np.array(geo.pose_to_encoding(jnp.asarray(T_pred, jnp.float32)))
    enc_gt = np.asarray(geo.pose_to_encoding(jnp.asarray(T_gt, jnp.float32)))
    enc_pred[::2, 3:] *= -1.0  # the sign of a quaternion must not matter
    e_loss = np.asarray(losses.pose_error6(jnp.asarray(enc_pred), jnp.asarray(enc_gt)))
    e_fusion = np.asarray(jax.vmap(fusion.pose_residual)(jnp.asarray(T_pred, jnp.float32),
                                                         jnp.asarray(T_gt, jnp.float32)))
    e_host = metrics.pose_error6(T_pred, T_gt)
    np.testing.assert_allclose(e_loss, e_host, atol=2e-4)
    np.testing.assert_allclose(e_fusion, e_host, atol=2e-4)
    assert np.abs(e_host[:, 3:]).max() > 0.02  # the rotations really differ


def test_pose_loss_nll_term_and_detached_pose_gradient():
    rng = np.random.default_rng(2)
    T_gt = jnp.asarray(_random_poses(rng, 4), jnp.float32)
    enc = geo.pose_to_encoding(T_gt)[:, None] + jnp.asarray(rng.normal(size=(4, 2, 7)) * 0.05, jnp.float32)
    log_b = jnp.full((4, 6), -2.0)
    l1, _ = losses.pose_loss(enc, T_gt)
    both, aux = losses.pose_loss(enc, T_gt, log_scale=log_b, w_nll=0.5)
    assert float(aux["loss_nll"]) > -2.0
    np.testing.assert_allclose(float(both), float(l1) + 0.5 * float(aux["loss_nll"]), rtol=1e-6)
    g_l1 = jax.jit(jax.grad(lambda e: losses.pose_loss(e, T_gt)[0]))(enc)
    g_det = jax.jit(jax.grad(lambda e: losses.pose_loss(e, T_gt, log_scale=log_b, w_nll=0.5,
                                                        nll_pose_grad=False)[0]))(enc)
    g_full = jax.jit(jax.grad(lambda e: losses.pose_loss(e, T_gt, log_scale=log_b, w_nll=0.5)[0]))(enc)
    np.testing.assert_allclose(np.asarray(g_det), np.asarray(g_l1), atol=1e-7)
    assert np.abs(np.asarray(g_full - g_l1)).max() > 1e-3
    with pytest.raises(ValueError, match="log_scale"):
        losses.pose_loss(enc, T_gt, w_nll=1.0)


def test_flag_off_leaves_parameters_and_outputs_unchanged_and_the_readout_leaves_pose_gradients():
    base = dcap.get_config("tiny", image_size=(16, 32), iterations=1, pose_head="hitch", kinematic_prior=True)
    cfg = dataclasses.replace(base, uncertainty=True)
    images, ego, valid, _ = dcap.example_inputs(base, batch=3)
    extra = dcap.example_hitch_inputs(base, batch=3)
    key = jax.random.PRNGKey(0)
    # Jitted: op-by-op dispatch of the model (and of three gradients) is what would make this slow.
    p_off = jax.jit(dcap.DCAP(base).init)(key, images, ego, valid, **extra)
    p_on = jax.jit(dcap.DCAP(cfg).init)(key, images, ego, valid, **extra)

    def strip(tree):
        refine = dict(tree["params"]["refine"])
        refine.pop("scale_head")
        return {"params": {**tree["params"], "refine": refine}}

    assert "scale_head" in p_on["params"]["refine"] and "scale_head" not in p_off["params"]["refine"]
    assert jax.tree.structure(strip(p_on)) == jax.tree.structure(p_off)
    for a, b in zip(jax.tree.leaves(strip(p_on)), jax.tree.leaves(p_off)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rng = np.random.default_rng(4)
    T_gt = jnp.asarray(_random_poses(rng, 3, angle=0.05), jnp.float32)
    spec = configs.LossConfig(w_nll=1.0)

    def grads(model_cfg, params, loss_cfg):
        """The loss's gradient and the model's outputs (one compiled program per model and loss)."""
        def f(p):
            out = dcap.DCAP(model_cfg).apply(p, images, ego, valid, **extra)
            return tr._pose_loss(out, T_gt, loss_cfg, model_cfg)[0], out
        return jax.jit(jax.grad(f, has_aux=True))(params)

    g_off, out_off = grads(base, p_off, configs.LossConfig())
    g_read, out_on = grads(cfg, p_on, spec)
    assert set(out_off) == {"pose_enc"} and set(out_on) == {"pose_enc", "log_scale"}
    # Equal up to float32 rounding: the two are separate XLA programs (bit-equal at XLA's default
    # optimization level, a few ulps apart at the suite's level 0).
    np.testing.assert_allclose(np.asarray(out_on["pose_enc"]), np.asarray(out_off["pose_enc"]), rtol=1e-6, atol=1e-7)
    assert out_on["log_scale"].shape == (3, 6) and out_on["log_scale"].dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out_on["log_scale"]), np.broadcast_to(LOG_SCALE_INIT, (3, 6)), atol=1e-6)

    # The read-out (uncertainty_joint=False): the NLL moves the scale head only, so every other
    # gradient is that of the L1 loss without the head; joint: the NLL reaches the pose network.
    assert np.abs(np.asarray(g_read["params"]["refine"]["scale_head"]["fc2"]["kernel"])).max() > 0
    for a, b in zip(jax.tree.leaves(strip(g_read)), jax.tree.leaves(g_off)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    g_joint, _ = grads(dataclasses.replace(cfg, uncertainty_joint=True), p_on, spec)
    diff = max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
               for a, b in zip(jax.tree.leaves(strip(g_joint)), jax.tree.leaves(g_off)))
    assert diff > 1e-4


def test_train_step_fits_the_scales():
    model = dcap.get_config("tiny", image_size=(16, 32), iterations=1, uncertainty=True)
    spec = StepSpec(model=model, optim=configs.OptimConfig(learning_rate=3e-2), loss=configs.LossConfig(w_nll=1.0),
                    total_steps=0)
    hash(spec)  # the jit's static part
    src = data.SyntheticSource(8, 4, (16, 32), seed=0, shuffle=False)
    batch = next(iter(src.epoch(0)))
    state = tr.init_state_jit(spec, {k: v[:1] for k, v in batch.items()}, 0)
    key = jax.random.PRNGKey(1)
    first = None
    for i in range(8):
        state, m = tr.train_step_jit(state, batch, jax.random.fold_in(key, i))
        first = first if first is not None else float(m["loss_nll"])
    assert np.isfinite(float(m["loss"])) and float(m["loss_nll"]) < first - 0.1
    # Jitted: op by op the model's forward costs more than its compile.
    pred = jax.jit(tr.predict_step, static_argnames="model_cfg")(state.params, batch, model_cfg=model)
    assert pred["T_pred"].shape == (4, 4, 4) and pred["log_scale"].shape == (4, 6)


def test_uncertainty_flag_and_nll_weight_go_together():
    cfg = configs.TrainConfig(model={"uncertainty": True})
    with pytest.raises(ValueError, match="w_nll"):
        cfg.validate()
    with pytest.raises(ValueError, match="uncertainty"):
        configs.TrainConfig(loss=configs.LossConfig(w_nll=1.0)).validate()
    configs.TrainConfig(model={"uncertainty": True}, loss=configs.LossConfig(w_nll=1.0)).validate()


def test_laplace_regions_cover_their_nominal_share():
    rng = np.random.default_rng(3)
    scale = rng.uniform(0.01, 0.5, (1500, 6))
    err = rng.laplace(size=scale.shape) * scale
    cov = metrics.laplace_coverage(err, scale)
    for name, v in cov.items():  # binomial std over 1500 frames: 0.012 at 68 %, 0.006 at 95 %
        assert abs(v["in68"] - 0.68) < 0.04 and abs(v["in95"] - 0.95) < 0.02, (name, v)
    narrow = metrics.laplace_coverage(err, 0.5 * scale)
    assert narrow["tx"]["in68"] < 0.5 and narrow["t_norm"]["in95"] < 0.85
    np.testing.assert_allclose(metrics.fit_temperature(err, 0.5 * scale), 2.0, rtol=0.05)
    np.testing.assert_allclose(np.asarray(fusion.laplace_variance(np.log(scale[:3]), 2.0)), 8 * scale[:3] ** 2,
                               rtol=1e-5)


def test_level_temperatures_cover_heavy_tails_on_new_frames():
    """Errors with heavier tails than the predicted Laplace (Student-t, 2.2 dof): one temperature
    (the Laplace fit) cannot hold both levels (68 % over-covered by 8 points, 95 % still short); a
    factor per region and level fitted on one half of the frames holds nominal on the other half
    at both."""
    rng = np.random.default_rng(4)
    scale = rng.uniform(0.01, 0.5, (3000, 6))
    err = rng.standard_t(2.2, size=scale.shape) * scale
    fit, new = slice(0, 1500), slice(1500, None)
    tau = metrics.fit_temperature(err[fit], scale[fit])
    one = metrics.laplace_coverage(err[new], tau * scale[new])
    assert one["t_norm"]["in68"] > 0.73 and one["t_norm"]["in95"] < 0.95, one["t_norm"]
    temps = metrics.level_temperatures(err[fit], scale[fit])
    assert temps["t_norm"][0.95] > temps["t_norm"][0.68]
    per_level = metrics.laplace_coverage(err[new], scale[new], temperatures=temps)
    for name, v in per_level.items():  # binomial std over 1500 frames: 0.012 at 68 %, 0.006 at 95 %
        assert abs(v["in68"] - 0.68) < 0.04 and abs(v["in95"] - 0.95) < 0.02, (name, v)
    with pytest.raises(ValueError, match="N > 0"):
        metrics.level_temperatures(err[:0], scale[:0])


def test_masked_source_blacks_out_the_failed_camera():
    src = data.SyntheticSource(4, 2, (16, 32), seed=0, shuffle=False)
    ok = np.ones(6, bool)
    ok[3] = False
    masked = _MaskedSource(src, lambda scene, frame: ok)
    batch = next(iter(masked.epoch(0)))
    assert batch["camera_mask"].shape == (2, 6) and not batch["camera_mask"][:, 3].any()
    assert not batch["images"][:, :, 3].any() and batch["images"][:, :, 0].any()


def test_calibration_table_record_renders_and_rejects_bad_shares(tmp_path):
    rows = [{"method": "raw", "scenario": "clean", "component": "tx", "in68": 0.7, "in95": 0.96, "mean_scale": 0.1}]
    table = results_doc.make_calibration_table("calib", "Calibration", rows, split="test", data="d", command="c",
                                               date="2026-12-16", temperature=1.2)
    path = tmp_path / "results.json"
    results_doc.record_calibration(path, table)
    text = results_doc.update_markdown("<!-- results:calib -->\nold\n<!-- /results:calib -->", results_doc.load(path))
    assert "| raw | clean | tx | 0.700 | 0.960 | 0.1000 |" in text
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        results_doc.make_calibration_table("calib", "C", [dict(rows[0], in95=1.5)], split="test", data="d",
                                           command="c", date="2026-12-16", temperature=1.0)


def test_calibration_table_reports_its_per_level_factors():
    from experiments import calibration_table

    rng = np.random.default_rng(5)
    scale = rng.uniform(0.01, 0.5, (400, 6))
    err = rng.standard_t(2.2, size=scale.shape) * scale
    temps = metrics.level_temperatures(err, scale, calibration_table.LEVELS)
    rows = calibration_table.coverage_rows(metrics.laplace_coverage(err, scale, calibration_table.LEVELS, temps),
                                           "per level (val quantiles)")
    result = {"run": "r", "temperature": 1.3, "val_frames": 400, "scenarios": {"clean": {"rows": rows}},
              "level_temperatures": {n: {str(p): t for p, t in v.items()} for n, v in temps.items()}}
    text = calibration_table.markdown(result)
    assert f"t_norm {temps['t_norm'][0.68]:.2f} / {temps['t_norm'][0.95]:.2f}" in text
    assert "| per level (val quantiles) | clean | t_norm |" in text
    record = calibration_table.calibration_record(result, "calib", "test", "d", "c", "2026-12-25")
    assert any("split conformal" in n for n in record["notes"])
