"""How long the Pallas replay kernels take to compile for a GPU, kernel by kernel (issue 22).

On an H100 (2026-12-21) a walk of 4096 draws in one program tripped XLA's slow-compile alarm
after 2 minutes, and every `replay_kernels=pallas` row was cut by its time limit. Each case here
lowers and compiles one kernel call (the walk or the write, at a batch, branching, capacity and
Triton warp count) in its own subprocess under ``--timeout``, so a slow case costs its timeout
and the table still says which kernel and which shape is slow. On a machine without a GPU the
cases are lowered for CUDA only (no compile: that needs the GPU's Triton).

Usage::

    python experiments/benchmarks/pallas_compile.py --timeout 40
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

# kernel, capacity N, branching K, batch B, Triton warps
CASES = {
    "walk-b32": ("walk", 10_000, 32, 32, 4),
    "walk-b4096": ("walk", 10_000, 32, 4096, 4),
    "write-b32-k32": ("write", 10_000, 32, 32, 4),
    "write-b32-k8": ("write", 10_000, 8, 32, 4),
    "write-b8-k32": ("write", 10_000, 32, 8, 4),
    "write-b32-k32-w8": ("write", 10_000, 32, 32, 8),
}


def one_case(name: str) -> None:
    """Child process: print 'lower_s compile_s' for one case (compile_s -1: not compiled)."""
    import jax
    import jax.numpy as jnp
    from jax.experimental.pallas import triton as pltriton

    from fper_jax.replay import sum_tree
    from fper_jax.replay_kernels import tree_walk

    kernel, capacity, branching, batch, warps = CASES[name]
    tree_walk._TRITON = pltriton.CompilerParams(num_warps=warps, num_stages=1)
    layout = sum_tree.layout(capacity, branching)
    tree = jax.ShapeDtypeStruct((layout.size, 4), jnp.float32)
    floats = jax.ShapeDtypeStruct((batch,), jnp.float32)
    if kernel == "walk":
        fn = jax.jit(lambda t, u: tree_walk.find_prefix_sum(t, layout, u, interpret=False))
        args = (tree, floats)
    else:
        fn = jax.jit(lambda t, i, s, k: tree_walk.update(t, layout, i, s, k, interpret=False))
        args = (tree, jax.ShapeDtypeStruct((batch,), jnp.int32), floats, floats)
    on_gpu = jax.default_backend() == "gpu"
    start = time.perf_counter()
    traced = fn.trace(*args)
    lowered = traced.lower() if on_gpu else traced.lower(lowering_platforms=("cuda",))
    lower_s = time.perf_counter() - start
    compile_s = -1.0
    if on_gpu:
        start = time.perf_counter()
        lowered.compile()
        compile_s = time.perf_counter() - start
    print(f"{lower_s:.2f} {compile_s:.2f}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    p.add_argument("--timeout", type=float, default=40.0, help="seconds per case")
    p.add_argument("--case", help=argparse.SUPPRESS)  # the child's one case
    args = p.parse_args()
    if args.case:
        return one_case(args.case)
    import benchtools  # this folder's timing helpers (the script's folder is on sys.path)

    for line in benchtools.machine_lines():
        print(line)
    print("\n| case | kernel | N | K | B | warps | lower s | compile s |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name in args.cases.split(","):
        kernel, capacity, branching, batch, warps = CASES[name]
        cells = f"| {name} | {kernel} | {capacity:.0e} | {branching} | {batch} | {warps} |"
        try:
            done = subprocess.run(
                [sys.executable, __file__, "--case", name],
                capture_output=True,
                text=True,
                timeout=args.timeout,
            )
        except subprocess.TimeoutExpired:
            print(f"{cells} > {args.timeout:.0f} (cut) | |", flush=True)
            continue
        words = done.stdout.split()
        if done.returncode or len(words) < 2:
            why = " ".join(done.stderr.split()[-30:])[:200]
            print(f"{cells} failed (rc {done.returncode}): {why} | |", flush=True)
            continue
        lower_s, compile_s = words[-2:]
        compile_cell = "not on a GPU" if compile_s == "-1.00" else compile_s
        print(f"{cells} {lower_s} | {compile_cell} |", flush=True)


if __name__ == "__main__":
    main()
