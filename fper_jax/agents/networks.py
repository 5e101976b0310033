"""Flax networks: the dueling Q-network (Eq. 4), the DDPG/TD3 actor and critics.

Every network takes observations [*batch, *obs_shape] and flattens the observation dims, so
one definition serves a single observation, a batch, or a vmapped run.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp


def dueling_aggregation(value: jax.Array, advantages: jax.Array) -> jax.Array:
    """Eq. (4): Q(s, a) = V(s) + (A(s, a) - mean_a' A(s, a')).

    Args:
      value: [*batch] state value V(s).
      advantages: [*batch, num_actions] advantages A(s, ·).

    Returns:
      [*batch, num_actions] action values Q(s, ·).
    """
    chex.assert_rank(advantages, value.ndim + 1)
    return value[..., None] + advantages - jnp.mean(advantages, axis=-1, keepdims=True)


def flatten_obs(obs: jax.Array, obs_ndim: int) -> jax.Array:
    """[*batch, *obs_shape] -> [*batch, prod(obs_shape)] float32."""
    batch_shape = obs.shape[: obs.ndim - obs_ndim]
    return jnp.reshape(obs, (*batch_shape, -1)).astype(jnp.float32)


class MLP(nn.Module):
    """ReLU layers of the given widths (no output layer)."""

    layer_sizes: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.layer_sizes:
            x = nn.relu(nn.Dense(width)(x))
        return x


class DuelingQNetwork(nn.Module):
    """Shared ReLU torso (paper: 512 -> 128), then a linear value head V(s) and a linear
    advantage head A(s, ·), combined by Eq. (4). Returns [*batch, num_actions]."""

    torso: Sequence[int]
    num_actions: int
    obs_ndim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        features = MLP(self.torso)(flatten_obs(obs, self.obs_ndim))
        value = nn.Dense(1, name="value")(features)[..., 0]
        advantages = nn.Dense(self.num_actions, name="advantage")(features)
        return dueling_aggregation(value, advantages)


class Actor(nn.Module):
    """Deterministic policy π(s): ReLU layers, then tanh squashed onto [low, high].
    Returns [*batch, action_dim] float32."""

    hidden: Sequence[int]
    action_low: tuple[float, ...]  # [action_dim], a tuple so the module stays hashable
    action_high: tuple[float, ...]  # [action_dim]
    obs_ndim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        low = jnp.asarray(self.action_low, jnp.float32)
        high = jnp.asarray(self.action_high, jnp.float32)
        features = MLP(self.hidden)(flatten_obs(obs, self.obs_ndim))
        squashed = jnp.tanh(nn.Dense(len(self.action_low))(features))
        return low + 0.5 * (high - low) * (squashed + 1.0)


class Critic(nn.Module):
    """Action-value network Q(s, a) on the concatenation [s, a]. Returns [*batch]."""

    hidden: Sequence[int]
    obs_ndim: int

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([flatten_obs(obs, self.obs_ndim), action.astype(jnp.float32)], -1)
        return nn.Dense(1)(MLP(self.hidden)(x))[..., 0]


class TwinCritic(nn.Module):
    """TD3's two independent critics Q1, Q2. Returns ([*batch], [*batch])."""

    hidden: Sequence[int]
    obs_ndim: int

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        q1 = Critic(self.hidden, self.obs_ndim, name="q1")(obs, action)
        q2 = Critic(self.hidden, self.obs_ndim, name="q2")(obs, action)
        return q1, q2
