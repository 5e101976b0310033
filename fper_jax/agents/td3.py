"""TD3 (Fujimoto et al. 2018), the stronger continuous-control baseline beside DDPG.

Twin critics trained on the clipped double-Q target with target policy smoothing; the actor
(Eq. 7 on the first critic) and all target networks move only every ``policy_delay`` learner
updates. The delayed update is computed every update and kept with ``jnp.where`` on
``update_count % policy_delay == 0`` (no ``lax.cond`` in the scanned step). Exploration is
DDPG's (`actor_critic.make_act`).

The TD error handed back to the prioritized buffer is the first critic's δ1 (both critics share
one target; δ1 is the error of the critic the actor follows).
The smoothing noise needs randomness inside ``learn``, so the state carries its own key.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

from fper_jax.agents import actor_critic
from fper_jax.agents.base import (
    Agent,
    AgentHParams,
    Transition,
    check_positive_int,
    loss_step,
    make_optimizer,
    select_tree,
    soft_update,
)
from fper_jax.agents.losses import (
    discount,
    td3_critic_td_errors,
    td3_smoothed_target_action,
    weighted_td_loss,
)
from fper_jax.agents.networks import TwinCritic
from fper_jax.presets import HALFCHEETAH

_DDPG = HALFCHEETAH.config  # the defaults: the paper's DDPG setting (one place, the preset)


@struct.dataclass
class TD3State:
    """Learner state of one TD3 run."""

    actor_params: Any  # pytree of float32: online actor π
    critic_params: Any  # pytree of float32: online twin critics {q1, q2}
    target_actor_params: Any  # pytree of float32: π', Polyak average of `actor_params`
    target_critic_params: Any  # pytree of float32: twin Q', Polyak average of `critic_params`
    actor_opt_state: Any  # optax state of the actor optimizer; holds the learning rate
    critic_opt_state: Any  # optax state of the critic optimizer; holds the learning rate
    update_count: jax.Array  # [] int32: learner updates done so far
    key: jax.Array  # PRNG key: target policy smoothing noise, split at every update


def make_agent(
    obs_shape: Sequence[int],
    action_dim: int,
    action_low: Any,
    action_high: Any,
    hidden: Sequence[int] = _DDPG.hidden,
    random_steps: int = _DDPG.random_steps,
    policy_delay: int = _DDPG.policy_delay,
    optimizer: str = _DDPG.optimizer,
    huber_delta: float | None = None,
) -> Agent:
    """Build a TD3 agent.

    Args:
      obs_shape: shape of one observation, e.g. (17,) for HalfCheetah.
      action_dim: number of action dims, e.g. 6 for HalfCheetah.
      action_low, action_high: scalars or [action_dim] bounds.
      hidden: widths of the ReLU layers of the actor and of each critic (paper's DDPG: 256, 256).
      random_steps: env steps of uniform random actions before the actor acts.
      policy_delay: learner updates per actor and target update (Fujimoto et al.: 2).
      optimizer: "adam" (default) or "rmsprop"; all nets use it with ``hp.lr``.
      huber_delta: None for the squared critic loss (default), else the Huber threshold.

    Returns:
      An `Agent` whose state is a `TD3State` and whose actions are [action_dim] float32.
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
        TwinCritic,
    )
    policy_delay = check_positive_int("policy_delay", policy_delay)
    actor, critic, huber_delta = nets.actor, nets.critic, nets.huber_delta
    action_low = jnp.asarray(nets.action_low)
    action_high = jnp.asarray(nets.action_high)

    def init(key: jax.Array, obs_example: jax.Array, hp: AgentHParams) -> TD3State:
        k_actor, k_critic, k_state = jax.random.split(key, 3)
        fields = actor_critic.init_fields(nets, k_actor, k_critic, obs_example, hp)
        return TD3State(**fields, key=k_state)

    def critic_loss_fn(critic_params, state: TD3State, batch: Transition, weights, k_smooth, hp):
        target_action = actor.apply(state.target_actor_params, batch.next_obs)
        standard_normal = jax.random.normal(k_smooth, target_action.shape, jnp.float32)
        smoothed_action = td3_smoothed_target_action(
            target_action, standard_normal, hp.policy_noise, hp.noise_clip, action_low, action_high
        )
        q1_t, q2_t = critic.apply(state.target_critic_params, batch.next_obs, smoothed_action)
        q1_tm1, q2_tm1 = critic.apply(critic_params, batch.obs, batch.action)
        td1, td2 = jax.vmap(td3_critic_td_errors)(
            q1_tm1, q2_tm1, batch.reward, discount(hp.gamma, batch.terminated), q1_t, q2_t
        )
        loss = weighted_td_loss(td1, weights, huber_delta) + weighted_td_loss(
            td2, weights, huber_delta
        )
        return loss, (td1, q1_tm1)

    def q1_of_action(critic_params, obs, action):
        return critic.apply(critic_params, obs, action)[0]

    def learn(
        state: TD3State, batch: Transition, weights: jax.Array, hp: AgentHParams
    ) -> tuple[TD3State, jax.Array, dict[str, jax.Array]]:
        chex.assert_rank([batch.reward, batch.terminated, weights], 1)
        chex.assert_rank(batch.action, 2)
        tx = make_optimizer(nets.optimizer, hp.lr)
        key, k_smooth = jax.random.split(state.key)

        critic_params, critic_opt_state, critic_loss, (td_error, q1_tm1) = loss_step(
            tx,
            critic_loss_fn,
            state.critic_params,
            state.critic_opt_state,
            hp.lr,
            state,
            batch,
            weights,
            k_smooth,
            hp,
        )
        delayed_actor_params, delayed_actor_opt_state, actor_loss = actor_critic.actor_step(
            nets,
            tx,
            q1_of_action,
            state.actor_params,
            state.actor_opt_state,
            critic_params,
            batch.obs,
            hp.lr,
        )

        update_count = state.update_count + 1
        is_policy_update = update_count % policy_delay == 0
        actor_params = select_tree(is_policy_update, delayed_actor_params, state.actor_params)
        actor_opt_state = select_tree(
            is_policy_update, delayed_actor_opt_state, state.actor_opt_state
        )
        target_actor_params = select_tree(
            is_policy_update,
            soft_update(actor_params, state.target_actor_params, hp.tau),
            state.target_actor_params,
        )
        target_critic_params = select_tree(
            is_policy_update,
            soft_update(critic_params, state.target_critic_params, hp.tau),
            state.target_critic_params,
        )

        new_state = TD3State(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=target_actor_params,
            target_critic_params=target_critic_params,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            update_count=update_count,
            key=key,
        )
        metrics = actor_critic.learn_metrics(critic_loss, actor_loss, q1_tm1, td_error)
        return new_state, td_error, metrics

    return Agent(init=init, act=actor_critic.make_act(nets), learn=learn)
