"""The CLI's sweep as separate programs, compiled ahead of time in the background, cached.

`fper_jax.loop.make_sweep_parts` splits a chunk of training into a training block
(``eval_every`` steps of every run and its metrics row) and ``evaluate`` (the greedy episodes
after it). At run width 1 (the CPU default) the block is itself split into ``train_steps`` (a
tenth of it, `progress_steps`) and ``finish_block`` (the row), so that progress shows every
tenth of a block; at other widths the row's reductions would then see their inputs in another
layout (one ulp off in the mean loss), so the block stays one program, ``train_block``. The
sweep's ``init`` and the others are lowered one after the other (tracing holds Python's lock)
and compiled in background threads (XLA's compile releases the lock; one thread, in order, on
a CPU backend, `compile_threads`), so the compiles overlap the lowering of the later programs
and the running of the earlier ones;
each compiled program is kept by `fper_jax.program_cache`, so the next launch loads it
without tracing. `StagedRun` calls the progress callback after every training call, while a
block's evaluation runs after it (or waits for its program to finish compiling). The metrics
equal `loop.make_sweep`'s ``run`` bit for bit on CPU.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from fper_jax import loop, program_cache, sharding

SPLIT_BLOCK = ("init", "train_steps", "finish_block", "evaluate")  # run width 1
WHOLE_BLOCK = ("init", "train_block", "evaluate")  # other run widths


def progress_steps(eval_every: int) -> int:
    """Env steps per ``train_steps`` call (one progress update) at run width 1: a tenth of
    ``eval_every`` where that divides it evenly and is at least 10 steps, else
    ``eval_every``."""
    return eval_every // 10 if eval_every % 10 == 0 and eval_every >= 100 else eval_every


def conform(compiled, *args):
    """``args`` placed as ``compiled`` expects them (e.g. a zero-size leaf that came out
    replicated from the previous program, where the next one was compiled for it sharded)."""
    expected = compiled.input_shardings[0]
    return jax.tree.map(
        lambda x, want: x if want is None or x.sharding == want else jax.device_put(x, want),
        args,
        expected,
    )


def compile_threads(platform: str, n_programs: int, cpus: int | None = None) -> int:
    """Threads that compile a sweep's programs: one on a CPU backend (in order, overlapping
    the lowering and running of the others: XLA:CPU's compile uses several threads of its own,
    and on a 2-core CPU programs compiled at once only contend), else one per program where
    the host has two cores for each (``cpus``: this process's usable cores by default), so an
    accelerator's programs compile side by side (RESULTS.md has both measurements)."""
    if platform == "cpu":
        return 1
    if cpus is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        cpus = cpus or 1
    return max(1, min(n_programs, cpus // 2))


class SweepPrograms:
    """A sweep's compiled ``init``, ``train_steps``, ``finish_block`` and ``evaluate``, ready
    or compiling.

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
        width = sharding.resolve_run_width(config.run_width)
        self.names = SPLIT_BLOCK if width == 1 else WHOLE_BLOCK
        keys = {n: program_cache.program_key(n, config, n_runs, devices) for n in self.names}
        self._keys = keys
        self._futures: dict[str, concurrent.futures.Future] = {}
        for name in self.names:
            compiled = program_cache.load(keys[name], devices)
            if compiled is not None:
                self._futures[name] = _done(compiled)
        self.parts = None if len(self._futures) == len(self.names) else build()
        self._lock = threading.Lock()

    def _runs_aval(self, x) -> jax.ShapeDtypeStruct:
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding.runs_sharding(self.mesh))

    def prepare(self, keys, hps) -> None:
        """Starts every missing program's compile (idempotent); ``keys, hps``: the [R] inputs
        of ``init`` (arrays or anything with shape and dtype)."""
        with self._lock:
            if len(self._futures) == len(self.names):
                return
            threads = compile_threads(self.mesh.devices.flat[0].platform, len(self.names))
            pool = concurrent.futures.ThreadPoolExecutor(threads, "fper-compile")
            avals = jax.tree.map(self._runs_aval, (keys, hps))
            hps_aval = avals[1]
            if "init" not in self._futures:
                lowered = self._lower("init", *avals)
                self._futures["init"] = pool.submit(self._compile, "init", lowered)
                state_info = lowered.out_info
            else:
                state_info = self._futures["init"].result().out_info
            states = jax.tree.map(self._runs_aval, state_info)
            if "train_block" in self.names:
                eval_info = self._start(pool, "train_block", 2, states, hps_aval)
            else:
                eval_info = self._start_split(pool, states, hps_aval)
            if "evaluate" not in self._futures:
                eval_inputs = jax.tree.map(self._runs_aval, eval_info)
                lowered = self._lower("evaluate", eval_inputs, hps_aval)
                self._futures["evaluate"] = pool.submit(self._compile, "evaluate", lowered)
            pool.shutdown(wait=False)

    def _start(self, pool, name: str, output: int, *avals):
        """Starts program ``name``'s compile unless loaded; returns its output ``output``'s
        shapes."""
        if name in self._futures:
            return self._futures[name].result().out_info[output]
        lowered = self._lower(name, *avals)
        self._futures[name] = pool.submit(self._compile, name, lowered)
        return lowered.out_info[output]

    def _start_split(self, pool, states, hps_aval):
        """`_start` of ``train_steps`` and ``finish_block``; returns the `EvalInputs` shapes."""
        n_steps = progress_steps(self.config.eval_every)
        piece_info = self._start(pool, "train_steps", 1, states, hps_aval, n_steps)
        n_pieces = self.config.eval_every // n_steps
        pieces = (jax.tree.map(self._runs_aval, piece_info),) * n_pieces
        return self._start(pool, "finish_block", 2, states, hps_aval, pieces)

    def _lower(self, name: str, *avals):
        program_cache.count_traced()
        return getattr(self.parts, name).lower(*avals)

    def _compile(self, name: str, lowered):
        compiled, fresh = program_cache.compile_program(lowered)
        if fresh:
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
        return init(*conform(init, keys, hps))


class StagedRun:
    """``run(states [R], hps [R], n_steps) -> (TrainState [R], Metrics [R, n_evals])``, as
    `loop.make_sweep`'s: per evaluation, one ``train_block`` (or `progress_steps`
    ``train_steps`` calls and one ``finish_block``) and one ``evaluate``.

    ``on_steps(steps)``, if given, is called after each training call has run, with the env
    steps of this call so far; evaluations are dispatched once their program is compiled and
    all are done when the call returns.
    """

    def __init__(self, programs: SweepPrograms):
        self.programs = programs

    def __call__(self, states, hps, n_steps: int, on_steps: Callable[[int], None] | None = None):
        every = self.programs.config.eval_every
        if n_steps % every:
            raise ValueError(f"n_steps={n_steps} must be a multiple of eval_every={every}")
        rows, eval_returns, waiting = [], [], []

        def dispatch(block: bool) -> None:
            evaluate = self.programs.program("evaluate", block=block)
            if evaluate is not None:
                eval_returns.extend(evaluate(*conform(evaluate, x, hps)) for x in waiting)
                waiting.clear()

        def moved(steps: int) -> None:
            if on_steps is not None:
                jax.block_until_ready(states.step)
                on_steps(steps)

        for i in range(n_steps // every):
            if "train_block" in self.programs.names:
                train_block = self.programs.program("train_block")
                states, row, eval_inputs = train_block(*conform(train_block, states, hps))
                moved((i + 1) * every)
            else:
                train_steps = self.programs.program("train_steps")
                piece = progress_steps(every)
                pieces = []
                for j in range(every // piece):
                    states, outputs = train_steps(*conform(train_steps, states, hps))
                    pieces.append(outputs)
                    moved(i * every + (j + 1) * piece)
                finish_block = self.programs.program("finish_block")
                states, row, eval_inputs = finish_block(
                    *conform(finish_block, states, hps, tuple(pieces))
                )
            rows.append(row)
            waiting.append(eval_inputs)
            dispatch(block=False)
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


def run_chunk(run: Callable, states, hps, n_steps: int, on_steps: Callable[[int], None]) -> Any:
    """``run(states, hps, n_steps)``, reporting its progress through ``on_steps`` where
    ``run`` is a `StagedRun` (any other ``run`` reports nothing until it returns)."""
    if isinstance(run, StagedRun):
        return run(states, hps, n_steps, on_steps)
    return run(states, hps, n_steps)
