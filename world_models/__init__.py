"""Dynamics models behind one protocol: mlp, ensemble (PETS), gp and the ground-truth MuJoCo model.

Importing this package stays light (it registers `testbed model-check`); the models load on first
use: `from world_models.registry import MODELS, make_model`, or `world_models.MODELS`.
"""

from typing import Any

from testbed.registry import SUBCOMMANDS
from world_models.cli import model_check

SUBCOMMANDS["model-check"] = model_check


def __getattr__(name: str) -> Any:
    if name in ("MODELS", "ModelSpec", "get_model", "make_model"):
        from world_models import registry

        return getattr(registry, name)
    raise AttributeError(f"module 'world_models' has no attribute {name!r}")
