"""Mirrored agent views (``ObservationBuilder.mirror_agents``, data augmentation): the
mirror of a view is the view of the mirrored world, at the start and along a rollout
with mirrored actions, for discs, an ellipse and rectangles as unsafe sets and goals,
both dynamics, with and without a local map.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from cbf_envs.env import LassoEnv
from cbf_envs.scenario import load_scenario, scenario_from_dict


def _mirror_dict(d: dict, sx: int, sy: int) -> dict:
    d = dict(d)
    regions = {}
    for name, r in d["regions"].items():
        r = dict(r)
        r["center"] = [sx * r["center"][0], sy * r["center"][1]]
        if "angle" in r and sx * sy == -1:
            r["angle"] = -r["angle"]
        regions[name] = r
    d["regions"] = regions
    robots = []
    for rb in d["robots"]:
        rb = dict(rb)
        s = list(rb["start"])
        s[0], s[1] = sx * s[0], sy * s[1]
        if len(s) > 2:  # heading: x -> -x is theta -> pi - theta, y -> -y is -theta
            s[2] = math.atan2(sy * math.sin(s[2]), sx * math.cos(s[2]))
        rb["start"] = s
        robots.append(rb)
    d["robots"] = robots
    props = {}
    for name, t in d.get("propositions", {}).items():
        # (p_j^x + delta1)^2 + delta2 - |p_j - p_i|^2: the mirror's offset is -delta1
        props[name] = dict(t, delta1=sx * t["delta1"])
    d["propositions"] = props
    return d


def _pair(sc, sx, sy, **kw):
    d = sc.to_dict()
    a = LassoEnv(scenario_from_dict(d), **kw)
    b = LassoEnv(scenario_from_dict(_mirror_dict(d, sx, sy)), **kw)
    return a, b


def _trap(seed):
    env = gym.make("cbf_envs/TrapLasso-v0")
    env.reset(seed=seed)
    return env.unwrapped.scenario


def _unicycle_surveillance():
    d = load_scenario("surveillance").to_dict()
    for rb in d["robots"]:  # turned starts, so that the headings are not all 0
        rb["start"] = list(rb["start"][:2]) + [0.7]
    return scenario_from_dict(d)


CASES = [
    ("trap", lambda: _trap(3), 5),  # discs (walls, goals) and a turned ellipse
    ("trap", lambda: _trap(11), None),
    ("rect", lambda: load_scenario("surveillance_rect"), 3),  # rectangles
    ("unicycle", _unicycle_surveillance, 5),
]


@pytest.mark.parametrize("sx,sy", [(-1, 1), (1, -1), (-1, -1)])
@pytest.mark.parametrize("name,make,L", CASES, ids=[c[0] + str(c[2]) for c in CASES])
def test_mirrored_views_are_the_mirrored_worlds_views(name, make, L, sx, sy):
    sc = make()
    kw = {"local_map": L} if L else {}
    a, b = _pair(sc, sx, sy, **kw)
    a.reset(seed=0)
    b.reset(seed=0)
    rng = np.random.default_rng(1)
    flip = np.tile([sx, sy], sc.n).astype(np.float32)
    for t in range(40):
        va, vb = a.agent_observations(), b.agent_observations()
        np.testing.assert_allclose(a.obs_builder.mirror_agents(va, sx, sy), vb,
                                   atol=2e-5, err_msg=f"step {t}")
        np.testing.assert_allclose(a.sim.points() * [sx, sy], b.sim.points(), atol=1e-9)
        act = rng.uniform(-1, 1, a.action_space.shape).astype(np.float32)
        a.step(act)
        b.step(act * flip)


def test_mirroring_twice_is_the_identity_and_batches_work():
    env = gym.make("cbf_envs/TrapLasso-v0", local_map=5)
    env.reset(seed=2)
    b = env.unwrapped
    v = b.agent_observations()
    m = b.obs_builder.mirror_agents(v[None], -1, -1)
    assert m.shape == (1,) + v.shape
    np.testing.assert_array_equal(b.obs_builder.mirror_agents(m, -1, -1)[0], v)
    assert not np.array_equal(m[0], v)


def test_bad_mirror_is_refused_by_name():
    env = gym.make("cbf_envs/TrapLasso-v0")
    env.reset(seed=0)
    ob = env.unwrapped.obs_builder
    with pytest.raises(ValueError, match="sx and sy"):
        ob.mirror_agents(env.unwrapped.agent_observations(), 0, 1)
    d = ob.task.scenario.to_dict()
    d["arena"] = [-1.6, 1.2, -1.0, 1.0]
    lop = LassoEnv(scenario_from_dict(d))
    lop.reset(seed=0)
    with pytest.raises(ValueError, match="symmetric"):
        lop.obs_builder.mirror_agents(lop.agent_observations(), -1, 1)
    lop.obs_builder.mirror_agents(lop.agent_observations(), 1, -1)  # y is symmetric
