"""What the freshness diagnostics cost the CartPole train step (issue 18 item 1: under 5%).

Two sweeps of the throughput benchmark's CartPole setting (`roofline.cartpole_config`:
Dueling DQN (512, 128), B 32, N 1e4, ``fper_lp`` mu .9, learning from step 1, a null
evaluation env, run width 0) are compiled in one process: the library's, and one whose
diagnostics are constants (`replay.sampled_freshness` per step and `replay.freshness` per
evaluation row patched out while it is traced). The insertion stamp each add writes (one
int32 per step) is in both: without it there is no age to measure. The two are timed in
alternation, ``--repeats`` rounds of each, so that both see the same load; the best and the
median of each are reported, with the cost as the best and median ratio.

Usage::

    python experiments/benchmarks/diagnostics_cost.py --runs 1,64 --chunk 500
"""

from __future__ import annotations

import argparse
import statistics
import time

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import roofline

from fper_jax import envs, loop, replay
from fper_jax.config import TracedConfig
from fper_jax.hparams import HParams


def constant_freshness(state, hp):
    return replay.Freshness(jnp.float32(0.0), jnp.float32(0.0))


def constant_sampled(state, indices):
    return jnp.float32(0.0), jnp.float32(0.0)


def build(runs: int, chunk: int, diagnostics: bool):
    """(``run(carry) -> carry``, carry) of ``runs`` CartPole runs, ``chunk`` steps a call."""
    config = roofline.cartpole_config(chunk)
    env = envs.make("cartpole")
    library = replay.freshness, replay.sampled_freshness
    if not diagnostics:
        replay.freshness, replay.sampled_freshness = constant_freshness, constant_sampled
    try:
        init, sweep = loop.make_sweep(config, env=env, eval_env=benchtools.null_env(env.spec))
        hp = HParams.create(TracedConfig(), roofline.VARIANT, roofline.MU)
        hps = jax.tree.map(lambda x: jnp.broadcast_to(x, (runs, *x.shape)), hp)
        states = init(jax.random.split(jax.random.PRNGKey(0), runs), hps)

        def run(states):
            return sweep(states, hps, chunk)[0]

        states = benchtools.block(run(states))  # traced and compiled here, under the patch
    finally:
        replay.freshness, replay.sampled_freshness = library
    return run, states


def time_round(run, states, chunk: int, calls: int):
    start = time.perf_counter()
    for _ in range(calls):
        states = run(states)
    benchtools.block(states)
    return calls * chunk / (time.perf_counter() - start), states


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="1,64", help="comma list of run counts R")
    p.add_argument("--chunk", type=int, default=500, help="train steps per call")
    p.add_argument("--seconds", type=float, default=2.0, help="min length of one round (s)")
    p.add_argument("--repeats", type=int, default=7, help="rounds of each, alternated")
    args = p.parse_args(argv)
    print("# Cost of the freshness diagnostics, CartPole train step\n")
    for line in benchtools.machine_lines():
        print(line)
    print(
        f"- {args.chunk} steps per call, {args.repeats} alternated rounds of >= "
        f"{args.seconds} s each\n"
    )
    print("| R | with (steps/s, best / median) | without (best / median) | cost, best | median |")
    print("|---:|---:|---:|---:|---:|")
    for runs in [int(x) for x in args.runs.split(",") if x.strip()]:
        arms = {on: build(runs, args.chunk, on) for on in (True, False)}
        one = {
            on: benchtools.time_calls(run, states, args.chunk, 0.0, 1)
            for on, (run, states) in arms.items()
        }
        calls = {on: max(1, round(args.seconds / t.seconds_per_call)) for on, t in one.items()}
        carry = {on: one[on].carry for on in arms}
        rates: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(args.repeats):
            for on in (True, False):
                rate, carry[on] = time_round(arms[on][0], carry[on], args.chunk, calls[on])
                rates[on].append(rate)
        best = {on: max(r) for on, r in rates.items()}
        median = {on: statistics.median(r) for on, r in rates.items()}
        print(
            f"| {runs} | {best[True] * runs:,.0f} / {median[True] * runs:,.0f} | "
            f"{best[False] * runs:,.0f} / {median[False] * runs:,.0f} | "
            f"{1 - best[True] / best[False]:+.1%} | {1 - median[True] / median[False]:+.1%} |",
            flush=True,
        )
    print("\n(steps/s are aggregate over the R runs; cost = 1 - with / without)")


if __name__ == "__main__":
    main()
