"""Rows of a grid: agent@set+field=value and bc>agent pipelines, their folders, and the views of a run."""

import pytest

from experiments.rows import parse_row, protocol_overrides, views
from testbed.errors import UserError


def test_rows_parse_into_agent_set_fields_and_pretraining():
    row = parse_row("ddpg_her@tuned+grasp_starts=0.5+n_step=3")
    assert (row.agent, row.settings, row.overrides) == ("ddpg_her", "tuned", ("grasp_starts=0.5", "n_step=3"))
    assert row.own_overrides() == ["settings=tuned", "grasp_starts=0.5", "n_step=3"] and row.pretrain is None
    assert row.slug == "ddpg_her@tuned_with_grasp_starts=0.5_with_n_step=3" and row.family == "model-free"
    pipe = parse_row("bc>ddpg_her@finetune")
    assert pipe.pretrain.agent == "bc" and pipe.agent == "ddpg_her" and pipe.settings == "finetune"
    assert pipe.family == "rl+demos" and pipe.slug == "bc_then_ddpg_her@finetune"
    assert parse_row("ppo").own_overrides() == []


@pytest.mark.parametrize("text, message", [
    ("dqn", "unknown agent 'dqn'"),
    ("ddpg_her@fast", "has no settings set 'fast'; its sets: defaults"),
    ("ddpg_her+n_step", "is not field=value"),
    ("ddpg_her+n_test=5", "n_test is the grid's"),
    ("bc>ppo>ddpg_her", "write AGENT"),
    ("ppo>ddpg_her", "starts from a bc policy only"),
    (">ddpg_her", "write AGENT"),
])
def test_bad_rows_are_one_line(text, message):
    with pytest.raises(UserError, match=message):
        parse_row(text)


def test_a_row_may_take_its_settings_from_a_file_of_the_study(tmp_path, monkeypatch):
    """agent@FILE.toml: the one set of a settings file (as `testbed tune` writes its best.toml)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "study").mkdir()
    (tmp_path / "study" / "best.toml").write_text('[best."Fetch*"]\nbatch_size = 512\n')
    row = parse_row("ddpg_her@study/best.toml+n_step=3")
    assert row.settings == "study/best.toml" and row.own_overrides() == ["settings=study/best.toml", "n_step=3"]
    assert row.slug == "ddpg_her@study_best.toml_with_n_step=3" and "/" not in row.slug
    assert parse_row("ddpg_her@study/best.toml:best").settings == "study/best.toml:best"
    for text, message in (("ddpg_her@study/none.toml", "no settings file study/none.toml"),
                          ("ddpg_her@study/best.toml:worst", "has no set 'worst'; its sets: best")):
        with pytest.raises(UserError, match=f"row '{text}': settings="):
            parse_row(text)
        with pytest.raises(UserError, match=message):
            parse_row(text)


def test_mpc_value_is_two_rows_named_by_its_shaping():
    row = parse_row("mpc_value@tuned")
    config = {"agent": "mpc_value", "agent_config": {"test_policy": "actor", "side_test": 20, "shaping": "reach"}}
    got = {(v.label, v.column, v.family) for v in views(row, config)}
    assert got == {("mpc_value@tuned [actor; reach-shaped plans]", "test_success_rate", "model-free"),
                   ("mpc_value@tuned [plans; reach-shaped plans]", "test_success_plan", "model-based")}
    config["agent_config"]["test_policy"] = "plan"
    assert {v.column for v in views(row, config) if "[actor" in v.label} == {"test_success_actor"}
    assert [v.label for v in views(parse_row("ppo"), {"agent_config": {}})] == ["ppo"]


def test_the_protocol_pins_the_test_and_plain_starts_unless_the_name_sets_an_aid():
    fields = {"n_test", "grasp_starts", "side_test"}
    assert protocol_overrides(parse_row("mpc_value"), 20, fields) == ["n_test=20", "side_test=20", "grasp_starts=0.0"]
    aided = parse_row("ddpg_her+grasp_starts=0.5")
    assert protocol_overrides(aided, 20, fields - {"side_test"}) == ["n_test=20"]
