"""The Orbax layer: retention (last N + best), config inside checkpoints, corrupt-checkpoint fallback."""

import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcap_jax.checkpoint import (
    QUARANTINE_DIR,
    CheckpointError,
    RunCheckpointer,
    read_checkpoint_config,
    read_run_config,
    write_json_atomic,
)


def _state(step: int) -> dict:
    return {"w": jnp.full((3, 2), float(step)), "step": jnp.asarray(step, jnp.int32)}


ABSTRACT = jax.eval_shape(lambda: _state(0))


def _truncate_arrays(step_dir: Path) -> None:
    """Cut every TensorStore data file of a step to a few bytes, as a crash mid-write would."""
    files = [p for p in step_dir.rglob("*") if p.is_file() and p.parent.name == "d"]
    assert files, f"no array data files under {step_dir}"
    for p in files:
        p.write_bytes(p.read_bytes()[:7])


def test_keeps_last_n_and_best(tmp_path):
    val = {1: 0.9, 2: 0.2, 3: 0.7, 4: 0.8, 5: 0.6}
    with RunCheckpointer(tmp_path, keep_last=2, keep_best=1, async_save=False) as ckpt:
        for step, dT in val.items():
            ckpt.save(step, _state(step), {"name": "t"}, metrics={"val_dT": dT})
        assert ckpt.all_steps() == [2, 4, 5]
        assert ckpt.best_step() == 2
        restored = ckpt.restore(2, ABSTRACT)
    np.testing.assert_array_equal(restored["w"], np.full((3, 2), 2.0))


def test_steps_without_metrics_are_kept_only_as_recent(tmp_path):
    with RunCheckpointer(tmp_path, keep_last=1, keep_best=1, async_save=False) as ckpt:
        ckpt.save(1, _state(1), {}, metrics={"val_dT": 0.5})
        ckpt.save(2, _state(2), {})
        ckpt.save(3, _state(3), {})
        assert ckpt.all_steps() == [1, 3]
        assert ckpt.best_step() == 1


def test_metrics_must_name_the_ranking_metric(tmp_path):
    with RunCheckpointer(tmp_path, async_save=False) as ckpt:
        with pytest.raises(ValueError, match="val_dT"):
            ckpt.save(1, _state(1), {}, metrics={"loss": 1.0})


def test_config_travels_inside_the_checkpoint(tmp_path):
    config = {"train": {"name": "x", "batch_size": 4}, "model": {"use_cca": True}}
    with RunCheckpointer(tmp_path, async_save=False) as ckpt:
        ckpt.save(7, _state(7), config)
    assert read_checkpoint_config(tmp_path) == config
    write_json_atomic(tmp_path / "config.json", config)
    assert read_run_config(tmp_path) == config
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left behind"


# TensorStore's failed read leaves an asyncio callback behind; it is noise, not a leak of ours.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_latest_falls_back_to_previous(tmp_path, caplog):
    with RunCheckpointer(tmp_path, keep_last=3, async_save=True) as ckpt:
        for step in (1, 2, 3):
            ckpt.save(step, _state(step), {})
    (tmp_path / "metrics.jsonl").write_text('{"step": 3}\n')
    _truncate_arrays(tmp_path / "checkpoints" / "3")

    with caplog.at_level(logging.ERROR, logger="dcap_jax.checkpoint"):
        with RunCheckpointer(tmp_path, keep_last=3) as ckpt:
            state, step = ckpt.restore_latest(ABSTRACT)
            assert ckpt.all_steps() == [1, 2]
            # A later save of the same step number must not collide with the bad one.
            assert ckpt.save(3, _state(3), {})
    assert step == 2 and int(state["step"]) == 2
    assert any("checkpoints/3 failed to restore" in r.getMessage() for r in caplog.records)
    quarantined = list((tmp_path / QUARANTINE_DIR).iterdir())
    assert [p.name.split("-")[0] for p in quarantined] == ["3"]
    assert (tmp_path / "metrics.jsonl").read_text() == '{"step": 3}\n'


def test_all_corrupt_raises(tmp_path):
    with RunCheckpointer(tmp_path, async_save=False) as ckpt:
        ckpt.save(1, _state(1), {})
    _truncate_arrays(tmp_path / "checkpoints" / "1")
    with RunCheckpointer(tmp_path) as ckpt:
        with pytest.raises(CheckpointError, match="could be restored"):
            ckpt.restore_latest(ABSTRACT)


def test_empty_run_restores_nothing(tmp_path):
    with RunCheckpointer(tmp_path) as ckpt:
        assert ckpt.restore_latest(ABSTRACT) is None


def test_bad_retention_raises(tmp_path):
    with pytest.raises(ValueError, match="keep_last"):
        RunCheckpointer(tmp_path, keep_last=0)
