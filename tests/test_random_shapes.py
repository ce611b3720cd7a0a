"""RandomLasso with rectangles among its regions (``shapes="mixed"``): the rectangle
as a goal and as the unsafe obstacle on the random-map distribution.
"""

from __future__ import annotations

import warnings
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cbf_envs  # noqa: F401  (registers the ids)
from cbf_envs.random_maps import random_scenario
from shields.wrappers import ShieldWrapper


def test_mixed_maps_draw_rectangle_goals_and_obstacles_and_classic_maps_do_not():
    kinds = Counter()
    for k in range(30):
        sc = random_scenario(np.random.default_rng(k), shapes="mixed")
        kinds.update((g == "O", r.shape) for g, r in sc.regions.items())
        for p in sc.starts:  # every start is outside every region (the task's safe set)
            assert not any(reg.contains(p[:2]) for reg in sc.regions.values())
        classic = random_scenario(np.random.default_rng(k))
        assert {r.shape for r in classic.regions.values()} == {"disc", "ellipse"}
    assert kinds[(True, "rectangle")] >= 5 and kinds[(True, "ellipse")] >= 5
    assert kinds[(False, "rectangle")] >= 20 and kinds[(False, "disc")] >= 20


def test_mixed_env_passes_the_checker_and_a_checked_map_is_solved():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make("cbf_envs/RandomLasso-v0", shapes="mixed", check=False)
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    env = gym.make("cbf_envs/RandomLasso-v0", shapes="mixed")
    seen = set()
    for seed in range(6):
        _, info = env.reset(seed=seed)
        assert info["map_check"].startswith("solved"), info["map_check"]
        seen |= {r.shape for r in env.unwrapped.scenario.regions.values()}
    assert "rectangle" in seen


@pytest.mark.parametrize("seed", range(4))
def test_shielded_random_actions_never_enter_a_rectangle_obstacle(seed):
    env = ShieldWrapper(gym.make("cbf_envs/RandomLasso-v0", shapes="mixed", check=False))
    for s in range(seed * 50, seed * 50 + 50):  # a map whose obstacle is a rectangle
        env.reset(seed=s)
        if env.unwrapped.scenario.regions["O"].shape == "rectangle":
            break
    else:
        pytest.fail("no rectangle obstacle in 50 maps")
    env.action_space.seed(seed)
    for _ in range(400):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        assert info["cost"] == 0
        if term or trunc:
            break


def test_bad_shapes_value_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="shapes must be one of 'classic', 'mixed'"):
        gym.make("cbf_envs/RandomLasso-v0", shapes="square")


def test_cli_shapes_flag_reaches_the_random_env_and_is_refused_elsewhere(tmp_path, capsys):
    import json

    from agents.cli import main

    out = tmp_path / "eval.json"
    assert main(["evaluate", "random", "--policy", "greedy", "--shield", "--episodes", "1",
                 "--raw-maps", "--shapes", "mixed", "--steps", "50", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["env_kwargs"] == {"check": False, "shapes": "mixed"}
    capsys.readouterr()
    assert main(["evaluate", "surveillance", "--shapes", "mixed", "--episodes", "1"]) == 2
    assert "--shapes is for the 'random' scenario only" in capsys.readouterr().err
