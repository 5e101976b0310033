"""`dense_rmsprop`'s fused step in an agent's update: the inputs x and output gradients dz of
chosen Dense layers from the loss's own forward and backward, and optax's step with those
layers' weights and RMSprop ν replaced by the kernel's.

Two ways to get dz:

* `apply_probed`: a zero probe added to each layer's output; the gradient by the probe is dz,
  and the backward below the layer stays XLA's (it reads W once more for dx = dz Wᵀ);
* `split_value_and_grad`: the backward split at one layer; a vjp of the layers above gives dz,
  the kernel (``input_grad=True``) gives dx from the W tiles it reads anyway, and a vjp of the
  layers below takes dx.

Either way the agent runs optax on every parameter, then `replace_steps` puts the kernel's W
and ν in: optax's update of those W and the gradient kernels that fed it are then dead code,
which XLA drops.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from fper_jax.agents.base import with_learning_rate
from fper_jax.agents.dense_rmsprop import DEFAULT_KERNEL, Kernel, dense_rmsprop_step

Path = tuple[str, ...]
"""A flax submodule's path in its network, e.g. ("MLP_0", "Dense_1")."""


def apply_probed(
    module: nn.Module,
    variables: Any,
    probes: dict[Path, jax.Array],
    *args: Any,
    replace: bool = False,
) -> tuple[Any, dict[Path, jax.Array]]:
    """``module.apply(variables, *args)`` with ``probes[path]`` added to the output of the
    Dense layer at each ``path`` (or, with ``replace``, taken as its output).

    With zero probes the output is the same; the gradient of a loss of it by ``probes[path]``
    is the loss's gradient dz at that layer's output z = x W + b. With ``replace`` the layer is
    not applied: the module's output is that of the layer's output ``probes[path]``.

    Args:
      module: a flax module; ``probes``' paths name `nn.Dense` submodules called once each.
      variables: its variables.
      probes: {path: [*rows, O] float32}, each the shape of that layer's output.
      *args: the module's inputs.
      replace: take ``probes[path]`` as the layer's output instead of adding it.

    Returns:
      (the module's output, {path: the layer's input x [*rows, I]}).
    """
    inputs = {}

    def interceptor(next_fun, call_args, kwargs, context):
        path = context.module.path
        if context.method_name != "__call__" or path not in probes:
            return next_fun(*call_args, **kwargs)
        inputs[path] = call_args[0]
        if replace:
            return probes[path]
        return next_fun(*call_args, **kwargs) + probes[path]

    with nn.intercept_methods(interceptor):
        out = module.apply(variables, *args)
    missing = sorted(set(probes) - set(inputs))
    if missing:
        raise ValueError(f"apply_probed: no Dense layer was called at {missing}")
    return out, inputs


def _get(tree: Any, path: Sequence[str]) -> Any:
    for key in path:
        tree = tree[key]
    return tree


def _replace(tree: Any, path: Sequence[str], value: Any) -> Any:
    if not path:
        return value
    return {**tree, path[0]: _replace(tree[path[0]], path[1:], value)}


def rmsprop_nu(opt_state: Any) -> Any:
    """RMSprop's ν tree (like the params) in ``base.make_optimizer("rmsprop")``'s state."""
    return opt_state.inner_state[0].nu


def with_rmsprop_nu(opt_state: Any, nu: Any) -> Any:
    """``opt_state`` (``base.make_optimizer("rmsprop")``'s) with RMSprop's ν tree ``nu``."""
    inner = opt_state.inner_state
    return opt_state._replace(inner_state=(inner[0]._replace(nu=nu), *inner[1:]))


def stepped_state(opt_state: Any, lr: jax.Array, nu: Any) -> Any:
    """``base.make_optimizer("rmsprop")``'s state after one step done outside optax: its step
    count advanced (as optax's, saturating), the learning rate ``lr`` held, ν ``nu``."""
    opt_state = with_learning_rate(opt_state, lr)
    opt_state = opt_state._replace(count=optax.safe_increment(opt_state.count))
    return with_rmsprop_nu(opt_state, nu)


def kernel_nu(opt_state: Any, path: Path) -> jax.Array:
    """RMSprop's ν of the kernel of the Dense layer at ``path``."""
    return _get(rmsprop_nu(opt_state), ("params", *path, "kernel"))


def split_value_and_grad(
    loss_fn: Callable[[Any, jax.Array], tuple[jax.Array, Any]],
    input_fn: Callable[[Any], jax.Array],
    params: Any,
    path: Path,
    nu: jax.Array,
    lr: jax.Array,
    kernel: Kernel = DEFAULT_KERNEL,
) -> tuple[tuple[jax.Array, Any], Any, tuple[jax.Array, jax.Array]]:
    """The loss, its gradient, and the Dense layer's RMSprop step, with the backward split at
    the layer (one pass: dz from the layers above, dx = dz Wᵀ from the kernel, then the layers
    below).

    Args:
      loss_fn: ``(params, z) -> (loss, aux)``: the loss with the layer's output z [rows, O]
        given (`apply_probed` with ``replace``).
      input_fn: ``params -> x`` [rows, I], the layer's input.
      params: the network's variables ({"params": ...}, the layer at ``("params", *path)``).
      path: the layer's path.
      nu: [I, O] RMSprop's ν of the layer's kernel.
      lr: [] learning rate.
      kernel: `dense_rmsprop.dense_rmsprop_step`'s (its ``block[1]`` widened to O, so that a
        tile spans W's columns).

    Returns:
      ((loss, aux), grads, (new W, new ν)): ``grads`` like ``params``, the layer's bias
      gradient Σ dz and its kernel's gradient zero (its step is the new W and ν).
    """
    x, input_vjp = jax.vjp(input_fn, params)
    layer = _get(params, ("params", *path))
    z = x @ layer["kernel"] + layer["bias"]  # nn.Dense's product
    loss, loss_vjp, aux = jax.vjp(loss_fn, params, z, has_aux=True)
    above, dz = loss_vjp(jnp.ones_like(loss))
    fan_out = layer["kernel"].shape[1]
    block = (kernel.block[0], max(kernel.block[1], fan_out))
    weight, nu, dx = dense_rmsprop_step(
        x,
        dz,
        layer["kernel"],
        nu,
        lr,
        kernel=dataclasses.replace(kernel, block=block),
        input_grad=True,
    )
    (below,) = input_vjp(dx)
    grads = jax.tree.map(jnp.add, above, below)
    grads = _replace(grads, ("params", *path, "bias"), jnp.sum(dz, axis=0))
    return (loss, aux), grads, (weight, nu)


def without_kernels(tree: Any, paths: Sequence[Path]) -> Any:
    """``tree`` (like the params) with the kernels of the Dense layers at ``paths`` left out
    (None): e.g. the gradients a barrier must wait for, less the fused layers' own (dead code
    once `replace_steps` puts the kernel's W in)."""
    for path in paths:
        tree = _replace(tree, ("params", *path, "kernel"), None)
    return tree


def replace_steps(params: Any, opt_state: Any, steps: dict[Path, tuple[jax.Array, jax.Array]]):
    """``params`` and ``opt_state`` (after optax's step) with each layer's kernel and its ν
    replaced by ``steps[path]`` = (W, ν)."""
    nu_tree = rmsprop_nu(opt_state)
    for path, (weight, nu) in steps.items():
        key = ("params", *path, "kernel")
        params = _replace(params, key, weight)
        nu_tree = _replace(nu_tree, key, nu)
    return params, with_rmsprop_nu(opt_state, nu_tree)


def dense_steps(
    old_params: Any,
    old_opt_state: Any,
    inputs: dict[Path, jax.Array],
    dz: dict[Path, jax.Array],
    lr: jax.Array,
    kernel: Kernel = DEFAULT_KERNEL,
    after: Any = None,
) -> dict[Path, tuple[jax.Array, jax.Array]]:
    """Each layer's (W, ν) after `dense_rmsprop.dense_rmsprop_step` (with ``kernel``) from its
    x and dz ({path: [B, I]}, {path: [B, O]}, e.g. `apply_probed`'s) and the params and
    optimizer state before the step; for `replace_steps`.

    ``after``: values (e.g. the backward's gradients) computed before the kernels run, through
    an optimization barrier with each W and ν: then every read of the old W in them (the
    backward's dz Wᵀ) comes first, and an in-place kernel may overwrite W without XLA copying
    it. None: no order is imposed."""
    steps = {}
    for path, x in inputs.items():
        weight = _get(old_params, ("params", *path, "kernel"))
        nu = kernel_nu(old_opt_state, path)
        if after is not None:
            weight, nu, _ = jax.lax.optimization_barrier((weight, nu, after))
        steps[path] = dense_rmsprop_step(x, dz[path], weight, nu, lr, kernel=kernel)
    return steps
