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

Compiled for a GPU (Triton) the tile's product may round apart from XLA's product (both may use
TF32); in Pallas' interpreter (the CPU) it is XLA's dot of the same tile.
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
"""A tile's rows and columns (both dimensions of W must be multiples of it, or smaller powers
of two than it: then one tile spans that dimension)."""


def _kernel(x_ref, dz_ref, lr_ref, weight_ref, nu_ref, weight_out, nu_out, *, decay, eps):
    """x_ref [B, bi], dz_ref [B, bo], lr_ref [1], weight_ref and nu_ref [bi, bo] (aliased to
    weight_out and nu_out)."""
    x = x_ref[...]
    dz = dz_ref[...]
    grad = jax.lax.dot_general(x, dz, (((0,), (0,)), ((), ())))  # [bi, bo] = xᵀ dz
    nu = (1 - decay) * grad**2 + decay * nu_ref[...]
    update = (1 / (jnp.sqrt(nu) + eps)) * grad
    weight_out[...] = weight_ref[...] + (-lr_ref[0]) * update
    nu_out[...] = nu


def tile(size: int, block: int = BLOCK) -> int | None:
    """The tile along a dimension of ``size``: ``block`` if it divides ``size``, ``size`` if it
    is a power of two below ``block``, else None (the kernel does not take it)."""
    if size % block == 0:
        return block
    if size < block and size & (size - 1) == 0:
        return size
    return None


def supports(batch: int, fan_in: int, fan_out: int) -> bool:
    """Whether `dense_rmsprop_step` takes a layer of these sizes: a power-of-two batch of at
    least 16 (Triton's dot) and tiles along both dimensions of W (`tile`)."""
    power_of_two = batch >= 16 and batch & (batch - 1) == 0
    return power_of_two and tile(fan_in) is not None and tile(fan_out) is not None


@functools.partial(jax.jit, static_argnames=("decay", "eps", "interpret"))
def dense_rmsprop_step(
    x: jax.Array,
    dz: jax.Array,
    weight: jax.Array,
    nu: jax.Array,
    lr: jax.Array,
    decay: float = DECAY,
    eps: float = EPS,
    interpret: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """The RMSprop step of W by g = xᵀ dz, in one kernel that never stores g.

    Args:
      x: [B, I] float32, the layer's inputs (B a power of two >= 16: `supports`).
      dz: [B, O] float32, the loss's gradient at the layer's outputs (pre-activation).
      weight: [I, O] float32 W.
      nu: [I, O] float32, RMSprop's second moment.
      lr: [] float32 learning rate.
      decay, eps: RMSprop's (static; PyTorch's defaults).
      interpret: the Pallas interpreter (CPU; default) or the compiled kernel (a GPU, Triton).

    Returns:
      The new (W, ν), each [I, O]: ``weight`` and ``nu`` are aliased to them, so in place
      inside a jitted program that does not read them after.
    """
    batch, fan_in = x.shape
    fan_out = dz.shape[1]
    if not supports(batch, fan_in, fan_out):
        raise ValueError(
            f"dense_rmsprop_step takes a power-of-two batch >= 16 and W's sides multiples of "
            f"{BLOCK} (or powers of two below it); got B {batch}, W [{fan_in}, {fan_out}]"
        )
    bi, bo = tile(fan_in), tile(fan_out)
    matrix = pl.BlockSpec((bi, bo), lambda i, j: (i, j))
    weight, nu = pl.pallas_call(
        functools.partial(_kernel, decay=decay, eps=eps),
        out_shape=[jax.ShapeDtypeStruct(weight.shape, weight.dtype)] * 2,
        grid=(fan_in // bi, fan_out // bo),
        in_specs=[
            pl.BlockSpec((batch, bi), lambda i, j: (0, i)),
            pl.BlockSpec((batch, bo), lambda i, j: (0, j)),
            pl.BlockSpec((1,), lambda i, j: (0,)),
            matrix,
            matrix,
        ],
        out_specs=[matrix, matrix],
        input_output_aliases={3: 0, 4: 1},
        interpret=interpret,
        compiler_params=pltriton.CompilerParams(num_warps=4, num_stages=1),
    )(x, dz, jnp.reshape(lr.astype(jnp.float32), (1,)), weight, nu)
    return weight, nu
