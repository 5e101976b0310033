"""Sharding the flat runs axis of a sweep over devices (and hosts) with ``jax.sharding``.

Runs are independent, so the runs axis is split over a one-dimensional ``Mesh`` named
``"runs"`` and XLA partitions the vmapped program without any communication per step. The
sweep is padded to a multiple of the device count (padding repeats the last run) and the
padding is dropped from the results.

Multi-host: start every host with the same command and ``jax.distributed.initialize()``
(see README, "Several devices and hosts"); each process builds the same host-side inputs, feeds
only the shards its devices own, and ``gather`` brings the metrics back to every process, of
which process 0 writes the run folder.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

RUNS_AXIS = "runs"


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
