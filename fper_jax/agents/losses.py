"""The agents' TD errors and losses, each equation in one named place.

As in rlax, a TD error handles a single transition (``q_tm1, a_tm1, r_t, discount_t, q_t``) and
callers batch it with ``jax.vmap``; the TD error, not a scalar loss, is what is returned, since
the prioritized buffer needs it back. ``discount_t = γ · (1 - terminated)``: a terminal s_t is
not bootstrapped, a truncated one is (truncation is never stored as terminated).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import optax


def discount(gamma: jax.Array, terminated: jax.Array) -> jax.Array:
    """Per-transition bootstrap discount γ·(1 - terminated): [B] float32."""
    return gamma * (1.0 - terminated.astype(jnp.float32))


def dqn_td_error(
    q_tm1: jax.Array,
    a_tm1: jax.Array,
    r_t: jax.Array,
    discount_t: jax.Array,
    q_t_target: jax.Array,
    q_t_online: jax.Array,
    double: jax.Array,
) -> jax.Array:
    """Eq. (8): δ = r_t + γ_t · Q'(s_t, argmax_a Q̃(s_t, a)) - Q(s_{t-1}, a_{t-1}).

    The argmax is taken over the target net's values Q̃ = Q' (DQN) or, with ``double``, over the
    online net's Q̃ = Q (Double DQN, van Hasselt et al. 2016); the target net evaluates it.

    Args:
      q_tm1: [A] online Q(s_{t-1}, ·).
      a_tm1: [] int action taken.
      r_t: [] reward.
      discount_t: [] γ·(1 - terminated).
      q_t_target: [A] target-net Q'(s_t, ·).
      q_t_online: [A] online-net Q(s_t, ·), only used to select when ``double``.
      double: [] bool.

    Returns:
      [] signed TD error δ; the bootstrap target carries no gradient.
    """
    chex.assert_rank([q_tm1, a_tm1, r_t, discount_t, q_t_target, q_t_online], [1, 0, 0, 0, 1, 1])
    selector = jnp.where(double, q_t_online, q_t_target)
    a_t = jnp.argmax(selector)
    target = jax.lax.stop_gradient(r_t + discount_t * q_t_target[a_t])
    return target - q_tm1[a_tm1]


def ddpg_critic_td_error(
    q_tm1: jax.Array, r_t: jax.Array, discount_t: jax.Array, q_t: jax.Array
) -> jax.Array:
    """Eq. (6): δ = r_t + γ_t · Q'(s_t, π'(s_t)) - Q(s_{t-1}, a_{t-1}); L(w) = δ².

    Args:
      q_tm1: [] online critic Q(s_{t-1}, a_{t-1}).
      r_t: [] reward.
      discount_t: [] γ·(1 - terminated).
      q_t: [] target critic at the target actor's action, Q'(s_t, π'(s_t)).

    Returns:
      [] signed TD error δ; the bootstrap target carries no gradient.
    """
    chex.assert_rank([q_tm1, r_t, discount_t, q_t], 0)
    return jax.lax.stop_gradient(r_t + discount_t * q_t) - q_tm1


def td3_critic_td_errors(
    q1_tm1: jax.Array,
    q2_tm1: jax.Array,
    r_t: jax.Array,
    discount_t: jax.Array,
    q1_t: jax.Array,
    q2_t: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """TD3 (Fujimoto et al. 2018) clipped double-Q: Eq. (6) with the target
    y = r_t + γ_t · min(Q1'(s_t, ã), Q2'(s_t, ã)), ã the smoothed target action, shared by both
    critics.

    Args:
      q1_tm1, q2_tm1: [] the two online critics at (s_{t-1}, a_{t-1}).
      r_t: [] reward.
      discount_t: [] γ·(1 - terminated).
      q1_t, q2_t: [] the two target critics at (s_t, ã).

    Returns:
      ([] δ1, [] δ2): signed TD errors of each critic against the shared target.
    """
    chex.assert_rank([q1_tm1, q2_tm1, r_t, discount_t, q1_t, q2_t], 0)
    target = jax.lax.stop_gradient(r_t + discount_t * jnp.minimum(q1_t, q2_t))
    return target - q1_tm1, target - q2_tm1


def td3_smoothed_target_action(
    a_t: jax.Array,
    standard_normal: jax.Array,
    policy_noise: jax.Array,
    noise_clip: jax.Array,
    action_low: jax.Array,
    action_high: jax.Array,
) -> jax.Array:
    """TD3 target policy smoothing: ã = clip(π'(s_t) + clip(σ ε, -c, c), low, high), ε ~ N(0, 1).

    σ and c are in units of the action half-range (high - low) / 2, so on [-1, 1] they are the
    usual absolute values.

    Args:
      a_t: [*batch, action_dim] target actor action π'(s_t).
      standard_normal: like ``a_t``, a N(0, 1) draw.
      policy_noise: [] σ; noise_clip: [] c.
      action_low, action_high: [action_dim] bounds.

    Returns:
      [*batch, action_dim] smoothed target action.
    """
    half_range = 0.5 * (action_high - action_low)
    clip = noise_clip * half_range
    smoothing = jnp.clip(policy_noise * half_range * standard_normal, -clip, clip)
    return jnp.clip(a_t + smoothing, action_low, action_high)


def ddpg_actor_objective(q_of_policy_action: jax.Array) -> jax.Array:
    """Eq. (7): the actor ascends Q(s, π(s)); as a loss to minimise, -Q(s, π(s)).

    Differentiating it w.r.t. the actor params only gives ∇_a Q(s, a)|_{a=π(s)} ∇_v π(s)
    (the critic params are not differentiated).

    Args:
      q_of_policy_action: [] critic value Q(s, π(s)).

    Returns:
      [] the per-transition actor loss.
    """
    chex.assert_rank(q_of_policy_action, 0)
    return -q_of_policy_action


def weighted_td_loss(
    td_error: jax.Array, weights: jax.Array, huber_delta: float | None = None
) -> jax.Array:
    """IS-weighted TD loss L = (1/B) Σ_j w_j · ℓ(δ_j) (Algorithm 2 line 20, with ½ so that
    ∇L = (1/B) Σ_j w_j δ_j ∇Q_j, the weight change of Algorithm 1 line 17).

    ℓ(δ) = ½ δ² by default; with ``huber_delta`` = d, the Huber loss (½ δ² for |δ| ≤ d, else
    d (|δ| - ½ d)). The mean is over the batch, not normalised by Σ w (the buffer already
    normalises weights by their maximum).

    Args:
      td_error: [B] signed δ.
      weights: [B] importance-sampling weights (1 for uniform replay).
      huber_delta: static; None for the squared loss.

    Returns:
      [] scalar loss.
    """
    chex.assert_rank([td_error, weights], 1)
    if huber_delta is None:
        per_sample = 0.5 * jnp.square(td_error)
    else:
        per_sample = optax.losses.huber_loss(td_error, delta=huber_delta)
    return jnp.mean(jax.lax.stop_gradient(weights) * per_sample)
