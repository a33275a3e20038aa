"""Every compare preset resolves into valid runs; per-agent overrides reach only their agents."""

from pathlib import Path

import pytest

from experiments.grid import _overrides, cells
from experiments.presets import PRESETS
from testbed.train import resolve


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_cell_of_every_preset_resolves(name):
    preset = PRESETS[name]
    for task, agent, seed in cells(preset):
        run = resolve(task, agent, seed, _overrides(preset, 2, task, agent), preset.budget(), Path("unused"))
        for override in preset.agent_overrides.get(agent, ()):
            key, value = override.split("=", 1)
            assert str(getattr(run.agent_cfg, key)) == value


def test_agent_overrides_apply_to_their_agents_only():
    preset = PRESETS["families"]
    assert preset.agent_overrides, "the families preset splits the MPC agents' budget differently"
    agent = next(iter(preset.agent_overrides))
    other = next(a for a in preset.agents if a not in preset.agent_overrides)
    assert set(preset.agent_overrides[agent]) <= set(_overrides(preset, 2, preset.tasks[0], agent))
    assert not set(preset.agent_overrides[agent]) & set(_overrides(preset, 2, preset.tasks[0], other))


@pytest.mark.parametrize("name", ["families", "families-manipulation", "thesis"])
def test_the_mission_presets_have_three_seeds(name):
    """The presets that answer the mission's questions report statistics over seeds: at least 3 each."""
    assert len(PRESETS[name].seeds) >= 3
