"""Environment throughput: env steps/s inside a jitted, vmapped `lax.scan`.

Rows: native JAX CartPole, the gymnasium bridge (CartPole-v1, LunarLander-v3, HalfCheetah-v5,
Ant-v5), brax MJX halfcheetah and ant, a plain-Python gymnasium loop for reference, and the
bridge's callback overhead alone (a `pure_callback` with the bridge's shapes that does nothing).
``--host-workers 0,4`` times each bridge row with its host envs in this process (0) and in 4
worker processes (`fper_jax.envs.host_envs.ProcessEnvs`); ``--mjx-ls-iterations env,8`` times each
MJX row with the env's own constraint line-search cap and with 8 (`envs.brax.make_brax_env`).

Every row times the second call of a compiled rollout (compile time is printed apart), with
random actions drawn inside JAX, so the scan mirrors the training loop's act-step pattern.

Usage:
  python experiments/benchmarks/envs.py                       # short default CPU run
  python experiments/benchmarks/envs.py --runs 1,64,1024 --mjx-runs 1,64,1024
  python experiments/benchmarks/envs.py --rows cartpole,mjx-halfcheetah --steps-budget 200000
  python experiments/benchmarks/envs.py --rows bridge-ant,python-ant --runs 10,100 \
      --host-workers 0,2
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from fper_jax import envs
from fper_jax.envs.base import Env

ROWS = {
    "cartpole": "cartpole",
    "bridge-cartpole": "gym:CartPole-v1",
    "bridge-lunarlander": "gym:LunarLander-v3",
    "bridge-halfcheetah": "gym:HalfCheetah-v5",
    "bridge-ant": "gym:Ant-v5",
    "mjx-halfcheetah": "halfcheetah",
    "mjx-ant": "ant",
    "python-cartpole": "CartPole-v1",
    "python-lunarlander": "LunarLander-v3",
    "python-halfcheetah": "HalfCheetah-v5",
    "python-ant": "Ant-v5",
    "null-callback": "gym:CartPole-v1",
    "null-callback-halfcheetah": "gym:HalfCheetah-v5",
}
DEFAULT_ROWS = (
    "cartpole,bridge-cartpole,bridge-lunarlander,bridge-halfcheetah,mjx-halfcheetah,mjx-ant,"
    "python-cartpole,python-lunarlander,python-halfcheetah,null-callback,null-callback-halfcheetah"
)


def _random_action(spec, key):
    if spec.is_discrete:
        return jax.random.randint(key, (), 0, spec.num_actions)
    low, high = spec.action_low, spec.action_high
    return jax.random.uniform(key, spec.action_shape, minval=low, maxval=high)


def _time_env_rollout(env: Env, num_runs: int, num_steps: int) -> tuple[float, float]:
    """Returns (compile + first call seconds, seconds of a second call)."""

    @jax.jit
    def rollout(key):
        reset_key, scan_key = jax.random.split(key)
        state, _ = jax.vmap(env.reset)(jax.random.split(reset_key, num_runs))

        def body(carry, key):
            state, reward_sum = carry
            action_key, step_key = jax.random.split(key)
            actions = jax.vmap(lambda k: _random_action(env.spec, k))(
                jax.random.split(action_key, num_runs)
            )
            state, ts = jax.vmap(env.step)(state, actions, jax.random.split(step_key, num_runs))
            return (state, reward_sum + ts.reward), None

        # The final state is returned so XLA cannot drop the physics (CartPole's reward is 1).
        (state, reward_sum), _ = jax.lax.scan(
            body, (state, jnp.zeros(num_runs)), jax.random.split(scan_key, num_steps)
        )
        return state, reward_sum

    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.key(0)))
    first = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.key(1)))
    return first, time.perf_counter() - start


def _time_null_callback(spec, num_runs: int, num_steps: int) -> tuple[float, float]:
    """A pure_callback with the bridge step's packed inputs and outputs that does no work."""
    result_structs = (
        jax.ShapeDtypeStruct((2, *spec.obs_shape), jnp.float32),
        jax.ShapeDtypeStruct((), jnp.float32),
        jax.ShapeDtypeStruct((3,), jnp.int32),
    )

    def host_noop(state_ints, *continuous_actions):
        batch_shape = np.shape(state_ints)[:-1]
        return tuple(
            np.zeros(batch_shape + struct.shape, struct.dtype) for struct in result_structs
        )

    def step(tick, key):
        action = _random_action(spec, key)
        if spec.is_discrete:
            args = (jnp.stack([tick, tick, tick, action]),)
        else:
            args = (jnp.stack([tick, tick, tick]), action)
        _, reward, flags = jax.pure_callback(
            host_noop, result_structs, *args, vmap_method="broadcast_all"
        )
        return flags[2] + 1, reward

    @jax.jit
    def rollout(key):
        def body(carry, key):
            ticks, reward_sum = carry
            ticks, reward = jax.vmap(step)(ticks, jax.random.split(key, num_runs))
            return (ticks, reward_sum + reward), None

        carry = (jnp.zeros(num_runs, jnp.int32), jnp.zeros(num_runs))
        (ticks, reward_sum), _ = jax.lax.scan(body, carry, jax.random.split(key, num_steps))
        return ticks, reward_sum

    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.key(0)))
    first = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.key(1)))
    return first, time.perf_counter() - start


def _time_python_loop(env_id: str, num_runs: int, num_steps: int) -> tuple[float, float]:
    """Plain gymnasium envs stepped in a Python loop with numpy random actions (no JAX)."""
    import gymnasium as gym

    gym_envs = [gym.make(env_id, disable_env_checker=True) for _ in range(num_runs)]
    for seed, gym_env in enumerate(gym_envs):
        gym_env.reset(seed=seed)
        gym_env.action_space.seed(seed)
    actions = [[e.action_space.sample() for e in gym_envs] for _ in range(min(num_steps, 64))]
    start = time.perf_counter()
    for t in range(num_steps):
        for gym_env, action in zip(gym_envs, actions[t % len(actions)], strict=True):
            _, _, terminated, truncated, _ = gym_env.step(action)
            if terminated or truncated:
                gym_env.reset()
    return 0.0, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default=DEFAULT_ROWS, help=f"comma list of {sorted(ROWS)}")
    parser.add_argument("--runs", default="1,64,1024", help="vmapped runs for non-MJX rows")
    parser.add_argument("--mjx-runs", default="1,16", help="vmapped runs for MJX rows")
    parser.add_argument(
        "--steps-budget", type=int, default=20_000, help="env steps (runs x scan length) per cell"
    )
    parser.add_argument("--mjx-steps-budget", type=int, default=2_000)
    parser.add_argument("--min-steps", type=int, default=20, help="shortest scan")
    parser.add_argument("--max-steps", type=int, default=2_000, help="longest scan")
    parser.add_argument(
        "--host-workers", default="0", help="bridge rows: worker processes (0: in this process)"
    )
    parser.add_argument(
        "--mjx-ls-iterations",
        default="env",
        help="MJX rows: comma list of line-search caps ('env': the env's own, 50 / 4)",
    )
    args = parser.parse_args()

    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}")
    header = "| row | env | runs | scan steps | compile+1st s | per step | env steps/s |"
    print(header)
    print("|---|---|---|---|---|---|---|")
    for row in args.rows.split(","):
        if row not in ROWS:
            raise SystemExit(f"unknown row {row!r}; known: {', '.join(sorted(ROWS))}")
        is_mjx = row.startswith("mjx-")
        runs_list = [int(r) for r in (args.mjx_runs if is_mjx else args.runs).split(",")]
        budget = args.mjx_steps_budget if is_mjx else args.steps_budget
        bridged = row.startswith("bridge-")
        caps = [None if c == "env" else int(c) for c in args.mjx_ls_iterations.split(",")]
        if bridged:
            variants = [(int(w), None) for w in args.host_workers.split(",")]
        elif is_mjx:
            variants = [(0, cap) for cap in caps]
        else:
            variants = [(0, None)]
        for workers, cap in variants:
            label = f"{row} ({workers} workers)" if workers else row
            label = f"{label} (ls {cap})" if cap else label
            env = (
                envs.make(ROWS[row], host_workers=workers, mjx_ls_iterations=cap)
                if bridged or is_mjx
                else None
            )
            for num_runs in runs_list:
                num_steps = int(np.clip(budget // num_runs, args.min_steps, args.max_steps))
                if row.startswith("python-"):
                    first, seconds = _time_python_loop(ROWS[row], num_runs, num_steps)
                elif row.startswith("null-callback"):
                    spec = envs.make(ROWS[row]).spec
                    first, seconds = _time_null_callback(spec, num_runs, num_steps)
                else:
                    first, seconds = _time_env_rollout(
                        env or envs.make(ROWS[row]), num_runs, num_steps
                    )
                per_step_us = seconds / num_steps * 1e6
                steps_per_s = num_runs * num_steps / seconds
                print(
                    f"| {label} | {ROWS[row]} | {num_runs} | {num_steps} | {first:.1f} | "
                    f"{per_step_us:,.0f} µs | {steps_per_s:,.0f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
