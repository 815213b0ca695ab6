"""Encoder pretraining on dense simulator labels, and loading it into dCAP (dcap_jax/pretrain.py)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from articulated_sim.nuscenes import export, synthetic
from dcap_jax import configs, data
from dcap_jax import pretrain as pt
from dcap_jax import train as tr
from dcap_jax.models.geometry_heads import CameraPoseHead, output_size
from dcap_jax.stt4at import geometry as geo

IMAGE = (16, 32)
MODEL = {"image_size": list(IMAGE), "patch_size": 8, "iterations": 1}
# Colour jitter on: the jitter test's step is then the fixture's compiled one.
JITTER = pt.AugmentConfig(brightness=0.3, contrast=0.3, saturation=0.3)
PCFG = pt.PretrainConfig(model=MODEL, heads=pt.HeadsConfig(features=8, upsample=1, pose_hidden=16), batch_size=2,
                         num_steps=4, warmup_steps=1, log_every=2, grad_scales=2, augment=JITTER)


@pytest.fixture(scope="module")
def dense_export(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("dense"))
    synthetic.write_synthetic_dataset(root, num_scenes=3, num_frames=4, dense=True)
    return root


@pytest.fixture(scope="module")
def pretrained(dense_export, tmp_path_factory):
    run = tmp_path_factory.mktemp("pre") / "run"
    state, val = pt.pretrain(dataclasses.replace(PCFG, data_root=dense_export), run)
    return run, state, val


def test_dense_export_round_trips(dense_export):
    scene = data.split_scenes(dense_export, "train")[0]
    with np.load(f"{dense_export}/samples/{scene}/{export.DENSE_FILE}") as z:
        assert {k: z[k].dtype for k in z.files} == export.DENSE_FIELDS
        truth = synthetic.synthetic_dense(4, 32, 24)
        np.testing.assert_allclose(z["depth"], truth["depth"], rtol=1e-3)
        np.testing.assert_array_equal(z["seg"], truth["seg"])


def test_load_frames_reads_the_split_and_poses_in_cam_front(dense_export):
    cfg = PCFG.model_config()
    hw = output_size(cfg, PCFG.heads)
    frames = pt.load_frames(dense_export, "train", cfg.image_size, hw)
    n_train = len(data.make_source(dense_export, "train", IMAGE))
    assert frames["images"].shape == (n_train, 6) + IMAGE + (3,)
    assert frames["depth"].shape == frames["seg"].shape == (n_train, 6) + hw
    # Sky rows carry no depth; ground depth grows towards the horizon (row 0 of the ground is farthest).
    assert np.all(frames["depth"][:, :, 0] == 0) and np.all(frames["seg"][:, :, 0] == 0)
    assert np.all(np.diff(frames["depth"][:, :, 1:, 0], axis=-1) < 0)
    np.testing.assert_allclose(frames["T_front_cam"][:, 0], np.tile(np.eye(4), (n_train, 1, 1)), atol=1e-9)
    src = data.make_source(dense_export, "train", IMAGE)
    np.testing.assert_allclose(frames["T_front_cam"][:, 3], np.stack([src[i]["T_front_rear"][-1]
                                                                      for i in range(n_train)]), atol=1e-4)
    # The classes at the image's own resolution (what recolouring reads): same frames, finer grid.
    fine = pt.load_frames(dense_export, "train", cfg.image_size, hw, image_seg=True)["seg_image"]
    assert fine.shape == (n_train, 6) + IMAGE and fine.dtype == np.uint8
    assert np.all(fine[:, :, 0] == 0) and set(np.unique(frames["seg"])) <= set(np.unique(fine))


def test_pretraining_takes_the_mirror_rig_and_refuses_a_camera_count_mismatch(dense_export, tmp_path):
    cfg = PCFG.model_config()
    hw = output_size(cfg, PCFG.heads)
    six = {sp: pt.load_frames(dense_export, sp, cfg.image_size, hw) for sp in ("train", "val")}
    # Eight cameras: the paper's six plus two cab cameras (copies of the front-left / front-right ones).
    eight = {sp: {k: np.concatenate([v, v[:, 1:3]], axis=1) for k, v in f.items()} for sp, f in six.items()}
    mirror = dataclasses.replace(PCFG, model={**MODEL, "num_cams": 8}, num_steps=1)
    _, val = pt.pretrain(mirror, tmp_path / "mirror", eight["train"], eight["val"])
    assert pt.rig_cameras(8)[6:] == ("CAM_MIRROR_LEFT", "CAM_MIRROR_RIGHT")
    assert np.isfinite(val["CAM_MIRROR_LEFT_dT"]) and val["CAM_MIRROR_RIGHT_mean_pose_dT"] == pytest.approx(
        val["CAM_FRONT_RIGHT_mean_pose_dT"])
    with pytest.raises(ValueError, match="model.num_cams=6"):
        pt.pretrain(mirror, tmp_path / "bad", six["train"], six["val"])


def test_camera_bias_lets_the_head_tell_cameras_with_the_same_token_apart():
    tokens = jnp.tile(jax.random.normal(jax.random.PRNGKey(1), (1, 1, 8)), (2, 3, 1))  # three cameras, one token
    target = jnp.tile(jnp.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                                 [0.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0]])[None], (2, 1, 1))
    fits = {}
    for bias in (False, True):
        head = CameraPoseHead(16, camera_bias=bias)
        params = head.init(jax.random.PRNGKey(0), tokens)
        assert ("camera_bias" in params["params"]) == bias
        opt = optax.adam(3e-2)
        loss = lambda p: jnp.abs(head.apply(p, tokens)[..., :3] - target[..., :3]).mean()  # noqa: E731

        @jax.jit
        def fit(params):
            # 150 Adam steps in one compiled loop: op by op they cost seconds of dispatch.
            def step(_, carry):
                params, st = carry
                upd, st = opt.update(jax.grad(loss)(params), st)
                return optax.apply_updates(params, upd), st
            return jax.lax.fori_loop(0, 150, step, (params, opt.init(params)))[0]

        fits[bias] = float(loss(fit(params)))
    # Without the bias every camera gets one pose (the best is the median: error 1/3 m per axis-mean).
    assert fits[False] > 0.3 and fits[True] < 0.1


def test_export_without_dense_labels_is_named(tmp_path):
    root = str(tmp_path / "plain")
    synthetic.write_synthetic_dataset(root, num_scenes=2, num_frames=3)
    with pytest.raises(FileNotFoundError, match="--dense"):
        pt.load_frames(root, "train", IMAGE, (4, 8))


def test_max_seconds_stops_early_and_still_saves(dense_export, tmp_path):
    # The fixture's spec (max_seconds is no part of it), so the step compiled there is reused.
    cut = dataclasses.replace(PCFG, data_root=dense_export, max_seconds=1e-9)
    state, val = pt.pretrain(cut, tmp_path / "cut", val_frames={})
    assert val["train_steps"] == int(state.step) == 1 < cut.num_steps
    assert int(pt.restore(tmp_path / "cut").step) == 1
    with pytest.raises(ValueError, match="max_seconds"):
        dataclasses.replace(PCFG, max_seconds=-1.0).validate()


def test_pretraining_never_reads_val_or_test_for_training():
    with pytest.raises(ValueError, match="training split only"):
        dataclasses.replace(PCFG, split="val").validate()


def test_colour_jitter_changes_the_input_images_only_and_old_configs_load_without_it():
    jitter = PCFG.augment
    spec_on = pt.PretrainSpec.of(PCFG)
    spec_off = pt.PretrainSpec.of(dataclasses.replace(PCFG, augment=pt.AugmentConfig()))
    rng = np.random.default_rng(0)
    n, s, (h, w) = 2, 6, IMAGE
    hw = output_size(PCFG.model_config(), PCFG.heads)
    batch = {"images": jnp.asarray(rng.integers(0, 256, (n, s, h, w, 3), dtype=np.uint8)),
             "depth": jnp.asarray(rng.uniform(1, 30, (n, s) + hw).astype(np.float32)),
             "seg": jnp.asarray(rng.integers(0, 17, (n, s) + hw, dtype=np.int32)),
             "pose_enc": jnp.asarray(np.tile([0, 0, 0, 1.0, 0, 0, 0], (n, s, 1)).astype(np.float32))}
    plain = np.asarray(batch["images"]) / 255.0
    on = jax.jit(pt.create_state, static_argnums=(0, 1))(spec_on, 0)
    off = on.replace(spec=spec_off)
    np.testing.assert_allclose(np.asarray(pt.input_images(off, batch["images"])), plain, atol=1e-6)
    x = np.asarray(pt.input_images(on, batch["images"]))
    assert x.shape == plain.shape and x.min() >= 0.0 and x.max() <= 1.0
    # One draw per (frame, camera): every view changes, and differently.
    change = np.abs(x - plain).mean(axis=(2, 3, 4))
    assert change.min() > 1e-3 and np.unique(np.round(change, 6)).size == n * s
    # A new step draws anew; the same step of the same seed draws the same.
    np.testing.assert_array_equal(x, np.asarray(pt.input_images(on, batch["images"])))
    assert not np.allclose(x, np.asarray(pt.input_images(on.replace(step=on.step + 1), batch["images"])))
    # The loss is taken on the jittered images against the unchanged targets.
    net = pt.GeometryNet(spec_on.model, spec_on.heads)
    want = jax.jit(lambda p, im: pt.total_loss(net.apply(p, im), batch, spec_on)[1]["loss"])(on.params, x)
    # Compiled as pretrain() compiles it (the state donated, here a copy): one program with the fixture's.
    step = jax.jit(pt.pretrain_step, donate_argnums=0)
    assert float(step(jax.tree.map(jnp.copy, on), batch)[1]["loss"]) == pytest.approx(float(want), rel=1e-4)
    # Recolouring tints each class of each view by one gain; it needs the classes at image resolution.
    recol = on.replace(spec=dataclasses.replace(spec_off, recolour=0.5))
    with pytest.raises(ValueError, match="seg_image"):
        pt.input_images(recol, batch["images"])
    seg_image = np.repeat(np.arange(h)[:, None] * 3 // h, w, 1)[None, None].repeat(n, 0).repeat(s, 1)
    ratio = np.asarray(pt.input_images(recol, batch["images"], jnp.asarray(seg_image))) / np.maximum(plain, 1e-6)
    lit = (plain > 0.1) & (plain < 0.6)  # away from 0 and from clipping
    gains = []
    for c in range(3):
        g = ratio[0, 0, :, :, 0][(seg_image[0, 0] == c) & lit[0, 0, :, :, 0]]
        np.testing.assert_allclose(g, g[0], rtol=1e-4)
        gains.append(g[0])
    assert np.unique(np.round(gains, 4)).size == 3
    with pytest.raises(ValueError, match="recolour"):
        dataclasses.replace(PCFG, recolour=1.0).validate()
    # Crops and camera dropout would move pixels under fixed dense targets: refused.
    with pytest.raises(ValueError, match="colour jitter only"):
        dataclasses.replace(PCFG, augment=pt.AugmentConfig(crop=0.1)).validate()
    d = dataclasses.replace(PCFG, augment=jitter).to_dict()
    assert pt.PretrainConfig.from_dict(d).augment == jitter
    del d["augment"]  # a checkpoint written before the field existed
    assert not pt.PretrainConfig.from_dict(d).augment.active


def test_losses_follow_vggt():
    q = jnp.array([[[0.0, 0.0, 0.0, 0.1, 0.99, 0.0, 0.0]]])
    q = q.at[..., 3:].set(q[..., 3:] / jnp.linalg.norm(q[..., 3:]))
    target = q.at[..., :3].set(jnp.array([5.0, 0.0, 0.0]))
    flipped = q.at[..., 3:].multiply(-1.0)
    # Translation in units of pose_scale; q and -q are the same rotation.
    assert float(pt.camera_loss(q, target, 10.0)[1]["loss_T"]) == pytest.approx(0.5 / 3)
    assert float(pt.camera_loss(flipped, target, 10.0)[0]) == pytest.approx(float(pt.camera_loss(q, target, 10.0)[0]))
    gt = jnp.tile(jnp.linspace(1.0, 30.0, 8)[None, None, :, None], (1, 1, 1, 6))
    mask = jnp.ones((1, 8, 6))
    # A constant error has no gradient; a noisy one does.
    assert float(pt.gradient_loss(jnp.full((1, 8, 6), 0.3), mask, 3)) == 0.0
    assert float(pt.gradient_loss(jnp.asarray(np.random.default_rng(0).normal(size=(1, 8, 6))), mask, 3)) > 0.1
    spec = pt.PretrainSpec.of(PCFG)
    conf = jnp.full(gt.shape, 2.0)
    exact, aux = pt.depth_loss(gt / spec.pose_scale, conf, gt, spec)
    assert float(aux["loss_reg_depth"]) == 0.0 and float(exact) == pytest.approx(-0.2 * np.log(2.0))
    # Sky pixels (gt 0) are not scored.
    sky = gt.at[..., :2, :].set(0.0)
    assert float(pt.depth_loss(gt / spec.pose_scale, conf, sky, spec)[1]["loss_reg_depth"]) == 0.0


def test_pretraining_learns_and_writes_a_checkpoint(pretrained):
    run, state, val = pretrained
    assert int(state.step) == PCFG.num_steps
    restored = pt.restore(run)
    for a, b in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (run / "pretrain_metrics.json").is_file()
    assert 0.0 <= val["seg_miou"] <= 1.0 and np.isfinite(val["depth_abs_rel"])
    with pytest.raises(FileExistsError, match="new run folder"):
        pt.save(run, state, PCFG, val, [])


def test_pretrained_encoder_loads_frozen_and_fine_tuned(pretrained, dense_export, tmp_path):
    run, state, _ = pretrained
    enc = state.params["params"]["encoder"]
    cfg = configs.TrainConfig(name="pre", model={**MODEL, "pose_head": "free"}, batch_size=2, num_epochs=1,
                              log_every=1, keep_last=1, pretrained_encoder=str(run))
    src = data.SyntheticSource(4, 2, IMAGE, seed=0)
    for frozen in (True, False):
        c = dataclasses.replace(cfg, model={**cfg.model, "frozen_encoder": frozen})
        result = tr.train(c, tmp_path / f"frozen_{frozen}", train_source=src, progress=False)
        after = result.state.params["params"]["encoder"]
        same = [np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(enc),
                                                                               jax.tree.leaves(after))]
        assert all(same) if frozen else not all(same)
    # The predictions differ from a random encoder's: the weights were really swapped in.
    rand = tr.train(dataclasses.replace(cfg, pretrained_encoder=""), tmp_path / "random", train_source=src,
                    progress=False)
    assert not np.array_equal(np.asarray(jax.tree.leaves(rand.state.params["params"]["encoder"])[0]),
                              np.asarray(jax.tree.leaves(enc)[0]))


def test_missing_checkpoint_names_make_pretrain(tmp_path):
    cfg = configs.TrainConfig(model=MODEL, batch_size=2, num_epochs=1, pretrained_encoder=str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError, match="make pretrain"):
        tr.train(cfg, tmp_path / "run", train_source=data.SyntheticSource(4, 2, IMAGE), progress=False)
    assert not (tmp_path / "run" / "config.json").exists()


def test_mismatched_encoder_is_refused_with_both_shapes(pretrained, tmp_path):
    run, state, _ = pretrained
    width = state.spec.model.enc_width
    cfg = configs.TrainConfig(model={**MODEL, "enc_width": 2 * width}, batch_size=2, num_epochs=1,
                              pretrained_encoder=str(run))
    with pytest.raises(ValueError) as err:
        tr.train(cfg, tmp_path / "run", train_source=data.SyntheticSource(4, 2, IMAGE), progress=False)
    msg = str(err.value)
    assert f"checkpoint (2, 1, {width}), config (2, 1, {2 * width})" in msg
    assert f"enc_width={width}" in msg and f"enc_width={2 * width}" in msg
    assert not (tmp_path / "run" / "config.json").exists()


def test_mean_pose_is_a_rotation_and_averages_translation():
    rng = np.random.default_rng(0)
    R = np.asarray(geo.axis_angle_to_quat(jnp.asarray(rng.normal(0, 0.05, (10, 2, 3)))))
    T = np.tile(np.eye(4), (10, 2, 1, 1))
    T[..., :3, :3] = np.asarray(geo.quat_to_mat(jnp.asarray(R)))
    T[..., :3, 3] = rng.normal(size=(10, 2, 3))
    m = pt.mean_pose(T)
    np.testing.assert_allclose(m[:, :3, :3] @ np.swapaxes(m[:, :3, :3], -1, -2), np.tile(np.eye(3), (2, 1, 1)),
                               atol=1e-9)
    np.testing.assert_allclose(m[:, :3, 3], T[..., :3, 3].mean(0))
    assert np.all(np.linalg.det(m[:, :3, :3]) > 0)


def test_make_pretrain_script_writes_checkpoint_png_and_table(dense_export, tmp_path, capsys):
    from PIL import Image

    from experiments import pretrain as script
    from experiments import results_doc

    cfg_file = tmp_path / "tiny_pretrain.py"
    cfg_file.write_text(
        "from dcap_jax.pretrain import AugmentConfig, HeadsConfig, PretrainConfig\n"
        f"def get_config():\n    return PretrainConfig(name='t', model={MODEL!r}, data_root={dense_export!r}, "
        "heads=HeadsConfig(features=8, upsample=1, pose_hidden=16), batch_size=2, num_steps=4, warmup_steps=1, "
        f"grad_scales=2, augment=AugmentConfig(**{dataclasses.asdict(JITTER)!r}))\n")  # PCFG's step spec: the
    # script reuses the fixture's compiled step
    run, results = tmp_path / "run", tmp_path / "results.json"
    assert script.main(["--config", str(cfg_file), "--run-dir", str(run), "--record", str(results)]) == 0
    assert "depth abs-rel" in capsys.readouterr().out
    png = np.asarray(Image.open(run / "val_predictions.png"))
    assert png.shape[0] == 6 * (4 + 2) * 4 and png.std() > 0  # six camera rows of 4 x 8 maps, 4x enlarged
    table = results_doc.load(results)["tables"][0]
    assert table["split"] == "val" and [r["n"] for r in table["rows"]] == [len(data.make_source(dense_export, "val",
                                                                                                 IMAGE))] * 2
    # Scoring the saved checkpoint again gives the same figures.
    assert script.main(["--config", str(cfg_file), "--run-dir", str(run), "--score-only", "--record",
                        str(results)]) == 0
    assert results_doc.load(results)["tables"][0]["rows"] == table["rows"]


def test_make_pretrain_config_fits_the_default_config_encoder():
    from experiments import configs as experiment_configs
    from experiments.configs import pretrain as module

    cfg = experiment_configs.load("pretrain", pt.PretrainConfig)
    assert "Run" in module.__doc__ and "make pretrain" in module.__doc__ and "Expect" in module.__doc__
    default = experiment_configs.load("default").model_config()
    assert pt.encoder_shapes(cfg.model_config()) == pt.encoder_shapes(default)
    with pytest.raises(ValueError, match="not PretrainConfig"):
        experiment_configs.load("default", pt.PretrainConfig)


def test_gpu_pretrain_config_fits_the_gpu_configs_encoder():
    from experiments import configs as experiment_configs
    from experiments.configs import gpu_pretrain as module

    cfg = experiment_configs.load("gpu_pretrain", pt.PretrainConfig)
    assert "Run" in module.__doc__ and "experiments.pretrain" in module.__doc__ and "Expect" in module.__doc__
    assert cfg.model_config().image_size == (128, 224) and cfg.heads.camera_bias
    pretrained = experiment_configs.load("gpu_pretrained")
    assert pretrained.pretrained_encoder == "runs/gpu_pretrain" and pretrained.model_config().frozen_encoder
    assert pretrained.data.root == cfg.data_root and pretrained.data.generate_args == ("--dense",)
    for name in ("gpu_default", "gpu_pretrained"):
        assert pt.encoder_shapes(cfg.model_config()) == pt.encoder_shapes(experiment_configs.load(name).model_config())


def test_mirror_pretrain_config_fits_the_mirror_config_encoder():
    from experiments import configs as experiment_configs
    from experiments.configs import pretrain_mirror as module

    cfg = experiment_configs.load("pretrain_mirror", pt.PretrainConfig)
    assert "Run" in module.__doc__ and "Expect" in module.__doc__
    assert cfg.model_config().num_cams == 8 and cfg.heads.camera_bias and cfg.generate_args == ("--rig", "mirror")
    mirror = experiment_configs.load("mirror").model_config()
    assert pt.encoder_shapes(cfg.model_config()) == pt.encoder_shapes(mirror)


def test_mirror_cue_refuses_an_export_without_mirror_cameras(pretrained):
    from experiments import mirror_cue

    run, _, _ = pretrained
    with pytest.raises(ValueError, match="--rig mirror --dense"):
        mirror_cue.run(str(run), "val", (1.0,))
    # An ensemble member pretrained on another export is refused, naming both exports.
    with pytest.raises(ValueError, match="was pretrained on .*, not elsewhere"):
        mirror_cue.member_features(str(run), "elsewhere", {"val": np.zeros((1, 6, 8, 8, 3), np.uint8)}, (0, 1))
    # One pretrained at another image size is refused, naming both sizes.
    with pytest.raises(ValueError, match=r"reads \(.*\) images, the first encoder \(8, 8\)"):
        mirror_cue.member_features(str(run), mirror_cue.pretrained_root(str(run)),
                                   {"val": np.zeros((1, 6, 8, 8, 3), np.uint8)}, (0, 1))
