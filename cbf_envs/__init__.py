"""cbf-envs: multi-robot LTL_robotic tasks as Gymnasium / PettingZoo environments.

``import cbf_envs`` registers the Gymnasium ids ``cbf_envs/<Name>-v0`` for every
built-in scenario, ``cbf_envs/Lasso-v0`` (keyword ``scenario=``) and
``cbf_envs/RandomLasso-v0``.
"""

from cbf_envs import corridor_v0, priority_v0, surveillance_v0
from cbf_envs.lasso import Lasso, Objective, lasso_sequence
from cbf_envs.monitor import MonitorReport, monitor, trace
from cbf_envs.parallel import parallel_env
from cbf_envs.parallel_vector import parallel_vector_env
from cbf_envs.rewards import register_reward
from cbf_envs.scenario import (
    Scenario,
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    scenario_from_dict,
)
from cbf_envs.spec import Literal, Spec, SpecError, parse_spec

__all__ = [
    "Lasso",
    "Literal",
    "MonitorReport",
    "Objective",
    "Scenario",
    "ScenarioError",
    "Spec",
    "SpecError",
    "builtin_scenarios",
    "corridor_v0",
    "env_id",
    "lasso_sequence",
    "load_scenario",
    "monitor",
    "parallel_env",
    "parallel_vector_env",
    "parse_spec",
    "priority_v0",
    "register_envs",
    "register_reward",
    "scenario_from_dict",
    "surveillance_v0",
    "trace",
]

__version__ = "0.1.0"

from cbf_envs.registration import env_id, register_envs  # noqa: E402

register_envs()
