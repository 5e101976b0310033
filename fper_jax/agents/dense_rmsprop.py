"""One RMSprop step of a dense layer's weight matrix, with its gradient computed inside the
step's kernel (a Pallas kernel; issue 22: the wide sweep's largest avoidable traffic).

A dense layer z = x W + b has the weight gradient g = xᵀ dz (x [B, I] its inputs, dz [B, O] the
loss's gradient at its outputs). XLA computes g as one kernel that writes it ([I, O]) and updates
W and RMSprop's ν in a second kernel that reads it back. With B small (DQN's batch of 32) g is
cheap to recompute, so here each program of the kernel computes one [bi, bo] tile of g from x
and dz and updates that tile of ν and W at once: g never goes to memory, which saves a write
and a read of [I, O] floats per step (a third of the optimizer's traffic).

The step is `base.make_optimizer("rmsprop")`'s (PyTorch's defaults through optax), in optax's
float32 operations and order::

    ν ← (1 - decay) g² + decay ν
    W ← W + (-lr) (g / (√ν + ε))

With ``input_grad`` the kernel also writes dx = dz Wᵀ [B, I] (the backward's gradient for the
layer below) from the tiles of the old W it reads anyway, where a tile spans W's columns.

Compiled for a GPU (Triton) the tile's product may round apart from XLA's product (both may use
TF32); in Pallas' interpreter (the CPU) it is XLA's dot of the same tile.

`fper_jax.agents.fused_layers` puts it in an agent's update.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

DECAY = 0.99
EPS = 1e-8
BLOCK = 64
"""A tile's rows and columns by default (each dimension of W must be a multiple of its tile
side, or a smaller power of two than it: then one tile spans that dimension)."""


def _kernel(x_ref, dz_ref, lr_ref, weight_ref, nu_ref, weight_out, nu_out, *dx_out, decay, eps):
    """x_ref [B, bi], dz_ref [B, bo], lr_ref [1], weight_ref and nu_ref [bi, bo] (aliased to
    weight_out and nu_out); with ``dx_out`` ([B, bi], bo = O) also dx = dz Wᵀ of the old W."""
    x = x_ref[...]
    dz = dz_ref[...]
    weight = weight_ref[...]  # read before the aliased write
    if dx_out:
        dx_out[0][...] = jax.lax.dot_general(dz, weight, (((1,), (1,)), ((), ())))  # dz Wᵀ
    grad = jax.lax.dot_general(x, dz, (((0,), (0,)), ((), ())))  # [bi, bo] = xᵀ dz
    decay, eps = jnp.float32(decay), jnp.float32(eps)  # optax's hyperparameters are float32
    nu = (1 - decay) * grad**2 + decay * nu_ref[...]
    update = (1 / (jnp.sqrt(nu) + eps)) * grad
    weight_out[...] = weight + (-lr_ref[0]) * update
    nu_out[...] = nu


MIN_SIDE = 16
"""The smallest side Triton's dot takes (a tile's rows, columns, and the batch it sums over)."""


def _power_of_two(size: int) -> bool:
    return size >= MIN_SIDE and size & (size - 1) == 0


def tile(size: int, block: int = BLOCK) -> int | None:
    """The tile along a dimension of ``size``: ``block`` if it divides ``size``, ``size`` if it
    is a power of two from `MIN_SIDE` below ``block``, else None (the kernel does not take
    it)."""
    if size % block == 0:
        return block
    if size < block and _power_of_two(size):
        return size
    return None


def supports(
    batch: int, fan_in: int, fan_out: int, block: tuple[int, int] = (BLOCK, BLOCK)
) -> bool:
    """Whether `dense_rmsprop_step` takes a layer of these sizes: a power-of-two batch of at
    least `MIN_SIDE` and tiles of ``block`` (rows, columns) along both dimensions of W
    (`tile`)."""
    return (
        _power_of_two(batch)
        and tile(fan_in, block[0]) is not None
        and tile(fan_out, block[1]) is not None
    )


@functools.partial(
    jax.jit,
    static_argnames=("decay", "eps", "interpret", "block", "num_warps", "input_grad", "in_place"),
)
def dense_rmsprop_step(
    x: jax.Array,
    dz: jax.Array,
    weight: jax.Array,
    nu: jax.Array,
    lr: jax.Array | float,
    decay: float = DECAY,
    eps: float = EPS,
    interpret: bool | None = None,
    block: tuple[int, int] = (BLOCK, BLOCK),
    num_warps: int = 4,
    input_grad: bool = False,
    in_place: bool = True,
) -> tuple[jax.Array, ...]:
    """The RMSprop step of W by g = xᵀ dz, in one kernel that never stores g.

    Args:
      x: [B, I] float32, the layer's inputs (B a power of two >= 16: `supports`).
      dz: [B, O] float32, the loss's gradient at the layer's outputs (pre-activation).
      weight: [I, O] float32 W.
      nu: [I, O] float32, RMSprop's second moment.
      lr: [] float32 learning rate.
      decay, eps: RMSprop's (static; PyTorch's defaults).
      interpret: the Pallas interpreter (True) or the compiled kernel (False: a GPU, Triton);
        None (default): the interpreter where the program is lowered for a CPU, else the kernel
        (chosen when lowering, so a program lowered for a GPU gets the kernel).
      block: (rows, columns) of a program's tile of W (static; powers of two >= 16).
      num_warps: Triton's warps per program (static).
      input_grad: also return dx = dz Wᵀ [B, I] of the old W, the gradient the backward
        passes to the layer below (static; a tile must span W's columns: ``block[1] >= O``).
      in_place: ``weight`` and ``nu`` aliased to the new W and ν (static): in place where XLA
        may overwrite them (no reader after, not a buffer it must keep), else XLA copies them
        first; False: fresh outputs.

    Returns:
      The new (W, ν), each [I, O], and with ``input_grad`` dx.
    """
    batch, fan_in = x.shape
    fan_out = dz.shape[1]
    if not supports(batch, fan_in, fan_out, block):
        raise ValueError(
            f"dense_rmsprop_step takes a power-of-two batch >= {MIN_SIDE} and W's sides multiples"
            f" of the tile {block[0]}x{block[1]} (or powers of two from {MIN_SIDE} below it); "
            f"got B {batch}, W [{fan_in}, {fan_out}]"
        )
    if input_grad and tile(fan_out, block[1]) != fan_out:
        raise ValueError(
            f"dense_rmsprop_step with input_grad needs a tile spanning W's {fan_out} columns; "
            f"got the tile {block[0]}x{block[1]}"
        )
    operands = (x, dz, jnp.reshape(jnp.asarray(lr, jnp.float32), (1,)), weight, nu)
    step = functools.partial(
        _step,
        decay=decay,
        eps=eps,
        block=block,
        num_warps=num_warps,
        input_grad=input_grad,
        in_place=in_place,
    )
    if interpret is not None:
        return step(*operands, interpret=interpret)
    return jax.lax.platform_dependent(
        *operands,
        cpu=functools.partial(step, interpret=True),
        default=functools.partial(step, interpret=False),
    )


def _step(x, dz, lr, weight, nu, *, decay, eps, block, num_warps, input_grad, in_place, interpret):
    """The ``pallas_call`` of `dense_rmsprop_step` (lr [1])."""
    batch, fan_in = x.shape
    fan_out = dz.shape[1]
    bi, bo = tile(fan_in, block[0]), tile(fan_out, block[1])
    matrix = pl.BlockSpec((bi, bo), lambda i, j: (i, j))
    out_shape = [jax.ShapeDtypeStruct(weight.shape, weight.dtype)] * 2
    out_specs = [matrix, matrix]
    if input_grad:  # one column tile (j = 0): program i writes dx's columns of its rows of W
        out_shape.append(jax.ShapeDtypeStruct(x.shape, x.dtype))
        out_specs.append(pl.BlockSpec((batch, bi), lambda i, j: (0, i)))
    outputs = pl.pallas_call(
        functools.partial(_kernel, decay=decay, eps=eps),
        out_shape=out_shape,
        grid=(fan_in // bi, fan_out // bo),
        in_specs=[
            pl.BlockSpec((batch, bi), lambda i, j: (0, i)),
            pl.BlockSpec((batch, bo), lambda i, j: (0, j)),
            pl.BlockSpec((1,), lambda i, j: (0,)),
            matrix,
            matrix,
        ],
        out_specs=out_specs,
        input_output_aliases={3: 0, 4: 1} if in_place else {},
        interpret=interpret,
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=1),
    )(x, dz, lr, weight, nu)
    return tuple(outputs)
