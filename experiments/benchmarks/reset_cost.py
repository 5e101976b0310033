"""An MJX env step with the reset computed every step against the reset only where an episode
ended (issue 17 item 4).

Before: each step computed a fresh ``reset(key)`` (one extra ``mjx.forward``) and kept it
where the episode had ended (``jnp.where``), so the reset's physics ran on every step. After
(`fper_jax.envs.base.step_reset_where_done`, the loop's path): the reset sits in a
``lax.cond`` on "this run's episode ended" (one run, unbatched) or "some run's episode ended"
(runs under a named ``vmap``, a ``psum`` over the axis), so it runs only on those steps. Both
are timed as a ``lax.scan`` of ``--steps`` steps of random actions, one compiled program per
(path, runs), with the episode limit 1000 (halfcheetah never terminates, so no episode ends inside
the timed scan; ant's random-action episodes end early and often).

Usage::

    python experiments/benchmarks/reset_cost.py --envs halfcheetah,ant --runs 1,16
"""

from __future__ import annotations

import argparse

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp

from fper_jax import envs, presets
from fper_jax.envs.base import step_reset_where_done

AXIS = "runs"
PRESETS = {"halfcheetah": presets.HALFCHEETAH, "ant": presets.ANT}


def step_always_reset(env, state, action, key):
    """The step before: the reset's physics at every step, kept where the episode ended."""
    stepped, ts = env.step_no_reset(state, action)
    fresh, fresh_obs = env.reset(key)
    done = ts.terminated | ts.truncated
    pick = lambda new, old: jnp.where(done, new, old)  # noqa: E731
    return jax.tree.map(pick, fresh, stepped), ts._replace(obs=pick(fresh_obs, ts.obs))


def rollout(env, path: str, runs: int, steps: int):
    """``run(carry) -> carry``: ``steps`` steps of ``runs`` envs (a named vmap), and its carry."""

    def one_step(state, key):
        k_action, k_reset = jax.random.split(key)
        action = jax.random.uniform(k_action, env.spec.action_shape, minval=-1.0, maxval=1.0)
        if path == "always":
            state, ts = step_always_reset(env, state, action, k_reset)
        else:
            state, ts = step_reset_where_done(env, state, action, k_reset, AXIS)
        return state, ts.reward

    def run_one(state, key):
        return jax.lax.scan(one_step, state, jax.random.split(key, steps))

    @jax.jit
    def run(carry):
        states, key = carry
        key, sub = jax.random.split(key)
        states, _ = jax.vmap(run_one, axis_name=AXIS)(states, jax.random.split(sub, runs))
        return states, key

    states, _ = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), runs))
    return run, (states, jax.random.PRNGKey(1))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="halfcheetah,ant")
    p.add_argument("--runs", default="1,16", help="comma list of run counts R")
    p.add_argument("--steps", type=int, default=200, help="steps per timed call")
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    print("# MJX step: reset every step against reset only where an episode ended\n")
    for line in benchtools.machine_lines():
        print(line)
    print(f"- {args.steps} steps per call, best of {args.repeats}; random actions\n")
    print("| env | R | reset every step, ms/step | reset where done, ms/step | speed-up |")
    print("|---|---:|---:|---:|---:|")
    for name in [x.strip() for x in args.envs.split(",") if x.strip()]:
        config = PRESETS[name].config  # the preset's solver (halfcheetah: line search 8)
        env = envs.make(
            name, mjx_ls_iterations=config.mjx_ls_iterations, mjx_iterations=config.mjx_iterations
        )
        for runs in [int(x) for x in args.runs.split(",") if x.strip()]:
            ms = {}
            for path in ("always", "where-done"):
                run, carry = rollout(env, path, runs, args.steps)
                timing = benchtools.time_calls(run, carry, args.steps, args.seconds, args.repeats)
                ms[path] = 1e3 / timing.rate
            print(
                f"| {name} | {runs} | {ms['always']:.2f} | {ms['where-done']:.2f} | "
                f"{ms['always'] / ms['where-done']:.2f}x |",
                flush=True,
            )


if __name__ == "__main__":
    main()
