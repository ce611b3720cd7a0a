"""Residual RL: the learned action is added to a nominal controller's, before the shield.

``cbf-envs train S --residual greedy|greedy-preposition|greedy-lookahead|baseline``:

* :class:`ResidualAction` wraps the (shielded) env: the action that reaches the shield
  is ``clip(a_nominal + a_learned, -1, 1)`` with ``a_nominal`` the normalised action of
  the nominal controller (:class:`agents.GreedyPolicy` or Algorithm 2,
  :class:`agents.LassoQPPolicy`) at the current state. The order is
  ``ResidualAction(ShieldWrapper(env))``: the shield still sees, and certifies, the
  action that is applied.
* :func:`zero_action_head` makes a fresh model start **exactly** at the nominal: the
  last layer that outputs the action's mean is zeroed (weights and bias), so the
  deterministic action is 0 whatever the observation. For PPO's diagonal Gaussian that
  is ``policy.action_net`` (the mean; ``log_std`` keeps its initial value, so
  exploration is Gaussian noise of std ``exp(log_std_init)`` around the nominal); for
  SAC ``actor.mu`` (the pre-tanh mean: ``tanh(0) = 0``; ``actor.log_std`` is left as is).
  The gradients of the zeroed layer are not zero (they are the hidden features times the
  advantage-weighted score), so learning moves away from the nominal where it pays.
* The model carries what it is residual to: :func:`mark_residual` stores the nominal's
  name on the model (``model.cbf_residual``, saved in ``model.zip``'s data by SB3's
  ``save`` and restored by ``load``, checkpoints included), and
  :func:`agents.train.train` also writes it to ``config.json``. :func:`residual_of` reads
  it back and :class:`ResidualPolicy` applies the same nominal at evaluation, so
  ``cbf-envs evaluate S --policy run/model.zip`` needs no extra flag.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from agents.greedy import GREEDY_POLICIES
from agents.run_files import run_config_value

__all__ = [
    "NOMINALS",
    "ResidualAction",
    "ResidualPolicy",
    "make_nominal",
    "mark_residual",
    "residual_of",
    "zero_action_head",
]

#: Nominal controllers a model can be residual to.
NOMINALS = (*GREEDY_POLICIES, "baseline")


def make_nominal(name: str, env):
    """The nominal policy ``name`` (one of :data:`NOMINALS`) on the Gymnasium ``env``."""
    if name not in NOMINALS:
        raise ValueError(
            f"unknown residual nominal {name!r}: use one of {', '.join(NOMINALS)}"
        )
    from agents.policies import make_policy

    return make_policy(name, env)


def _add(nominal: np.ndarray, learned) -> np.ndarray:
    a = np.asarray(nominal, dtype=np.float32) + np.asarray(learned, dtype=np.float32)
    return np.clip(a, -1.0, 1.0).astype(np.float32)


class ResidualAction(gym.Wrapper):
    """``step(a)`` applies ``clip(nominal(state) + a, -1, 1)`` to the wrapped env.

    Parameters
    ----------
    env : gymnasium.Env
        A ``cbf_envs`` env, usually under :class:`shields.ShieldWrapper`.
    nominal : str
        One of :data:`NOMINALS`.

    The last nominal action is kept in :attr:`last_nominal` (2N,).
    """

    def __init__(self, env: gym.Env, nominal: str):
        super().__init__(env)
        self.nominal_name = str(nominal)
        self.nominal = make_nominal(self.nominal_name, env)
        self.last_nominal: np.ndarray | None = None

    def step(self, action):
        self.last_nominal = self.nominal.predict(None)[0]
        return self.env.step(_add(self.last_nominal, action))


class ResidualPolicy:
    """A trained residual model as a policy: ``predict`` returns
    ``clip(nominal(state) + model.predict(obs), -1, 1)`` on the Gymnasium ``env``.
    """

    def __init__(self, model, nominal: str, env):
        self.model = model
        self.nominal_name = str(nominal)
        self.nominal = make_nominal(self.nominal_name, env)
        self.observation_space = model.observation_space
        self.action_space = model.action_space

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        a, state = self.model.predict(observation, state, episode_start, deterministic)
        return _add(self.nominal.predict(None)[0], a), state


def zero_action_head(model) -> None:
    """Zero the layer that outputs the action mean (PPO: ``policy.action_net``; SAC:
    ``actor.mu``), so the deterministic action is 0 for every observation.
    """
    import torch

    policy = model.policy
    if hasattr(policy, "action_net"):  # ActorCriticPolicy (PPO, A2C)
        layer = policy.action_net
    elif hasattr(policy, "actor") and hasattr(policy.actor, "mu"):  # SAC / TD3 actor
        layer = policy.actor.mu
        if hasattr(policy, "actor_target"):  # TD3: the target starts where the actor does
            policy.actor_target.load_state_dict(policy.actor.state_dict())
    else:
        raise ValueError(
            f"residual training needs PPO or SAC; {type(model).__name__} has no known "
            "action head to zero"
        )
    if not isinstance(layer, torch.nn.Linear):
        raise ValueError(f"the action head is {type(layer).__name__}, expected a Linear layer")
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.zero_()


def mark_residual(model, nominal: str | None) -> None:
    """Store the nominal's name on ``model`` (saved with it); ``None`` for a plain model."""
    if nominal is not None and nominal not in NOMINALS:
        raise ValueError(f"unknown residual nominal {nominal!r}: use one of {', '.join(NOMINALS)}")
    model.cbf_residual = nominal


def residual_of(model, path: str | Path | None = None) -> str | None:
    """What ``model`` is residual to: the name saved in the model, else the ``residual``
    of the run's ``config.json`` (beside ``path`` or one level up, for checkpoints),
    else None.
    """
    name = getattr(model, "cbf_residual", None)
    if name is None:
        name = run_config_value(path, "residual")
    if name is not None and name not in NOMINALS:
        raise ValueError(
            f"model {path or ''} is residual to {name!r}, which is not a known nominal "
            f"({', '.join(NOMINALS)})"
        )
    return name
