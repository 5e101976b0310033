"""CartPole-v1 in pure JAX, step for step equal to gymnasium's `CartPole-v1`.

Gymnasium integrates in float64 and returns float32 observations; here the state is float32
throughout. One step from the same state agrees to ~1e-7, but the upright pole is unstable, so
rounding grows along a trajectory: over a long balanced episode two open-loop runs drift apart
(~2e-5 by step 100, O(1) by step 300 under the same actions). Compare one step at a time.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from fper_jax.envs.base import Env, EnvSpec, TimeStep

GRAVITY = 9.8
MASS_CART = 1.0
MASS_POLE = 0.1
TOTAL_MASS = MASS_POLE + MASS_CART
HALF_POLE_LENGTH = 0.5
POLEMASS_LENGTH = MASS_POLE * HALF_POLE_LENGTH
FORCE_MAG = 10.0
TAU = 0.02
THETA_THRESHOLD_RADIANS = 12 * 2 * math.pi / 360
X_THRESHOLD = 2.4
RESET_BOUND = 0.05
MAX_EPISODE_STEPS = 500


class CartPoleState(NamedTuple):
    physics: jax.Array  # [4] float32: x, x_dot, theta, theta_dot
    episode_step: jax.Array  # [] int32: steps taken in the current episode


def _sample_physics(key: jax.Array) -> jax.Array:
    return jax.random.uniform(key, (4,), jnp.float32, -RESET_BOUND, RESET_BOUND)


def reset(key: jax.Array) -> tuple[CartPoleState, jax.Array]:
    """Starts an episode. Args: key. Returns (state, obs [4] float32)."""
    physics = _sample_physics(key)
    return CartPoleState(physics, jnp.zeros((), jnp.int32)), physics


def physics_step(physics: jax.Array, action: jax.Array) -> jax.Array:
    """Gymnasium's euler update. Args: physics [4] float32, action [] int (0 left, 1 right)."""
    x, x_dot, theta, theta_dot = physics
    force = jnp.where(action == 1, FORCE_MAG, -FORCE_MAG)
    costheta = jnp.cos(theta)
    sintheta = jnp.sin(theta)
    temp = (force + POLEMASS_LENGTH * jnp.square(theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        HALF_POLE_LENGTH * (4.0 / 3.0 - MASS_POLE * jnp.square(costheta) / TOTAL_MASS)
    )
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    return jnp.stack(
        [x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc]
    ).astype(jnp.float32)


def step(state: CartPoleState, action: jax.Array, key: jax.Array) -> tuple[CartPoleState, TimeStep]:
    """One step with auto-reset.

    Args:
      state: CartPoleState of one run.
      action: [] int32, 0 pushes left, 1 pushes right.
      key: used only to draw the next episode's start state.
    Returns:
      (state, TimeStep) with reward 1.0 on every step, including the terminating one.
    """
    final_physics = physics_step(state.physics, action)
    x, theta = final_physics[0], final_physics[2]
    terminated = (jnp.abs(x) > X_THRESHOLD) | (jnp.abs(theta) > THETA_THRESHOLD_RADIANS)
    episode_step = state.episode_step + 1
    truncated = (episode_step >= MAX_EPISODE_STEPS) & ~terminated
    done = terminated | truncated
    next_physics = jnp.where(done, _sample_physics(key), final_physics)
    next_state = CartPoleState(next_physics, jnp.where(done, 0, episode_step).astype(jnp.int32))
    timestep = TimeStep(
        obs=next_physics,
        reward=jnp.ones((), jnp.float32),
        terminated=terminated,
        truncated=truncated,
        final_obs=final_physics,
    )
    return next_state, timestep


SPEC = EnvSpec(
    name="cartpole",
    obs_shape=(4,),
    num_actions=2,
    action_shape=(),
    action_low=None,
    action_high=None,
    max_episode_steps=MAX_EPISODE_STEPS,
)


def make_cartpole() -> Env:
    """The native JAX CartPole-v1."""
    return Env(spec=SPEC, reset=reset, step=step)
