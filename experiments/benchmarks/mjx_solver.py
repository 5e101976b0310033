"""MJX solver settings for halfcheetah and ant: do they change the physics, and what do they cost?

For each setting (Newton-iteration cap ``it``, line-search cap ``ls``; ``env`` = brax's own):

* ``--check``: float64 trajectories of ``--envs`` envs x ``--steps`` steps of random bang-bang
  actions (the same actions for every setting), against the stock setting's: the largest
  absolute difference of qpos / qvel over the whole trajectory and the share of steps that are
  bit-equal (MJX does not report how many iterations a solve used). Then a
  distribution check in float32: the random-policy (uniform actions) episode returns of the same
  envs, mean ± std and a two-sample Kolmogorov-Smirnov p against the stock setting's.
* ``--time``: float32 step latency of ``jit(vmap(step))`` in a ``lax.scan`` at ``--runs``
  widths, reset excluded (``step_no_reset``, as the training loop runs it), compile apart.

Usage::

    python experiments/benchmarks/mjx_solver.py --check --time --settings env,ls8,ls8-it2
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from fper_jax.envs.brax import make_brax_env


def parse_setting(text: str) -> tuple[int | None, int | None]:
    """'env' -> (None, None); 'ls8' -> (8, None); 'ls8-it2' -> (8, 2); 'it1' -> (None, 1)."""
    ls = it = None
    if text != "env":
        for part in text.split("-"):
            if part.startswith("ls"):
                ls = int(part[2:])
            elif part.startswith("it"):
                it = int(part[2:])
            else:
                raise SystemExit(f"bad setting {text!r}: use env, lsN, itN or lsN-itM")
    return ls, it


def _env(name: str, setting: str):
    ls, it = parse_setting(setting)
    return make_brax_env(name, ls_iterations=ls, iterations=it)


def trajectory(name: str, setting: str, n_envs: int, n_steps: int, bang_bang: bool):
    """(qpos [T, E, nq], qvel [T, E, nv], reward [T, E]) of one rollout."""
    env = _env(name, setting)
    action_dim = env.spec.action_shape[0]

    @jax.jit
    def rollout(key):
        k_reset, k_act = jax.random.split(key)
        state, _ = jax.vmap(env.reset)(jax.random.split(k_reset, n_envs))

        def body(state, key):
            actions = jax.random.uniform(key, (n_envs, action_dim), minval=-1, maxval=1)
            actions = jnp.sign(actions) if bang_bang else actions
            state, ts = jax.vmap(env.step_no_reset)(state, actions)
            data = state.brax_state.pipeline_state
            return state, (data.qpos, data.qvel, ts.reward)

        return jax.lax.scan(body, state, jax.random.split(k_act, n_steps))[1]

    return jax.tree.map(np.asarray, rollout(jax.random.key(0)))


def check(names, settings, n_envs, n_steps) -> None:
    from scipy.stats import ks_2samp

    enable_x64 = jax.enable_x64 if hasattr(jax, "enable_x64") else jax.experimental.enable_x64
    print(f"\n### float64 trajectories: {n_envs} envs x {n_steps} bang-bang steps vs `env`\n")
    print("| env | setting | max abs dqpos | max abs dqvel | bit-equal steps |")
    print("|---|---|---:|---:|---:|")
    for name in names:
        with enable_x64(True):
            stock = trajectory(name, "env", n_envs, n_steps, bang_bang=True)
            for setting in settings:
                other = (
                    stock
                    if setting == "env"
                    else trajectory(name, setting, n_envs, n_steps, bang_bang=True)
                )
                dq = np.abs(other[0] - stock[0]).max()
                dv = np.abs(other[1] - stock[1]).max()
                equal = np.mean([np.array_equal(other[0][t], stock[0][t]) for t in range(n_steps)])
                print(f"| {name} | {setting} | {dq:.3g} | {dv:.3g} | {equal:.1%} |", flush=True)
    print(f"\n### float32 random-policy returns: {n_envs} episodes of {n_steps} steps\n")
    print("| env | setting | mean return | std | KS p vs env |")
    print("|---|---|---:|---:|---:|")
    for name in names:
        stock = trajectory(name, "env", n_envs, n_steps, bang_bang=False)[2].sum(axis=0)
        for setting in settings:
            returns = trajectory(name, setting, n_envs, n_steps, bang_bang=False)[2].sum(axis=0)
            p = ks_2samp(returns, stock).pvalue
            print(
                f"| {name} | {setting} | {returns.mean():.2f} | {returns.std():.2f} | {p:.3f} |",
                flush=True,
            )


def time_steps(names, settings, runs_list, n_steps, repeats) -> None:
    print(f"\n### step latency, float32, {n_steps}-step scans (best of {repeats})\n")
    print("| env | setting | runs | compile+1st s | per step | env steps/s |")
    print("|---|---|---:|---:|---:|---:|")
    for name in names:
        for setting in settings:
            env = _env(name, setting)
            for n_runs in runs_list:

                @jax.jit
                def rollout(state, key, env=env, n_runs=n_runs):
                    def body(state, key):
                        actions = jax.random.uniform(
                            key, (n_runs, *env.spec.action_shape), minval=-1, maxval=1
                        )
                        return jax.vmap(env.step_no_reset)(state, actions)[0], None

                    return jax.lax.scan(body, state, jax.random.split(key, n_steps))[0]

                state, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), n_runs))
                start = time.perf_counter()
                state = jax.block_until_ready(rollout(state, jax.random.key(1)))
                first = time.perf_counter() - start
                best = np.inf
                for i in range(repeats):
                    start = time.perf_counter()
                    state = jax.block_until_ready(rollout(state, jax.random.key(2 + i)))
                    best = min(best, time.perf_counter() - start)
                per_step = best / n_steps
                print(
                    f"| {name} | {setting} | {n_runs} | {first:.1f} | {per_step * 1e3:.2f} ms | "
                    f"{n_runs / per_step:,.0f} |",
                    flush=True,
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs-names", default="halfcheetah,ant")
    parser.add_argument("--settings", default="env,ls16,ls8,ls4,ls8-it2,ls8-it1")
    parser.add_argument("--check", action="store_true")
    parser.add_argument("--time", action="store_true")
    parser.add_argument("--envs", type=int, default=64, help="envs in the check")
    parser.add_argument("--steps", type=int, default=1000, help="steps in the check")
    parser.add_argument("--runs", default="1,40", help="widths timed")
    parser.add_argument("--time-steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    names = args.envs_names.split(",")
    settings = args.settings.split(",")
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}")
    if args.check:
        check(names, settings, args.envs, args.steps)
    if args.time:
        runs = [int(r) for r in args.runs.split(",")]
        time_steps(names, settings, runs, args.time_steps, args.repeats)


if __name__ == "__main__":
    main()
