"""DQN with ``fused_rmsprop``: the torso layers that `dense_rmsprop.supports` take their RMSprop
step from the fused kernel (Pallas' interpreter here), the same update as optax's within float
rounding, per run under a named vmap; XLA drops the gradient kernel it replaces; the switch's
checks and defaults; `fused_layers.apply_probed`'s inputs and output gradients."""

import dataclasses
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import execution, loop
from fper_jax.agents import dense_rmsprop, dueling_dqn, fused_layers
from fper_jax.agents.base import AgentHParams
from tests.agents.sweeps import UPDATES, trained_agents
from tests.agents.transitions import random_transitions

OBS_SHAPE = (4,)
BATCH = 16
TORSO = (64, 32)  # Dense_1 [64, 32] is fused; Dense_0 [4, 64] is too narrow for the kernel
AXIS = "runs"


def random_batch(key):
    return random_transitions(key, BATCH, OBS_SHAPE, num_actions=2, terminated_p=0.2)


def agents(input_grad=False, **kwargs):
    """(the optax agent, the fused one; with ``input_grad`` its backward split at the layer)."""
    return [
        dueling_dqn.make_agent(OBS_SHAPE, 2, torso=TORSO, fused_rmsprop=False, **kwargs),
        dueling_dqn.make_agent(
            OBS_SHAPE, 2, torso=TORSO, fused_rmsprop=True, fused_input_grad=input_grad, **kwargs
        ),
    ]


def assert_trees_close(a, b, rtol=1e-5, atol=1e-7):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


@pytest.mark.parametrize("input_grad", [False, True])
@pytest.mark.parametrize("joint_forward", [False, True])
def test_three_updates_of_a_vmapped_sweep_equal_optax_within_rounding(joint_forward, input_grad):
    """Two runs (own learning rates, one Double DQN) under a named vmap: δ, the parameters and
    RMSprop's ν after each of three updates match optax's step within float32 rounding, with
    the probe's dz and with the backward split at the layer (``input_grad``)."""
    optax_agent, fused_agent = agents(input_grad, axis_name=AXIS, joint_forward=joint_forward)
    hps = AgentHParams.create()
    hps = jax.tree.map(lambda x: jnp.stack([x, x]), hps)
    hps = hps.replace(lr=jnp.asarray([1e-3, 3e-3]), double=jnp.asarray([False, True]))
    keys = jax.random.split(jax.random.key(0), 2)
    start = jax.vmap(lambda k, hp: optax_agent.init(k, jnp.zeros(OBS_SHAPE), hp))(keys, hps)
    weights = jnp.linspace(0.5, 1.0, BATCH)[None].repeat(2, 0)
    learn = [jax.jit(jax.vmap(a.learn, axis_name=AXIS)) for a in (optax_agent, fused_agent)]
    states = [start, start]
    for step in range(3):
        batches = jax.vmap(random_batch)(jax.random.split(jax.random.key(step + 1), 2))
        (states[0], td_a, info_a), (states[1], td_b, info_b) = (
            f(s, batches, weights, hps) for f, s in zip(learn, states, strict=True)
        )
        np.testing.assert_allclose(td_a, td_b, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(info_a["loss/critic"], info_b["loss/critic"], rtol=1e-5)
        assert_trees_close(states[0].params, states[1].params)
        assert_trees_close(states[0].opt_state, states[1].opt_state, atol=1e-12)
    fused_kernel = states[1].params["params"]["MLP_0"]["Dense_1"]["kernel"]
    start_kernel = start.params["params"]["MLP_0"]["Dense_1"]["kernel"]
    assert float(jnp.min(jnp.max(jnp.abs(fused_kernel - start_kernel), axis=(1, 2)))) > 1e-4


@pytest.mark.parametrize("run_width, input_grad", [(0, False), (1, False), (0, True)])
def test_a_cartpole_sweep_trains_as_with_optax_within_rounding(monkeypatch, run_width, input_grad):
    """The compiled loop (scan, vmap over 3 runs of PER and FPER) with the fused step: after
    21 learner updates the agents' parameters and ν equal optax's within float32 rounding."""
    specs = [
        loop.RunSpec("per", 1.0, 0),
        loop.RunSpec("fper", 0.9, 1),
        loop.RunSpec("fper", 0.5, 2),
    ]
    replace_steps = fused_layers.replace_steps
    traced = []  # the layers whose step the fused kernel took, per trace of learn

    def counted(params, opt_state, steps):
        traced.append(sorted(steps))
        return replace_steps(params, opt_state, steps)

    monkeypatch.setattr(fused_layers, "replace_steps", counted)
    variants = [{"fused_rmsprop": fused, "fused_input_grad": input_grad} for fused in (False, True)]
    agents = trained_agents(variants, specs, TORSO, BATCH, run_width)
    optax_agent, fused_agent = agents
    assert traced and all(layers == [("MLP_0", "Dense_1")] for layers in traced)
    np.testing.assert_array_equal(fused_agent.update_count, UPDATES)
    assert_trees_close(optax_agent.params, fused_agent.params, rtol=1e-4, atol=1e-6)
    assert_trees_close(optax_agent.opt_state, fused_agent.opt_state, rtol=1e-4, atol=1e-10)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="reads XLA:CPU's dot instructions")
def test_the_paper_layer_s_gradient_kernel_is_dropped():
    """The paper's torso (512 -> 128) at batch 32: optax's program has the [512, 128] weight
    gradient dot; the fused one has none (its tiles are the kernel's own [64, 64] dots)."""

    def dots(fused, input_grad=False):
        """The program's dots by output shape: {"[512,128]": n, "[32,512]": n}."""
        agent = dueling_dqn.make_agent(
            OBS_SHAPE, 2, fused_rmsprop=fused, fused_input_grad=input_grad
        )
        hp = AgentHParams.create()
        state = agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
        batch = jax.tree.map(lambda x: jnp.concatenate([x, x]), random_batch(jax.random.key(1)))
        hlo = jax.jit(agent.learn).lower(state, batch, jnp.ones(32), hp).compile().as_text()
        return {
            shape: len(re.findall(rf"f32\[{shape}\]\{{[^}}]*\}} dot\(", hlo))
            for shape in ("512,128", "32,512")
        }

    optax_dots, fused_dots, split_dots = dots(False), dots(True), dots(True, input_grad=True)
    assert optax_dots["512,128"] == 1  # XLA's dW2 = h1ᵀ dz2
    assert fused_dots["512,128"] == split_dots["512,128"] == 0
    # the split backward's dh1 = dz2 W2ᵀ [32, 512] is the kernel's, not a dot
    assert optax_dots["32,512"] == fused_dots["32,512"] == split_dots["32,512"] + 1


@pytest.mark.parametrize("input_grad", [False, True])
def test_lowered_for_a_gpu_the_vmapped_learn_has_one_triton_kernel(input_grad):
    _, fused_agent = agents(input_grad, axis_name=AXIS)
    hp = AgentHParams.create()
    state = fused_agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
    stack = lambda tree: jax.tree.map(lambda x: jnp.stack([x] * 3), tree)  # noqa: E731
    args = stack(state), stack(random_batch(jax.random.key(1))), jnp.ones((3, BATCH)), stack(hp)
    learn = jax.jit(jax.vmap(fused_agent.learn, axis_name=AXIS))
    text = learn.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert re.findall(r"custom_call @(\S+?)\(", text) == ["__gpu$xla.gpu.triton"]


def test_fused_rmsprop_needs_rmsprop():
    with pytest.raises(
        ValueError, match=re.escape("fused_rmsprop needs optimizer 'rmsprop', got 'adam'")
    ):
        dueling_dqn.make_agent(OBS_SHAPE, 2, optimizer="adam", fused_rmsprop=True)


def uses_the_kernel(agent) -> bool:
    hp = AgentHParams.create()
    state = agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
    jaxpr = jax.make_jaxpr(agent.learn)(state, random_batch(jax.random.key(1)), jnp.ones(BATCH), hp)
    return "pallas_call" in str(jaxpr)


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_the_kernel_runs_only_where_the_execution_asks_for_it(backend):
    """`execution.resolve` never turns ``fused_rmsprop`` on by itself, on any backend, and
    keeps it where asked; the agent's default is optax's step."""
    facts = execution.Facts(backend, 1, False, True, "rmsprop", "jax", BATCH, (), True)
    assert not execution.resolve(execution.Execution(update="xla"), facts).fused_rmsprop
    asked = execution.Execution(update="xla", fused_rmsprop=True)
    assert execution.resolve(asked, facts).fused_rmsprop
    with pytest.raises(ValueError, match="fused_rmsprop=true needs optimizer=rmsprop"):
        execution.resolve(asked, dataclasses.replace(facts, optimizer="adam"))
    assert not uses_the_kernel(dueling_dqn.make_agent(OBS_SHAPE, 2, torso=TORSO))
    assert uses_the_kernel(agents()[1])


def test_layers_the_kernel_does_not_take_keep_optax():
    # batch 16 with a torso of widths 24 and 12: no layer has sides the kernel takes
    agent = dueling_dqn.make_agent(OBS_SHAPE, 2, torso=(24, 12), fused_rmsprop=True)
    assert not uses_the_kernel(agent)
    assert uses_the_kernel(agents()[1])


class TwoLayers(nn.Module):
    @nn.compact
    def __call__(self, x):
        hidden = jnp.tanh(nn.Dense(5)(x))  # Dense_0
        return jnp.sum(nn.Dense(3)(hidden) ** 2)  # Dense_1


def test_apply_probed_gives_each_layer_s_input_and_output_gradient():
    model = TwoLayers()
    x = jax.random.normal(jax.random.key(0), (7, 4))
    variables = model.init(jax.random.key(1), x)
    probes = {("Dense_1",): jnp.zeros((7, 3))}

    def loss(variables, probes):
        out, inputs = fused_layers.apply_probed(model, variables, probes, x)
        return out, inputs

    (out, inputs), (grads, dz) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(
        variables, probes
    )
    assert out == model.apply(variables, x)
    p = variables["params"]
    h = jnp.tanh(x @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"])
    z = h @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"]
    np.testing.assert_allclose(inputs[("Dense_1",)], h, rtol=1e-6)
    np.testing.assert_allclose(dz[("Dense_1",)], 2 * z, rtol=1e-5)  # d/dz of sum(z²)
    # xᵀ dz is the weight gradient
    np.testing.assert_allclose(
        inputs[("Dense_1",)].T @ dz[("Dense_1",)], grads["params"]["Dense_1"]["kernel"], rtol=1e-5
    )


def test_apply_probed_names_a_path_with_no_layer():
    model = TwoLayers()
    x = jnp.ones((2, 4))
    variables = model.init(jax.random.key(1), x)
    message = "apply_probed: no Dense layer was called at [('Dense_7',)]"
    with pytest.raises(ValueError, match=re.escape(message)):
        fused_layers.apply_probed(model, variables, {("Dense_7",): jnp.zeros((2, 3))}, x)


@pytest.mark.parametrize(
    "torso, split",
    [
        (TORSO, True),  # one fused layer, [64, 32]
        ((64, 32, 32), False),  # two fused layers: each by its probe
        ((64, dueling_dqn.SPLIT_MAX_WIDTH * 2), False),  # too wide for one column tile
    ],
)
def test_the_backward_is_split_at_one_fused_layer_of_at_most_the_max_width(
    monkeypatch, torso, split
):
    calls = []
    split_value_and_grad = fused_layers.split_value_and_grad

    def counted(*args, **kwargs):
        calls.append(args[3])
        return split_value_and_grad(*args, **kwargs)

    monkeypatch.setattr(fused_layers, "split_value_and_grad", counted)
    agent = dueling_dqn.make_agent(
        OBS_SHAPE, 2, torso=torso, fused_rmsprop=True, fused_input_grad=True
    )
    assert uses_the_kernel(agent)
    assert calls == ([("MLP_0", "Dense_1")] if split else [])


def learn_args(agent):
    """(state, batch, weights, hp): one unbatched `learn` call's arguments."""
    hp = AgentHParams.create()
    state = agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
    return state, random_batch(jax.random.key(1)), jnp.ones(BATCH), hp


@pytest.mark.parametrize("after_backward", [True, False])
def test_the_in_place_kernel_waits_for_the_backward_through_a_barrier(after_backward):
    """Without the split, XLA's backward reads the old W (dz Wᵀ): ``rmsprop_after_backward``
    puts W and ν through an optimization barrier with the other gradients, so the in-place
    kernel comes after that read; the barrier holds W2 [64, 32] and not the fused layer's own
    (dead) gradient, whose dot XLA still drops."""
    _, fused_agent = agents(False, rmsprop_after_backward=after_backward)
    args = learn_args(fused_agent)
    text = jax.jit(fused_agent.learn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    barriers = re.findall(r"stablehlo.optimization_barrier .*? : (.*)", text)
    assert len(barriers) == int(after_backward)
    if after_backward:
        shapes = barriers[0]
        assert shapes.startswith("tensor<64x32xf32>, tensor<64x32xf32>, ")  # W2 and its ν
        assert shapes.count("tensor<64x32xf32>") == 2  # not W2's gradient
    # the kernel's W and ν are the barrier's outputs (not the old W beside it)
    jaxpr = jax.make_jaxpr(fused_agent.learn)(*args).jaxpr
    barrier_out = [
        v for e in jaxpr.eqns if "optimization_barrier" in str(e.primitive) for v in e.outvars
    ]
    (kernel_call,) = [e for e in jaxpr.eqns if e.params.get("name") == "dense_rmsprop_step"]
    weight_and_nu = kernel_call.invars[2:4]
    assert all((v in barrier_out) == after_backward for v in weight_and_nu)


def test_no_barrier_where_nothing_is_updated_in_place():
    """Fresh outputs, or the step in jax.numpy (``grad_by="xla"``): no barrier is needed."""
    for kernel in (dense_rmsprop.Kernel(in_place=False), dense_rmsprop.Kernel(grad_by="xla")):
        _, fused_agent = agents(False, rmsprop_kernel=kernel)
        args = learn_args(fused_agent)
        text = str(jax.make_jaxpr(fused_agent.learn)(*args))
        assert "optimization_barrier" not in text
