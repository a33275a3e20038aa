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


def test_a_cells_hours_left_count_only_the_env_steps_its_folder_has_not_reached(tmp_path):
    """The resumed grid's ETA weights: all of a fresh cell, the unfinished part of a half-done one, none of a
    cell already at the preset's `until`."""
    from dataclasses import replace

    from experiments.estimate import cpu_hours, hours_left
    from testbed import runs

    preset = replace(PRESETS["families"], steps=20_000, until=0.9)
    task, agent = "FetchReach", "ddpg_her"
    full = hours_left(preset, task, agent, 0, tmp_path / "absent")
    assert full == pytest.approx(cpu_hours(20_000, task, agent)) and full > 0
    runs.write_metrics(tmp_path, [{"epoch": 0, "env_steps": 5_000, "test_success_rate": 0.4}])
    assert hours_left(preset, task, agent, 0, tmp_path) == pytest.approx(0.75 * full)
    runs.write_metrics(tmp_path, [{"epoch": 0, "env_steps": 5_000, "test_success_rate": 0.95}])
    assert hours_left(preset, task, agent, 0, tmp_path) == 0.0
    assert hours_left(replace(preset, until=None), task, agent, 0, tmp_path) == pytest.approx(0.75 * full)
