"""The search spaces of `testbed tune` (experiments/space.py): every bad table is one UserError naming it."""

import pytest

from experiments.space import Dist, check_values, declared_fields, load_space
from testbed.errors import UserError
from testbed.loop import TrainConfig
from testbed.registry import get_agent, load_plugins
from testbed.types import Budget

load_plugins()
DECLARED = declared_fields(TrainConfig, get_agent("ddpg_her").config_cls)


def test_a_space_of_ranges_and_choices(tmp_path):
    space = "[lr_actor]\nlow = 1e-4\nhigh = 3e-3\nlog = true\n[n_step]\nlow = 1\nhigh = 5\nstep = 2\n" \
            "[her]\nchoices = ['future', 'final']\n[same_params]\nchoices = [true, false]\n"
    dists = load_space(_file(tmp_path, space), DECLARED)
    assert dists == [Dist("lr_actor", "float", 1e-4, 3e-3, True), Dist("n_step", "int", 1, 5, False, 2),
                     Dist("her", "choice", choices=("future", "final")),
                     Dist("same_params", "choice", choices=(True, False))]
    check_values(dists, "FetchReach", "ddpg_her", 0, [], Budget(None, 1000), _file(tmp_path, space))


@pytest.mark.parametrize("space, said", [
    ("[lr_actor]\nlow = 1e-3\nhigh = 1e-4\n", "the range is empty"),
    ("[n_step]\nlow = 1.5\nhigh = 4\n", "n_step is an int setting; low and high must be ints"),
    ("[lr_actor]\nlow = 0.0\nhigh = 1e-3\nlog = true\n", "a log range needs low > 0"),
    ("[lr_actor]\nlow = 1e-4\nhigh = 1e-3\nstep = 2\n", "step is for int ranges"),
    ("[lr_actor]\nlow = 1e-4\nhigh = 1e-3\nlgo = true\n", "unknown keys lgo"),
    ("[lr_actor]\nlow = 1e-4\n", "needs low and high, or choices"),
    ("[her]\nlow = 1\nhigh = 2\n", "her is a str setting; give it choices"),
    ("[batch_size]\nchoices = []\n", "choices must be a list of at least one value"),
    ("[batch_size]\nchoices = [256, 256]\n", "choices repeat a value"),
    ("[batch_size]\nchoices = [256, 'big']\n", "choice 'big' is not"),
    ("[same_params]\nchoices = [1, 0]\n", "choice 1 is not"),
    ("[batch_size]\nchoices = [256]\nlow = 1\n", "choices go alone"),
    ("[n_test]\nchoices = [10, 20]\n", "held the same for every trial"),
    ("[grasp_starts]\nlow = 0.0\nhigh = 0.5\n", "held the same for every trial"),
    ("lr_actor = 3\n", "must be a table"),
    ("", "names no setting"),
])
def test_bad_tables_are_named(tmp_path, space, said):
    with pytest.raises(UserError, match="--space .*space.toml") as e:
        load_space(_file(tmp_path, space), DECLARED)
    assert said in str(e.value)


def test_values_the_run_refuses_are_refused_before_the_first_trial(tmp_path):
    path = _file(tmp_path, "[batch_size]\nchoices = [256, 100000000]\n")
    with pytest.raises(UserError, match=r"\[batch_size\] 100000000: "):
        check_values(load_space(path, DECLARED), "FetchReach", "ddpg_her", 0, [], Budget(None, 1000), path)


def _file(folder, text):
    (folder / "space.toml").write_text(text)
    return folder / "space.toml"
