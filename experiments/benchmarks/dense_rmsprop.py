"""The RMSprop step of the paper's DQN layer W2 [512, 128]: XLA's gradient kernel and optimizer
kernel against `fper_jax.agents.dense_rmsprop`'s one kernel, at R runs.

What is measured
----------------
Per step of R runs (vmapped), from the layer's inputs x [R, 32, 512] and output gradients
dz [R, 32, 128]:

* ``xla``: g = xᵀ dz (einsum), then the agents' optax RMSprop (`base.make_optimizer`,
  `base.optimizer_step`) of W by g: what `agents.dueling_dqn` compiles today;
* ``fused``: `dense_rmsprop.dense_rmsprop_step` (compiled for the GPU; in Pallas' interpreter
  on a CPU, which times nothing useful and only checks the script).

Each call runs ``--steps`` steps in a ``fori_loop`` with W and ν carried (donated, so updated in
place); best of ``--repeats``. The minimal traffic per step: ``fused`` reads x, dz, W, ν and
writes W, ν; ``xla`` also writes g and reads it back. GB/s = those bytes / time.

Usage::

    python experiments/benchmarks/dense_rmsprop.py --runs 1,64,1024
"""

from __future__ import annotations

import argparse

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp

from fper_jax.agents import dense_rmsprop
from fper_jax.agents.base import make_optimizer, optimizer_step

BATCH, FAN_IN, FAN_OUT = 32, 512, 128
F32 = 4


def xla_step(x, dz, weight, nu, lr):
    """One run's step as the agent compiles it: g in memory, then optax's RMSprop."""
    tx = make_optimizer("rmsprop", lr)
    state = tx.init({"w": weight})
    inner = state.inner_state[0]._replace(nu={"w": nu})
    state = state._replace(inner_state=(inner, *state.inner_state[1:]))
    grad = jnp.einsum("bi,bo->io", x, dz)
    params, state = optimizer_step(tx, {"w": grad}, state, {"w": weight}, lr)
    return params["w"], state.inner_state[0].nu["w"]


def fused_step(x, dz, weight, nu, lr):
    """One run's step as one kernel (Pallas' interpreter where lowered for a CPU)."""
    return dense_rmsprop.dense_rmsprop_step(x, dz, weight, nu, lr)


def program(step, steps: int):
    """``steps`` vmapped steps as one jitted call of the carry (W, ν), donated."""

    def run(carry, x, dz, lr):
        def body(_, c):
            return jax.vmap(step)(x, dz, *c, lr)

        return jax.lax.fori_loop(0, steps, body, carry)

    return jax.jit(run, donate_argnums=0)


def traffic(runs: int, fused: bool) -> float:
    """Bytes per step: x, dz in; W, ν in and out; and for XLA g out and in."""
    matrix = runs * FAN_IN * FAN_OUT * F32
    inputs = runs * BATCH * (FAN_IN + FAN_OUT) * F32
    return inputs + 4 * matrix + (0 if fused else 2 * matrix)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="1,64,1024", help="comma list of run counts R")
    p.add_argument("--steps", type=int, default=100, help="steps per timed call")
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    print("# RMSprop step of W2 [512, 128]: XLA's two kernels vs one fused kernel\n")
    for line in benchtools.machine_lines():
        print(line)
    print("\n| R | path | µs per step | GB/s (minimal traffic) | max abs diff of W vs xla |")
    print("|---:|---|---:|---:|---:|")
    for runs in [int(r) for r in args.runs.split(",") if r.strip()]:
        keys = jax.random.split(jax.random.key(0), 3)
        x = jax.nn.relu(jax.random.normal(keys[0], (runs, BATCH, FAN_IN)))
        dz = 1e-2 * jax.random.normal(keys[1], (runs, BATCH, FAN_OUT))
        weight = 0.05 * jax.random.normal(keys[2], (runs, FAN_IN, FAN_OUT))
        lr = jnp.full((runs,), 1e-4, jnp.float32)
        results = {}
        for name, step in (("xla", xla_step), ("fused", fused_step)):
            run = program(step, args.steps)
            carry = (jnp.copy(weight), jnp.zeros_like(weight))
            one = program(step, 1)((jnp.copy(weight), jnp.zeros_like(weight)), x, dz, lr)
            timing = benchtools.time_calls(
                lambda c, run=run, a=(x, dz, lr): run(c, *a),
                carry,
                args.steps,
                args.seconds,
                args.repeats,
            )
            results[name] = (timing, one[0])
        for name, (timing, first_w) in results.items():
            us = 1e6 / timing.rate
            gbs = traffic(runs, name == "fused") / (us * 1e-6) / 1e9
            diff = float(jnp.max(jnp.abs(first_w - results["xla"][1])))
            print(f"| {runs} | {name} | {us:,.1f} | {gbs:,.0f} | {diff:.1e} |", flush=True)


if __name__ == "__main__":
    main()
