"""Timing helpers shared by the benchmark scripts in this folder.

``replay.py`` keeps its own equivalents (``_block``, ``time_calls``, ``header``); these differ
in two ways that matter for slow programs (an MJX env step costs ~11 ms on an H100): the first
timed call doubles as the calibration, so no call is run only to pick ``k``, and the time of
the compile-plus-first call is returned, so a script can report it.
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax


def block(tree: Any) -> Any:
    """``block_until_ready`` on every array leaf of ``tree``; returns ``tree``."""
    for leaf in jax.tree.leaves(tree):
        if hasattr(leaf, "block_until_ready"):
            leaf.block_until_ready()
    return tree


class Timing(NamedTuple):
    rate: float  # best steps/s over the timings
    seconds_per_call: float  # best seconds per call
    first_call_s: float  # compile + first call
    calls: int  # calls per timing
    carry: Any  # the carry after the last call


def time_calls(
    run: Callable[[Any], Any],
    carry: Any,
    steps_per_call: int,
    seconds: float,
    repeats: int,
) -> Timing:
    """Best steps/s of ``k`` back-to-back ``carry = run(carry)`` calls, ended by a block.

    The first call (compile + run) is not timed. The next single call is the first timing; if
    it lasted >= ``seconds`` every timing is one call, else ``k = ceil(seconds / t)`` calls.
    ``repeats`` timings in all (the first included); the best is reported.
    """
    start = time.perf_counter()
    carry = block(run(carry))
    first_call_s = time.perf_counter() - start

    start = time.perf_counter()
    carry = block(run(carry))
    single = max(time.perf_counter() - start, 1e-9)
    if single >= seconds:
        calls, timings = 1, [single]
    else:
        calls, timings = max(1, math.ceil(seconds / single)), []
    while len(timings) < max(1, repeats):
        start = time.perf_counter()
        for _ in range(calls):
            carry = run(carry)
        block(carry)
        timings.append(time.perf_counter() - start)
    best = min(timings)
    return Timing(calls * steps_per_call / best, best / calls, first_call_s, calls, carry)


def time_python_steps(
    step: Callable[[int], None], seconds: float, repeats: int, calibrate: int = 100
) -> float:
    """Best steps/s of a Python loop ``for i in range(n): step(i)`` (after ``calibrate`` warm-up
    steps and ``calibrate`` calibration steps); ``n`` is chosen so a timing lasts >= ``seconds``.
    """
    for i in range(calibrate):
        step(i)
    start = time.perf_counter()
    for i in range(calibrate):
        step(i)
    per_step = max((time.perf_counter() - start) / calibrate, 1e-9)
    n = max(calibrate, math.ceil(seconds / per_step))
    best = math.inf
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        for i in range(n):
            step(i)
        best = min(best, time.perf_counter() - start)
    return n / best


def machine_lines() -> list[str]:
    """Markdown bullet lines: date, device, versions, host, command line."""
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", str(dev))
    try:
        import jaxlib

        jaxlib_version = jaxlib.__version__
    except (ImportError, AttributeError):
        jaxlib_version = "?"
    return [
        f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"- device: {jax.default_backend()} / {kind} (x{jax.device_count()}); host "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        f"- jax {jax.__version__}, jaxlib {jaxlib_version}, python {platform.python_version()}",
        f"- command: {' '.join(sys.argv)}",
    ]


def null_env(spec: Any) -> Any:
    """An `fper_jax.envs.Env` of ``spec`` whose every step ends the episode, so an evaluation
    costs one act (the benchmarks time training, not evaluation)."""
    import jax.numpy as jnp

    from fper_jax.envs.base import Env, TimeStep

    def reset(key):
        del key
        return jnp.zeros((), jnp.int32), jnp.zeros(spec.obs_shape, jnp.float32)

    def step(state, action, key):
        del action, key
        obs = jnp.zeros(spec.obs_shape, jnp.float32)
        done = jnp.ones((), bool)
        return state, TimeStep(obs, jnp.zeros(()), done, jnp.zeros((), bool), obs)

    return Env(spec=spec, reset=reset, step=step)
