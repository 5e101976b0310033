"""Insertion stamps, the freshness diagnostics and the pointer's two eviction rules."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fper_jax import replay
from tests.replay.kernels import KERNELS
from tests.replay.reference import ReferenceFPER

ADD = jax.jit(replay.add)
UPDATE = jax.jit(replay.update)
FRESHNESS = jax.jit(replay.freshness)


def item_of(value):
    return {"obs": jnp.full((2,), value, jnp.float32)}


def run_sequence(capacity, hp, ref, rng, steps, batch=3):
    """Random adds and updates (random slots, signed td) on the buffer and the reference."""
    state = replay.init(capacity, item_of(0.0), kernels=KERNELS)
    for t in range(steps):
        if ref.size == 0 or rng.random() < 0.5:
            state = ADD(state, item_of(float(t)), hp)
            ref.add(float(t), slot=int(state.newest))
        else:
            indices = rng.integers(0, ref.size, batch)
            td = (rng.choice([-1, 1], batch) * 10.0 ** rng.uniform(-2, 1, batch)).astype(np.float32)
            state = UPDATE(state, jnp.asarray(indices), jnp.asarray(td), hp)
            order = np.argsort(indices, kind="stable")
            ref.update(indices[order], td[order])
    return state


def test_stamps_and_ages_count_adds():
    hp = replay.make_hparams(lifetime_pointer=True)
    state = replay.init(3, item_of(0.0), kernels=KERNELS)
    for v in range(5):  # slots 0, 1, 2, then the pointer's: slot 0 twice (all |td| tie)
        state = ADD(state, item_of(float(v)), hp)
    assert int(state.added) == 5
    assert int(state.inserted[int(state.newest)]) == 5
    assert int(replay.ages(state, state.newest[None])[0]) == 0
    np.testing.assert_array_equal(np.asarray(replay.ages(state, jnp.arange(3))), [0, 3, 2])


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), batch=st.sampled_from([1, 4, 9]), apply=st.booleans())
def test_sampled_freshness_after_update_reads_the_update_s_counts_before_it(seed, batch, apply):
    """`sampled_freshness_after_update` of a state equals `sampled_freshness` of the state
    the update returns, for slots that repeat in the batch and errors that are not finite."""
    rng = np.random.default_rng(seed)
    hp = replay.make_hparams(mu=0.9, lifetime_pointer=True)
    state = run_sequence(8, hp, ReferenceFPER(8, 0.9, 0.6, 1e-6, True), rng, 30)
    indices = jnp.asarray(rng.integers(0, int(state.size), batch), jnp.int32)
    td = rng.normal(size=batch).astype(np.float32)
    td[rng.random(batch) < 0.3] = rng.choice([np.nan, np.inf])
    after = replay.sampled_freshness(UPDATE(state, indices, jnp.asarray(td), hp, apply), indices)
    before = replay.sampled_freshness_after_update(state, indices, jnp.asarray(td), apply)
    np.testing.assert_array_equal(np.asarray(before), np.asarray(after))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    capacity=st.sampled_from([1, 4, 11, 25]),
    lifetime_pointer=st.booleans(),
    pointer_rule=st.sampled_from(["td", "priority"]),
    alpha=st.sampled_from([0.0, 0.6]),
)
def test_freshness_matches_numpy(seed, capacity, lifetime_pointer, pointer_rule, alpha):
    rng = np.random.default_rng(seed)
    hp = replay.make_hparams(
        mu=0.8, alpha=alpha, eps=1e-3, lifetime_pointer=lifetime_pointer, pointer_rule=pointer_rule
    )
    ref = ReferenceFPER(capacity, 0.8, alpha, 1e-3, lifetime_pointer, pointer_rule)
    state = run_sequence(capacity, hp, ref, rng, steps=3 * capacity + 4)
    got = FRESHNESS(state, hp)
    mean_age, newest_share = ref.freshness()
    assert float(got.mean_age) == pytest.approx(mean_age, rel=1e-6)
    assert float(got.newest_share) == pytest.approx(newest_share, rel=1e-5)
    # uniform sampling: the newest ceil(n / 10) slots' share of the filled slots
    uniform = FRESHNESS(state, hp.replace(prioritized=jnp.asarray(False)))
    assert float(uniform.newest_share) == pytest.approx(math.ceil(ref.size / 10) / ref.size)


def test_freshness_is_nan_on_an_empty_buffer_and_vmaps():
    hp = replay.make_hparams()
    empty = replay.init(8, item_of(0.0), kernels=KERNELS)
    got = FRESHNESS(empty, hp)
    assert math.isnan(float(got.mean_age)) and math.isnan(float(got.newest_share))
    one = ADD(empty, item_of(1.0), hp)
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), empty, one)
    batched = jax.jit(jax.vmap(replay.freshness, in_axes=(0, None)))(stacked, hp)
    assert math.isnan(float(batched.mean_age[0]))
    assert float(batched.mean_age[1]) == 0.0 and float(batched.newest_share[1]) == 1.0


def test_newest_share_ranks_by_stamp_not_by_slot():
    """Under the pointer, the newest slot need not be the highest one."""
    hp = replay.make_hparams(alpha=1.0, eps=1e-6, lifetime_pointer=True)
    state = replay.init(10, item_of(0.0), kernels=KERNELS)
    for v in range(10):
        state = ADD(state, item_of(float(v)), hp)
    td = jnp.asarray([1.0, 1.0, 1.0, 0.01, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    state = UPDATE(state, jnp.arange(10), td, hp)
    state = ADD(state, item_of(10.0), hp)  # evicts slot 3, the lowest |td|
    assert int(state.newest) == 3
    p = np.asarray(state.priority, np.float64)
    got = FRESHNESS(state, hp)
    assert float(got.newest_share) == pytest.approx(p[3] / p.sum(), rel=1e-5)
    ages = [10 - i for i in range(10)]  # slot i written by add i + 1 of 11 ...
    ages[3] = 0  # ... but slot 3 by the last
    assert float(got.mean_age) == pytest.approx(np.mean(ages))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), capacity=st.sampled_from([2, 5, 16]))
def test_priority_rule_evicts_the_argmin_of_the_priority(seed, capacity):
    rng = np.random.default_rng(seed)
    hp = replay.make_hparams(mu=0.5, eps=1e-3, lifetime_pointer=True, pointer_rule="priority")
    ref = ReferenceFPER(capacity, 0.5, 0.6, 1e-3, True, "priority")
    state = run_sequence(capacity, hp, ref, rng, steps=4 * capacity)
    for v in range(capacity + 2):  # fill up, then evict a few times
        full = int(state.size) == capacity
        priority = np.asarray(state.priority)
        state = ADD(state, item_of(100.0 + v), hp)
        if full:
            slot = int(state.newest)
            assert priority[slot] == priority.min()
            assert float(state.items["obs"][slot, 0]) == 100.0 + v


def test_the_two_rules_evict_different_slots():
    """A slot replayed often keeps a large |td| but gets a low priority mu^C |td| + eps."""
    evicted = {}
    for rule in ("td", "priority"):
        hp = replay.make_hparams(mu=0.5, lifetime_pointer=True, pointer_rule=rule)
        state = replay.init(4, item_of(0.0), kernels=KERNELS)
        for v in range(4):
            state = ADD(state, item_of(float(v)), hp)
        state = UPDATE(state, jnp.arange(4), jnp.asarray([0.3, 0.2, 0.4, 0.5]), hp)
        for _ in range(4):  # slot 3: C = 5, p = 0.5^5 * 0.5 + eps; the others 0.5 |td| + eps
            state = UPDATE(state, jnp.asarray([3]), jnp.asarray([0.5]), hp)
        evicted[rule] = int(ADD(state, item_of(9.0), hp).newest)
    assert evicted == {"td": 1, "priority": 3}


def test_rule_is_traced_one_program_runs_both():
    def evict(hp):
        state = replay.init(4, item_of(0.0), kernels=KERNELS)
        for v in range(4):
            state = replay.add(state, item_of(float(v)), hp)
        state = replay.update(state, jnp.arange(4), jnp.asarray([0.3, 0.2, 0.4, 0.5]), hp)
        for _ in range(4):
            state = replay.update(state, jnp.asarray([3]), jnp.asarray([0.5]), hp)
        return replay.add(state, item_of(9.0), hp).newest

    hps = [replay.make_hparams(mu=0.5, lifetime_pointer=True, pointer_rule=r) for r in (0, 1)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *hps)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(evict))(stacked)), [1, 3])


@pytest.mark.parametrize(
    ("rule", "message"),
    [
        ("lowest", "pointer_rule must be one of \\['priority', 'td'\\]"),
        (2, "pointer_rule must be 0 or 1"),
    ],
)
def test_make_hparams_refuses_unknown_rules(rule, message):
    with pytest.raises(ValueError, match=message):
        replay.make_hparams(pointer_rule=rule)


def test_default_rule_is_the_papers():
    assert int(replay.make_hparams().pointer_rule) == replay.POINTER_TD == 0
    assert int(replay.make_hparams(pointer_rule="priority").pointer_rule) == 1


def test_variants_pass_the_rule():
    from fper_jax.config import TracedConfig
    from fper_jax.hparams import HParams

    traced = TracedConfig(mu=0.9)
    got = {v: HParams.create(traced, v).replay for v in ("per_lp", "fper_lp", "fper_lpp")}
    assert float(got["per_lp"].mu) == 1.0 and bool(got["per_lp"].lifetime_pointer)
    assert int(got["per_lp"].pointer_rule) == int(got["fper_lp"].pointer_rule) == 0
    assert float(got["fper_lpp"].mu) == pytest.approx(0.9)
    assert int(got["fper_lpp"].pointer_rule) == 1 and bool(got["fper_lpp"].lifetime_pointer)
