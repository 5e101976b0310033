"""The Pallas replay kernels lower for a GPU on a machine without one: each is one Triton
program (not Mosaic GPU, JAX's default, which stages the whole tree in shared memory and
cannot hold it), and a training block with ``replay_kernels="pallas"`` lowered for CUDA calls
them, while the same block lowered for the CPU runs them in the interpreter."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import pytest

from fper_jax import loop, presets
from fper_jax.replay import sum_tree
from fper_jax.replay_kernels import tree_walk

TRITON = "__gpu$xla.gpu.triton"


def custom_calls(lowered) -> list[str]:
    return re.findall(r"custom_call @(\S+?)\(", lowered.as_text())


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

    for fn, args in ((walk, (tree, draws)), (write, (tree, slots, draws, draws))):
        lowered = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",))
        assert custom_calls(lowered) == [TRITON]
        assert "grid_x = 1 : i32" in lowered.as_text()  # one program for the whole batch


@pytest.mark.parametrize("run_width", [0, 1])
def test_a_training_block_lowered_for_cuda_calls_the_kernels(run_width):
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
    )
    keys, hps = loop.sweep_inputs(
        presets.CARTPOLE.traced, loop.sweep_specs(["fper_lp"], [0.9], range(2))
    )
    parts = loop.make_sweep_parts(config)
    states = jax.eval_shape(parts.init, keys, hps)
    on_gpu = parts.train_block.trace(states, hps).lower(lowering_platforms=("cuda",))
    on_cpu = parts.train_block.trace(states, hps).lower(lowering_platforms=("cpu",))
    # the add's write, the sample's walk and the priority update's write
    assert custom_calls(on_gpu).count(TRITON) == 3
    assert TRITON not in custom_calls(on_cpu)
