"""The paper's Dueling DQN update (CartPole: obs 4, torso 512 -> 128, 2 actions, batch 32) at
R runs: XLA's program (optax) against `fper_jax.agents.fused_dqn`'s kernels (one or three a run).

What is measured
----------------
Per update of R runs (``agent.learn`` vmapped over runs with the loop's ``axis_name``), one
fixed batch per run, the DQN state carried (donated, so updated in place):

* ``xla``: ``dueling_dqn.make_agent(fused_update=False)``, what the library compiles today;
* ``fused SPEC``: ``fused_update=True`` with the `fused_dqn.Kernel` of each SPEC of
  ``--kernels`` (`roofline.parse_update_kernel`'s ``cN/wW[/sS][/fresh][/select][/splitP]``),
  compiled for the GPU (in Pallas' interpreter on a CPU, which times nothing useful and only
  checks the script).

``--double`` makes every run Double DQN (one more online forward). Each call runs ``--steps``
updates in a ``fori_loop``; best of ``--repeats``. The minimal traffic of a run's update: the
online weights read by two passes (the forwards and the backward), the target's read once, ν
read once, the weights and ν written once: GB/s = R x those bytes / time. The
last columns are the largest differences from the ``xla`` row after one update.

Usage::

    python experiments/benchmarks/fused_update.py --runs 1,64,1024
"""

from __future__ import annotations

import argparse

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import roofline

from fper_jax.agents import dueling_dqn
from fper_jax.agents.base import AgentHParams
from fper_jax.agents.fused_dqn import DEFAULT_KERNEL, NARROW_KERNEL

OBS, TORSO, ACTIONS, BATCH = 4, (512, 128), 2, 32
AXIS = "runs"
F32 = 4


def parameters() -> int:
    sides = (OBS, *TORSO)
    torso = sum((i + 1) * o for i, o in zip(sides[:-1], sides[1:], strict=True))
    return torso + (TORSO[-1] + 1) * (1 + ACTIONS)


def traffic(runs: int) -> float:
    """Bytes of R runs' updates at the minimum: weights read twice, target once, ν once,
    weights and ν written once; the batch."""
    batch = BATCH * (2 * OBS + 4) * F32
    return runs * (parameters() * F32 * (2 + 1 + 1 + 2) + batch)


def program(agent, steps: int):
    learn = jax.vmap(agent.learn, axis_name=AXIS)

    def run(state, batch, weights, hps):
        def body(_, s):
            return learn(s, batch, weights, hps)[0]

        return jax.lax.fori_loop(0, steps, body, state)

    return jax.jit(run, donate_argnums=0)


def measure(runs, name, fused, kernel, inputs, first, args) -> str:
    """One row: ``name``'s agent timed on ``inputs`` (batch, weights, hps); its δ and W2
    after one update kept in ``first`` (compared with the ``xla`` row's)."""
    dueling_dqn.FUSED_UPDATE_KERNEL, dueling_dqn.FUSED_UPDATE_NARROW_KERNEL = kernel, None
    agent = dueling_dqn.make_agent((OBS,), ACTIONS, torso=TORSO, fused_update=fused, axis_name=AXIS)
    hps = inputs[2]
    init = jax.vmap(lambda k, hp: agent.init(k, jnp.zeros(OBS), hp))
    keys = jax.random.split(jax.random.key(1), runs)

    def start():  # target params = params at init: copies, so that both can be donated
        return jax.tree.map(jnp.copy, init(keys, hps))

    try:
        state, td, _ = jax.jit(jax.vmap(agent.learn, axis_name=AXIS))(start(), *inputs)
        first[name] = (td, state.params["params"]["MLP_0"]["Dense_1"]["kernel"])
        run = program(agent, args.steps)
        timing = benchtools.time_calls(
            lambda s: run(s, *inputs), start(), args.steps, args.seconds, args.repeats
        )
    except Exception as error:  # a kernel Triton does not compile: say so, go on
        lines = str(error).strip().splitlines() or [""]
        return f"| {runs} | {name} | failed: {type(error).__name__} {lines[0][:120]} | | |"
    finally:
        dueling_dqn.FUSED_UPDATE_KERNEL = DEFAULT_KERNEL
        dueling_dqn.FUSED_UPDATE_NARROW_KERNEL = NARROW_KERNEL
    us = 1e6 / timing.rate
    gbs = traffic(runs) / (us * 1e-6) / 1e9
    diffs = ["–", "–"]
    if "xla" in first and name != "xla":
        diffs = [
            f"{float(jnp.max(jnp.abs(a - b))):.1e}"
            for a, b in zip(first[name], first["xla"], strict=True)
        ]
    return f"| {runs} | {name} | {us:,.1f} | {gbs:,.0f} | {diffs[0]} | {diffs[1]} |"


def main(argv: list[str] | None = None) -> None:
    raise SystemExit(
        "not ported to fper_jax.execution yet: this benchmark rebound module globals the "
        "library no longer reads (pass TrainConfig.execution / replay.init(warps=) instead)"
    )
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="1,64,1024", help="comma list of run counts R")
    p.add_argument("--steps", type=int, default=200, help="updates per timed call")
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--double", action="store_true", help="every run Double DQN")
    p.add_argument(
        "--kernels",
        default="c32/w4,c32/w4/split1,c32/w4/split4,c32/w4/split16,c64/w4/split8",
        help="comma list of fused kernels, cN/wW[/sS][/fresh][/select][/splitP]",
    )
    args = p.parse_args(argv)
    paths = {"xla": (False, DEFAULT_KERNEL)}
    for spec in [s for s in args.kernels.split(",") if s.strip()]:
        paths[f"fused {spec}"] = (True, roofline.parse_update_kernel(spec))
    print("# The Dueling DQN update: XLA's program vs one fused kernel per run\n")
    for line in benchtools.machine_lines():
        print(line)
    print(f"- Double DQN: {args.double}; {parameters():,} parameters a net\n")
    print("| R | path | µs per update | GB/s (minimal traffic) | max abs diff of δ | of W2 |")
    print("|---:|---|---:|---:|---:|---:|")
    for runs in [int(r) for r in args.runs.split(",") if r.strip()]:
        hp = AgentHParams.create().replace(double=jnp.asarray(args.double))
        hps = jax.tree.map(lambda x, r=runs: jnp.broadcast_to(x, (r, *x.shape)), hp)
        keys = jax.random.split(jax.random.key(0), 6)
        batch = dueling_dqn.Transition(
            obs=jax.random.normal(keys[0], (runs, BATCH, OBS)),
            action=jax.random.randint(keys[1], (runs, BATCH), 0, ACTIONS),
            reward=jax.random.normal(keys[2], (runs, BATCH)),
            terminated=jax.random.bernoulli(keys[3], 0.1, (runs, BATCH)),
            next_obs=jax.random.normal(keys[4], (runs, BATCH, OBS)),
        )
        weights = jnp.ones((runs, BATCH))
        first = {}
        for name, (fused, kernel) in paths.items():
            row = measure(runs, name, fused, kernel, (batch, weights, hps), first, args)
            print(row, flush=True)


if __name__ == "__main__":
    main()
