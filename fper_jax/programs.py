"""The CLI's sweep as three programs, compiled ahead of time in parallel and cached whole.

`fper_jax.loop.make_sweep_parts` splits a chunk of training into ``train_block``
(``eval_every`` steps of every run) and ``evaluate`` (the greedy episodes after it). Here the
sweep's ``init``, ``train_block`` and ``evaluate`` are lowered one after the other (tracing
holds Python's lock) and each is compiled in a thread of its own as soon as it is lowered
(XLA's compile releases it), so the three XLA compiles overlap; and each compiled program is
kept by `fper_jax.program_cache`, so the next launch loads it without tracing. `StagedRun`
runs a chunk block by block: the progress callback fires when a block's training is done,
while its evaluation runs after (or waits for its program to finish compiling). The metrics
equal `loop.make_sweep`'s ``run`` bit for bit on CPU.
"""

from __future__ import annotations

import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from fper_jax import loop, program_cache, sharding

NAMES = ("init", "train_block", "evaluate")


class SweepPrograms:
    """A sweep's compiled ``init``, ``train_block`` and ``evaluate``, ready or compiling.

    Args:
      config: the static `TrainConfig` (part of the cache key).
      mesh: the 1-D runs mesh the programs run on.
      n_runs: the padded runs count the programs are compiled for.
      build: makes the jitted `loop.SweepParts` (host-side env setup; may raise ValueError).
        Called here unless every program is in the program cache.
    """

    def __init__(self, config, mesh: Mesh, n_runs: int, build: Callable[[], loop.SweepParts]):
        devices = list(mesh.devices.flat)
        self.config, self.mesh, self.n_runs = config, mesh, n_runs
        self._keys = {n: program_cache.program_key(n, config, n_runs, devices) for n in NAMES}
        self._futures: dict[str, concurrent.futures.Future] = {}
        for name in NAMES:
            compiled = program_cache.load(self._keys[name], devices)
            if compiled is not None:
                self._futures[name] = _done(compiled)
        self.parts = None if len(self._futures) == len(NAMES) else build()
        self._lock = threading.Lock()

    def _runs_aval(self, x) -> jax.ShapeDtypeStruct:
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding.runs_sharding(self.mesh))

    def prepare(self, keys, hps) -> None:
        """Starts every missing program's compile (idempotent); ``keys, hps``: the [R] inputs
        of ``init`` (arrays or anything with shape and dtype)."""
        with self._lock:
            if len(self._futures) == len(NAMES):
                return
            pool = concurrent.futures.ThreadPoolExecutor(len(NAMES), "fper-compile")
            avals = jax.tree.map(self._runs_aval, (keys, hps))
            hps_aval = avals[1]
            if "init" not in self._futures:
                lowered = self._lower("init", *avals)
                self._futures["init"] = pool.submit(self._compile, "init", lowered)
                state_info = lowered.out_info
            else:
                state_info = self._futures["init"].result().out_info
            states = jax.tree.map(self._runs_aval, state_info)
            if "train_block" not in self._futures:
                lowered = self._lower("train_block", states, hps_aval)
                self._futures["train_block"] = pool.submit(self._compile, "train_block", lowered)
                eval_info = lowered.out_info[2]
            else:
                eval_info = self._futures["train_block"].result().out_info[2]
            if "evaluate" not in self._futures:
                eval_inputs = jax.tree.map(self._runs_aval, eval_info)
                lowered = self._lower("evaluate", eval_inputs, hps_aval)
                self._futures["evaluate"] = pool.submit(self._compile, "evaluate", lowered)
            pool.shutdown(wait=False)

    def _lower(self, name: str, *avals):
        program_cache.count_traced()
        return getattr(self.parts, name).lower(*avals)

    def _compile(self, name: str, lowered):
        compiled = lowered.compile()
        program_cache.store(self._keys[name], compiled)
        return compiled

    def program(self, name: str, block: bool = True):
        """Compiled program ``name`` (waits for its compile), or None if ``block`` is False
        and it is still compiling. `prepare` must have run."""
        future = self._futures[name]
        if not block and not future.done():
            return None
        return future.result()


def _done(value) -> concurrent.futures.Future:
    future: concurrent.futures.Future = concurrent.futures.Future()
    future.set_result(value)
    return future


class StagedInit:
    """``init(keys [R], hps [R]) -> TrainState [R]`` of `SweepPrograms` (also under
    ``jax.eval_shape``, which gets the state's shapes without running anything)."""

    def __init__(self, programs: SweepPrograms):
        self.programs = programs

    def __call__(self, keys, hps):
        self.programs.prepare(keys, hps)
        init = self.programs.program("init")
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((keys, hps))):
            return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), init.out_info)
        return init(keys, hps)


class StagedRun:
    """``run(states [R], hps [R], n_steps) -> (TrainState [R], Metrics [R, n_evals])``, as
    `loop.make_sweep`'s, one ``train_block`` and one ``evaluate`` per evaluation.

    ``on_block(steps)``, if given, is called once a block's training is done with the env
    steps of this call so far; evaluations are dispatched once their program is compiled and
    all are done when the call returns.
    """

    def __init__(self, programs: SweepPrograms):
        self.programs = programs

    def __call__(self, states, hps, n_steps: int, on_block: Callable[[int], None] | None = None):
        every = self.programs.config.eval_every
        if n_steps % every:
            raise ValueError(f"n_steps={n_steps} must be a multiple of eval_every={every}")
        train_block = self.programs.program("train_block")
        rows, eval_returns, waiting = [], [], []

        def dispatch(block: bool) -> None:
            evaluate = self.programs.program("evaluate", block=block)
            if evaluate is not None:
                eval_returns.extend(evaluate(inputs, hps) for inputs in waiting)
                waiting.clear()

        for i in range(n_steps // every):
            states, row, eval_inputs = train_block(states, hps)
            rows.append(row)
            waiting.append(eval_inputs)
            dispatch(block=False)
            if on_block is not None:
                jax.block_until_ready(row.step)
                on_block((i + 1) * every)
        dispatch(block=True)
        rows = [r._replace(eval_return=e) for r, e in zip(rows, eval_returns, strict=True)]
        metrics = jax.tree.map(lambda *xs: jnp.stack(xs, axis=1), *rows)
        return states, metrics


def staged_sweep(
    config, mesh: Mesh, n_runs: int, build: Callable[[], loop.SweepParts]
) -> tuple[StagedInit, StagedRun]:
    """``(init, run)`` of the sweep for `fper_jax.train.execute` (see `SweepPrograms`)."""
    programs = SweepPrograms(config, mesh, n_runs, build)
    return StagedInit(programs), StagedRun(programs)


def run_chunk(run: Callable, states, hps, n_steps: int, on_block: Callable[[int], None]) -> Any:
    """``run(states, hps, n_steps)``, reporting each training block through ``on_block``
    where ``run`` is a `StagedRun` (any other ``run`` reports nothing until it returns)."""
    if isinstance(run, StagedRun):
        return run(states, hps, n_steps, on_block)
    return run(states, hps, n_steps)
