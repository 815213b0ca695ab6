"""The training loop on synthetic batches: updates, frozen encoder, exact resume, NaN stop, data parallel."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from dcap_jax import checkpoint, configs, data
from dcap_jax import train as tr

IMAGE = (16, 32)
# One model/optimizer spec for every test: they then share one compiled step. One refinement
# iteration keeps the compile short; the loop does not depend on the model's depth.
CFG = configs.TrainConfig(
    name="test",
    model={"image_size": list(IMAGE), "iterations": 1},
    optim=configs.OptimConfig(learning_rate=3e-3),
    batch_size=4,
    num_epochs=2,
    log_every=2,
    ckpt_every_steps=2,
    keep_last=3,
)


def _sources():
    return data.SyntheticSource(12, 4, IMAGE, seed=0), data.SyntheticSource(6, 3, IMAGE, seed=1, shuffle=False)


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "straight"
    train_src, val_src = _sources()
    losses = []
    result = tr.train(CFG, run_dir, train_source=train_src, val_source=val_src, progress=False,
                      on_step=lambda step, m: losses.append(m["loss"]))
    return result, losses


def test_run_trains_logs_and_checkpoints(uninterrupted):
    result, losses = uninterrupted
    assert int(result.state.step) == 6 and result.resumed_from is None
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    run = result.run_dir
    records = [json.loads(line) for line in (run / tr.METRICS_FILE).read_text().splitlines()]
    train_steps = [r["step"] for r in records if r.get("split") == "train"]
    val = [r for r in records if r.get("split") == "val"]
    assert train_steps == [2, 4, 6]
    assert [r["step"] for r in val] == [3, 6]
    assert {"val_dT", "val_rra_rad", "val_dx", "val_dy", "val_dz"} <= set(val[-1])
    assert val[-1]["val_dT"] == pytest.approx(result.val_metrics["val_dT"])
    assert list((run / tr.TB_DIR).glob("events.out.tfevents.*"))
    saved = json.loads((run / checkpoint.CONFIG_FILE).read_text())
    assert configs.TrainConfig.from_dict(saved["train"]) == CFG
    assert saved["model"]["image_size"] == list(IMAGE)
    with checkpoint.RunCheckpointer(run, read_only=True) as ckpt:
        assert ckpt.all_steps() == [3, 4, 6]  # last 3 (2 dropped) and the best
        assert ckpt.best_step() in (3, 6)
        assert ckpt.read_config(6) == saved


def test_frozen_encoder_is_not_updated(uninterrupted):
    result, _ = uninterrupted
    train_src, _ = _sources()
    model_cfg = CFG.model_config()
    assert model_cfg.frozen_encoder
    example = {k: v[:1] for k, v in next(train_src.epoch(0)).items() if k in tr.BATCH_KEYS}
    spec = result.state.spec
    fresh = tr.init_state_jit(spec, example, CFG.seed)
    trained = result.state.params["params"]
    for name in trained:
        same = all(np.array_equal(a, b) for a, b in zip(_leaves(fresh.params["params"][name]), _leaves(trained[name])))
        assert same == (name == "encoder"), f"{name}: unchanged={same}"


# TensorStore's failed read of the damaged step leaves an asyncio callback behind: noise.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_killed_run_resumes_to_identical_parameters(uninterrupted, tmp_path, caplog):
    expected, expected_losses = uninterrupted
    run_dir = tmp_path / "killed"
    train_src, val_src = _sources()

    def crash(step, _):
        if step == 5:
            raise KeyboardInterrupt("simulated kill")

    with pytest.raises(KeyboardInterrupt):
        tr.train(CFG, run_dir, train_source=train_src, val_source=val_src, progress=False, on_step=crash)
    # The newest checkpoint (step 4) is damaged, as by a crash during its write.
    for p in (run_dir / "checkpoints" / "4").rglob("*"):
        if p.is_file() and p.parent.name == "d":
            p.write_bytes(b"\0\0")
    log_before = (run_dir / tr.METRICS_FILE).read_text()

    losses = []
    result = tr.train(CFG, run_dir, train_source=train_src, val_source=val_src, progress=False,
                      on_step=lambda step, m: losses.append(m["loss"]))
    assert result.resumed_from == 3
    assert any("failed to restore" in r.getMessage() for r in caplog.records)
    assert [p.name.split("-")[0] for p in (run_dir / checkpoint.QUARANTINE_DIR).iterdir()] == ["4"]
    for a, b in zip(_leaves(result.state), _leaves(expected.state), strict=True):
        np.testing.assert_array_equal(a, b)
    assert losses == expected_losses[3:]
    log_after = (run_dir / tr.METRICS_FILE).read_text()
    assert log_after.startswith(log_before) and '"event": "resume"' in log_after


def test_resume_with_another_config_is_refused(uninterrupted):
    result, _ = uninterrupted
    other = configs.override(CFG, ["optim.learning_rate=1e-3"])
    train_src, val_src = _sources()
    with pytest.raises(ValueError, match="optim"):
        tr.train(other, result.run_dir, train_source=train_src, val_source=val_src, progress=False)


class _NaNAfter:
    """Wraps a source; from batch ``at`` on the targets are NaN."""

    def __init__(self, source, at):
        self.source, self.at = source, at
        self.steps_per_epoch = source.steps_per_epoch

    def epoch(self, epoch, start=0):
        for i, batch in enumerate(self.source.epoch(epoch, start), start):
            if i >= self.at:
                batch = dict(batch, T_front_rear=np.full_like(batch["T_front_rear"], np.nan))
            yield batch


def test_nan_loss_stops_with_a_clear_message(tmp_path):
    train_src, _ = _sources()
    with pytest.raises(tr.NonFiniteLossError, match="at step 2"):
        tr.train(CFG, tmp_path / "nan", train_source=_NaNAfter(train_src, 1), progress=False)
    records = (tmp_path / "nan" / tr.METRICS_FILE).read_text()
    assert '"event": "nonfinite_loss"' in records


def test_bad_config_raises_before_compiling(tmp_path):
    train_src, _ = _sources()
    for bad, field in [
        (configs.override(CFG, ["batch_size=0"]), "batch_size"),
        (configs.override(CFG, ["optim.schedule=linear"]), "schedule"),
        (configs.override(CFG, ["loss.w_trans=0", "loss.w_rot=0"]), "loss weights"),
    ]:
        with pytest.raises(ValueError, match=field):
            tr.train(bad, tmp_path / "bad", train_source=train_src, progress=False)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="unknown field"):
        configs.override(CFG, ["optim.lr=1"])
    with pytest.raises(ValueError, match="unknown TrainConfig fields"):
        configs.TrainConfig.from_dict({"epochs": 3})


def test_config_round_trips_through_json():
    cfg = configs.override(CFG, ["model.use_cta=false", "optim.schedule=cosine", "data.root=data/x"])
    assert cfg.model["use_cta"] is False and cfg.optim.schedule == "cosine"
    assert configs.TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


_DATA_PARALLEL = textwrap.dedent(
    """
    import sys, json
    import jax, numpy as np
    sys.path.insert(0, {tests!r})
    sys.path.insert(0, {suite!r})
    from fast_compile import unroll_cpu_threefry
    unroll_cpu_threefry()  # as in the suite's own processes (its init compiles in a third of the time)
    from test_train import CFG, _sources
    from dcap_jax import configs
    from dcap_jax import data
    from dcap_jax import train as tr
    assert jax.device_count() == 4, jax.devices()
    train_src, val_src = _sources()
    r = tr.train(CFG, {run!r}, train_source=train_src, val_source=val_src, progress=False)
    leaves = jax.tree.leaves(r.state.params)
    assert all(x.sharding.is_fully_replicated and len(x.sharding.device_set) == 4 for x in leaves)
    np.savez({out!r}, *[np.asarray(x) for x in leaves])
    print(json.dumps(r.val_metrics))
    """
)


def test_data_parallel_on_four_devices_matches_one(uninterrupted, tmp_path):
    expected, _ = uninterrupted
    script = _DATA_PARALLEL.format(tests=str(Path(__file__).parent), suite=str(Path(__file__).parents[1]),
                                   run=str(tmp_path / "dp"), out=str(tmp_path / "p.npz"))
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    val = json.loads(proc.stdout.strip().splitlines()[-1])
    got = np.load(tmp_path / "p.npz")
    for i, ref in enumerate(_leaves(expected.state.params)):
        # Sharded reductions sum in another order: equal up to float32 rounding through 6 Adam steps.
        np.testing.assert_allclose(got[f"arr_{i}"], ref, rtol=1e-3, atol=1e-4)
    # 6 validation samples in batches of 3 on 4 devices: padded, then the padding dropped.
    assert val["val_n"] == 6
    assert val["val_dT"] == pytest.approx(expected.val_metrics["val_dT"], rel=1e-3)


def test_load_calibrator_rebuilds_the_trained_model(uninterrupted):
    from dcap_jax.calibrator import load_calibrator

    result, _ = uninterrupted
    calib = load_calibrator(str(result.run_dir), step="latest")
    assert calib.cfg == result.state.spec.model
    for a, b in zip(_leaves(calib.params), _leaves(result.state.params), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="not among the kept checkpoints"):
        load_calibrator(str(result.run_dir), step=1)


@pytest.fixture(scope="module")
def export_root(tmp_path_factory):
    from articulated_sim.nuscenes import synthetic

    root = tmp_path_factory.mktemp("export") / "mini"
    synthetic.write_synthetic_dataset(str(root), num_scenes=3, num_frames=6)
    return str(root)


def _ids(batch) -> list[tuple[int, int]]:
    return list(zip(batch["scene_index"].tolist(), batch["frame_index"].tolist()))


def test_grain_source_order_is_a_function_of_the_step(export_root):
    src = data.GrainSource(export_root, "all", 4, IMAGE, seed=5)
    again = data.GrainSource(export_root, "all", 4, IMAGE, seed=5)
    n = len(src.source)
    assert src.steps_per_epoch == n // 4
    epochs = [[_ids(b) for b in src.epoch(e)] for e in range(2)]
    assert epochs[0] != epochs[1], "the order must change between epochs"
    assert [_ids(b) for b in again.epoch(1, start=1)] == epochs[1][1:]
    assert len(set(sum(epochs[0], []))) == 4 * src.steps_per_epoch  # no sample twice in an epoch
    batch = next(src.epoch(0))
    assert batch["images"].shape == (4, 3, 6) + IMAGE + (3,) and batch["images"].dtype == np.uint8

    halves = [data.GrainSource(export_root, "all", 4, IMAGE, seed=5, shard_index=i, shard_count=2) for i in (0, 1)]
    rows = [_ids(next(h.epoch(0))) for h in halves]
    assert all(len(r) == 2 for r in rows) and not set(rows[0]) & set(rows[1])


def test_grain_eval_source_keeps_every_frame(export_root):
    src = data.GrainSource(export_root, "val", 4, IMAGE, train=False)
    seen = sum((_ids(b) for b in src.epoch(0)), [])
    assert len(seen) == len(src.source) == len(set(seen))
    assert src.steps_per_epoch == -(-len(src.source) // 4)


@pytest.mark.parametrize(
    "name", ["default", "zero_start", "paper", "ablation_none", "ablation_cca", "ablation_cta", "ablation_cca_cta",
             "gpu_full", "mirror", "held_out_40ft", "res_224", "gpu_default", "gpu_pretrained", "gpu_trailer_vo"]
)
def test_experiment_configs_load_and_describe_themselves(name):
    from experiments import configs

    cfg = configs.load(name)
    model_cfg = cfg.model_config()
    module = __import__(f"experiments.configs.{name}", fromlist=["get_config"])
    assert "Run" in module.__doc__ and "experiments.train" in module.__doc__ and "Expect" in module.__doc__
    if name.startswith("ablation_"):
        flags = name.removeprefix("ablation_")
        assert (model_cfg.use_cca, model_cfg.use_cta) == ("cca" in flags, "cta" in flags)
    if name == "mirror":
        assert model_cfg.num_cams == 8 and cfg.data.generate_args == ("--rig", "mirror")
    if name == "default":  # make train's export: the training towns' colours drawn, textures kept
        assert cfg.data.generate_args == ("--randomize-appearance", "--keep-textures")
        assert cfg.data.root == "data/default_colours"
    if name == "held_out_40ft":
        assert cfg.data.trailer_types == ("53ft", "48ft")
    # make train's default and the GPU row's config integrate the prior over the CAN bus lead-in,
    # gpu_trailer_vo starts it from the trailer cameras; the configs whose rows were measured with the
    # prior from zero keep it.
    assert cfg.data.kinematic_start == {"default": "lead_in", "gpu_lead_in": "lead_in",
                                        "gpu_trailer_vo": "trailer_vo"}.get(name, "zero")
    # Only make train's default takes the prior's articulation (an inference rule, session 15); none
    # takes the prior's whole pose near straight any more.
    assert model_cfg.prior_yaw == (name == "default") and model_cfg.straight_prior == 0.0


def test_hitch_prior_run_with_augmentation_trains_and_streams(export_root, tmp_path):
    from dcap_jax.baselines import runner
    from dcap_jax.calibrator import load_calibrator

    src = data.GrainSource(export_root, "train", 4, IMAGE, seed=0, truck=True)
    batch = next(src.epoch(0))
    assert batch["arms"].shape == (4, 2, 4, 4) and batch["kin"].shape == (4, 2)
    first = batch["frame_index"] == 0
    np.testing.assert_array_equal(batch["kin"][first], np.tile([0.0, 1.0], (int(first.sum()), 1)))
    cfg = configs.TrainConfig(
        name="hitch", model={**CFG.model, "pose_head": "hitch", "kinematic_prior": True},
        data=configs.DataConfig(root=export_root), optim=CFG.optim, batch_size=4, num_epochs=1, log_every=1,
        augment=configs.AugmentConfig(brightness=0.1, crop=0.1, camera_dropout=0.2),
    )
    val = data.GrainSource(export_root, "val", 4, IMAGE, train=False, truck=True)
    result = tr.train(cfg, tmp_path / "hitch", train_source=src, val_source=val, progress=False)
    assert np.isfinite(result.val_metrics["val_dT"])
    geom = next(iter(runner.workshop_geometry(export_root, "train").values()))
    calib = load_calibrator(str(result.run_dir), step="latest", geometry=geom)
    sample = val.source[0]
    T = calib.step(sample["images"][-1].astype(np.float32) / 255.0, sample["ego_motion"][-1])
    assert T.shape == (4, 4) and np.all(np.isfinite(T))

    # experiments.eval scores the run; an ensemble of the run with itself is the run's own pose.
    from experiments.eval import evaluate_run

    report = evaluate_run(str(result.run_dir), "latest", "val", ensemble=(str(result.run_dir),))
    (own, own_row), (mean, mean_row) = [(n, r) for n, r in report["rows"].items() if n != "Static Calibration"]
    assert mean == f"{own}, mean of 2 runs" and report["ensemble"] == [str(result.run_dir)] * 2
    assert own_row["n"] == mean_row["n"] == report["num_frames"] > 0
    for key in ("dT", "rra_rad"):
        np.testing.assert_allclose(mean_row[key], own_row[key], atol=1e-4)
    clip_time = report["by_clip_time"][own]  # the synthetic clips have 6 frames
    assert list(clip_time) == ["frame 0", "frames 1-2", "frames 3-5"]
    assert sum(g["n"] for g in clip_time.values()) == report["num_frames"]


def test_per_epoch_validation_scores_the_network_not_the_rule(monkeypatch):
    """The inference rules may replace every pose, or its yaw, by the prior's (make train's since
    session 14); the per-epoch validation, which picks the "best" checkpoint, must score the
    network's own."""
    import dataclasses
    import types

    from dcap_jax.models.dcap import DCAPConfig

    seen = []

    def predict(params, model_cfg, source, mesh, max_batches=0):
        seen.append((model_cfg.straight_prior, model_cfg.prior_yaw))
        T = np.tile(np.eye(4), (3, 1, 1))
        return {"T_pred": T, "T_gt": T}

    monkeypatch.setattr(tr, "predict_source", predict)
    model_cfg = dataclasses.replace(DCAPConfig(), straight_prior=1000.0, prior_yaw=True)
    out = tr._evaluate(types.SimpleNamespace(params=None), model_cfg, object(), None, configs.TrainConfig())
    assert seen == [(0.0, False)] and out["val_dT"] == 0.0 and out["val_n"] == 3
