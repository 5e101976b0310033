"""The compiled training loop: reproducible seeds, sweeps equal to lone runs, real learning."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import envs, execution, loop, presets, sharding
from fper_jax.agents.base import Lookahead
from fper_jax.config import TracedConfig
from fper_jax.execution import Execution
from fper_jax.hparams import make_run_hparams
from tests.agents.sweeps import assert_states_equal

TINY = dataclasses.replace(
    presets.CARTPOLE.config,
    hidden=(128, 128),  # widths at which XLA:CPU's batched reductions are run-count exact
    total_steps=600,
    eval_every=200,
    eval_episodes=3,
    capacity=300,
    learning_starts=100,
    target_period=50,
)


@pytest.fixture(scope="module")
def tiny_sweep():
    """One compiled sweep: fper_lp seeds 0, 1, 0 and per seed 1 (runs axis of 4)."""
    specs = [
        loop.RunSpec("fper_lp", 0.9, 0),
        loop.RunSpec("fper_lp", 0.9, 1),
        loop.RunSpec("fper_lp", 0.9, 0),
        loop.RunSpec("per", 1.0, 1),
    ]
    keys, hps = loop.sweep_inputs(TracedConfig(), specs)
    init, run = loop.make_sweep(TINY)
    states, metrics = run(init(keys, hps), hps, TINY.total_steps)
    return specs, jax.device_get(states), jax.device_get(metrics)


def leaves_equal(a, b):
    return all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def run_slice(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_same_seed_same_run_and_different_seeds_differ(tiny_sweep):
    _, states, metrics = tiny_sweep
    assert leaves_equal(run_slice(states, 0), run_slice(states, 2))
    assert leaves_equal(run_slice(metrics, 0), run_slice(metrics, 2))
    first_layer = jax.tree.leaves(states.agent.params)[0]
    assert not np.array_equal(first_layer[0], first_layer[1])
    assert not np.array_equal(states.replay.items.obs[0], states.replay.items.obs[1])


def test_run_in_sweep_equals_run_alone(tiny_sweep):
    specs, states, metrics = tiny_sweep
    keys, hps = loop.sweep_inputs(TracedConfig(), specs[1:2])
    init, run = loop.make_sweep(TINY)
    state, alone = jax.device_get(run(init(keys, hps), hps, TINY.total_steps))
    np.testing.assert_array_equal(alone.eval_return[0], metrics.eval_return[1])
    np.testing.assert_array_equal(alone.loss[0], metrics.loss[1])
    np.testing.assert_array_equal(state.replay.items.action[0], states.replay.items.action[1])
    # unbatched, the same run follows the same trajectory up to float rounding
    init_one, run_one = loop.make_train(TINY)
    hp = make_run_hparams(TracedConfig(), specs[1].variant, specs[1].mu)
    one = jax.jit(init_one)(jax.random.PRNGKey(specs[1].seed), hp)
    _, unbatched = jax.jit(run_one, static_argnums=2)(one, hp, TINY.eval_every)
    np.testing.assert_allclose(unbatched.loss[0], metrics.loss[1, 0], rtol=1e-4)


def test_metrics_rows_and_learning_start(tiny_sweep):
    _, states, metrics = tiny_sweep
    np.testing.assert_array_equal(metrics.step[0], [200, 400, 600])
    assert metrics.finite.all()
    assert np.isfinite(metrics.loss).all()
    assert np.all(states.step == TINY.total_steps)
    # updates happen from learning_starts on: the replay counts add up to B per update
    updates = TINY.total_steps - TINY.learning_starts + 1
    assert int(states.replay.count[3].sum()) <= updates * TINY.batch_size
    assert int(states.agent.update_count[3]) == updates
    # the pointer variant kept replacing low-|td| slots, PER wrote cyclically
    assert int(states.replay.cursor[3]) == TINY.total_steps % TINY.capacity
    assert int(states.replay.cursor[0]) == 0


def test_terminal_transitions_are_stored_with_their_final_obs(tiny_sweep):
    _, states, _ = tiny_sweep
    items = states.replay.items
    terminated = items.terminated[0]
    assert terminated.any()
    # a terminal next_obs is outside CartPole's bounds (|x| > 2.4 or |theta| > 12 degrees)
    final = items.next_obs[0][terminated]
    assert np.all((np.abs(final[:, 0]) > 2.4) | (np.abs(final[:, 2]) > 12 * 2 * np.pi / 360))
    # and every non-terminal transition chains: next_obs is within bounds
    inside = items.next_obs[0][~terminated]
    assert np.all((np.abs(inside[:, 0]) <= 2.4) & (np.abs(inside[:, 2]) <= 12 * 2 * np.pi / 360))


def test_bad_config_is_rejected_before_tracing():
    with pytest.raises(ValueError, match="batch_size"):
        loop.make_train(dataclasses.replace(TINY, batch_size=1000))
    with pytest.raises(ValueError, match="multiple of eval_every"):
        loop.make_train(dataclasses.replace(TINY, total_steps=650))
    with pytest.raises(ValueError, match="unknown variant"):
        loop.sweep_specs(["fperr"], [0.9], [0])


def test_sweep_specs_do_not_repeat_mu_free_variants():
    specs = loop.sweep_specs(["per", "fper"], [0.8, 0.9], [0, 1])
    assert [(s.variant, s.mu) for s in specs[:2]] == [("per", 1.0)] * 2
    assert [(s.variant, s.mu, s.seed) for s in specs[2:]] == [
        ("fper", 0.8, 0),
        ("fper", 0.8, 1),
        ("fper", 0.9, 0),
        ("fper", 0.9, 1),
    ]


def test_bridged_env_sweep_evaluates_runs_whose_episodes_end_apart():
    """Bridged envs step every row each call, so evaluation cannot stop rows early."""
    config = dataclasses.replace(
        presets.LUNARLANDER.config,
        hidden=(32, 32),
        total_steps=200,
        eval_every=100,
        eval_episodes=2,
        capacity=200,
        learning_starts=50,
    )
    specs = loop.sweep_specs(["per", "fper_lp"], [0.9], range(2))
    keys, hps = loop.sweep_inputs(presets.LUNARLANDER.traced, specs)
    init, run = loop.make_sweep(config)
    _, metrics = run(init(keys, hps), hps, config.total_steps)
    eval_return = np.asarray(metrics.eval_return)
    assert eval_return.shape == (4, 2) and np.isfinite(eval_return).all()
    assert len(np.unique(eval_return)) > 1


def test_freshness_metrics_follow_the_buffer(tiny_sweep):
    """Ages count env steps since insertion: at step 200 (buffer of 300 not yet full) the mean
    age of 200 slots is 99.5; replayed transitions were replayed at least once; under cyclic
    writing (PER) the full buffer's mean age stays (capacity - 1) / 2."""
    _, states, metrics = tiny_sweep
    np.testing.assert_allclose(metrics.buffer_age[:, 0], 99.5)
    assert (metrics.buffer_age[3, 1:] == 149.5).all()  # per: full, cyclic
    np.testing.assert_array_equal(metrics.step[0], [200, 400, 600])
    assert (metrics.sampled_count >= 1).all() and np.isfinite(metrics.sampled_age).all()
    assert (metrics.sampled_age <= metrics.step).all()
    assert ((metrics.newest_mass > 0) & (metrics.newest_mass <= 1)).all()
    # the same number from the replay state itself
    ages = states.replay.added[3] - states.replay.inserted[3]
    assert metrics.buffer_age[3, -1] == np.mean(ages)


def test_importance_exponent_anneals_to_one_or_stays_fixed():
    annealed = make_run_hparams(TracedConfig(), "per")
    fixed = make_run_hparams(TracedConfig(anneal_beta=False), "per")
    steps = jax.numpy.asarray([0, 300, 600, 900])
    beta = jax.vmap(lambda t: loop.importance_exponent(annealed, t, 600))(steps)
    np.testing.assert_allclose(beta, [0.4, 0.7, 1.0, 1.0], rtol=1e-6)
    beta = jax.vmap(lambda t: loop.importance_exponent(fixed, t, 600))(steps)
    np.testing.assert_array_equal(beta, np.float32(0.4))


def unfused_copies(hlo: str) -> set[tuple[int, ...]]:
    """Shapes of the float32 ``copy`` instructions of an optimized HLO module that run as
    kernels of their own (not those inside a fusion's computation, e.g. a fused transpose)."""
    fusions = set(re.findall(r"calls=%?([\w.\-]+)", hlo))
    shapes, computation = set(), None
    for line in hlo.splitlines():
        header = re.match(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", line)
        if header:
            computation = header.group(1)
            continue
        copy = re.search(r"= f32\[([\d,]+)\]\{[\d,]*\} copy\(", line)
        if copy and computation not in fusions:
            shapes.add(tuple(int(d) for d in copy.group(1).split(",")))
    return shapes


@pytest.mark.parametrize("run_width", [0, 1])
def test_the_training_loop_updates_the_weights_in_place(run_width):
    """No copy of a weight matrix in the compiled sweep: the optimizer writes a step's new
    weights into the old ones' buffers, after the backward pass has read them
    (`sharding.COMPILER_OPTIONS`; without it XLA copies every weight the backward pass reads,
    every step)."""
    config = dataclasses.replace(TINY, hidden=(48, 40), run_width=run_width)
    keys, hps = loop.sweep_inputs(TracedConfig(), [loop.RunSpec("fper_lp", 0.9, 0)])
    init, run = loop.make_sweep(config)
    states = jax.eval_shape(init, keys, hps)
    kernels = [leaf.shape[1:] for leaf in jax.tree.leaves(states.agent.params) if leaf.ndim == 3]
    assert sorted(kernels) == [(4, 48), (40, 1), (40, 2), (48, 40)]
    copied = unfused_copies(run.lower(states, hps, config.eval_every).compile().as_text())
    assert copied  # the parse finds the program's other copies (of small state arrays)
    weight_shapes = {shape for kernel in kernels for shape in (kernel, (1, *kernel))}
    assert not copied & weight_shapes, sorted(copied & weight_shapes)


def test_compiler_options_leave_out_an_option_this_xla_does_not_know(monkeypatch):
    """A sweep names only the XLA options its jaxlib knows (an older one refuses a program that
    names another), and keeps the copy-insertion options this one has."""
    names = {**sharding.COMPILER_OPTIONS, "xla_no_such_option": True}
    monkeypatch.setattr(sharding, "COMPILER_OPTIONS", names)
    sharding.compiler_options.cache_clear()
    try:
        known = sharding.compiler_options()
    finally:
        sharding.compiler_options.cache_clear()
    assert "xla_no_such_option" not in known
    assert known["xla_cpu_copy_insertion_use_region_analysis"] is True


def obs_parity(obs, key, step, hp, explore):
    """A fixed policy of the observation's bits (its int32 words' sum, mod 2; obs [*batch, D]):
    a different observation gives another action about half the time."""
    words = jax.lax.bitcast_convert_type(obs, jnp.int32)
    return (jnp.sum(words, axis=-1) % 2).astype(jnp.int32)


def test_the_loop_hands_the_lookahead_the_observation_the_next_step_acts_on(monkeypatch):
    """An agent whose `Lookahead` values are the observation ``learn`` is given, acting on
    their bits, against the same policy on ``ts.obs``: bit-equal runs over steps with episode
    ends (so the values must be of the reset observation, not the final one) and before
    learning starts (the forward's branch)."""
    config = dataclasses.replace(
        TINY, hidden=(16,), total_steps=80, eval_every=80, learning_starts=20, capacity=100
    )
    make_agent = loop.make_agent

    def on_obs(config, spec, axis_name=None, how=None):
        agent = make_agent(config, spec, axis_name, how)
        return dataclasses.replace(
            agent,
            act=lambda state, obs, key, step, hp, explore: obs_parity(obs, key, step, hp, explore),
            lookahead=None,
        )

    def ahead(config, spec, axis_name=None, how=None):
        agent = make_agent(config, spec, axis_name, how)
        lookahead = Lookahead(
            used=lambda batch_size: True,
            values=lambda state, obs: obs,
            learn=lambda state, batch, weights, hp, obs: (
                *agent.learn(state, batch, weights, hp),
                obs,
            ),
            act=obs_parity,
        )
        return dataclasses.replace(agent, lookahead=lookahead)

    specs = [loop.RunSpec("fper", 0.9, 0), loop.RunSpec("per", 1.0, 1)]
    keys, hps = loop.sweep_inputs(TracedConfig(), specs)
    finals = []
    for make in (on_obs, ahead):
        monkeypatch.setattr(loop, "make_agent", make)
        init, run = loop.make_sweep(config)
        finals.append(jax.device_get(run(init(keys, hps), hps, config.total_steps)[0]))
    reference, carried = finals
    assert int(np.sum(reference.replay.items.terminated)) >= 4  # episode ends in both runs
    assert_states_equal(reference, carried)


TWO_BLOCKS = dataclasses.replace(
    TINY,
    hidden=(16,),
    total_steps=120,
    eval_every=60,
    eval_episodes=1,
    learning_starts=20,
    capacity=100,
)
"""Two blocks of 60 steps, past a 100-slot buffer's fill, learning from step 20."""
TWO_RUNS = [loop.RunSpec("fper_lp", 0.9, 0), loop.RunSpec("per", 1.0, 1)]


@pytest.mark.parametrize("run_width", [0, 1])
def test_each_step_s_update_run_in_the_next_step_s_replay_kernel_trains_the_same(
    monkeypatch, run_width
):
    """``replay_ahead`` on the Pallas path (Pallas' interpreter here): each step's priority
    update run with the next step's add and sample (`replay.update_add_and_sample`), the last
    one at the end of each block, gives the update-in-its-step loop's states and metrics (the
    sampled slots' freshness included) bit for bit, over two blocks and past the buffer's
    fill, before and after learning starts; vmapped (``run_width`` 0) and one run a program."""
    base = dataclasses.replace(TWO_BLOCKS, replay_kernels="pallas", run_width=run_width)
    keys, hps = loop.sweep_inputs(TracedConfig(), TWO_RUNS)
    fused = loop.replay.update_add_and_sample
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return fused(*args, **kwargs)

    monkeypatch.setattr(loop.replay, "update_add_and_sample", counted)
    results = []
    for ahead in (False, True):
        config = dataclasses.replace(base, execution=Execution(replay_ahead=ahead))
        init, run = loop.make_sweep(config)
        results.append(jax.device_get(run(init(keys, hps), hps, config.total_steps)))
        assert bool(calls) == ahead  # traced only where on
    (states, metrics), (states_ahead, metrics_ahead) = results
    assert_states_equal(states, states_ahead)
    assert leaves_equal(metrics, metrics_ahead)
    assert np.all(np.asarray(metrics.sampled_count) > 0)  # counts after learning starts


def test_an_unrolled_scan_of_the_steps_trains_the_same():
    """``scan_unroll``: the steps of a block run 7 a trip of the compiled loop (8 trips of
    the block's 60 and a remainder of 4) give the one-a-trip loop's states and metrics bit for
    bit, past the buffer's fill and the start of learning."""
    keys, hps = loop.sweep_inputs(TracedConfig(), TWO_RUNS)
    results = []
    for unroll in (1, 7):
        config = dataclasses.replace(TWO_BLOCKS, execution=Execution(scan_unroll=unroll))
        init, run = loop.make_sweep(config)
        states = init(keys, hps)
        program = str(run.trace(states, hps, config.total_steps).jaxpr)
        assert f"unroll={unroll}" in program  # the steps' scan takes the setting
        results.append(jax.device_get(run(states, hps, config.total_steps)))
    (states, metrics), (states_unrolled, metrics_unrolled) = results
    assert_states_equal(states, states_unrolled)
    assert leaves_equal(metrics, metrics_unrolled)
    assert np.all(np.asarray(metrics.sampled_count) > 0)  # counts after learning starts


@pytest.mark.parametrize(
    ("short_step", "replay_kernels", "backend", "unroll"),
    [
        (True, "pallas", "gpu", execution.PALLAS_SCAN_UNROLL),
        (True, "jax", "gpu", 1),
        (True, "pallas", "cpu", 1),
        (False, "pallas", "gpu", 1),  # MJX's no-reset step, or the gymnasium bridge's host step
    ],
)
def test_the_scan_is_unrolled_on_a_gpu_with_pallas_replay_and_a_device_env(
    short_step, replay_kernels, backend, unroll
):
    """``scan_unroll=null`` resolves to `execution.PALLAS_SCAN_UNROLL` steps a trip only with
    Pallas replay kernels on a GPU and an env stepped on the device with a cheap reset; a set
    value wins everywhere."""
    facts = execution.Facts(backend, 1, False, True, "rmsprop", replay_kernels, 32, (), short_step)
    assert execution.resolve(Execution(), facts).scan_unroll == unroll
    assert execution.resolve(Execution(scan_unroll=3), facts).scan_unroll == 3


def test_the_env_makers_mark_the_envs_the_scan_is_not_unrolled_for():
    """The properties the loop's short step is read from, as the env makers set them: MJX's
    envs have a ``step_no_reset``, the gymnasium bridge's are `host_stepped`, CartPole neither;
    `envs.describe` (what the command line plans with) says the same of each."""
    cartpole = envs.make("cartpole")
    assert not cartpole.host_stepped and cartpole.step_no_reset is None
    assert envs.make("halfcheetah").step_no_reset is not None
    gym = envs.make("gym:CartPole-v1")
    assert gym.host_stepped
    assert envs.describe("cartpole") == (cartpole.spec, True)
    assert envs.describe("halfcheetah") == (None, False)
    assert envs.describe("gym:CartPole-v1") == (gym.spec, False)
