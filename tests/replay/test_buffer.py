"""The FPER buffer against the numpy reference of Algorithm 1, and its sampling distribution."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

from fper_jax import replay
from tests.replay.kernels import KERNELS, supported
from tests.replay.reference import ReferenceFPER

BATCH = 4


def item_of(value):
    return {
        "obs": jnp.full((3,), value, jnp.float32),
        "action": jnp.asarray(value).astype(jnp.int32),
    }


ADD = jax.jit(replay.add)
SAMPLE = jax.jit(replay.sample, static_argnums=2)
UPDATE = jax.jit(replay.update)


def assert_matches(state, ref):
    n = ref.size
    assert int(state.size) == ref.size
    assert int(state.cursor) == ref.cursor
    assert int(state.newest) == ref.newest
    np.testing.assert_array_equal(np.asarray(state.count), ref.count)
    np.testing.assert_array_equal(np.asarray(state.inserted), ref.inserted)
    assert int(state.added) == ref.added
    np.testing.assert_allclose(np.asarray(state.priority), ref.priority, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(state.td_abs), ref.td_abs, rtol=1e-6)
    np.testing.assert_allclose(float(state.max_priority), ref.max_priority, rtol=1e-5)
    np.testing.assert_allclose(float(state.max_td_abs), ref.max_td_abs, rtol=1e-6)
    if n:
        # the pointer is the argmin; under float32 ties it may name any slot of the minimum
        key = ref.eviction_key()
        assert key[int(state.pointer)] == pytest.approx(key.min(), rel=1e-5)
        np.testing.assert_array_equal(
            np.asarray(replay.ages(state, jnp.arange(n))), ref.ages(np.arange(n))
        )
        stored = np.asarray(state.items["obs"][:n, 0])
        np.testing.assert_array_equal(stored, [ref.items[i] for i in range(n)])


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    capacity=st.sampled_from([1, 3, 5, 8, 13]),
    mu=st.sampled_from([1.0, 0.9, 0.5]),
    alpha=st.sampled_from([0.6, 1.0]),
    lifetime_pointer=st.booleans(),
    combined=st.booleans(),
    branching=st.sampled_from([k for k in (2, 3, 32) if supported(k)]),
    pointer_rule=st.sampled_from(["td", "priority"]),
)
def test_random_sequences_match_reference(
    seed, capacity, mu, alpha, lifetime_pointer, combined, branching, pointer_rule
):
    rng = np.random.default_rng(seed)
    eps = 1e-3
    hp = replay.make_hparams(
        mu=mu,
        alpha=alpha,
        eps=eps,
        combined=combined,
        lifetime_pointer=lifetime_pointer,
        pointer_rule=pointer_rule,
    )
    ref = ReferenceFPER(capacity, mu, alpha, eps, lifetime_pointer, pointer_rule)
    state = replay.init(capacity, item_of(0.0), branching=branching, kernels=KERNELS)
    add, sample, update = ADD, SAMPLE, UPDATE
    key = jax.random.PRNGKey(seed)
    next_value = 1.0
    for _ in range(4 * capacity + 6):  # wraps around several times
        if ref.size == 0 or rng.random() < 0.5:
            state = add(state, item_of(next_value), hp)
            ref.add(next_value, slot=int(state.newest))
            next_value += 1.0
        else:
            key, k_sample = jax.random.split(key)
            beta = float(rng.uniform(0.4, 1.0))
            batch = sample(state, k_sample, BATCH, hp, beta)
            indices = np.asarray(batch.indices)
            assert np.all(indices < ref.size)
            if combined:
                assert indices[-1] == ref.newest
            np.testing.assert_allclose(np.asarray(batch.probs), ref.probs()[indices], rtol=1e-4)
            np.testing.assert_allclose(
                np.asarray(batch.weights), ref.weights(indices, beta), rtol=1e-4
            )
            np.testing.assert_array_equal(
                np.asarray(batch.items["obs"][:, 0]), [ref.items[i] for i in indices]
            )
            # TD errors: signed, spread over orders of magnitude, duplicates agree or not
            td = rng.choice([-1, 1], BATCH) * 10.0 ** rng.uniform(-3, 1, BATCH)
            state = update(state, batch.indices, jnp.asarray(td, jnp.float32), hp)
            order = np.argsort(indices, kind="stable")  # the reference processes any order
            ref.update(indices[order], td.astype(np.float32)[order])
        assert_matches(state, ref)


def test_lifetime_pointer_overwrites_lowest_td_slot():
    hp = replay.make_hparams(mu=0.9, eps=1e-6, lifetime_pointer=True)
    state = replay.init(4, item_of(0.0), kernels=KERNELS)
    for v in range(4):
        state = replay.add(state, item_of(float(v + 1)), hp)
    state = replay.update(state, jnp.arange(4), jnp.array([0.5, -0.05, 2.0, 0.3]), hp)
    assert int(state.pointer) == 1
    state = replay.add(state, item_of(9.0), hp)
    assert float(state.items["obs"][1, 0]) == 9.0  # slot 1 had the lowest |td|
    assert int(state.count[1]) == 0
    assert float(state.td_abs[1]) == pytest.approx(2.0)  # running max |td|: not evicted next
    assert int(state.pointer) == 3
    assert int(state.cursor) == 0  # the cyclic cursor does not move while the pointer writes
    off = hp.replace(lifetime_pointer=jnp.asarray(False))
    state = replay.add(state, item_of(10.0), off)
    assert float(state.items["obs"][0, 0]) == 10.0


def filled_state(capacity, n_filled, alpha, seed=0):
    """A buffer with n_filled slots of known, distinct priorities."""
    # eps = 0 (make_hparams refuses it) so the expected priorities are exactly |td|^alpha
    hp = replay.make_hparams(alpha=alpha).replace(eps=jnp.float32(0.0))
    state = replay.init(capacity, item_of(0.0), kernels=KERNELS)
    add = jax.jit(replay.add)
    for v in range(n_filled):
        state = add(state, item_of(float(v)), hp)
    td = jax.random.uniform(jax.random.PRNGKey(seed), (n_filled,), minval=0.05, maxval=3.0)
    state = replay.update(state, jnp.arange(n_filled), td, hp)
    return state, hp


def test_sampling_distribution_chi_square():
    n, batch, draws = 50, 32, 4000
    state, hp = filled_state(100, n, alpha=0.7)
    keys = jax.random.split(jax.random.PRNGKey(1), draws)
    indices = jax.jit(jax.vmap(lambda k: replay.sample(state, k, batch, hp, 0.5).indices))(keys)
    observed = np.bincount(np.asarray(indices).ravel(), minlength=100)
    assert observed[n:].sum() == 0
    p = np.asarray(state.priority[:n], np.float64) ** 0.7
    expected = p / p.sum() * observed.sum()
    chi2, p_value = stats.chisquare(observed[:n], expected)
    assert p_value > 1e-3, (chi2, p_value)
    # and the test has power: the same counts are far from uniform
    assert stats.chisquare(observed[:n])[1] < 1e-6


def test_cer_keeps_every_slot_reachable_chi_square():
    """CER's B - 1 prioritized draws follow P(i) over the whole buffer; the last is the newest."""
    n, batch, draws = 50, 8, 4000
    state, hp = filled_state(100, n, alpha=0.7)
    hp = hp.replace(combined=jnp.asarray(True))
    keys = jax.random.split(jax.random.PRNGKey(5), draws)
    indices = np.asarray(
        jax.jit(jax.vmap(lambda k: replay.sample(state, k, batch, hp, 0.5).indices))(keys)
    )
    np.testing.assert_array_equal(indices[:, -1], int(state.newest))
    observed = np.bincount(indices[:, :-1].ravel(), minlength=100)
    assert observed[n:].sum() == 0
    p = np.asarray(state.priority[:n], np.float64) ** 0.7
    expected = p / p.sum() * observed.sum()
    chi2, p_value = stats.chisquare(observed[:n], expected)
    assert p_value > 1e-3, (chi2, p_value)


def test_uniform_sampling_chi_square_and_unit_weights():
    n, batch, draws = 40, 32, 2000
    state, hp = filled_state(64, n, alpha=0.6)
    hp = hp.replace(prioritized=jnp.asarray(False))
    keys = jax.random.split(jax.random.PRNGKey(2), draws)
    out = jax.jit(jax.vmap(lambda k: replay.sample(state, k, batch, hp, 0.5)))(keys)
    observed = np.bincount(np.asarray(out.indices).ravel(), minlength=64)
    assert observed[n:].sum() == 0
    assert stats.chisquare(observed[:n])[1] > 1e-3
    np.testing.assert_array_equal(np.asarray(out.weights), 1.0)
    np.testing.assert_allclose(np.asarray(out.probs), 1.0 / n)


def test_no_empty_slot_in_1e5_batches_on_half_full_buffer():
    capacity, batch, draws = 1000, 32, 100_000
    state, hp = filled_state(capacity, capacity // 2, alpha=0.6)

    def count_empty(carry, key):
        indices = replay.sample(state, key, batch, hp, 0.4).indices
        return carry + jnp.sum(indices >= capacity // 2), None

    keys = jax.random.split(jax.random.PRNGKey(3), draws)
    empty, _ = jax.jit(lambda k: jax.lax.scan(count_empty, jnp.zeros((), jnp.int32), k))(keys)
    assert int(empty) == 0


def test_importance_weights_equal_formula():
    state, hp = filled_state(30, 20, alpha=0.6)
    beta = 0.4
    batch = replay.sample(state, jax.random.PRNGKey(4), 16, hp, beta)
    p = np.asarray(state.priority[:20], np.float64) ** 0.6
    probs = p / p.sum()
    w = (20 * probs) ** -beta
    idx = np.asarray(batch.indices)
    np.testing.assert_allclose(np.asarray(batch.probs), probs[idx], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(batch.weights), w[idx] / w.max(), rtol=1e-5)


def test_vmap_over_variants_equals_runs_one_by_one():
    variants = [
        dict(mu=1.0, prioritized=False),
        dict(mu=1.0),
        dict(mu=1.0, combined=True),
        dict(mu=0.9),
        dict(mu=0.9, lifetime_pointer=True),
        dict(mu=0.9, lifetime_pointer=True, pointer_rule="priority"),
    ]
    hps = [replay.make_hparams(eps=1e-3, **v) for v in variants]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *hps)

    def run(hp, key):
        state = replay.init(16, item_of(0.0), kernels=KERNELS)

        def step(state, inputs):
            t, key = inputs
            k_sample, k_td = jax.random.split(key)
            state = replay.add(state, item_of(t.astype(jnp.float32)), hp)
            batch = replay.sample(state, k_sample, 8, hp, 0.5)
            td = jax.random.normal(k_td, (8,))
            return replay.update(state, batch.indices, td, hp), batch.indices

        steps = jnp.arange(40)
        return jax.lax.scan(step, state, (steps, jax.random.split(key, 40)))

    keys = jax.random.split(jax.random.PRNGKey(5), len(hps))
    batched_state, batched_idx = jax.jit(jax.vmap(run))(stacked, keys)
    for i, hp in enumerate(hps):
        state, idx = jax.jit(run)(hp, keys[i])
        np.testing.assert_array_equal(np.asarray(batched_idx[i]), np.asarray(idx))
        for a, b in zip(
            jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], batched_state)),
            jax.tree.leaves(state),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    # the variants really behave differently
    assert not np.array_equal(np.asarray(batched_idx[0]), np.asarray(batched_idx[1]))
    assert np.all(np.asarray(batched_idx[2][:, -1]) == np.arange(40) % 16)


def test_jitted_step_does_not_recompile():
    traces = []

    @jax.jit
    def step(state, key, hp):
        traces.append(1)
        state = replay.add(state, item_of(1.0), hp)
        batch = replay.sample(state, key, 8, hp, 0.4)
        return replay.update(state, batch.indices, batch.weights, hp)

    state = replay.init(32, item_of(0.0), kernels=KERNELS)
    state = step(state, jax.random.PRNGKey(0), replay.make_hparams(mu=0.9))
    state = step(state, jax.random.PRNGKey(1), replay.make_hparams(mu=0.5, combined=True))
    state = step(state, jax.random.PRNGKey(2), replay.make_hparams(lifetime_pointer=True))
    assert len(traces) == 1


def test_update_not_applied_leaves_state_unchanged():
    state, hp = filled_state(20, 12, alpha=0.6)
    indices = jnp.array([3, 3, 7, 0])
    td = jnp.array([5.0, 5.0, -0.01, 2.0])
    same = replay.update(state, indices, td, hp.replace(mu=jnp.asarray(0.9)), apply=False)
    for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    changed = replay.update(state, indices, td, hp, apply=True)
    assert int(changed.count[3]) == int(state.count[3]) + 2
    assert float(changed.td_abs[7]) == pytest.approx(0.01)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(eps=0.0), "eps must be > 0"),
        (dict(mu=0.0), "mu must be in"),
        (dict(mu=[0.9, 1.5]), "mu must be in"),
        (dict(alpha=-0.1), "alpha must be >= 0"),
    ],
)
def test_make_hparams_refuses_bad_concrete_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        replay.make_hparams(**kwargs)


def test_make_hparams_leaves_traced_values_unchecked():
    hp = jax.jit(lambda eps: replay.make_hparams(eps=eps))(jnp.float32(0.0))
    assert float(hp.eps) == 0.0
