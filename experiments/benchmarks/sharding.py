"""Sharded vs. plain vmap: what the sharded runs axis costs on one device, gains on several.

One CartPole Dueling-DQN + FPER sweep per row, learning from step 1, timed in chunks of the
compiled ``run``: plain ``jax.jit(jax.vmap(...))`` (``make_sweep(mesh=None)``) against the
sharded path (``make_sweep(mesh=runs_mesh(n))``, inputs placed with ``put_runs``) on 1 and on
all local devices. A script, not a test: prints a markdown table.

    python experiments/benchmarks/sharding.py --runs 64,1024
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python experiments/benchmarks/sharding.py
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
from benchtools import machine_lines, time_calls  # this folder's timing helpers

from fper_jax import loop, presets, sharding  # noqa: E402


def time_sweep(config, n_runs: int, mesh, args) -> float:
    """Aggregate env steps/s of an ``n_runs`` sweep on ``mesh`` (None: plain vmap)."""
    specs = loop.sweep_specs(["fper_lp"], [0.9], range(n_runs))
    keys, hps = loop.sweep_inputs(presets.CARTPOLE.traced, specs)
    if mesh is not None:
        n_padded = sharding.padded_size(n_runs, mesh)
        keys, hps = sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh)
    init, run = loop.make_sweep(config, mesh=mesh)
    states = init(keys, hps)
    timing = time_calls(
        lambda s: run(s, hps, args.chunk)[0], states, args.chunk * n_runs, args.seconds, 2
    )
    return timing.rate


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="8,64", help="comma list of sweep widths")
    parser.add_argument("--chunk", type=int, default=200, help="env steps per compiled call")
    parser.add_argument("--seconds", type=float, default=1.0, help="min length of a timing")
    args = parser.parse_args(argv)
    config = dataclasses.replace(
        presets.CARTPOLE.config, learning_starts=1, eval_every=args.chunk, eval_episodes=1
    )
    print("\n".join(["# Sharded vs plain vmap", "", *machine_lines(), ""]))
    print("| runs | plain vmap | sharded, 1 device | sharded, all devices | devices |")
    print("|---:|---:|---:|---:|---:|")
    n_devices = len(jax.devices())
    for n_runs in (int(r) for r in args.runs.split(",")):
        plain = time_sweep(config, n_runs, None, args)
        one = time_sweep(config, n_runs, sharding.runs_mesh(1), args)
        every = time_sweep(config, n_runs, sharding.runs_mesh(0), args) if n_devices > 1 else one
        print(
            f"| {n_runs:,} | {plain:,.0f} | {one:,.0f} | {every:,.0f} | {n_devices} |", flush=True
        )
    print("\n(aggregate env steps/s: one env step + one update per step)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
