"""DDPG (Lillicrap et al. 2016) as in the paper's Sec. 5.3 and Algorithm 2.

Actor π(s) and critic Q(s, a), both ReLU 256 x 256 (paper), Adam 3e-4, soft targets with rate τ.
Per learner update: the critic descends the IS-weighted ½ δ² of Eq. (6); then the actor descends
Eq. (7)'s -Q(s, π(s)) under the just-updated critic (as in Fujimoto et al.'s reference DDPG), with
uniform weights (Algorithm 2 line 21 averages it over the batch without IS weights); then both
targets move by τ. Exploration: uniform random actions for the first ``random_steps`` env steps,
then π(s) + N(0, noise), clipped to the bounds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import chex
import jax
from flax import struct

from fper_jax.agents import actor_critic
from fper_jax.agents.base import (
    Agent,
    AgentHParams,
    Transition,
    loss_step,
    make_optimizer,
    soft_update,
)
from fper_jax.agents.losses import (
    ddpg_critic_td_error,
    discount,
    weighted_td_loss,
)
from fper_jax.agents.networks import Critic
from fper_jax.presets import HALFCHEETAH

_DDPG = HALFCHEETAH.config  # the defaults: the paper's DDPG setting (one place, the preset)


@struct.dataclass
class DDPGState:
    """Learner state of one DDPG run."""

    actor_params: Any  # pytree of float32: online actor π
    critic_params: Any  # pytree of float32: online critic Q
    target_actor_params: Any  # pytree of float32: π', Polyak average of `actor_params`
    target_critic_params: Any  # pytree of float32: Q', Polyak average of `critic_params`
    actor_opt_state: Any  # optax state of the actor optimizer; holds the learning rate
    critic_opt_state: Any  # optax state of the critic optimizer; holds the learning rate
    update_count: jax.Array  # [] int32: learner updates done so far


def make_agent(
    obs_shape: Sequence[int],
    action_dim: int,
    action_low: Any,
    action_high: Any,
    hidden: Sequence[int] = _DDPG.hidden,
    random_steps: int = _DDPG.random_steps,
    optimizer: str = _DDPG.optimizer,
    huber_delta: float | None = None,
) -> Agent:
    """Build a DDPG agent.

    Args:
      obs_shape: shape of one observation, e.g. (17,) for HalfCheetah.
      action_dim: number of action dims, e.g. 6 for HalfCheetah.
      action_low, action_high: scalars or [action_dim] bounds.
      hidden: widths of the ReLU layers of both actor and critic (paper: (256, 256)).
      random_steps: env steps of uniform random actions before the actor acts (paper: 10,000).
      optimizer: "adam" (paper) or "rmsprop"; both nets use it with ``hp.lr`` (paper: 3e-4).
      huber_delta: None for the squared critic loss (default), else the Huber threshold.

    Returns:
      An `Agent` whose state is a `DDPGState` and whose actions are [action_dim] float32.
    """
    nets = actor_critic.build(
        obs_shape,
        action_dim,
        action_low,
        action_high,
        hidden,
        random_steps,
        optimizer,
        huber_delta,
        Critic,
    )
    actor, critic, huber_delta = nets.actor, nets.critic, nets.huber_delta

    def init(key: jax.Array, obs_example: jax.Array, hp: AgentHParams) -> DDPGState:
        k_actor, k_critic = jax.random.split(key)
        return DDPGState(**actor_critic.init_fields(nets, k_actor, k_critic, obs_example, hp))

    def critic_loss_fn(critic_params, state: DDPGState, batch: Transition, weights, hp):
        a_t = actor.apply(state.target_actor_params, batch.next_obs)
        q_t = critic.apply(state.target_critic_params, batch.next_obs, a_t)
        q_tm1 = critic.apply(critic_params, batch.obs, batch.action)
        td_error = jax.vmap(ddpg_critic_td_error)(
            q_tm1, batch.reward, discount(hp.gamma, batch.terminated), q_t
        )
        return weighted_td_loss(td_error, weights, huber_delta), (td_error, q_tm1)

    def learn(
        state: DDPGState, batch: Transition, weights: jax.Array, hp: AgentHParams
    ) -> tuple[DDPGState, jax.Array, dict[str, jax.Array]]:
        chex.assert_rank([batch.reward, batch.terminated, weights], 1)
        chex.assert_rank(batch.action, 2)
        tx = make_optimizer(nets.optimizer, hp.lr)

        critic_params, critic_opt_state, critic_loss, (td_error, q_tm1) = loss_step(
            tx,
            critic_loss_fn,
            state.critic_params,
            state.critic_opt_state,
            hp.lr,
            state,
            batch,
            weights,
            hp,
        )
        actor_params, actor_opt_state, actor_loss = actor_critic.actor_step(
            nets,
            tx,
            critic.apply,
            state.actor_params,
            state.actor_opt_state,
            critic_params,
            batch.obs,
            hp.lr,
        )

        new_state = DDPGState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=soft_update(actor_params, state.target_actor_params, hp.tau),
            target_critic_params=soft_update(critic_params, state.target_critic_params, hp.tau),
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            update_count=state.update_count + 1,
        )
        metrics = actor_critic.learn_metrics(critic_loss, actor_loss, q_tm1, td_error)
        return new_state, td_error, metrics

    return Agent(init=init, act=actor_critic.make_act(nets), learn=learn)
