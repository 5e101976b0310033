"""The Pallas replay kernels lower for a GPU on a machine without one: each is one Triton
program (not Mosaic GPU, JAX's default, which stages the whole tree in shared memory and
cannot hold it) with no select of constants in its body (which Pallas' Triton lowering
miscompiles), and a training block with ``replay_kernels="pallas"`` lowered for CUDA calls
them, while the same block lowered for the CPU runs them in the interpreter."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import pytest
from jax.extend import core as jex_core

from fper_jax import execution, loop, presets, replay
from fper_jax.execution import Execution
from fper_jax.replay import sum_tree
from fper_jax.replay_kernels import buffer_kernels, tree_walk

TRITON = "__gpu$xla.gpu.triton"


def custom_calls(lowered) -> list[str]:
    return re.findall(r"custom_call @(\S+?)\(", lowered.as_text())


def constant_selects(jaxpr, in_kernel=False, constants=frozenset(), call=None) -> list[str]:
    """The ``select_n`` equations of the Pallas kernel bodies in ``jaxpr`` whose cases are all
    constants (literals, also ones passed into a nested jit such as ``jnp.where``'s), as the
    text of the equation or of the call that made it. Pallas' Triton lowering (jax 0.10, 0.11)
    gives such constants the predicate's type, i1: ``where(c, 15, 16)`` compiles to ``c`` (seen
    on an H100; the lowered IR reads ``arith.select %c, %true, %false : i1``). A select of a
    constant and a variable compiles right."""

    def constant(x):
        return isinstance(x, jex_core.Literal) or x in constants

    found = []
    for eqn in jaxpr.eqns:
        inside = in_kernel or eqn.primitive.name == "pallas_call"
        if inside and eqn.primitive.name == "select_n" and all(map(constant, eqn.invars[1:])):
            found.append(call or str(eqn))
        name = eqn.primitive.name
        # the operands a nested call binds its parameters to (a cond's after its index)
        operands = eqn.invars[1:] if name == "cond" else eqn.invars
        forwards = name == "cond" or name in CALLS
        for sub in jex_core.jaxprs_in_params(eqn.params):
            inner = getattr(sub, "jaxpr", sub)
            passed = frozenset(
                v for v, x in zip(inner.invars, operands, strict=False) if forwards and constant(x)
            )
            line = f"{eqn.params.get('name', name)}{eqn.invars}" if forwards else call
            found += constant_selects(inner, inside, passed, line)
    return found


CALLS = ("jit", "pjit", "closed_call", "core_call", "checkpoint", "remat", "custom_jvp_call")
"""Primitives whose sub-jaxpr takes the equation's operands as its parameters, one to one (the
nested jit is ``pjit`` or ``jit`` by jax version)."""


def compiled_update_add_and_sample(layout, arrays, slots, index, td, offset, mu):
    """`buffer_kernels.update_add_and_sample` compiled (not interpreted): the update of
    ``index``, ``td`` with FPER's ``mu``, the add of a zero row, 32 draws from ``offset`` (the
    index as their uniform draws)."""
    width = slots[0].shape[-1]
    return buffer_kernels.update_add_and_sample(
        layout,
        arrays,
        slots,
        index,
        td,
        (True, 100, mu, 0.6, 1e-6, False),
        (1.0, 1.0, 0),
        (jnp.zeros((width,)), jnp.zeros((), bool)),
        (True, 0.6, False),
        (3, 100, 100),
        offset,
        index,
        (True, True, 0.4),
        False,
    )


@pytest.mark.parametrize("capacity, branching", [(10_000, 8), (1_000_000, 8), (10_000, 32)])
def test_each_kernel_is_one_triton_program(capacity, branching):
    layout = sum_tree.layout(capacity, branching)
    tree = jax.ShapeDtypeStruct((layout.size, 4), jnp.float32)
    draws = jax.ShapeDtypeStruct((32,), jnp.float32)
    slots = jax.ShapeDtypeStruct((32,), jnp.int32)

    def walk(tree, target):
        return tree_walk.find_prefix_sum(tree, layout, target, interpret=False)

    def write(tree, index, scaled, key):
        return tree_walk.update(tree, layout, index, scaled, key, interpret=False)

    def write_matched(tree, index, scaled, key):
        return tree_walk.update(tree, layout, index, scaled, key, interpret=False, levels="match")

    def write_rows(tree, index, scaled, key, obs, count, done):
        rows = (jnp.zeros((32, 17)), jnp.zeros((32,), jnp.int32), jnp.zeros((32,), bool))
        return tree_walk.update(
            tree,
            layout,
            index,
            scaled,
            key,
            interpret=False,
            arrays=(obs, count, done),
            rows=rows,
        )

    def update_priorities(tree, priority, td_abs, count, index, td):
        settings = (True, 100, 0.9, 0.6, 1e-6, False)
        return buffer_kernels.update_priorities(
            layout, (tree, priority, td_abs, count), index, td, settings, (1.0, 1.0, 0), False
        )

    def add_item(tree, priority, td_abs, count, obs, done):
        arrays = (tree, priority, td_abs, count, count)
        rows = (jnp.zeros((17,)), jnp.zeros((), bool))
        settings = (True, 1.0, 1.0, 0.6, False)
        return buffer_kernels.add_item(
            layout, arrays, (obs, done), rows, settings, (3, 100, 0, 100), False
        )

    def sample_batch(tree, obs, done, offset, uniform):
        settings = (True, False, 0, 100, 0.4)
        return buffer_kernels.sample_batch(
            layout, tree, (obs, done), offset, uniform, settings, False
        )

    def add_and_sample(tree, priority, td_abs, count, obs, done, offset, uniform):
        arrays = (tree, priority, td_abs, count, count)
        rows = (jnp.zeros((17,)), jnp.zeros((), bool))
        settings = (True, 1.0, 1.0, 0.6, False)
        return buffer_kernels.add_and_sample(
            layout,
            arrays,
            (obs, done),
            rows,
            settings,
            (3, 100, 0, 100),
            offset,
            uniform,
            (True, True, 0.4),
            False,
        )

    def update_add_and_sample(tree, priority, td_abs, count, obs, done, index, td, offset):
        arrays = (tree, priority, td_abs, count, count)
        return compiled_update_add_and_sample(layout, arrays, (obs, done), index, td, offset, 0.9)

    four = (tree, slots, draws, draws)
    obs = jax.ShapeDtypeStruct((capacity, 17), jnp.float32)  # a width that is not a power of 2
    count = jax.ShapeDtypeStruct((capacity,), jnp.int32)
    done = jax.ShapeDtypeStruct((capacity,), jnp.bool_)
    priority = jax.ShapeDtypeStruct((capacity,), jnp.float32)
    for fn, args in (
        (walk, (tree, draws)),
        (write, four),
        (write_matched, four),
        (write_rows, (*four, obs, count, done)),
        (update_priorities, (tree, priority, priority, count, slots, draws)),
        (add_item, (tree, priority, priority, count, obs, done)),
        (sample_batch, (tree, obs, done, draws, slots)),
        (add_and_sample, (tree, priority, priority, count, obs, done, draws, slots)),
        (
            update_add_and_sample,
            (tree, priority, priority, count, obs, done, slots, draws, draws),
        ),
    ):
        traced = jax.jit(fn).trace(*args)
        assert constant_selects(traced.jaxpr.jaxpr) == [], fn.__name__
        lowered = traced.lower(lowering_platforms=("cuda",))
        assert custom_calls(lowered) == [TRITON]
        assert "grid_x = 1 : i32" in lowered.as_text()  # one program for the whole batch


def test_the_buffer_kernels_lower_vmapped_and_in_blocks():
    """The buffer's kernels (the update with the add and the sample included) over 3 runs (a
    grid axis of runs) and a sample of 80 draws (4 programs of the walk's block a run) lower to
    one Triton program each."""
    runs, batch, capacity = 3, 80, 1000
    layout = sum_tree.layout(capacity, 8)

    def stacked(shape, dtype=jnp.float32):
        return jax.ShapeDtypeStruct((runs, *shape), dtype)

    tree = stacked((layout.size, 4))
    priority, count = stacked((capacity,)), stacked((capacity,), jnp.int32)
    obs, done = stacked((capacity, 5)), stacked((capacity,), jnp.bool_)
    scalar, flag = stacked(()), stacked((), jnp.bool_)

    def update(tree, priority, count, index, td, mu):
        settings = (True, 100, mu, 0.6, 1e-6, False)
        return buffer_kernels.update_priorities(
            layout, (tree, priority, priority, count), index, td, settings, (1.0, 1.0, 0), False
        )

    def add(tree, priority, count, obs, done, lifetime_pointer):
        rows = (jnp.zeros((5,)), jnp.zeros((), bool))
        settings = (lifetime_pointer, 1.0, 1.0, 0.6, False)
        return buffer_kernels.add_item(
            layout,
            (tree, priority, priority, count, count),
            (obs, done),
            rows,
            settings,
            (3, 100, 0, 100),
            False,
        )

    def sample(tree, obs, done, offset, uniform, beta):
        settings = (True, True, 0, 100, beta)
        return buffer_kernels.sample_batch(
            layout, tree, (obs, done), offset, uniform, settings, False
        )

    def update_add_and_sample(tree, priority, count, obs, done, index, td, offset, mu):
        arrays = (tree, priority, priority, count, count)
        return compiled_update_add_and_sample(layout, arrays, (obs, done), index, td, offset, mu)

    entries = (stacked((32,), jnp.int32), stacked((32,)))
    for fn, args in (
        (update, (tree, priority, count, *entries, scalar)),
        (
            update_add_and_sample,
            (tree, priority, count, obs, done, *entries, stacked((32,)), scalar),
        ),
        (add, (tree, priority, count, obs, done, flag)),
        (sample, (tree, obs, done, stacked((batch,)), stacked((batch,), jnp.int32), scalar)),
    ):
        lowered = jax.jit(jax.vmap(fn)).trace(*args).lower(lowering_platforms=("cuda",))
        assert custom_calls(lowered) == [TRITON]
    text = lowered.as_text()  # the sample's grid: 3 runs x 4 blocks of 32 (80 padded to 128)
    assert sorted(re.findall(r"grid_[xyz] = (\d+) : i32", text)[:2]) == ["3", "4"]


def test_the_add_with_the_sample_and_the_update_each_take_one_packed_array():
    """Lowered for CUDA, the Triton call of `replay.add_and_sample` takes the slot arrays and
    one int32 array of the draws and the transition (one XLA kernel packs both), that of
    `replay.update_add_and_sample` the same (the update's entries in the one array) and that of
    `replay.update` the four slot arrays and one of the entries."""
    example = dict(obs=jnp.zeros(4), done=jnp.zeros((), bool))
    hp = replay.make_hparams(mu=0.9, prioritized=True, lifetime_pointer=True)
    state = replay.init(256, example, 8, "pallas")

    def operands(fn, *args):
        text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
        (names,) = re.findall(r"custom_call @__gpu\$xla\.gpu\.triton\(([^)]*)\)", text)
        return len(names.split(", "))

    def add_and_sample(state, item, key):
        return replay.add_and_sample(state, item, key, 32, hp, 0.4)

    def update(state, index, td, learning):
        return replay.update(state, index, td, hp, apply=learning)

    def update_add_and_sample(state, index, td, item, key):
        return replay.update_add_and_sample(state, index, td, item, key, 32, hp, 0.4)

    add_sample = operands(add_and_sample, state, example, jax.random.key(0))
    assert add_sample == buffer_kernels.BOOKKEEPING + len(example) + 1
    entries = (jnp.zeros(32, jnp.int32), jnp.zeros(32))
    all_three = operands(update_add_and_sample, state, *entries, example, jax.random.key(0))
    assert all_three == add_sample
    assert operands(update, state, jnp.zeros(32, jnp.int32), jnp.zeros(32), True) == 4 + 1


@pytest.mark.parametrize("run_width", [0, 1])
def test_a_training_block_lowered_for_cuda_calls_the_kernels(run_width):
    # the DQN update by XLA (on a GPU its default is Triton kernels too): the replay's alone
    config = dataclasses.replace(
        presets.CARTPOLE.config,
        hidden=(32, 32),
        total_steps=200,
        eval_every=100,
        eval_episodes=2,
        capacity=256,
        learning_starts=50,
        replay_kernels="pallas",
        run_width=run_width,
        execution=Execution(update="xla"),
    )
    keys, hps = loop.sweep_inputs(
        presets.CARTPOLE.traced, loop.sweep_specs(["fper_lp"], [0.9], range(2))
    )
    parts = loop.make_sweep_parts(config)
    states = jax.eval_shape(parts.init, keys, hps)
    on_gpu = parts.train_block.trace(states, hps).lower(lowering_platforms=("cuda",))
    on_cpu = parts.train_block.trace(states, hps).lower(lowering_platforms=("cpu",))
    # the add with the sample (one kernel at B = 32) and the priority update
    assert custom_calls(on_gpu).count(TRITON) == 2
    assert TRITON not in custom_calls(on_cpu)


def test_the_walk_compiles_one_program_for_any_batch_above_a_block():
    """A wide walk (4096 draws) is a grid of blocks running the very Triton program of a
    two-block walk, so its compile does not grow with the batch; a training batch of one
    block is one program."""
    layout = sum_tree.layout(10_000, 32)
    tree = jax.ShapeDtypeStruct((layout.size, 4), jnp.float32)

    def lowered(batch):
        draws = jax.ShapeDtypeStruct((batch,), jnp.float32)
        fn = jax.jit(lambda t, u: tree_walk.find_prefix_sum(t, layout, u, interpret=False))
        text = fn.trace(tree, draws).lower(lowering_platforms=("cuda",)).as_text()
        [program] = re.findall(r'ir = "(.*?)"', text)
        [grid] = re.findall(r"grid_x = (\d+) : i32", text)
        return program, int(grid)

    block = tree_walk.WALK_BLOCK
    one, two, wide = lowered(block), lowered(2 * block), lowered(4096)
    assert (one[1], two[1], wide[1]) == (1, 2, 4096 // block)
    assert wide[0] == two[0]


def test_a_wide_write_runs_the_program_of_one_block_in_a_loop():
    """A write of 1000 entries runs, in a loop, the very Triton program of a one-block
    (`WRITE_BLOCK`) write, so its compile does not grow with the batch ([B, B] matching)."""
    layout = sum_tree.layout(10_000, 32)
    tree = jax.ShapeDtypeStruct((layout.size, 4), jnp.float32)

    def lowered(batch):
        slots = jax.ShapeDtypeStruct((batch,), jnp.int32)
        draws = jax.ShapeDtypeStruct((batch,), jnp.float32)
        fn = jax.jit(lambda t, i, p, k: tree_walk.update(t, layout, i, p, k, interpret=False))
        text = fn.trace(tree, slots, draws, draws).lower(lowering_platforms=("cuda",)).as_text()
        return re.findall(r'ir = "(.*?)"', text), "stablehlo.while" in text

    block, block_loop = lowered(tree_walk.WRITE_BLOCK)
    wide, wide_loop = lowered(1000)
    assert len(block) == len(wide) == 1
    assert wide == block
    assert (block_loop, wide_loop) == (False, True)


def test_the_replay_kernels_take_their_warps_from_the_tree_layout():
    """`TreeLayout.warps` (`Execution.replay_warps`) reaches every Triton program."""
    tree = jax.ShapeDtypeStruct((sum_tree.layout(10_000, 32).size, 4), jnp.float32)
    draws = jax.ShapeDtypeStruct((32,), jnp.float32)
    slots = jax.ShapeDtypeStruct((32,), jnp.int32)
    priority = jax.ShapeDtypeStruct((10_000,), jnp.float32)
    count = jax.ShapeDtypeStruct((10_000,), jnp.int32)
    obs = jax.ShapeDtypeStruct((10_000, 4), jnp.float32)
    done = jax.ShapeDtypeStruct((10_000,), jnp.bool_)

    def programs(layout):
        def walk(tree, target):
            return tree_walk.find_prefix_sum(tree, layout, target, interpret=False)

        def update_add_and_sample(tree, priority, count, obs, done, index, td, offset):
            arrays = (tree, priority, priority, count, count)
            slots = (obs, done)
            return compiled_update_add_and_sample(layout, arrays, slots, index, td, offset, 0.9)

        return walk, update_add_and_sample

    def warps(fn, *args):
        text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
        return [int(n) for n in re.findall(r"num_warps = (\d+) : i32", text)]

    assert sum_tree.layout(10_000, 32).warps == execution.REPLAY_WARPS == 8
    for num_warps in (execution.REPLAY_WARPS, 4, 2):
        walk, update_add_and_sample = programs(sum_tree.layout(10_000, 32, warps=num_warps))
        cases = (
            (walk, (tree, draws)),
            (update_add_and_sample, (tree, priority, count, obs, done, slots, draws, draws)),
        )
        for fn, args in cases:
            assert warps(fn, *args) == [num_warps], fn.__name__
