"""DDPG (Lillicrap et al. 2016) as in the paper's Sec. 5.3 and Algorithm 2.

Actor π(s) and critic Q(s, a), both ReLU 256 x 256 (paper), Adam 3e-4, soft targets with rate τ.
Per learner update: the critic descends the IS-weighted ½ δ² of Eq. (6); then the actor descends
Eq. (7)'s -Q(s, π(s)) under the just-updated critic (as in Fujimoto et al.'s reference DDPG), with
uniform weights (Algorithm 2 line 21 averages it over the batch without IS weights); then both
targets move by τ. Exploration: uniform random actions for the first ``random_steps`` env steps,
then π(s) + N(0, noise), clipped to the bounds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fper_jax.agents.base import (
    Agent,
    AgentHParams,
    Transition,
    batch_shape_of,
    check_huber_delta,
    check_layer_sizes,
    check_obs_shape,
    check_positive_int,
    make_optimizer,
    optimizer_step,
    soft_update,
)
from fper_jax.agents.losses import (
    ddpg_actor_objective,
    ddpg_critic_td_error,
    discount,
    weighted_td_loss,
)
from fper_jax.agents.networks import Actor, Critic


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


def check_action_space(
    action_dim: int, action_low: Any, action_high: Any
) -> tuple[int, np.ndarray, np.ndarray]:
    """Validate a box action space in plain Python.

    Args:
      action_dim: number of action dims (>= 1).
      action_low, action_high: scalars or [action_dim] finite bounds with low < high.

    Returns:
      (action_dim, low [action_dim] float32, high [action_dim] float32) as numpy arrays.
    """
    action_dim = check_positive_int("action_dim", action_dim)
    bounds = []
    for name, value in (("action_low", action_low), ("action_high", action_high)):
        array = np.asarray(value, dtype=np.float32)
        if array.shape not in ((), (action_dim,)):
            raise ValueError(
                f"{name} must be a scalar or of shape ({action_dim},), got shape {array.shape}"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{name} must be finite, got {value!r}")
        bounds.append(np.broadcast_to(array, (action_dim,)).copy())
    low, high = bounds
    if not np.all(low < high):
        raise ValueError(f"action_low must be < action_high in every dim, got {low} and {high}")
    return action_dim, low, high


def make_continuous_act(
    actor: Actor,
    obs_shape: tuple[int, ...],
    action_low: np.ndarray,
    action_high: np.ndarray,
    random_steps: int,
) -> Callable[..., jax.Array]:
    """The act function shared by DDPG and TD3 (any state with ``actor_params``).

    explore=False: π(s). explore=True: uniform on [low, high] while ``step < random_steps``
    (paper: 10,000), else clip(π(s) + hp.noise · (high - low)/2 · N(0, 1), low, high); both are
    computed and one is selected with ``jnp.where``. Returns [*batch, action_dim] float32.
    """
    low = jnp.asarray(action_low)
    high = jnp.asarray(action_high)
    half_range = 0.5 * (high - low)

    def act(state, obs, key, step, hp: AgentHParams, explore: bool) -> jax.Array:
        batch_shape_of(obs, obs_shape)
        policy_action = actor.apply(state.actor_params, obs)
        if not explore:
            return policy_action
        k_uniform, k_noise = jax.random.split(key)
        shape = policy_action.shape
        uniform_action = jax.random.uniform(k_uniform, shape, jnp.float32, low, high)
        gaussian = jax.random.normal(k_noise, shape, jnp.float32)
        noisy_action = jnp.clip(policy_action + hp.noise * half_range * gaussian, low, high)
        return jnp.where(step < random_steps, uniform_action, noisy_action)

    return act


def make_agent(
    obs_shape: Sequence[int],
    action_dim: int,
    action_low: Any,
    action_high: Any,
    hidden: Sequence[int] = (256, 256),
    random_steps: int = 10_000,
    optimizer: str = "adam",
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
    obs_shape = check_obs_shape(obs_shape)
    action_dim, low, high = check_action_space(action_dim, action_low, action_high)
    hidden = check_layer_sizes("hidden", hidden)
    random_steps = check_positive_int("random_steps", random_steps, minimum=0)
    huber_delta = check_huber_delta(huber_delta)
    make_optimizer(optimizer, 1e-3)

    obs_ndim = len(obs_shape)
    actor = Actor(hidden, tuple(low.tolist()), tuple(high.tolist()), obs_ndim)
    critic = Critic(hidden, obs_ndim)

    def init(key: jax.Array, obs_example: jax.Array, hp: AgentHParams) -> DDPGState:
        batch_shape_of(obs_example, obs_shape)
        k_actor, k_critic = jax.random.split(key)
        action_example = jnp.zeros((*obs_example.shape[: obs_example.ndim - obs_ndim], action_dim))
        actor_params = actor.init(k_actor, obs_example)
        critic_params = critic.init(k_critic, obs_example, action_example)
        tx = make_optimizer(optimizer, hp.lr)
        return DDPGState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=actor_params,
            target_critic_params=critic_params,
            actor_opt_state=tx.init(actor_params),
            critic_opt_state=tx.init(critic_params),
            update_count=jnp.zeros((), jnp.int32),
        )

    def critic_loss_fn(critic_params, state: DDPGState, batch: Transition, weights, hp):
        a_t = actor.apply(state.target_actor_params, batch.next_obs)
        q_t = critic.apply(state.target_critic_params, batch.next_obs, a_t)
        q_tm1 = critic.apply(critic_params, batch.obs, batch.action)
        td_error = jax.vmap(ddpg_critic_td_error)(
            q_tm1, batch.reward, discount(hp.gamma, batch.terminated), q_t
        )
        return weighted_td_loss(td_error, weights, huber_delta), (td_error, q_tm1)

    def actor_loss_fn(actor_params, critic_params, obs):
        q_of_policy_action = critic.apply(critic_params, obs, actor.apply(actor_params, obs))
        return jnp.mean(jax.vmap(ddpg_actor_objective)(q_of_policy_action))

    def learn(
        state: DDPGState, batch: Transition, weights: jax.Array, hp: AgentHParams
    ) -> tuple[DDPGState, jax.Array, dict[str, jax.Array]]:
        chex.assert_rank([batch.reward, batch.terminated, weights], 1)
        chex.assert_rank(batch.action, 2)
        tx = make_optimizer(optimizer, hp.lr)

        (critic_loss, (td_error, q_tm1)), critic_grads = jax.value_and_grad(
            critic_loss_fn, has_aux=True
        )(state.critic_params, state, batch, weights, hp)
        critic_params, critic_opt_state = optimizer_step(
            tx, critic_grads, state.critic_opt_state, state.critic_params, hp.lr
        )

        actor_loss, actor_grads = jax.value_and_grad(actor_loss_fn)(
            state.actor_params, critic_params, batch.obs
        )
        actor_params, actor_opt_state = optimizer_step(
            tx, actor_grads, state.actor_opt_state, state.actor_params, hp.lr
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
        metrics = {
            "loss/critic": critic_loss,
            "loss/actor": actor_loss,
            "q/mean": jnp.mean(q_tm1),
            "td/abs_mean": jnp.mean(jnp.abs(td_error)),
        }
        return new_state, td_error, metrics

    act = make_continuous_act(actor, obs_shape, low, high, random_steps)
    return Agent(init=init, act=act, learn=learn)
