"""Agents: Dueling DQN (optionally Double), DDPG and TD3 as pure functions.

Each module's ``make_agent(...)`` returns an `Agent` record of ``init``, ``act`` and ``learn``;
see `fper_jax.agents.base` for the shared `Transition` and `AgentHParams`.
"""

from fper_jax.agents import ddpg, dueling_dqn, losses, networks, td3
from fper_jax.agents.base import Agent, AgentHParams, Transition

__all__ = [
    "Agent",
    "AgentHParams",
    "Transition",
    "ddpg",
    "dueling_dqn",
    "losses",
    "networks",
    "td3",
]
