"""Scripted experts: success on 20 seeded episodes at or above the README figure minus a margin."""

import numpy as np
import pytest

from demos.experts import scripted_expert
from testbed.collect import Collector
from testbed.errors import UserError
from testbed.tasks import get_task

README_FIGURES = {"FetchReach": 1.0, "FetchPush": 0.96, "FetchPickAndPlace": 1.0, "FetchSlide": 0.75}
MARGIN = 0.1
MARGINS = {"FetchSlide": 0.15}
"""Slide succeeds on ~3/4 of episodes, so 20 episodes scatter by sd 0.1 around the 200-episode figure."""


@pytest.mark.parametrize("name", list(README_FIGURES))
def test_scripted_expert_success(name):
    task = get_task(name)
    with Collector(task, n_envs=10, n_workers=0, seed=123) as c:
        success = np.concatenate([c.rollout(scripted_expert(name)).success[:, -1] for _ in range(2)])
    assert success.mean() >= README_FIGURES[name] - MARGINS.get(name, MARGIN)


def test_no_expert_for_hand_tasks():
    with pytest.raises(UserError, match="scripted experts: FetchReach"):
        scripted_expert("HandManipulateBlock")
