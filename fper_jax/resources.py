"""Will a sweep fit? Its memory, estimated from shapes before anything compiles.

The sweep's state (`fper_jax.loop.TrainState`, all runs: replay buffers, networks, optimizer
states, env states) stays on the device for the whole run; a training step adds gradients and
optimizer temporaries about the size of the networks, and an evaluation keeps
``eval_episodes`` env states per run. The limit: the device's own memory on an accelerator,
a share of the host's physical memory on a CPU.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

CPU_SHARE = 0.8  # of physical memory a CPU sweep may plan to use


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Bytes a sweep needs, by part; ``total`` is what is compared with the limit."""

    state: int  # the TrainState of every run
    learn: int  # gradients + optimizer temporaries of one update (2x the agent state)
    evaluation: int  # eval_episodes env states, observations and activations per run

    @property
    def total(self) -> int:
        return self.state + self.learn + self.evaluation


def _bytes(tree: Any) -> int:
    import jax

    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def estimate(state_shapes: Any, eval_episodes: int, hidden: tuple[int, ...]) -> Estimate:
    """From ``jax.eval_shape(init, keys, hps)`` ([R]-leading TrainState shapes) and the
    networks' widths (an evaluation's forward pass holds float32 activations for
    ``eval_episodes`` × R observations; twice that for its temporaries)."""
    n_runs = len(state_shapes.step) if np.ndim(state_shapes.step) else 1
    env_part = _bytes(state_shapes.env_state) + _bytes(state_shapes.obs)
    activations = 2 * 4 * sum(hidden) * n_runs
    return Estimate(
        state=_bytes(state_shapes),
        learn=2 * _bytes(state_shapes.agent),
        evaluation=eval_episodes * (env_part + activations),
    )


def memory_limit() -> tuple[int, str]:
    """(bytes, what they are) the sweep may use on the default backend's first device."""
    import jax

    device = jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"{device.device_kind} memory"
    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return int(CPU_SHARE * physical), f"{CPU_SHARE:.0%} of this host's memory"


def human(n_bytes: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n_bytes < 1000 or unit == "TB":
            return f"{n_bytes:.0f} {unit}" if unit == "B" else f"{n_bytes:.1f} {unit}"
        n_bytes /= 1000
    raise AssertionError


def check(found: Estimate, limit: int, what: str, n_devices: int = 1) -> str | None:
    """The one-line refusal when ``found`` (split over ``n_devices``) exceeds ``limit``."""
    per_device = found.total / max(n_devices, 1)
    if per_device <= limit:
        return None
    return (
        f"the sweep needs about {human(per_device)} per device (state {human(found.state)}, "
        f"updates {human(found.learn)}, evaluation {human(found.evaluation)}, over "
        f"{n_devices} device(s)) but has {human(limit)} ({what}); use fewer seeds, a smaller "
        "capacity, hidden or eval_episodes, or more devices"
    )
