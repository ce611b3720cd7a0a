"""agents: Algorithm 2 as a policy, reference policies, SB3 training/evaluation, the CLI."""

from agents.lasso_qp import LassoQPController, LassoQPPolicy
from agents.policies import AdversarialPolicy, RandomPolicy, ZeroPolicy, make_policy

__all__ = [
    "AdversarialPolicy",
    "LassoQPController",
    "LassoQPPolicy",
    "RandomPolicy",
    "ZeroPolicy",
    "make_policy",
]
