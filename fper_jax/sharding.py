"""Sharding the flat runs axis of a sweep over devices (and hosts) with ``jax.sharding``.

Runs are independent, so the runs axis is split over a one-dimensional ``Mesh`` named
``"runs"`` and each device runs its own runs (``shard_map``), without any communication per
step. The sweep is padded to a multiple of the device count (padding repeats the last run)
and the padding is dropped from the results.

Run width: XLA compiles a batched kernel for the batch it sees, and its float rounding can
depend on that width (on XLA:CPU, e.g., the minibatch sum of a bias gradient at widths 1 vs 2,
and the sum-tree's 32-child sums at widths 1-2 vs 6), which RL amplifies into another
trajectory. With a run width W >= 1 each device's runs go through ``lax.map`` in groups of W,
each group one ``vmap`` of width W (the last group padded), so every run meets the same kernels
whatever the sweep: its result depends on its own setting and W, not on the sweep's width, its
other runs, its place in the sweep or the device count. W = 0 vmaps all of a device's runs
together (fastest on a GPU; results depend on the sweep's shape).

Multi-host: start every host with the same command and ``jax.distributed.initialize()``
(see README, "Several devices and hosts"); each process builds the same host-side inputs, feeds
only the shards its devices own, and ``gather`` brings the metrics back to every process, of
which process 0 writes the run folder.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

RUNS_AXIS = "runs"
BATCH_AXIS = "run_batch"  # the vmap over one device's runs (a group of W, or all at W = 0)

COMPILER_OPTIONS = {
    "xla_cpu_copy_insertion_use_region_analysis": True,
    "xla_gpu_copy_insertion_use_region_analysis": True,
}
"""XLA options of every sweep program (`jit_runs`, through `compiler_options`). Region analysis
lets XLA's copy insertion see that a step's reads of the old weights (the backward pass's
``delta @ W.T``) come before the optimizer writes the new ones, so the weights are updated in
place in the training loop instead of copied on every step; it changes no value (buffers
only)."""


@functools.cache
def compiler_options() -> dict[str, bool]:
    """The `COMPILER_OPTIONS` this jaxlib's XLA knows (an older one may lack one, and would
    refuse a program that names it), found by compiling an identity with each."""
    known = {}
    for name, value in COMPILER_OPTIONS.items():
        try:
            jax.jit(lambda x: x, compiler_options={name: value}).lower(0.0).compile()
        except jax.errors.JaxRuntimeError:  # "No such compile option"
            continue
        known[name] = value
    return known


def runs_mesh(devices: int | None = None) -> Mesh:
    """A 1-D mesh over the first ``devices`` of ``jax.devices()`` (all of them when None or 0).

    On several hosts ``jax.devices()`` lists every host's devices; use all of them there.
    """
    available = jax.devices()
    if devices is None or devices == 0:
        devices = len(available)
    if not 1 <= devices <= len(available):
        raise ValueError(f"devices must be in [1, {len(available)}] (0 = all), got {devices}")
    return Mesh(np.asarray(available[:devices]), (RUNS_AXIS,))


def runs_sharding(mesh: Mesh) -> NamedSharding:
    """Splits the leading (runs) axis of every leaf over the mesh."""
    return NamedSharding(mesh, PartitionSpec(RUNS_AXIS))


def padded_size(n_runs: int, mesh: Mesh) -> int:
    """The smallest multiple of the mesh size that holds ``n_runs``."""
    n_devices = mesh.devices.size
    return math.ceil(n_runs / n_devices) * n_devices


def pad_runs(tree: Any, n_padded: int) -> Any:
    """Pads the leading axis of every (host) leaf to ``n_padded`` by repeating its last entry."""

    def pad(x):
        x = np.asarray(x)
        extra = n_padded - x.shape[0]
        return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)]) if extra else x

    return jax.tree.map(pad, tree)


def put_runs(tree: Any, mesh: Mesh) -> Any:
    """Places a host pytree (leading runs axis, padded) as global arrays sharded over runs.

    Every process passes the same full tree; each supplies only its own devices' shards, so
    this works on one host and on several.
    """
    sharding = runs_sharding(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, tree)


def gather(tree: Any, n_runs: int) -> Any:
    """The first ``n_runs`` runs of a sharded pytree as host numpy arrays, on every process."""
    if jax.process_count() > 1:
        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(lambda x: np.asarray(x)[:n_runs], jax.device_get(tree))


def resolve_run_width(run_width: int | None, host_stepped: bool = False) -> int:
    """The run width W to use: ``run_width``, or when None 1 on CPU and 0 elsewhere (and 0 for
    a host-stepped env, whose host pool steps the whole batch in one callback)."""
    if run_width is None:
        return 0 if host_stepped or jax.default_backend() != "cpu" else 1
    if isinstance(run_width, bool) or not isinstance(run_width, int) or run_width < 0:
        raise ValueError(f"run_width must be an int >= 0 or None, got {run_width!r}")
    if host_stepped and run_width:
        raise ValueError(
            f"run_width={run_width} needs a JAX env; a bridged gym env steps its host pool "
            "in one batch (run_width=0)"
        )
    return run_width


def map_runs(f: Callable, width: int, *args: Any, axis_name: str | None = None) -> Any:
    """``f`` (one run, unbatched) over the leading runs axis [R] of ``args`` at run width W.

    W = 0: one ``vmap`` over all R runs. W >= 1: ``lax.map`` over ceil(R / W) groups, each a
    ``vmap`` of width W (W = 1: ``f`` itself, unbatched); the last group is padded by repeating
    the last run and the padding dropped. ``axis_name`` names the ``vmap`` (W != 1), so that
    ``f`` may use collectives over the runs of its batch. Returns f's outputs stacked over [R].
    """
    if width == 0:
        return jax.vmap(f, axis_name=axis_name)(*args)
    if width == 1:
        return jax.lax.map(lambda a: f(*a), args)
    n_runs = jax.tree.leaves(args)[0].shape[0]
    n_groups = math.ceil(n_runs / width)
    extra = n_groups * width - n_runs

    def group(x):
        if extra:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])
        return x.reshape(n_groups, width, *x.shape[1:])

    out = jax.lax.map(lambda a: jax.vmap(f, axis_name=axis_name)(*a), jax.tree.map(group, args))
    return jax.tree.map(lambda x: x.reshape(n_groups * width, *x.shape[2:])[:n_runs], out)


def jit_runs(
    f: Callable, width: int, mesh: Mesh | None, static_argnums=(), donate_argnums=()
) -> Callable:
    """``jax.jit`` of ``f(*runs_args, *static)``, whose runs arguments and outputs all carry a
    leading runs axis, at run width W.

    On a mesh of several devices ``f`` sees one device's runs (``jax.shard_map`` over
    ``mesh``): at W >= 1 the groups of W are formed on each device; at W = 0 ``f``'s own
    ``vmap`` spans that device's runs only, so a collective over its axis (e.g.
    `agents.base.computed_where_any`) stays on the device, a width rule (e.g.
    `agents.dueling_dqn.FUSED_UPDATE_MIN_RUNS`) sees the runs per device, and a custom call
    (a Pallas kernel) is not gathered onto every device by XLA's partitioner, which cannot
    split it. Without a mesh, or at W = 0 on one device, ``f`` is jitted as given (with the
    runs sharded over a one-device ``mesh`` by ``jit``'s shardings).
    """
    if mesh is None or (width == 0 and mesh.size == 1):
        shardings = {}
        if mesh is not None:
            runs = runs_sharding(mesh)
            shardings = dict(in_shardings=runs, out_shardings=runs)
        return jax.jit(
            f,
            static_argnums=static_argnums,
            donate_argnums=donate_argnums,
            compiler_options=compiler_options(),
            **shardings,
        )

    static = {static_argnums} if isinstance(static_argnums, int) else set(static_argnums)

    def sharded(*args):
        dynamic = [a for i, a in enumerate(args) if i not in static]

        def local(*dyn):
            it = iter(dyn)
            return f(*(a if i in static else next(it) for i, a in enumerate(args)))

        spec = PartitionSpec(RUNS_AXIS)
        return jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(
            *dynamic
        )

    return jax.jit(
        sharded,
        static_argnums=static_argnums,
        donate_argnums=donate_argnums,
        compiler_options=compiler_options(),
    )


def width_note(run_width: int, n_runs: int, n_devices: int) -> str | None:
    """A one-line note when a run of this sweep would not be reproduced by the same run alone:
    run width 0 with more than one run per device. None otherwise."""
    per_device = math.ceil(n_runs / n_devices)
    if run_width != 0 or per_device == 1:
        return None
    return (
        f"note: run_width=0 vmaps {per_device} runs per device together, so a run's floats "
        "depend on this sweep's shape (seed=k seeds=1 need not reproduce run k; run_width=1 "
        "would)"
    )
