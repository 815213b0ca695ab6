"""Experiment configs: each file defines ``get_config() -> dcap_jax.configs.TrainConfig``
(``pretrain.py``: a ``dcap_jax.pretrain.PretrainConfig``, loaded with ``load(name, PretrainConfig)``).

``load("default")`` or ``load("experiments/configs/ablation_cca.py")`` returns one; every file's
docstring says how to run it and what it prints.
"""

from __future__ import annotations

import importlib
import importlib.util
import os

from dcap_jax.configs import TrainConfig


def load(name_or_path: str, kind: type = TrainConfig):
    """The config of a module name under ``experiments.configs`` or of a ``.py`` file path; it must
    be a ``kind``."""
    if name_or_path.endswith(".py"):
        if not os.path.isfile(name_or_path):
            raise ValueError(f"config file {name_or_path} does not exist")
        spec = importlib.util.spec_from_file_location("_experiment_config", name_or_path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(f"experiments.configs.{name_or_path}")
        except ModuleNotFoundError as err:
            here = os.path.dirname(__file__)
            names = sorted(f[:-3] for f in os.listdir(here) if f.endswith(".py") and not f.startswith("_"))
            raise ValueError(f"no config {name_or_path!r}; available: {names}") from err
    if not hasattr(module, "get_config"):
        raise ValueError(f"config {name_or_path} defines no get_config()")
    cfg = module.get_config()
    if not isinstance(cfg, kind):
        raise ValueError(f"{name_or_path}: get_config() returned {type(cfg).__name__}, not {kind.__name__}")
    cfg.validate()
    return cfg
