"""Training throughput: env steps/s with one env step + one gradient update per step.

What is timed
-------------
* ``ours``: the real training loop, ``fper_jax.loop.make_sweep`` (``jit(vmap(run))`` over R
  runs), with ``learning_starts=1`` (and DDPG ``random_steps=1``) so every timed step acts,
  steps the env, adds, samples a batch of 32, learns and updates 32 priorities. Evaluation is
  kept out by giving ``make_train`` a null evaluation env (same spec, every episode ends after
  one step): each call of ``run`` is one block of ``eval_every`` = ``--chunk`` (CartPole) or
  ``--cheetah-steps`` (HalfCheetah) train steps followed by a one-step greedy "evaluation"
  (one forward pass), so nothing of the loop is copied here and the evaluation residue is one
  tiny while-loop iteration per block.
  - CartPole (native JAX env): Dueling DQN (512, 128), RMSprop, B 32, N 1e4, FPER + lifetime
    pointer (``fper_lp``, mu .9), R in ``--cartpole-runs``.
  - HalfCheetah: DDPG 256x256, Adam, B 32, N 1e4, FPER (``fper``, mu .98), R in
    ``--cheetah-runs``, on ``halfcheetah`` (brax MJX) and ``gym:HalfCheetah-v5`` (gymnasium
    MuJoCo through the host bridge).
* ``env only``: the same env at the same width, random actions, one ``lax.scan`` of the same
  number of steps per call under ``jit(vmap)``. Learner overhead = t(train step) / t(env-only
  step) - 1: what acting, replay and learning add on top of the simulator.
* ``baseline``: what a CleanRL user writes in JAX: a Python loop over one gymnasium env
  (``CartPole-v1`` / ``HalfCheetah-v5``), a jitted act and a jitted update built from the same
  ``agent.act`` / ``agent.learn`` (same network, optimizer, loss), and a cpprb
  ``PrioritizedReplayBuffer`` (plain PER, alpha .6: add, sample(32, beta), update_priorities).
  Ratio = our aggregate steps/s / the baseline's steps/s for the same task.
* ``--profile``: where a CartPole step's time goes, at width 1 and at the widest CartPole R:
  ``agent.learn`` alone in a scan (unbatched and vmapped), replay add+sample+update alone,
  act+env alone, next to the full train step.

Every program is compiled and run once before timing (that first call is reported as
"first call s"); a timing is k back-to-back calls ended by ``block_until_ready``, k chosen so a
timing lasts >= ``--seconds``; best of ``--repeats`` (``--mjx-repeats`` for MJX, where one call
of 200 steps already lasts ~2 s on an H100).

Usage::

    python experiments/benchmarks/train_throughput.py            # full run (GPU: < ~6 min)
    python experiments/benchmarks/train_throughput.py --quick --profile   # 2-core CPU
    python experiments/benchmarks/train_throughput.py --only cartpole,baseline \
        --cartpole-runs 1,1024
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time
import traceback
from collections.abc import Callable
from typing import Any, NamedTuple

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import numpy as np
import replay_step  # the profile's replay steps
import roofline  # noqa: E402  (DQN code-path switches for before/after rows)

from fper_jax import (  # noqa: E402
    envs,
    loop,  # noqa: E402
    presets,
    replay,
)
from fper_jax.agents.base import Transition  # noqa: E402
from fper_jax.config import TracedConfig, TrainConfig  # noqa: E402
from fper_jax.envs.base import Env, EnvSpec  # noqa: E402
from fper_jax.hparams import make_run_hparams  # noqa: E402

BATCH = 32
CAPACITY = 10_000
CARTPOLE_VARIANT, CARTPOLE_MU = "fper_lp", 0.90
CHEETAH_VARIANT, CHEETAH_MU = "fper", 0.98
ENV_LABELS = {
    "cartpole": "cartpole (JAX)",
    "halfcheetah": "halfcheetah (MJX)",
    "gym:HalfCheetah-v5": "HalfCheetah-v5 (bridge)",
    "CartPole-v1": "CartPole-v1 (gymnasium)",
    "HalfCheetah-v5": "HalfCheetah-v5 (gymnasium)",
}


class Row(NamedTuple):
    name: str
    task: str  # "cartpole" or "halfcheetah": which baseline it is compared with
    env: str
    runs: int
    per_run: float | None  # steps/s of one run (None: failed)
    first_call_s: float | None
    kind: str  # "train", "env", "baseline"
    note: str = ""


# ----------------------------------------------------------------------------- configs


def cartpole_config(chunk: int, replay_kernels: str = "jax") -> TrainConfig:
    """The paper's CartPole setting, learning from step 1, one block of ``chunk`` steps."""
    return dataclasses.replace(
        presets.CARTPOLE.config,
        batch_size=BATCH,
        capacity=CAPACITY,
        eval_every=chunk,
        total_steps=chunk * 10_000,
        eval_episodes=1,
        learning_starts=1,
        replay_kernels=replay_kernels,
    )


def traced_of(config: TrainConfig) -> TracedConfig:
    """The traced defaults of the preset ``config`` came from (CartPole's DQN or DDPG's)."""
    return (presets.CARTPOLE if config.agent == "dueling_dqn" else presets.HALFCHEETAH).traced


def cheetah_config(env_name: str, chunk: int) -> TrainConfig:
    """The paper's HalfCheetah DDPG setting on ``env_name``, learning from step 1."""
    return dataclasses.replace(
        presets.HALFCHEETAH.config,
        env=env_name,
        batch_size=BATCH,
        capacity=CAPACITY,
        eval_every=chunk,
        total_steps=chunk * 10_000,
        eval_episodes=1,
        learning_starts=1,
        random_steps=1,
    )


def random_action(spec: EnvSpec, key: jax.Array) -> jax.Array:
    if spec.is_discrete:
        return jax.random.randint(key, (), 0, spec.num_actions, jnp.int32)
    return jax.random.uniform(
        key, spec.action_shape, jnp.float32, spec.action_low, spec.action_high
    )


# ----------------------------------------------------------------------------- ours


def bench_train(
    config: TrainConfig, variant: str, mu: float, runs: int, steps: int, repeats: int, args
) -> benchtools.Timing:
    """Steps/s of one run in a ``make_sweep`` of ``runs`` runs, ``steps`` train steps a call."""
    env = envs.make(config.env)
    init, run = loop.make_sweep(config, env=env, eval_env=benchtools.null_env(env.spec))
    specs = [loop.RunSpec(variant, mu, seed) for seed in range(runs)]
    keys, hps = loop.sweep_inputs(traced_of(config), specs)
    states = init(keys, hps)
    timing = benchtools.time_calls(
        lambda s: run(s, hps, steps)[0], states, steps, args.seconds, repeats
    )
    return timing._replace(carry=None)


def make_env_rollout(env: Env, steps: int) -> Callable[[Any], Any]:
    """``jit(vmap)`` of a scan of ``steps`` random-action env steps; carry (state, key, acc)."""
    spec = env.spec

    def one_run(carry):
        def body(c, _):
            env_state, key, acc = c
            key, k_action, k_step = jax.random.split(key, 3)
            env_state, ts = env.step(env_state, random_action(spec, k_action), k_step)
            acc = acc + ts.reward + jnp.sum(ts.final_obs) * 1e-6
            return (env_state, key, acc), None

        return jax.lax.scan(body, carry, None, length=steps)[0]

    return jax.jit(jax.vmap(one_run), donate_argnums=0)


def bench_env_only(env_name: str, runs: int, steps: int, repeats: int, args) -> benchtools.Timing:
    env = envs.make(env_name)
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    env_states, _ = jax.jit(jax.vmap(env.reset))(keys)
    carry = (env_states, jax.random.split(jax.random.PRNGKey(1), runs), jnp.zeros(runs))
    rollout = make_env_rollout(env, steps)
    return benchtools.time_calls(rollout, carry, steps, args.seconds, repeats)._replace(carry=None)


# ----------------------------------------------------------------------------- baseline


def bench_baseline(task: str, args) -> float:
    """Steps/s of a CleanRL-style Python loop: gymnasium env, jitted act/learn, cpprb PER."""
    import cpprb
    import gymnasium as gym

    if task == "cartpole":
        config, gym_id = cartpole_config(args.chunk), "CartPole-v1"
        spec = envs.make("cartpole").spec
    else:
        config, gym_id = cheetah_config("halfcheetah", args.cheetah_steps), "HalfCheetah-v5"
        spec = envs.make("gym:HalfCheetah-v5").spec
    agent = loop.make_agent(config, spec)
    traced = traced_of(config)
    hp = make_run_hparams(traced, "per").agent  # cpprb is plain PER; learn is the same code
    env = gym.make(gym_id)
    obs_dim = spec.obs_shape[0]
    act_spec = {"dtype": np.int32} if spec.is_discrete else {"shape": spec.action_shape[0]}
    rb = cpprb.PrioritizedReplayBuffer(
        config.capacity,
        {
            "obs": {"shape": obs_dim, "dtype": np.float32},
            "act": act_spec,
            "rew": {"dtype": np.float32},
            "next_obs": {"shape": obs_dim, "dtype": np.float32},
            "done": {"dtype": np.float32},
        },
        alpha=traced_of(config).alpha,
        eps=traced_of(config).priority_eps,
    )

    @jax.jit
    def act(agent_state, obs, key, step):
        key, k_act = jax.random.split(key)
        return agent.act(agent_state, obs, k_act, step, hp, explore=True), key

    @jax.jit
    def update(agent_state, obs, action, reward, done, next_obs, weights):
        batch = Transition(obs, action, reward, done > 0.5, next_obs)
        agent_state, td_error, _ = agent.learn(agent_state, batch, weights, hp)
        return agent_state, td_error

    key = jax.random.PRNGKey(0)
    obs, _ = env.reset(seed=0)
    obs = np.asarray(obs, np.float32)
    agent_state = agent.init(key, jnp.asarray(obs), hp)
    state = {"agent": agent_state, "obs": obs, "key": key}
    beta = float(traced_of(config).beta0)

    def step(i: int) -> None:
        action, state["key"] = act(state["agent"], state["obs"], state["key"], i)
        action = int(action) if spec.is_discrete else np.asarray(action)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        next_obs = np.asarray(next_obs, np.float32)
        rb.add(obs=state["obs"], act=action, rew=reward, next_obs=next_obs, done=terminated)
        if terminated or truncated:
            next_obs = np.asarray(env.reset()[0], np.float32)
        state["obs"] = next_obs
        s = rb.sample(config.batch_size, beta=beta)
        action_batch = s["act"][:, 0].astype(np.int32) if spec.is_discrete else s["act"]
        state["agent"], td_error = update(
            state["agent"],
            s["obs"],
            action_batch,
            s["rew"][:, 0],
            s["done"][:, 0],
            s["next_obs"],
            s["weights"].astype(np.float32),
        )
        rb.update_priorities(s["indexes"], np.abs(np.asarray(td_error)) + traced.priority_eps)

    return benchtools.time_python_steps(step, args.seconds, args.repeats, calibrate=100)


# ----------------------------------------------------------------------------- profile


def profile_cartpole(runs: int, per_step_full_us: float | None, args) -> list[tuple]:
    """µs per scan iteration of each part of a CartPole train step at width ``runs``."""
    config = cartpole_config(args.chunk, args.replay_kernels)
    env = envs.make("cartpole")
    spec = env.spec
    agent = loop.make_agent(config, spec)
    # learn as make_sweep vmaps it: under a named runs axis (DQN's conditional copies then branch)
    named_agent = loop.make_agent(config, spec, "run_batch")
    hp = make_run_hparams(traced_of(config), CARTPOLE_VARIANT, CARTPOLE_MU)
    steps = args.chunk
    unroll = loop.scan_unroll(config, env)  # the train step's
    key = jax.random.PRNGKey(0)
    k_obs, k_next, k_act = jax.random.split(key, 3)
    batch = Transition(
        jax.random.normal(k_obs, (BATCH, 4)),
        jax.random.randint(k_act, (BATCH,), 0, 2, jnp.int32),
        jnp.ones(BATCH),
        jnp.zeros(BATCH, bool),
        jax.random.normal(k_next, (BATCH, 4)),
    )
    weights = jnp.ones(BATCH)
    agent_state = agent.init(key, jnp.zeros(4), hp.agent)
    stack = lambda tree: jax.tree.map(lambda x: jnp.stack([x] * runs), tree)

    def learn_scan(state, agent=agent):
        def body(s, _):
            s, td, metrics = agent.learn(s, batch, weights, hp.agent)
            return s, None

        return jax.lax.scan(body, state, None, length=steps, unroll=unroll)[0]

    named_learn_scan = functools.partial(learn_scan, agent=named_agent)

    replay_scan = replay_step.scan_steps("separate", steps, hp.replay, unroll)
    replay_ahead_scan = replay_step.scan_steps("ahead", steps, hp.replay, unroll)

    def act_env_scan(carry):
        def body(c, _):
            env_state, obs, key, t, acc = c
            key, k_act, k_step = jax.random.split(key, 3)
            action = agent.act(agent_state, obs, k_act, t, hp.agent, explore=True)
            env_state, ts = env.step(env_state, action, k_step)
            return (env_state, ts.obs, key, t + 1, acc + ts.reward), None

        return jax.lax.scan(body, carry, None, length=steps, unroll=unroll)[0]

    env_state, obs = env.reset(key)
    buffer = replay.init(config.capacity, roofline.example_item(), kernels=config.replay_kernels)
    act_carry = (env_state, obs, key, jnp.zeros((), jnp.int32), jnp.zeros(()))
    parts = [
        ("agent.learn alone, unbatched (no vmap)", jax.jit(learn_scan), agent_state, 1),
        (
            "agent.learn alone, vmapped",
            jax.jit(jax.vmap(named_learn_scan, axis_name="run_batch")),
            stack(agent_state),
            runs,
        ),
        (
            "replay add+sample+update alone, vmapped",
            jax.jit(jax.vmap(replay_scan)),
            stack(replay_step.initial_carry("separate", buffer, key)),
            runs,
        ),
        (
            "replay update+add+sample alone, vmapped (update_add_and_sample)",
            jax.jit(jax.vmap(replay_ahead_scan)),
            stack(replay_step.initial_carry("ahead", buffer, key)),
            runs,
        ),
        ("act + env.step alone, vmapped", jax.jit(jax.vmap(act_env_scan)), stack(act_carry), runs),
    ]
    out = []
    for name, fn, carry, width in parts:
        if width == 1 and runs != 1 and "unbatched" in name:
            continue
        timing = benchtools.time_calls(fn, carry, steps, args.seconds, args.repeats)
        us = timing.seconds_per_call / steps * 1e6
        share = f"{us / per_step_full_us:.0%}" if per_step_full_us else "–"
        out.append((name, width, us, share))
        print(f"  profile R={runs}: {name}: {us:,.1f} µs per step ({share})", flush=True)
    return out


# ----------------------------------------------------------------------------- report


def _fmt(x: float | None, digits: int = 0) -> str:
    return "failed" if x is None else f"{x:,.{digits}f}"


def print_table(rows: list[Row]) -> None:
    base = {r.task: r.per_run for r in rows if r.kind == "baseline" and r.per_run}
    env_rate = {(r.env, r.runs): r.per_run for r in rows if r.kind == "env" and r.per_run}
    print()
    print(
        "| name | env | runs | steps/s per run | aggregate steps/s | ratio vs baseline | "
        "learner overhead | first call s |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        aggregate = None if r.per_run is None else r.per_run * r.runs
        ratio = "–"
        if r.kind == "train" and aggregate and base.get(r.task):
            ratio = f"{aggregate / base[r.task]:.2f}x"
        overhead = "–"
        env_per_run = env_rate.get((r.env, r.runs))
        if r.kind == "train" and r.per_run and env_per_run:
            overhead = f"{env_per_run / r.per_run - 1:+.0%}"
        first = "–" if r.first_call_s is None else f"{r.first_call_s:.1f}"
        name = r.name + (f" ({r.note})" if r.note else "")
        print(
            f"| {name} | {ENV_LABELS.get(r.env, r.env)} | {r.runs:,} | {_fmt(r.per_run)} | "
            f"{_fmt(aggregate)} | {ratio} | {overhead} | {first} |"
        )
    print(
        "\nsteps/s per run: env+update steps of one run; aggregate = x runs. Learner overhead ="
        " t(train step) / t(env-only step at the same width) - 1. Ratio = aggregate / the"
        " CleanRL-style baseline of the same task (1 env, Python loop, cpprb PER)."
    )


def print_targets(rows: list[Row]) -> None:
    gpu = jax.default_backend() != "cpu"
    lines = []
    train = {(r.env, r.runs): r.per_run for r in rows if r.kind == "train" and r.per_run}
    envonly = {(r.env, r.runs): r.per_run for r in rows if r.kind == "env" and r.per_run}
    base = {r.task: r.per_run for r in rows if r.kind == "baseline" and r.per_run}
    one = train.get(("cartpole", 1))
    if one:
        goal = 5_000 if gpu else 3_000
        lines.append(
            f"one CartPole run >= {goal:,} steps/s: {one:,.0f} -> "
            f"{'met' if one >= goal else 'MISSED'}"
        )
        if base.get("cartpole"):
            ratio = one / base["cartpole"]
            lines.append(
                f"one CartPole run >= 2x baseline: {ratio:.2f}x -> "
                f"{'met' if ratio >= 2 else 'MISSED'}"
            )
    if gpu and train.get(("cartpole", 1024)):
        agg = train[("cartpole", 1024)] * 1024
        lines.append(
            f"1024 CartPole runs >= 2M aggregate: {agg:,.0f} -> {'met' if agg >= 2e6 else 'MISSED'}"
        )
    for (env, runs), rate in sorted(train.items()):
        if env != "cartpole" and envonly.get((env, runs)):
            overhead = envonly[(env, runs)] / rate - 1
            verdict = "met" if overhead <= 0.25 else "MISSED"
            where = "" if gpu else " (target is for the GPU)"
            lines.append(
                f"learner overhead <= 25% on {ENV_LABELS.get(env, env)} x{runs}: "
                f"{overhead:+.0%} -> {verdict}{where}"
            )
    if lines:
        print("\nTargets:")
        for line in lines:
            print(f"- {line}")


# ----------------------------------------------------------------------------- main


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--only",
        default="cartpole,halfcheetah,baseline",
        help="comma list of cartpole, halfcheetah, baseline",
    )
    p.add_argument(
        "--cartpole-runs",
        default=None,
        help="R list (default 1,8,64,512,1024,4096 on GPU/TPU; 1,8,64 on CPU)",
    )
    p.add_argument("--cheetah-runs", default=None, help="R list (default 1,10,100)")
    p.add_argument("--cheetah-envs", default="mjx,gym", help="comma list of mjx, gym")
    p.add_argument("--no-env-only", action="store_true", help="skip the env-only rollouts")
    p.add_argument("--seconds", type=float, default=1.0, help="min length of one timing (s)")
    p.add_argument("--repeats", type=int, default=2, help="timings per setting; best reported")
    p.add_argument(
        "--mjx-repeats",
        type=int,
        default=1,
        help="timings per MJX setting (one call of --cheetah-steps MJX steps is ~2 s on an H100)",
    )
    p.add_argument(
        "--chunk", type=int, default=500, help="CartPole train steps per jitted call (= eval_every)"
    )
    p.add_argument(
        "--cheetah-steps",
        type=int,
        default=200,
        help="HalfCheetah train steps per jitted call (= eval_every)",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="also time the parts of a CartPole step (learn, replay, act+env)",
    )
    p.add_argument(
        "--quick", action="store_true", help="short timings, small R: a smoke run on a small CPU"
    )
    roofline.add_dqn_path_args(p)  # the DQN paths to compare (roofline.use_dqn_paths)
    p.add_argument(
        "--replay-kernels",
        default="jax",
        choices=("jax", "pallas"),
        help="the CartPole rows' replay tree kernels (TrainConfig.replay_kernels)",
    )
    args = p.parse_args(argv)
    roofline.use_dqn_paths(*roofline.dqn_paths_of(args))
    on_cpu = jax.default_backend() == "cpu"
    if args.quick:
        args.seconds, args.repeats, args.mjx_repeats = 0.5, 1, 1
        args.chunk, args.cheetah_steps = 200, 100
        args.cartpole_runs = args.cartpole_runs or "1,8"
        args.cheetah_runs = args.cheetah_runs or "1,10"
    args.cartpole_runs = args.cartpole_runs or ("1,8,64" if on_cpu else "1,8,64,512,1024,4096")
    args.cheetah_runs = args.cheetah_runs or "1,10,100"
    return args


def _ints(text: str) -> list[int]:
    return [int(float(x)) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    only = {x.strip() for x in args.only.split(",") if x.strip()}
    unknown = only - {"cartpole", "halfcheetah", "baseline"}
    if unknown:
        raise SystemExit(f"--only: unknown {sorted(unknown)}")
    cheetah_envs = [x.strip() for x in args.cheetah_envs.split(",") if x.strip()]
    env_names = {"mjx": "halfcheetah", "gym": "gym:HalfCheetah-v5"}
    if set(cheetah_envs) - set(env_names):
        raise SystemExit(f"--cheetah-envs: choose from {sorted(env_names)}")
    t_start = time.perf_counter()

    print("# Training throughput: one env step + one gradient update per step\n")
    for line in benchtools.machine_lines():
        print(line)
    print(
        f"- settings: batch {BATCH}, capacity {CAPACITY:,}; CartPole Dueling DQN (512, 128) "
        f"RMSprop + {CARTPOLE_VARIANT} (mu {CARTPOLE_MU}); HalfCheetah DDPG 256x256 Adam + "
        f"{CHEETAH_VARIANT} (mu {CHEETAH_MU}); learning from step 1; seconds {args.seconds}, "
        f"repeats {args.repeats} (MJX {args.mjx_repeats}), CartPole {args.chunk} / HalfCheetah "
        f"{args.cheetah_steps} steps per call; {roofline.describe_dqn_paths(args)}\n",
        flush=True,
    )

    rows: list[Row] = []

    def record(row: Row) -> None:
        rows.append(row)
        agg = "failed" if row.per_run is None else f"{row.per_run * row.runs:,.0f}"
        print(
            f"  [{time.perf_counter() - t_start:6.0f} s] {row.name} | {row.env} | R={row.runs} |"
            f" per run {_fmt(row.per_run)} | aggregate {agg}",
            flush=True,
        )

    def attempt(name, task, env, runs, kind, fn) -> Row:
        try:
            value = fn()
        except Exception as error:  # keep going: one missing dependency must not end the run
            traceback.print_exc()
            row = Row(name, task, env, runs, None, None, kind, f"{type(error).__name__}")
        else:
            if isinstance(value, benchtools.Timing):
                row = Row(name, task, env, runs, value.rate, value.first_call_s, kind)
            else:
                row = Row(name, task, env, runs, value, None, kind)
        record(row)
        return row

    if "baseline" in only and ("cartpole" in only or "halfcheetah" not in only):
        attempt(
            "CleanRL-style DQN + cpprb PER",
            "cartpole",
            "CartPole-v1",
            1,
            "baseline",
            lambda: bench_baseline("cartpole", args),
        )
    if "baseline" in only and ("halfcheetah" in only or "cartpole" not in only):
        attempt(
            "CleanRL-style DDPG + cpprb PER",
            "halfcheetah",
            "HalfCheetah-v5",
            1,
            "baseline",
            lambda: bench_baseline("halfcheetah", args),
        )

    full_step_us: dict[int, float] = {}
    if "cartpole" in only:
        for runs in _ints(args.cartpole_runs):
            row = attempt(
                f"ours: Dueling DQN + {CARTPOLE_VARIANT}",
                "cartpole",
                "cartpole",
                runs,
                "train",
                lambda runs=runs: bench_train(
                    cartpole_config(args.chunk, args.replay_kernels),
                    CARTPOLE_VARIANT,
                    CARTPOLE_MU,
                    runs,
                    args.chunk,
                    args.repeats,
                    args,
                ),
            )
            if row.per_run:
                full_step_us[runs] = 1e6 / row.per_run
            if not args.no_env_only:
                attempt(
                    "env only (random actions)",
                    "cartpole",
                    "cartpole",
                    runs,
                    "env",
                    lambda runs=runs: bench_env_only(
                        "cartpole", runs, args.chunk, args.repeats, args
                    ),
                )

    if "halfcheetah" in only:
        for key in cheetah_envs:
            env_name = env_names[key]
            repeats = args.mjx_repeats if key == "mjx" else args.repeats
            for runs in _ints(args.cheetah_runs):
                attempt(
                    f"ours: DDPG + {CHEETAH_VARIANT}",
                    "halfcheetah",
                    env_name,
                    runs,
                    "train",
                    lambda runs=runs, env_name=env_name, repeats=repeats: bench_train(
                        cheetah_config(env_name, args.cheetah_steps),
                        CHEETAH_VARIANT,
                        CHEETAH_MU,
                        runs,
                        args.cheetah_steps,
                        repeats,
                        args,
                    ),
                )
                if not args.no_env_only:
                    attempt(
                        "env only (random actions)",
                        "halfcheetah",
                        env_name,
                        runs,
                        "env",
                        lambda runs=runs, env_name=env_name, repeats=repeats: bench_env_only(
                            env_name, runs, args.cheetah_steps, repeats, args
                        ),
                    )

    print_table(rows)
    print_targets(rows)

    if args.profile:
        widths = sorted({1, max(_ints(args.cartpole_runs))})
        print("\n## Where a CartPole step's time goes\n")
        results = []
        for runs in widths:
            results += [(runs, *r) for r in profile_cartpole(runs, full_step_us.get(runs), args)]
        print("\n| R | part | width timed | µs per scan iteration | share of full step |")
        print("|---:|---|---:|---:|---:|")
        for runs in widths:
            full = full_step_us.get(runs)
            print(
                f"| {runs} | full train step (make_sweep) | {runs} | "
                f"{'–' if full is None else f'{full:,.1f}'} | 100% |"
            )
            for r, name, width, us, share in results:
                if r == runs:
                    print(f"| {runs} | {name} | {width} | {us:,.1f} | {share} |")
        print(
            "\nµs per scan iteration = for all R runs at once (a vmapped iteration steps every "
            "run); the full train step is 1e6 / (steps/s per run)."
        )

    print(f"\ntotal wall time: {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
