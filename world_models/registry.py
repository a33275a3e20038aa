"""The world models by name: `MODELS["ensemble"].make(task, cfg, seed)`, with each one's config class."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from testbed.errors import UserError
from testbed.protocols import WorldModel
from testbed.tasks import Task
from world_models.ensemble import EnsembleConfig, EnsembleModel
from world_models.gp import GPConfig, GPModel
from world_models.ground_truth import MujocoModel, MujocoModelConfig
from world_models.mlp import MLPConfig, MLPModel


@dataclass(frozen=True)
class ModelSpec:
    """How to build one world model: `make(task, config, seed)`; `config_cls` is its frozen config."""

    name: str
    summary: str
    config_cls: type
    make: Callable[[Task, Any, int], WorldModel]


MODELS: dict[str, ModelSpec] = {
    s.name: s
    for s in [
        ModelSpec("mlp", "deterministic MLP on standardised deltas", MLPConfig, MLPModel),
        ModelSpec("ensemble", "PETS probabilistic ensemble (ts1 / tsinf / mean)", EnsembleConfig, EnsembleModel),
        ModelSpec("gp", "Gaussian process per output, exact or sparse FITC", GPConfig, GPModel),
        ModelSpec("mujoco", "the simulator itself over MuJoCo integration states", MujocoModelConfig, MujocoModel),
    ]
}

MODEL_CONFIGS: dict[str, type] = {name: spec.config_cls for name, spec in MODELS.items()}
"""model name -> its config class (an agent's `model.FIELD=VALUE` sets that class's fields)"""


def get_model(name: str) -> ModelSpec:
    """The spec called `name`, or a UserError listing the valid names."""
    if name not in MODELS:
        raise UserError(f"unknown model {name!r}; valid models: {', '.join(MODELS)}")
    return MODELS[name]


def make_model(name: str, task: Task, cfg: Any = None, seed: int = 0) -> WorldModel:
    """Build model `name` for `task` with `cfg` (its config class's defaults when None)."""
    spec = get_model(name)
    return spec.make(task, cfg if cfg is not None else spec.config_cls(), seed)
