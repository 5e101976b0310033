"""The RMSprop step of the paper's DQN layer W2 [512, 128]: XLA's gradient kernel and optimizer
kernel against `fper_jax.agents.dense_rmsprop`'s one kernel, at R runs.

What is measured
----------------
Per step of R runs (vmapped), from the layer's inputs x [R, 32, 512] and output gradients
dz [R, 32, 128]:

* ``xla``: g = xᵀ dz (einsum), then the agents' optax RMSprop (`base.make_optimizer`,
  `base.optimizer_step`) of W by g: what `agents.dueling_dqn` compiles today;
* ``fused SPEC``: `dense_rmsprop.dense_rmsprop_step` with the `dense_rmsprop.Kernel` of each
  SPEC of ``--kernels`` (`roofline.parse_kernel`'s ``RxC/wW[/outer|/xla][/lN][/sS]``: tiles
  of R x C, W warps per program, g by outer products or by XLA's fusion, N row tiles per
  program, S pipelining stages), compiled for the GPU; in Pallas' interpreter on a CPU, which
  times nothing useful and only checks the script;
* ``xla + dx`` and ``fused + dx SPEC`` (``--dx-kernels``, tiles spanning W's 128 columns):
  the same, also computing dx = dz Wᵀ [R, 32, 512] (the backward's gradient for the layer
  below; XLA: one more gemm reading W; fused: ``input_grad=True``).

Each call runs ``--steps`` steps in a ``fori_loop`` with W and ν carried (donated, so updated in
place); best of ``--repeats``. The minimal traffic per step: ``fused`` reads x, dz, W, ν and
writes W, ν; ``xla`` also writes g and reads it back; ``+ dx`` writes dx, and for XLA reads W
once more. GB/s = those bytes / time (for a ``/xla`` row too: as if XLA's fusion kept g out of
memory, which it may not).

Usage::

    python experiments/benchmarks/dense_rmsprop.py --runs 1,64,1024
"""

from __future__ import annotations

import argparse

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import roofline

from fper_jax.agents import dense_rmsprop, fused_layers
from fper_jax.agents.base import make_optimizer, optimizer_step

BATCH, FAN_IN, FAN_OUT = 32, 512, 128
F32 = 4


def xla_step(input_grad: bool):
    """One run's step as the agent compiles it: g in memory, then optax's RMSprop; with
    ``input_grad`` also dx = dz Wᵀ (the backward's gradient for the layer below)."""

    def step(x, dz, weight, nu, lr):
        tx = make_optimizer("rmsprop", lr)
        state = fused_layers.with_rmsprop_nu(tx.init({"w": weight}), {"w": nu})
        grad = jnp.einsum("bi,bo->io", x, dz)
        params, state = optimizer_step(tx, {"w": grad}, state, {"w": weight}, lr)
        out = (params["w"], fused_layers.rmsprop_nu(state)["w"])
        return (*out, jnp.einsum("bo,io->bi", dz, weight)) if input_grad else out

    return step


def fused_step(kernel: dense_rmsprop.Kernel, input_grad: bool):
    """One run's step as one kernel (Pallas' interpreter where lowered for a CPU)."""

    def step(x, dz, weight, nu, lr):
        return dense_rmsprop.dense_rmsprop_step(
            x, dz, weight, nu, lr, kernel=kernel, input_grad=input_grad
        )

    return step


def program(step, steps: int):
    """``steps`` vmapped steps as one jitted call of the carry (W, ν[, dx]), donated (dx, when
    carried, is each step's new one: kept, so XLA cannot drop it)."""

    def run(carry, x, dz, lr):
        def body(_, c):
            return jax.vmap(step)(x, dz, c[0], c[1], lr)

        return jax.lax.fori_loop(0, steps, body, carry)

    return jax.jit(run, donate_argnums=0)


def traffic(runs: int, fused: bool, input_grad: bool) -> float:
    """Bytes per step: x, dz in; W, ν in and out; for XLA g out and in; with dx, dx out and for
    XLA one more read of W."""
    matrix = runs * FAN_IN * FAN_OUT * F32
    inputs = runs * BATCH * (FAN_IN + FAN_OUT) * F32
    dx = runs * BATCH * FAN_IN * F32 if input_grad else 0
    return inputs + dx + (4 if fused else 6 + input_grad) * matrix


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="1,64,1024", help="comma list of run counts R")
    p.add_argument("--steps", type=int, default=100, help="steps per timed call")
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--kernels",
        default="64x64/w4,32x128/w4,64x64/w4/outer,32x128/w4/outer,32x128/w4/outer/l4/s2,"
        "64x64/w4/xla",
        help="comma list of fused kernels, RxC/wW[/outer|/xla][/lN][/sS]",
    )
    p.add_argument(
        "--dx-kernels",
        default="32x128/w4,32x128/w4/outer,16x128/w4/outer,32x128/w4/outer/l4/s2,32x128/w4/xla",
        help="the same, with dx (tiles spanning W's 128 columns)",
    )
    args = p.parse_args(argv)
    paths = {}  # name: (step, with dx, the XLA row it is compared with)
    for input_grad, specs in ((False, args.kernels), (True, args.dx_kernels)):
        reference = "xla + dx" if input_grad else "xla"
        paths[reference] = (xla_step(input_grad), input_grad, reference)
        for spec in [s for s in specs.split(",") if s.strip()]:
            kernel = roofline.parse_kernel(spec)
            name = f"fused{' + dx' if input_grad else ''} {spec}"
            paths[name] = (fused_step(kernel, input_grad), input_grad, reference)
    print("# RMSprop step of W2 [512, 128]: XLA's kernels vs one fused kernel\n")
    for line in benchtools.machine_lines():
        print(line)
    print(
        "\n| R | path | µs per step | GB/s (minimal traffic) | max abs diff of W vs its xla row "
        "| max abs diff of ν / max ν |"
    )
    print("|---:|---|---:|---:|---:|---:|")
    for runs in [int(r) for r in args.runs.split(",") if r.strip()]:
        keys = jax.random.split(jax.random.key(0), 3)
        x = jax.nn.relu(jax.random.normal(keys[0], (runs, BATCH, FAN_IN)))
        dz = 1e-2 * jax.random.normal(keys[1], (runs, BATCH, FAN_OUT))
        weight = 0.05 * jax.random.normal(keys[2], (runs, FAN_IN, FAN_OUT))
        lr = jnp.full((runs,), 1e-4, jnp.float32)

        def start(input_grad, weight=weight, x=x):
            carry = (jnp.copy(weight), jnp.zeros_like(weight))
            return (*carry, jnp.zeros_like(x)) if input_grad else carry

        first = {}  # name: (W, ν) after one step
        for name, (step, input_grad, reference) in paths.items():
            try:
                first[name] = program(step, 1)(start(input_grad), x, dz, lr)[:2]
                run = program(step, args.steps)
                timing = benchtools.time_calls(
                    lambda c, run=run, a=(x, dz, lr): run(c, *a),
                    start(input_grad),
                    args.steps,
                    args.seconds,
                    args.repeats,
                )
            except Exception as error:  # a tile Triton does not compile: say so, go on
                lines = str(error).strip().splitlines() or [""]
                failure = f"failed: {type(error).__name__} {lines[0][:120]}"
                print(f"| {runs} | {name} | {failure} | | | |")
                continue
            us = 1e6 / timing.rate
            gbs = traffic(runs, not name.startswith("xla"), input_grad) / (us * 1e-6) / 1e9
            diff = nu_diff = "–"
            if reference in first:  # a flipped sign of a near-zero g moves W by 2 x 10 lr; ν
                # (0.01 g² after one step) shows the gradient's own rounding
                (w, nu), (w_ref, nu_ref) = first[name], first[reference]
                diff = f"{float(jnp.max(jnp.abs(w - w_ref))):.1e}"
                nu_diff = f"{float(jnp.max(jnp.abs(nu - nu_ref)) / jnp.max(nu_ref)):.1e}"
            print(f"| {runs} | {name} | {us:,.1f} | {gbs:,.0f} | {diff} | {nu_diff} |", flush=True)


if __name__ == "__main__":
    main()
