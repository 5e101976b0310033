"""One RMSprop step of a dense layer's weight matrix, with its gradient computed inside the
step's kernel (a Pallas kernel; issue 22: the wide sweep's largest avoidable traffic).

A dense layer z = x W + b has the weight gradient g = xᵀ dz (x [B, I] its inputs, dz [B, O] the
loss's gradient at its outputs). XLA computes g as one kernel that writes it ([I, O]) and updates
W and RMSprop's ν in a second kernel that reads it back. With B small (DQN's batch of 32) g is
cheap to recompute, so here each program of the kernel computes a [bi, bo] tile of g (or
several, one after another) from x and dz and updates that tile of ν and W at once: g never
goes to memory, which saves a write and a read of [I, O] floats per step (a third of the
optimizer's traffic).

The step is `base.make_optimizer("rmsprop")`'s (PyTorch's defaults through optax), in optax's
float32 operations and order::

    ν ← (1 - decay) g² + decay ν
    W ← W + (-lr) (g / (√ν + ε))

With ``input_grad`` the kernel also writes dx = dz Wᵀ [B, I] (the backward's gradient for the
layer below) from the tiles of the old W it reads anyway, where a tile spans W's columns.

`Kernel` says how: the tiles of W over Triton programs (and how many tiles one program walks),
whether W and ν are updated in place, and how a tile's g is computed: Triton's dot (which may
round apart from XLA's product: both may use TF32), a float32 sum of the B outer products (no
dot, so no change of register layout between g and the W tile), or no kernel at all (``xla``:
g as a broadcast product summed over B, left to XLA's fusion). In Pallas' interpreter (the
CPU) the kernel's products are XLA's.

`fper_jax.agents.fused_layers` puts it in an agent's update.
"""

from __future__ import annotations

import dataclasses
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
GRAD_BY = ("dot", "outer", "xla")

MIN_SIDE = 16
"""The smallest side Triton's dot takes (a tile's rows, columns, and the batch it sums over)."""


def power_of_two(size: int) -> bool:
    """Whether ``size`` is a power of two of at least `MIN_SIDE` (a side a tile can span)."""
    return size >= MIN_SIDE and size & (size - 1) == 0


@dataclasses.dataclass(frozen=True)
class Kernel:
    """How `dense_rmsprop_step` computes the step (static: part of the compiled program).

    Attributes:
      block: (rows, columns) of a tile of W (powers of two >= 16).
      num_warps: Triton's warps per program.
      in_place: W and ν aliased to the new W and ν: in place where XLA may overwrite them (no
        reader after, not a buffer it must keep), else XLA copies them first; False: fresh
        outputs.
      grad_by: a tile's g = xᵀ dz by ``dot`` (Triton's), ``outer`` (Σ_b of x_b's and dz_b's
        outer product, float32, in the kernel) or ``xla`` (no kernel: the step in jax.numpy).
      loop: row tiles per program, walked in a loop (a program's rows: ``block[0] * loop``).
      num_stages: Triton's software-pipelining stages of that loop.
    """

    block: tuple[int, int] = (BLOCK, BLOCK)
    num_warps: int = 4
    in_place: bool = True
    grad_by: str = "dot"
    loop: int = 1
    num_stages: int = 1

    def __post_init__(self):
        object.__setattr__(self, "block", tuple(self.block))  # hashable: a static argument
        if len(self.block) != 2 or not all(power_of_two(side) for side in self.block):
            raise ValueError(f"Kernel.block must be two powers of two >= 16; got {self.block}")
        if self.grad_by not in GRAD_BY:
            raise ValueError(f"Kernel.grad_by must be one of {GRAD_BY}; got {self.grad_by!r}")
        if self.loop < 1 or self.num_stages < 1 or self.num_warps < 1:
            raise ValueError(
                f"Kernel.loop, num_stages and num_warps must be >= 1; got {self.loop}, "
                f"{self.num_stages}, {self.num_warps}"
            )


DEFAULT_KERNEL = Kernel()


def rmsprop_update(grad, weight, nu, lr, decay, eps):
    """optax's RMSprop of one tile (float32 hyperparameters, optax's order): (new W, new ν)."""
    decay, eps = jnp.float32(decay), jnp.float32(eps)
    nu = (1 - decay) * grad**2 + decay * nu
    update = (1 / (jnp.sqrt(nu) + eps)) * grad
    return weight + (-lr) * update, nu


def _kernel(
    x_ref, dz_ref, lr_ref, weight_ref, nu_ref, weight_out, nu_out, *dx_out, decay, eps, kernel
):
    """One program: x_ref [B, P], dz_ref [B, bo], lr_ref [1], weight_ref and nu_ref [P, bo]
    (aliased to weight_out and nu_out where ``kernel.in_place``), P = bi * ``kernel.loop``
    rows walked as ``kernel.loop`` tiles of bi; with ``dx_out`` ([B, P], bo = O) also
    dx = dz Wᵀ of the old W."""
    batch = x_ref.shape[0]
    rows = x_ref.shape[1] // kernel.loop
    dz = dz_ref[...] if dx_out or kernel.grad_by == "dot" else None  # once for all row tiles

    def tile_step(k):
        r = pl.ds(k * rows, rows) if kernel.loop > 1 else slice(None)
        weight = weight_ref[r, :]  # read before the aliased write
        if dx_out:
            dx_out[0][:, r] = jax.lax.dot_general(dz, weight, (((1,), (1,)), ((), ())))  # dz Wᵀ
        if kernel.grad_by == "dot":
            grad = jax.lax.dot_general(x_ref[:, r], dz, (((0,), (0,)), ((), ())))
        else:  # Σ_b x_b dz_bᵀ, in the tile's own layout
            grad = x_ref[0, r][:, None] * dz_ref[0, :][None, :]
            for b in range(1, batch):
                grad = grad + x_ref[b, r][:, None] * dz_ref[b, :][None, :]
        weight, nu = rmsprop_update(grad, weight, nu_ref[r, :], lr_ref[0], decay, eps)
        weight_out[r, :] = weight
        nu_out[r, :] = nu

    def body(k, carry):
        tile_step(k)
        return carry

    if kernel.loop == 1:
        tile_step(0)
    else:
        jax.lax.fori_loop(0, kernel.loop, body, 0)


def tile(size: int, block: int = BLOCK) -> int | None:
    """The tile along a dimension of ``size``: ``block`` if it divides ``size``, ``size`` if it
    is a power of two from `MIN_SIDE` below ``block``, else None (the kernel does not take
    it)."""
    if size % block == 0:
        return block
    if size < block and power_of_two(size):
        return size
    return None


def supports(batch: int, fan_in: int, fan_out: int, kernel: Kernel = DEFAULT_KERNEL) -> bool:
    """Whether `dense_rmsprop_step` takes a layer of these sizes: a power-of-two batch of at
    least `MIN_SIDE` and tiles of ``kernel.block`` (rows, columns) along both dimensions of W
    (`tile`), the rows a whole number of ``kernel.loop`` tiles."""
    rows, cols = tile(fan_in, kernel.block[0]), tile(fan_out, kernel.block[1])
    return (
        power_of_two(batch)
        and rows is not None
        and cols is not None
        and fan_in % (rows * kernel.loop) == 0
    )


@functools.partial(jax.jit, static_argnames=("decay", "eps", "interpret", "kernel", "input_grad"))
def dense_rmsprop_step(
    x: jax.Array,
    dz: jax.Array,
    weight: jax.Array,
    nu: jax.Array,
    lr: jax.Array | float,
    decay: float = DECAY,
    eps: float = EPS,
    interpret: bool | None = None,
    kernel: Kernel = DEFAULT_KERNEL,
    input_grad: bool = False,
) -> tuple[jax.Array, ...]:
    """The RMSprop step of W by g = xᵀ dz, in one kernel that never stores g (with
    ``kernel.grad_by="xla"``: in jax.numpy, fused as XLA chooses).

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
      kernel: the tiles, warps, aliasing, g's computation and loop (static; `Kernel`).
      input_grad: also return dx = dz Wᵀ [B, I] of the old W, the gradient the backward
        passes to the layer below (static; a tile must span W's columns:
        ``kernel.block[1] >= O``).

    Returns:
      The new (W, ν), each [I, O], and with ``input_grad`` dx.
    """
    batch, fan_in = x.shape
    fan_out = dz.shape[1]
    block = kernel.block
    if not supports(batch, fan_in, fan_out, kernel):
        loop = f" in loops of {kernel.loop} row tiles" if kernel.loop > 1 else ""
        raise ValueError(
            f"dense_rmsprop_step takes a power-of-two batch >= {MIN_SIDE} and W's sides multiples"
            f" of the tile {block[0]}x{block[1]} (or powers of two from {MIN_SIDE} below it)"
            f"{loop}; got B {batch}, W [{fan_in}, {fan_out}]"
        )
    if input_grad and tile(fan_out, block[1]) != fan_out:
        raise ValueError(
            f"dense_rmsprop_step with input_grad needs a tile spanning W's {fan_out} columns; "
            f"got the tile {block[0]}x{block[1]}"
        )
    lr = jnp.asarray(lr, jnp.float32)
    if kernel.grad_by == "xla":
        grad = jnp.sum(x[:, :, None] * dz[:, None, :], axis=0)
        new = rmsprop_update(grad, weight, nu, lr, decay, eps)
        return (*new, dz @ weight.T) if input_grad else new
    operands = (x, dz, jnp.reshape(lr, (1,)), weight, nu)
    step = functools.partial(_step, decay=decay, eps=eps, kernel=kernel, input_grad=input_grad)
    if interpret is not None:
        return step(*operands, interpret=interpret)
    return jax.lax.platform_dependent(
        *operands,
        cpu=functools.partial(step, interpret=True),
        default=functools.partial(step, interpret=False),
    )


def _step(x, dz, lr, weight, nu, *, decay, eps, kernel, input_grad, interpret):
    """The ``pallas_call`` of `dense_rmsprop_step` (lr [1])."""
    batch, fan_in = x.shape
    fan_out = dz.shape[1]
    rows = tile(fan_in, kernel.block[0]) * kernel.loop  # a program's rows
    bo = tile(fan_out, kernel.block[1])
    matrix = pl.BlockSpec((rows, bo), lambda i, j: (i, j))
    out_shape = [jax.ShapeDtypeStruct(weight.shape, weight.dtype)] * 2
    out_specs = [matrix, matrix]
    if input_grad:  # one column tile (j = 0): program i writes dx's columns of its rows of W
        out_shape.append(jax.ShapeDtypeStruct(x.shape, x.dtype))
        out_specs.append(pl.BlockSpec((batch, rows), lambda i, j: (0, i)))
    outputs = pl.pallas_call(
        functools.partial(_kernel, decay=decay, eps=eps, kernel=kernel),
        out_shape=out_shape,
        grid=(fan_in // rows, fan_out // bo),
        in_specs=[
            pl.BlockSpec((batch, rows), lambda i, j: (0, i)),
            pl.BlockSpec((batch, bo), lambda i, j: (0, j)),
            pl.BlockSpec((1,), lambda i, j: (0,)),
            matrix,
            matrix,
        ],
        out_specs=out_specs,
        input_output_aliases={3: 0, 4: 1} if kernel.in_place else {},
        interpret=interpret,
        compiler_params=pltriton.CompilerParams(
            num_warps=kernel.num_warps, num_stages=kernel.num_stages
        ),
    )(x, dz, lr, weight, nu)
    return tuple(outputs)
