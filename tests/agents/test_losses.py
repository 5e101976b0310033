"""Hand-derived values for each equation of `fper_jax.agents.losses` and `networks`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax.agents import losses
from fper_jax.agents.networks import dueling_aggregation


def test_dueling_aggregation_eq4():
    # V = 1, A = [1, 2, 3], mean A = 2  ->  Q = 1 + A - 2 = [0, 1, 2].
    q = dueling_aggregation(jnp.array(1.0), jnp.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(q, [0.0, 1.0, 2.0])
    # Batched: V = [0, -1], A = [[2, 0], [5, 5]]  ->  [[1, -1], [-1, -1]].
    q = dueling_aggregation(jnp.array([0.0, -1.0]), jnp.array([[2.0, 0.0], [5.0, 5.0]]))
    np.testing.assert_allclose(q, [[1.0, -1.0], [-1.0, -1.0]])


def test_discount_masks_only_termination():
    gamma = jnp.float32(0.99)
    np.testing.assert_allclose(losses.discount(gamma, jnp.array([False, True])), [0.99, 0.0])


Q_TM1 = jnp.array([1.0, 2.0])
Q_T_TARGET = jnp.array([3.0, 5.0])  # the target net prefers action 1
Q_T_ONLINE = jnp.array([4.0, 0.0])  # the online net prefers action 0


@pytest.mark.parametrize(
    ("double", "terminated", "expected"),
    [
        (False, False, 1.0 + 0.9 * 5.0 - 2.0),  # Q'(s', argmax Q') = 5
        (True, False, 1.0 + 0.9 * 3.0 - 2.0),  # Q'(s', argmax Q) = 3
        (False, True, 1.0 - 2.0),  # terminal: no bootstrap, δ < 0
        (True, True, 1.0 - 2.0),
    ],
)
def test_dqn_td_error_eq8(double, terminated, expected):
    discount_t = losses.discount(jnp.float32(0.9), jnp.array(terminated))
    td = losses.dqn_td_error(
        Q_TM1, jnp.array(1), jnp.array(1.0), discount_t, Q_T_TARGET, Q_T_ONLINE, jnp.array(double)
    )
    np.testing.assert_allclose(td, expected, rtol=1e-6)


def test_dqn_td_error_gradient_only_through_q_tm1():
    def loss(q_tm1, q_t_target):
        td = losses.dqn_td_error(
            q_tm1, jnp.array(0), jnp.array(1.0), jnp.array(0.9), q_t_target, Q_T_ONLINE, True
        )
        return 0.5 * td**2

    g_tm1, g_target = jax.grad(loss, argnums=(0, 1))(Q_TM1, Q_T_TARGET)
    td = 1.0 + 0.9 * 3.0 - 1.0
    np.testing.assert_allclose(g_tm1, [-td, 0.0], rtol=1e-6)  # dL/dQ(s,a) = -δ
    np.testing.assert_allclose(g_target, [0.0, 0.0])


def test_ddpg_critic_td_error_eq6():
    td = losses.ddpg_critic_td_error(jnp.array(2.0), jnp.array(1.0), jnp.array(0.5), jnp.array(4.0))
    np.testing.assert_allclose(td, 1.0 + 0.5 * 4.0 - 2.0)
    td = losses.ddpg_critic_td_error(jnp.array(2.0), jnp.array(1.0), jnp.array(0.0), jnp.array(4.0))
    np.testing.assert_allclose(td, -1.0)


def test_td3_critic_td_errors_use_min_of_target_critics():
    td1, td2 = losses.td3_critic_td_errors(
        jnp.array(1.0),
        jnp.array(2.0),
        jnp.array(0.5),
        jnp.array(0.9),
        jnp.array(3.0),
        jnp.array(5.0),
    )
    target = 0.5 + 0.9 * 3.0
    np.testing.assert_allclose([td1, td2], [target - 1.0, target - 2.0], rtol=1e-6)


def test_td3_smoothing_noise_is_clipped_in_half_range_units():
    low, high = jnp.array([-1.0, 0.0]), jnp.array([1.0, 4.0])  # half ranges 1 and 2
    a_t = jnp.array([0.0, 1.0])
    big = jnp.array([10.0, -10.0])
    smoothed = losses.td3_smoothed_target_action(a_t, big, 0.2, 0.5, low, high)
    np.testing.assert_allclose(smoothed, [0.5, 0.0])  # noise clipped to ±0.5 and ±1.0
    small = jnp.array([1.0, 1.0])
    smoothed = losses.td3_smoothed_target_action(jnp.array([0.9, 3.9]), small, 0.2, 0.5, low, high)
    np.testing.assert_allclose(smoothed, [1.0, 4.0])  # then clipped to the bounds


def test_ddpg_actor_objective_eq7_ascends_q():
    # Q(s, a) = -(a - 3)^2: the loss gradient w.r.t. a points away from the maximum at 3.
    grad = jax.grad(lambda a: losses.ddpg_actor_objective(-((a - 3.0) ** 2)))(jnp.array(1.0))
    np.testing.assert_allclose(grad, -4.0)


def test_weighted_td_loss_value():
    td, weights = jnp.array([1.0, -2.0]), jnp.array([1.0, 0.5])
    # mean(w · ½ δ²) = mean(0.5, 0.5 · 2) = 0.75.
    np.testing.assert_allclose(losses.weighted_td_loss(td, weights), 0.75)
    # Huber, d = 1: ℓ = [0.5, 1 · (2 - 0.5)] -> mean(0.5, 0.75) = 0.625.
    np.testing.assert_allclose(losses.weighted_td_loss(td, weights, huber_delta=1.0), 0.625)
    # The weights scale the gradient: dL/dδ = w δ / B, and carry none themselves.
    g_td, g_w = jax.grad(losses.weighted_td_loss, argnums=(0, 1))(td, weights)
    np.testing.assert_allclose(g_td, [0.5, -0.5])
    np.testing.assert_allclose(g_w, [0.0, 0.0])
