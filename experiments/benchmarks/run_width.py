"""Run width W (``TrainConfig.run_width``): its cost, and whether run k is the same in any sweep.

One CartPole Dueling-DQN + FPER sweep of R runs (seeds 0 .. R-1) per (W, R), learning from
step 1: ``init``, then two compiled calls of ``--steps`` env steps (the first one compiles);
later calls are timed (best of 3 timings of >= ``--seconds``). Run k's metric rows and final
agent state after the two calls are hashed, and for each W the script reports whether run k's
hash is the same in every sweep that holds it (W = 0 is the one-batch baseline, which is not
expected to be). A script, not a test: writes ``run_width.json`` and ``run_width.md`` to
``--out`` and prints the markdown.

    python experiments/benchmarks/run_width.py --runs 1,6 --run-widths 0,1 --out /tmp/rw
    python experiments/benchmarks/run_width.py --runs 1,6,64 --run-widths 0,1,6,64 --out $OUT
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import time

import jax
import numpy as np
from benchtools import block, machine_lines, time_calls  # this folder's timing helpers

from fper_jax import loop, presets, sharding  # noqa: E402


def run_hashes(metrics, agent, n_runs: int) -> list[str]:
    """sha256 of each run's metric rows and final agent state (every leaf's bytes)."""
    hashes = []
    for i in range(n_runs):
        digest = hashlib.sha256()
        for leaf in (*metrics, *jax.tree.leaves(agent)):
            digest.update(np.ascontiguousarray(np.asarray(leaf)[i]).tobytes())
        hashes.append(digest.hexdigest()[:16])
    return hashes


def measure(config, n_runs: int, steps: int, devices: int, seconds: float) -> dict:
    """First call (compile) seconds, best steps/s of later calls, and run hashes."""
    mesh = sharding.runs_mesh(devices)
    specs = loop.sweep_specs(["fper_lp"], [0.9], range(n_runs))
    keys, hps = loop.sweep_inputs(presets.CARTPOLE.traced, specs)
    n_padded = sharding.padded_size(n_runs, mesh)
    keys, hps = sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh)
    init, run = loop.make_sweep(config, mesh=mesh)
    start = time.perf_counter()
    states, first = block(run(block(init(keys, hps)), hps, steps))
    first_s = time.perf_counter() - start
    states, second = block(run(states, hps, steps))
    first, second = sharding.gather((first, second), n_runs)
    metrics = [np.concatenate([a, b], axis=1) for a, b in zip(first, second, strict=True)]
    hashes = run_hashes(metrics, sharding.gather(states.agent, n_runs), n_runs)
    timing = time_calls(lambda s: run(s, hps, steps)[0], states, steps * n_runs, seconds, 3)
    return {
        "first_call_s": round(first_s, 2),
        "steps_per_s": round(timing.rate, 1),
        "hashes": hashes,
        "final_eval": [float(x) for x in np.asarray(metrics[1])[:, -1]],
    }


def identical_runs(rows: dict[int, dict]) -> tuple[int, int]:
    """(runs k that have the same hash in every sweep holding them, runs compared)."""
    same, compared = 0, 0
    for k in range(max(rows)):
        holders = [r["hashes"][k] for n, r in rows.items() if n > k]
        if len(holders) > 1:
            compared += 1
            same += len(set(holders)) == 1
    return same, compared


def report(results: dict, runs: list[int], args) -> str:
    """The markdown table: steps/s per (W, R) and how many runs k agree across sweeps."""
    lines = ["# Run width: speed and run k across sweeps", "", *results["machine"], ""]
    lines.append(f"`--steps {args.steps} --hidden {args.hidden} --devices {args.devices}`; ")
    lines.append("best aggregate env steps/s (first call: compile + run, s)")
    lines += ["", "| W | " + " | ".join(f"R={n}" for n in runs) + " | run k same in all |"]
    lines.append("|---:|" + "---:|" * len(runs) + "---:|")
    for width, rows in results["widths"].items():
        same, compared = identical_runs(rows)
        cells = [f"{r['steps_per_s']:,.0f} ({r['first_call_s']:.0f} s)" for r in rows.values()]
        lines.append(f"| {width} | " + " | ".join(cells) + f" | {same}/{compared} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="1,6", help="comma list of sweep sizes R")
    parser.add_argument("--run-widths", default="0,1", help="comma list of run widths W")
    parser.add_argument("--steps", type=int, default=500, help="env steps per compiled call")
    parser.add_argument("--seconds", type=float, default=2.0, help="min length of a timing")
    parser.add_argument("--devices", type=int, default=1, help="devices (0: all)")
    parser.add_argument("--hidden", default="512,128", help="layer widths")
    parser.add_argument("--out", default=None, help="folder for run_width.json / .md")
    args = parser.parse_args(argv)
    config = dataclasses.replace(
        presets.CARTPOLE.config,
        hidden=tuple(int(h) for h in args.hidden.split(",")),
        learning_starts=1,
        eval_every=args.steps,
        total_steps=2 * args.steps,
        eval_episodes=1,
    )
    runs = [int(r) for r in args.runs.split(",")]
    widths = [int(w) for w in args.run_widths.split(",")]
    results: dict = {"machine": machine_lines(), "devices": args.devices, "widths": {}}
    out = pathlib.Path(args.out) if args.out else None
    for width in widths:
        rows = {}
        for n_runs in runs:
            rows[n_runs] = measure(
                dataclasses.replace(config, run_width=width),
                n_runs,
                args.steps,
                args.devices,
                args.seconds,
            )
            print(f"W={width} R={n_runs}: {rows[n_runs]['steps_per_s']:,.0f} steps/s", flush=True)
        results["widths"][width] = rows
        if out is not None:  # after every width, so a run cut short keeps what it measured
            out.mkdir(parents=True, exist_ok=True)
            (out / "run_width.json").write_text(json.dumps(results, indent=1))
            (out / "run_width.md").write_text(report(results, runs, args) + "\n")
    print(report(results, runs, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
