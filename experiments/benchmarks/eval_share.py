"""The share of a continuous sweep's wall time spent in evaluation (issue 17 item 5).

The CLI's chunk is two programs (`fper_jax.loop.make_sweep_parts`): ``train_block``
(``eval_every`` training steps of every run: act, env step, replay, a DDPG update) and
``evaluate`` (``eval_episodes`` greedy episodes of up to 1000 steps, one env batch per run, a
``while_loop`` that stops once every episode has ended). Both are compiled for the preset
(``halfcheetah``, ``ant``: the Table 2 setting, eval every 5000 steps, 10 episodes) with
``learning_starts`` 1, so every timed training step updates, as all steps after the first
10k of a run do, and each is timed after a warm-up call: the share is evaluate / (train_block +
evaluate), per evaluation interval. "Both dispatched together" times an evaluation and the next
block dispatched back to back without a wait between them, as the CLI does (`fper_jax.programs`):
where the runtime runs them at once (XLA:CPU on a spare core), the evaluation is hidden.

Usage::

    python experiments/benchmarks/eval_share.py --envs halfcheetah,ant --runs 1 --repeats 2
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax

from fper_jax import loop, presets, sharding
from fper_jax.config import sweep_specs
from fper_jax.hparams import sweep_inputs

PRESETS = {"halfcheetah": presets.HALFCHEETAH, "ant": presets.ANT}


def timed(fn, *args):
    start = time.perf_counter()
    out = benchtools.block(fn(*args))
    return out, time.perf_counter() - start


def measure(env: str, runs: int, repeats: int, eval_every: int | None) -> dict:
    preset = PRESETS[env]
    config = dataclasses.replace(
        preset.config, env=env, learning_starts=1, eval_every=eval_every or preset.config.eval_every
    )
    mesh = sharding.runs_mesh()
    specs = sweep_specs(["fper"], [0.95], range(runs))
    keys, hps = sweep_inputs(preset.traced, specs)
    n_padded = sharding.padded_size(len(specs), mesh)
    keys, hps = sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh)
    parts = loop.make_sweep_parts(config, mesh=mesh)
    states, init_s = timed(parts.init, keys, hps)
    (states, _, inputs), train_first = timed(parts.train_block, states, hps)
    _, eval_first = timed(parts.evaluate, inputs, hps)
    train_s, eval_s = [], []
    for _ in range(repeats):
        (states, _, inputs), seconds = timed(parts.train_block, states, hps)
        train_s.append(seconds)
        eval_s.append(timed(parts.evaluate, inputs, hps)[1])
    overlapped_s = []
    for _ in range(repeats):  # as the CLI dispatches them: evaluation, then the next block
        start = time.perf_counter()
        returns = parts.evaluate(inputs, hps)
        states, _, inputs = parts.train_block(states, hps)
        benchtools.block((returns, states))
        overlapped_s.append(time.perf_counter() - start)
    train, evaluate = min(train_s), min(eval_s)
    return dict(
        env=env,
        runs=runs,
        eval_every=config.eval_every,
        episodes=config.eval_episodes,
        first_calls=init_s + train_first + eval_first,
        train=train,
        evaluate=evaluate,
        share=evaluate / (train + evaluate),
        overlapped=min(overlapped_s),
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="halfcheetah,ant")
    p.add_argument("--runs", default="1", help="comma list of run counts R")
    p.add_argument("--repeats", type=int, default=2, help="timed intervals; best reported")
    p.add_argument("--eval-every", type=int, default=None, help="default: the preset's")
    args = p.parse_args(argv)
    print("# Evaluation's share of a continuous sweep's wall time\n")
    for line in benchtools.machine_lines():
        print(line)
    print(f"- devices: {len(jax.devices())}; best of {args.repeats} intervals\n")
    print(
        "| env | R | eval every | episodes | training s | evaluation s | evaluation share "
        "| both dispatched together s | compile + first calls s |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for env in [x.strip() for x in args.envs.split(",") if x.strip()]:
        for runs in [int(x) for x in args.runs.split(",") if x.strip()]:
            r = measure(env, runs, args.repeats, args.eval_every)
            print(
                f"| {r['env']} | {r['runs']} | {r['eval_every']:,} | {r['episodes']} | "
                f"{r['train']:.2f} | {r['evaluate']:.2f} | {r['share']:.1%} | "
                f"{r['overlapped']:.2f} | {r['first_calls']:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
