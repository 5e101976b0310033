"""What DDPG and TD3 share: the box action space, the deterministic actor with its critic(s),
their initial parameters and optimizer states, and exploration (Algorithm 2's act step).

`build` validates the arguments of a continuous agent's ``make_agent`` once and returns the
networks as one frozen record; `init_fields` and `make_act` are the pure functions both agents
use on it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from fper_jax.agents.base import (
    AgentHParams,
    batch_shape_of,
    check_huber_delta,
    check_layer_sizes,
    check_obs_shape,
    check_positive_int,
    make_optimizer,
    optimizer_step,
)
from fper_jax.agents.losses import ddpg_actor_objective
from fper_jax.agents.networks import Actor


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


@dataclasses.dataclass(frozen=True)
class ActorCritic:
    """The validated networks and settings of one continuous agent.

    obs_shape: shape of one observation.
    action_dim, action_low, action_high: the box action space ([action_dim] float32 bounds).
    actor: π(s) -> [*batch, action_dim] on [low, high].
    critic: Q(s, a) (a `Critic`, or a `TwinCritic` for TD3).
    optimizer: "adam" or "rmsprop", used for both nets with ``hp.lr``.
    random_steps: env steps of uniform random actions before the actor acts.
    huber_delta: None for the squared critic loss, else the Huber threshold.
    """

    obs_shape: tuple[int, ...]
    action_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    actor: Actor
    critic: nn.Module
    optimizer: str
    random_steps: int
    huber_delta: float | None


def build(
    obs_shape: Sequence[int],
    action_dim: int,
    action_low: Any,
    action_high: Any,
    hidden: Sequence[int],
    random_steps: int,
    optimizer: str,
    huber_delta: float | None,
    critic_class: Callable[..., nn.Module],
) -> ActorCritic:
    """Validates a continuous agent's arguments (clear errors, in plain Python) and builds its
    networks: the actor and ``critic_class(hidden, obs_ndim)``, both with ReLU layers ``hidden``.
    """
    obs_shape = check_obs_shape(obs_shape)
    action_dim, low, high = check_action_space(action_dim, action_low, action_high)
    hidden = check_layer_sizes("hidden", hidden)
    random_steps = check_positive_int("random_steps", random_steps, minimum=0)
    huber_delta = check_huber_delta(huber_delta)
    make_optimizer(optimizer, 1e-3)  # raises on an unknown name
    obs_ndim = len(obs_shape)
    return ActorCritic(
        obs_shape=obs_shape,
        action_dim=action_dim,
        action_low=low,
        action_high=high,
        actor=Actor(hidden, tuple(low.tolist()), tuple(high.tolist()), obs_ndim),
        critic=critic_class(hidden, obs_ndim),
        optimizer=optimizer,
        random_steps=random_steps,
        huber_delta=huber_delta,
    )


def init_fields(
    nets: ActorCritic,
    k_actor: jax.Array,
    k_critic: jax.Array,
    obs_example: jax.Array,
    hp: AgentHParams,
) -> dict[str, Any]:
    """The fields DDPG's and TD3's states share, freshly initialised.

    Args:
      nets: from `build`.
      k_actor, k_critic: PRNG keys of the actor's and the critic's initial parameters.
      obs_example: [*batch, *obs_shape] observations that fix the parameter shapes.
      hp: the run's hyperparameters (``hp.lr`` goes into the optimizer states).

    Returns:
      {actor_params, critic_params, target_actor_params, target_critic_params,
      actor_opt_state, critic_opt_state, update_count}: targets start equal to the online nets.
    """
    batch_shape = batch_shape_of(obs_example, nets.obs_shape)
    action_example = jnp.zeros((*batch_shape, nets.action_dim))
    actor_params = nets.actor.init(k_actor, obs_example)
    critic_params = nets.critic.init(k_critic, obs_example, action_example)
    tx = make_optimizer(nets.optimizer, hp.lr)
    return {
        "actor_params": actor_params,
        "critic_params": critic_params,
        "target_actor_params": actor_params,
        "target_critic_params": critic_params,
        "actor_opt_state": tx.init(actor_params),
        "critic_opt_state": tx.init(critic_params),
        "update_count": jnp.zeros((), jnp.int32),
    }


def make_act(nets: ActorCritic) -> Callable[..., jax.Array]:
    """The act function of DDPG and TD3 (any state with ``actor_params``).

    explore=False: π(s). explore=True: uniform on [low, high] while ``step < random_steps``
    (paper: 10,000), else clip(π(s) + hp.noise · (high - low)/2 · N(0, 1), low, high); both are
    computed and one is selected with ``jnp.where``. Returns [*batch, action_dim] float32.
    """
    low = jnp.asarray(nets.action_low)
    high = jnp.asarray(nets.action_high)
    half_range = 0.5 * (high - low)

    def act(state, obs, key, step, hp: AgentHParams, explore: bool) -> jax.Array:
        batch_shape_of(obs, nets.obs_shape)
        policy_action = nets.actor.apply(state.actor_params, obs)
        if not explore:
            return policy_action
        k_uniform, k_noise = jax.random.split(key)
        shape = policy_action.shape
        uniform_action = jax.random.uniform(k_uniform, shape, jnp.float32, low, high)
        gaussian = jax.random.normal(k_noise, shape, jnp.float32)
        noisy_action = jnp.clip(policy_action + hp.noise * half_range * gaussian, low, high)
        return jnp.where(step < nets.random_steps, uniform_action, noisy_action)

    return act


def actor_step(
    nets: ActorCritic,
    tx,
    q_of_action: Callable[[Any, jax.Array, jax.Array], jax.Array],
    actor_params: Any,
    actor_opt_state: Any,
    critic_params: Any,
    obs: jax.Array,
    lr: jax.Array,
) -> tuple[Any, Any, jax.Array]:
    """One optimizer step of the actor on Eq. (7): minimise mean_j -Q(s_j, π(s_j)).

    Args:
      nets: from `build`.
      tx: the optax optimizer (`base.make_optimizer`).
      q_of_action: (critic_params, obs [B, *obs_shape], action [B, action_dim]) -> [B] the Q the
        actor follows (DDPG's critic, TD3's first critic).
      actor_params, actor_opt_state: the actor's parameters and optimizer state.
      critic_params: the critic's parameters, already updated in this learner step.
      obs: [B, *obs_shape] the sampled s_{t-1}; the batch mean is unweighted (Algorithm 2 l. 21).
      lr: [] the run's learning rate.

    Returns:
      (new actor params, new actor optimizer state, the objective before the step).
    """

    def objective(params):
        q = q_of_action(critic_params, obs, nets.actor.apply(params, obs))
        return jnp.mean(jax.vmap(ddpg_actor_objective)(q))

    actor_loss, grads = jax.value_and_grad(objective)(actor_params)
    new_params, new_opt_state = optimizer_step(tx, grads, actor_opt_state, actor_params, lr)
    return new_params, new_opt_state, actor_loss


def learn_metrics(
    critic_loss: jax.Array, actor_loss: jax.Array, q_tm1: jax.Array, td_error: jax.Array
) -> dict[str, jax.Array]:
    """The scalars both continuous agents report per learner update."""
    return {
        "loss/critic": critic_loss,
        "loss/actor": actor_loss,
        "q/mean": jnp.mean(q_tm1),
        "td/abs_mean": jnp.mean(jnp.abs(td_error)),
    }
