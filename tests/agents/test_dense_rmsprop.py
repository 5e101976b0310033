"""The fused dense-layer RMSprop step (`agents.dense_rmsprop`) against optax's RMSprop of the
same gradient (the agents' optimizer, `base.make_optimizer`), one run and vmapped runs, over
several steps; its checks; and that it lowers for a GPU to one Triton kernel."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax.agents import dense_rmsprop
from fper_jax.agents.base import make_optimizer, optimizer_step


def layer(key, batch=32, fan_in=128, fan_out=64):
    k_x, k_dz, k_w = jax.random.split(key, 3)
    x = jax.nn.relu(jax.random.normal(k_x, (batch, fan_in)))
    dz = jax.random.normal(k_dz, (batch, fan_out)) * 1e-2
    weight = jax.random.normal(k_w, (fan_in, fan_out)) * 0.1
    return x, dz, weight


def optax_steps(x_steps, dz_steps, weight, lr, kernel=None):
    """optax's RMSprop (PyTorch's defaults) of W by g = xᵀ dz, one step per (x, dz); g at
    XLA's default precision for a ``dot`` kernel (compiled for a GPU both products may use
    TF32, which rounds their inputs alike), else at float32's (``outer`` and ``xla`` sum the
    float32 products)."""
    precision = None if kernel is None or kernel.grad_by == "dot" else "highest"
    tx = make_optimizer("rmsprop", lr)
    params = {"w": weight}
    state = tx.init(params)
    for x, dz in zip(x_steps, dz_steps, strict=True):
        grad = jnp.matmul(x.T, dz, precision=precision)
        params, state = optimizer_step(tx, {"w": grad}, state, params, lr)
    return params["w"], state.inner_state[0].nu["w"]


Kernel = dense_rmsprop.Kernel
KERNELS = [
    Kernel(block=(64, 64)),
    Kernel(block=(32, 64)),
    Kernel(block=(128, 16)),
    Kernel(block=(32, 64), grad_by="outer"),
    Kernel(block=(32, 64), loop=2),
    Kernel(block=(16, 64), grad_by="outer", loop=4, num_stages=2),
    Kernel(grad_by="xla"),
]


@pytest.mark.parametrize("kernel", KERNELS, ids=str)
def test_three_steps_equal_optax_rmsprop_of_the_same_gradient(kernel):
    lr = jnp.float32(1e-3)
    keys = jax.random.split(jax.random.key(0), 3)
    steps = [layer(k) for k in keys]
    weight = steps[0][2]
    expected_w, expected_nu = optax_steps(
        [s[0] for s in steps], [s[1] for s in steps], weight, lr, kernel
    )
    w, nu = weight, jnp.zeros_like(weight)
    for x, dz, _ in steps:
        w, nu = dense_rmsprop.dense_rmsprop_step(x, dz, w, nu, lr, kernel=kernel)
    np.testing.assert_allclose(nu, expected_nu, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(w, expected_w, rtol=1e-5, atol=1e-7)
    assert float(jnp.max(jnp.abs(w - weight))) > 1e-4  # the steps moved W


@pytest.mark.parametrize(
    "kernel",
    [Kernel(), Kernel(block=(16, 64), grad_by="outer", loop=4), Kernel(grad_by="xla")],
    ids=str,
)
def test_vmapped_runs_each_follow_their_own_learning_rate(kernel):
    runs = 3
    lrs = jnp.asarray([1e-3, 3e-4, 1e-2], jnp.float32)
    xs, dzs, weights = jax.vmap(layer)(jax.random.split(jax.random.key(1), runs))
    step = jax.jit(jax.vmap(lambda *a: dense_rmsprop.dense_rmsprop_step(*a, kernel=kernel)))
    w, nu = step(xs, dzs, weights, jnp.zeros_like(weights), lrs)
    for r in range(runs):
        expected_w, expected_nu = optax_steps([xs[r]], [dzs[r]], weights[r], lrs[r], kernel)
        np.testing.assert_allclose(nu[r], expected_nu, rtol=1e-5, atol=1e-12)
        np.testing.assert_allclose(w[r], expected_w, rtol=1e-5, atol=1e-7)


def test_a_side_below_the_tile_is_one_tile():
    # a side of 16 or 32 is one tile; the paper's value and advantage heads (W [128, 1] and
    # [128, 2]) and the CartPole torso's input layer ([4, 512]) are too narrow for Triton's dot
    assert dense_rmsprop.tile(16) == 16
    assert dense_rmsprop.tile(32) == 32
    assert dense_rmsprop.tile(512) == dense_rmsprop.BLOCK
    assert [dense_rmsprop.tile(n) for n in (1, 2, 4, 8, 100)] == [None] * 5
    assert not dense_rmsprop.supports(32, 4, 512)
    x, dz, weight = layer(jax.random.key(2), fan_in=16, fan_out=128)
    w, nu = dense_rmsprop.dense_rmsprop_step(x, dz, weight, jnp.zeros_like(weight), 1e-3)
    expected_w, expected_nu = optax_steps([x], [dz], weight, jnp.float32(1e-3))
    np.testing.assert_allclose(w, expected_w, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    "batch, fan_in, fan_out",
    [(24, 128, 64), (8, 128, 64), (32, 100, 64), (32, 128, 96), (32, 4, 512), (32, 128, 2)],
)
def test_sizes_the_kernel_does_not_take_are_refused(batch, fan_in, fan_out):
    assert not dense_rmsprop.supports(batch, fan_in, fan_out)
    x, dz, weight = layer(jax.random.key(3), batch, fan_in, fan_out)
    message = (
        f"dense_rmsprop_step takes a power-of-two batch >= 16 and W's sides multiples of the "
        f"tile 64x64 (or powers of two from 16 below it); got B {batch}, W [{fan_in}, {fan_out}]"
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        dense_rmsprop.dense_rmsprop_step(x, dz, weight, weight, 1e-3)


def test_lowers_for_a_gpu_to_one_triton_kernel_vmapped():
    """The paper's W2 [512, 128] over 4 runs: one Triton call (a grid of runs x tiles), chosen
    by the default ``interpret=None`` when the program is lowered for a GPU."""
    runs = 4

    def spec(*shape):
        return jax.ShapeDtypeStruct((runs, *shape), jnp.float32)

    def step(x, dz, weight, nu, lr):
        return jax.vmap(dense_rmsprop.dense_rmsprop_step)(x, dz, weight, nu, lr)

    lowered = (
        jax.jit(step)
        .trace(spec(32, 512), spec(32, 128), spec(512, 128), spec(512, 128), spec())
        .lower(lowering_platforms=("cuda",))
    )
    calls = re.findall(r"custom_call @(\S+?)\(", lowered.as_text())
    assert calls == ["__gpu$xla.gpu.triton"]


@pytest.mark.parametrize(
    "kernel",
    [
        Kernel(block=(64, 32)),
        Kernel(block=(32, 32), loop=2),
        Kernel(block=(32, 32), grad_by="outer", loop=2),
        Kernel(block=(64, 32), grad_by="xla"),
    ],
    ids=str,
)
def test_input_grad_is_dz_times_the_old_weights_transposed(kernel):
    """``input_grad``: dx = dz Wᵀ of W before the step, per vmapped run, and the same W and ν
    as without it. dx within TF32's rounding of each product (2⁻¹⁰ of Σ|dz||W|: compiled for a
    GPU, Triton's dot may round its inputs to TF32); on a CPU it is float32's."""
    xs, dzs, weights = jax.vmap(lambda k: layer(k, fan_in=128, fan_out=32))(
        jax.random.split(jax.random.key(4), 2)
    )
    nus = jnp.zeros_like(weights)
    lrs = jnp.asarray([1e-3, 1e-2], jnp.float32)
    with_dx = jax.vmap(
        lambda *a: dense_rmsprop.dense_rmsprop_step(*a, kernel=kernel, input_grad=True)
    )(xs, dzs, weights, nus, lrs)
    without = jax.vmap(lambda *a: dense_rmsprop.dense_rmsprop_step(*a, kernel=kernel))(
        xs, dzs, weights, nus, lrs
    )
    assert len(with_dx) == 3 and len(without) == 2
    np.testing.assert_array_equal(with_dx[0], without[0])
    np.testing.assert_array_equal(with_dx[1], without[1])
    dzs, weights = np.asarray(dzs, np.float64), np.asarray(weights, np.float64)
    expected_dx = np.einsum("rbo,rio->rbi", dzs, weights)
    scale = np.einsum("rbo,rio->rbi", np.abs(dzs), np.abs(weights))
    error = np.abs(np.asarray(with_dx[2], np.float64) - expected_dx)
    assert np.all(error <= 2.0**-10 * scale + 1e-9), float(np.max(error / scale))
    if jax.default_backend() == "cpu":
        np.testing.assert_allclose(with_dx[2], expected_dx, rtol=1e-5, atol=1e-7)


def test_input_grad_needs_a_tile_spanning_the_columns():
    x, dz, weight = layer(jax.random.key(5), fan_in=128, fan_out=128)
    message = (
        "dense_rmsprop_step with input_grad needs a tile spanning W's 128 columns; got the "
        "tile 64x64"
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        dense_rmsprop.dense_rmsprop_step(x, dz, weight, weight, 1e-3, input_grad=True)


def lowered_for_a_gpu(kernel=dense_rmsprop.DEFAULT_KERNEL, input_grad=False) -> str:
    """The program text of the paper's W2 [512, 128] step at batch 32, lowered for a GPU."""
    spec = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    step = jax.jit(
        lambda *a: dense_rmsprop.dense_rmsprop_step(*a, kernel=kernel, input_grad=input_grad)
    )
    return (
        step.trace(spec(32, 512), spec(32, 128), spec(512, 128), spec(512, 128), spec())
        .lower(lowering_platforms=("cuda",))
        .as_text()
    )


def custom_calls(text: str) -> list[str]:
    return re.findall(r"custom_call @(\S+?)\(", text)


def test_input_grad_lowers_for_a_gpu_to_one_triton_kernel():
    text = lowered_for_a_gpu(Kernel(block=(64, 128)), input_grad=True)
    assert custom_calls(text) == ["__gpu$xla.gpu.triton"]


def test_fresh_outputs_are_the_in_place_step_s_and_lower_without_aliases():
    """``Kernel(in_place=False)``: the same W and ν, bit for bit; lowered for a GPU, the Triton call
    aliases W and ν to its outputs only in place."""
    x, dz, weight = layer(jax.random.key(6))
    nu = jnp.full_like(weight, 1e-4)
    in_place = dense_rmsprop.dense_rmsprop_step(x, dz, weight, nu, 1e-3)
    fresh = dense_rmsprop.dense_rmsprop_step(x, dz, weight, nu, 1e-3, kernel=Kernel(in_place=False))
    for a, b in zip(in_place, fresh, strict=True):
        np.testing.assert_array_equal(a, b)

    def aliases(in_place):
        return re.findall(r"operand_index = (\d+)", lowered_for_a_gpu(Kernel(in_place=in_place)))

    assert aliases(True) == ["3", "4"]
    assert aliases(False) == []


def test_an_outer_product_loop_lowers_for_a_gpu_to_one_triton_kernel():
    """g by outer products, 4 row tiles per program in a pipelined loop, with dx: still one
    Triton call; the ``xla`` kernel lowers to none."""
    looped = Kernel(block=(32, 128), grad_by="outer", loop=4, num_stages=2)
    assert custom_calls(lowered_for_a_gpu(looped, input_grad=True)) == ["__gpu$xla.gpu.triton"]
    xla = Kernel(block=(32, 128), grad_by="xla")
    assert custom_calls(lowered_for_a_gpu(xla, input_grad=True)) == []


def test_a_loop_must_divide_the_rows_and_settings_are_checked():
    x, dz, weight = layer(jax.random.key(7), fan_in=128, fan_out=64)
    kernel = Kernel(block=(64, 64), loop=4)
    assert not dense_rmsprop.supports(32, 128, 64, kernel)
    assert dense_rmsprop.supports(32, 256, 64, kernel)
    message = (
        "dense_rmsprop_step takes a power-of-two batch >= 16 and W's sides multiples of the tile "
        "64x64 (or powers of two from 16 below it) in loops of 4 row tiles; got B 32, W [128, 64]"
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        dense_rmsprop.dense_rmsprop_step(x, dz, weight, weight, 1e-3, kernel=kernel)
    with pytest.raises(
        ValueError,
        match=re.escape("Kernel.grad_by must be one of ('dot', 'outer', 'xla'); got 'fft'"),
    ):
        Kernel(grad_by="fft")
    for settings in ({"loop": 0}, {"num_stages": 0}, {"num_warps": 0}):
        with pytest.raises(ValueError, match="Kernel.loop, num_stages and num_warps must be >= 1"):
            Kernel(**settings)
    for block in ((64, 48), (8, 64), (64,)):
        with pytest.raises(ValueError, match=re.escape(f"two powers of two >= 16; got {block}")):
            Kernel(block=block)
    assert Kernel(block=[32, 64]) == Kernel(block=(32, 64))  # a list is kept as a tuple
    # a loop over a side below the tile: the side is one tile, so only loop 1 takes it
    assert dense_rmsprop.supports(32, 32, 64, Kernel(block=(64, 64)))
    assert not dense_rmsprop.supports(32, 32, 64, Kernel(block=(64, 64), loop=2))
