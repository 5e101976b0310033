"""Where a sweep's start-up time goes: tracing + lowering vs XLA compile, per compiled program.

For a CLI command (same ``key=value`` arguments as ``python -m fper_jax.train``) this builds the
sweep exactly as the CLI does and times, for each program the CLI compiles (``init`` and one
training chunk, which holds the training steps and the evaluation), ``jax.jit(...).lower`` and
``.compile()`` separately, counts the optimized HLO's instructions, then runs the first chunk.
Pass ``--no-cache`` to keep JAX's persistent compilation cache out of the measurement.

Usage::

    python experiments/benchmarks/compile_time.py env=halfcheetah total_steps=2000 seeds=1 \
        eval_every=1000 variant=fper
"""

from __future__ import annotations

import argparse
import json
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
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    from fper_jax import compile_cache

    if args.no_cache:
        compile_cache.disable()
    import jax

    from fper_jax import loop, sharding
    from fper_jax.cli_config import resolve
    from fper_jax.train import build_sweep

    overrides = [*args.overrides, "out=/tmp/fper_jax-compile-time-unused"]
    plan = resolve(overrides)
    t_import = time.perf_counter() - t0
    start = time.perf_counter()
    init, run = build_sweep(plan)
    t_build = time.perf_counter() - start
    keys, hps = loop.sweep_inputs(plan.traced, plan.specs)
    mesh = sharding.runs_mesh(1 if plan.bridged else int(plan.settings.get("devices", 0)))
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

    init_c = timed("init", init, keys, hps)
    start = time.perf_counter()
    states = jax.block_until_ready(init_c(keys, hps))
    t_init_run = time.perf_counter() - start
    run_c = timed(
        f"train chunk ({plan.chunk_steps} steps + eval)", run, states, hps, plan.chunk_steps
    )
    start = time.perf_counter()
    jax.block_until_ready(run_c(states, hps))
    t_chunk = time.perf_counter() - start

    print(f"command: {' '.join(args.overrides)}")
    print(
        f"jax {jax.__version__}, {jax.devices()[0].device_kind}, python "
        f"{platform.python_version()}, cache {'off' if args.no_cache else 'on'}"
    )
    print(f"imports + resolve: {t_import:.1f} s; make_sweep (host setup): {t_build:.1f} s")
    print("| program | trace + lower s | XLA compile s | optimized HLO instructions |")
    print("|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['program']} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | {r['hlo_ops']:,} |")
    print(f"init run: {t_init_run:.2f} s; first chunk run: {t_chunk:.1f} s")
    total = t_import + t_build + sum(r["lower_s"] + r["compile_s"] for r in rows)
    print(f"launch to first chunk started: {total + t_init_run:.1f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                dict(
                    rows=rows,
                    import_s=t_import,
                    build_s=t_build,
                    init_run_s=t_init_run,
                    chunk_s=t_chunk,
                ),
                f,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
