"""Where a sweep's start-up time goes: tracing + lowering vs XLA compile, per compiled program.

For a CLI command (same ``key=value`` arguments as ``python -m fper_jax.train``) this builds the
sweep's programs as the CLI does (`fper_jax.loop.make_sweep_parts`) and times, for each program
the CLI compiles (``init``; ``train_steps``: a tenth of ``eval_every`` training steps;
``finish_block``: the metrics row of ``eval_every`` steps; ``evaluate``: the greedy evaluation),
``jax.jit(...).lower`` and ``.compile()`` separately, one after the other, and counts the
optimized HLO's instructions; then the four compiled again at once in threads as the CLI does
(`fper_jax.programs`: lowered in turn, each compiled in a thread of its own), with the
persistent cache off. ``--fused`` also times the one-program chunk
(``make_sweep``'s ``run``: training blocks and evaluations in one ``lax.scan``) the CLI
compiled before. Pass ``--no-cache`` to keep JAX's persistent compilation cache out of the
sequential measurement.

Usage::

    python experiments/benchmarks/compile_time.py --no-cache env=halfcheetah total_steps=2000 \
        seeds=1 eval_every=1000 variant=fper
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import platform
import sys
import time


def _count_instructions(hlo_text: str) -> int:
    return sum(1 for line in hlo_text.splitlines() if " = " in line and "ENTRY" not in line)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="CLI key=value arguments")
    parser.add_argument("--no-cache", action="store_true", help="disable the persistent cache")
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--fused", action="store_true", help="also time the one-program chunk")
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    from fper_jax import compile_cache

    if args.no_cache:
        compile_cache.disable()
    import jax

    from fper_jax import loop, programs, sharding
    from fper_jax.cli_config import resolve

    overrides = [*args.overrides, "out=/tmp/fper_jax-compile-time-unused"]
    plan = resolve(overrides)
    t_import = time.perf_counter() - t0
    mesh = sharding.runs_mesh(1 if plan.bridged else int(plan.settings.get("devices", 0)))
    start = time.perf_counter()
    parts = loop.make_sweep_parts(plan.config, mesh=mesh)
    t_build = time.perf_counter() - start
    keys, hps = loop.sweep_inputs(plan.traced, plan.specs)
    n_padded = sharding.padded_size(len(plan.specs), mesh)
    keys, hps = sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh)

    rows = []

    def timed(name, jitted, *call_args):
        start = time.perf_counter()
        lowered = jitted.lower(*call_args)
        t_lower = time.perf_counter() - start
        start = time.perf_counter()
        compiled = lowered.compile()
        t_compile = time.perf_counter() - start
        n_ops = _count_instructions(compiled.as_text())
        rows.append(dict(program=name, lower_s=t_lower, compile_s=t_compile, hlo_ops=n_ops))
        return compiled

    init_c = timed("init", parts.init, keys, hps)
    start = time.perf_counter()
    states = jax.block_until_ready(init_c(keys, hps))
    t_init_run = time.perf_counter() - start
    every = plan.config.eval_every
    piece = programs.progress_steps(every)
    state_avals = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), states
    )
    steps_c = timed(f"train_steps ({piece} steps)", parts.train_steps, states, hps, piece)
    start = time.perf_counter()
    pieces = []
    for _ in range(every // piece):
        states, outputs = steps_c(states, hps)
        pieces.append(outputs)
    jax.block_until_ready(states)
    t_block = time.perf_counter() - start
    pieces = tuple(pieces)
    piece_avals = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), pieces
    )
    finish_c = timed("finish_block", parts.finish_block, states, hps, pieces)
    after, row, eval_inputs = jax.block_until_ready(finish_c(states, hps, pieces))
    eval_c = timed("evaluate", parts.evaluate, eval_inputs, hps)
    start = time.perf_counter()
    jax.block_until_ready(eval_c(eval_inputs, hps))
    t_eval = time.perf_counter() - start
    if args.fused:
        timed(
            f"fused chunk ({plan.chunk_steps} steps + evals)",
            parts.run,
            after,
            hps,
            plan.chunk_steps,
        )

    compile_cache.disable()  # the parallel compile must not read what was just compiled
    parts = loop.make_sweep_parts(plan.config, mesh=mesh)  # fresh jit objects, nothing cached
    start = time.perf_counter()
    lowered = [parts.init.lower(keys, hps)]
    lowered.append(parts.train_steps.lower(state_avals, hps, piece))
    lowered.append(parts.finish_block.lower(state_avals, hps, piece_avals))
    lowered.append(parts.evaluate.lower(eval_inputs, hps))
    t_lower_all = time.perf_counter() - start
    start = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(len(lowered)) as pool:
        list(pool.map(lambda low: low.compile(), lowered))
    t_parallel = time.perf_counter() - start

    print(f"command: {' '.join(args.overrides)}")
    print(
        f"jax {jax.__version__}, {jax.devices()[0].device_kind}, python "
        f"{platform.python_version()}, cache {'off' if args.no_cache else 'on'}, "
        f"load {os.getloadavg()[0]:.1f}"
    )
    print(f"imports + resolve: {t_import:.1f} s; make_sweep_parts (host setup): {t_build:.1f} s")
    print("| program | trace + lower s | XLA compile s | optimized HLO instructions |")
    print("|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['program']} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | {r['hlo_ops']:,} |")
    print(
        f"runs: init {t_init_run:.2f} s, {every} training steps {t_block:.1f} s, "
        f"evaluate {t_eval:.1f} s"
    )
    sequential = sum(r["compile_s"] for r in rows[:4])
    print(
        f"the four XLA compiles: {sequential:.1f} s one after the other, {t_parallel:.1f} s "
        f"in four threads (after {t_lower_all:.1f} s lowering them again)"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                dict(
                    rows=rows,
                    import_s=t_import,
                    build_s=t_build,
                    init_run_s=t_init_run,
                    block_s=t_block,
                    eval_s=t_eval,
                    parallel_compile_s=t_parallel,
                ),
                f,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
