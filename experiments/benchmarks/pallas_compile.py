"""How long the Pallas replay kernels take to compile for a GPU, kernel by kernel (issue 22).

The GPU benchmarks' `replay_kernels=pallas` rows were all cut by their time limits before
printing a row (RESULTS.md, 2026-12-21). Each case here lowers and compiles one kernel call (the
walk or the write, at a batch, branching, capacity and Triton warp count) in its own subprocess
under ``--timeout``, so a slow case costs its timeout and the table still says which kernel and
which shape is slow. On a machine without a GPU the cases are lowered for CUDA only (no
compile: that needs the GPU's Triton).

Usage::

    python experiments/benchmarks/pallas_compile.py --timeout 30
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

# kernel (write: levels="match" | "barrier"), capacity N, branching K, batch B, Triton warps;
# the writes first (the suspects)
CASES = {
    "write-b32-k32": ("write", 10_000, 32, 32, 4),
    "write-barrier-b32-k32": ("write-barrier", 10_000, 32, 32, 4),
    "write-b8-k32": ("write", 10_000, 32, 8, 4),
    "write-b32-k8": ("write", 10_000, 8, 32, 4),
    "write-b32-k32-w8": ("write", 10_000, 32, 32, 8),
    "walk-b32": ("walk", 10_000, 32, 32, 4),
    "walk-b4096": ("walk", 10_000, 32, 4096, 4),
}


def one_case(name: str) -> None:
    """Child process: print 'backend lower_s' once lowered, then 'compile_s' once compiled
    (on a GPU only), so a parent that cuts it still knows whether it got past lowering."""
    import jax
    import jax.numpy as jnp

    from fper_jax.replay import sum_tree
    from fper_jax.replay_kernels import tree_walk

    kernel, capacity, branching, batch, warps = CASES[name]
    tree_walk.NUM_WARPS = warps
    layout = sum_tree.layout(capacity, branching)
    tree = jax.ShapeDtypeStruct((layout.size, 4), jnp.float32)
    floats = jax.ShapeDtypeStruct((batch,), jnp.float32)
    if kernel == "walk":
        fn = jax.jit(lambda t, u: tree_walk.find_prefix_sum(t, layout, u, interpret=False))
        args = (tree, floats)
    else:
        levels = "barrier" if kernel == "write-barrier" else "match"

        def write(t, i, s, k):
            return tree_walk.update(t, layout, i, s, k, interpret=False, levels=levels)

        fn = jax.jit(write)
        args = (tree, jax.ShapeDtypeStruct((batch,), jnp.int32), floats, floats)
    on_gpu = jax.default_backend() == "gpu"
    start = time.perf_counter()
    traced = fn.trace(*args)
    lowered = traced.lower() if on_gpu else traced.lower(lowering_platforms=("cuda",))
    print(jax.default_backend(), f"{time.perf_counter() - start:.2f}", flush=True)
    if on_gpu:
        start = time.perf_counter()
        lowered.compile()
        print(f"{time.perf_counter() - start:.2f}", flush=True)


def main() -> None:
    raise SystemExit(
        "not ported to fper_jax.execution yet: this benchmark rebound module globals the "
        "library no longer reads (pass TrainConfig.execution / replay.init(warps=) instead)"
    )
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    p.add_argument("--timeout", type=float, default=40.0, help="seconds per case")
    p.add_argument("--case", help=argparse.SUPPRESS)  # the child's one case
    args = p.parse_args()
    if args.case:
        return one_case(args.case)
    # this process holds the GPU too (benchtools asks for its name): leave the memory to the cases
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
    import jax

    backend = jax.default_backend()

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
                timeout=args.timeout,
            )
            out, err, rc = done.stdout, done.stderr, done.returncode
        except subprocess.TimeoutExpired as cut:  # its output so far (bytes, or None)
            out, err, rc = cut.stdout, cut.stderr, None
        lines = (out or b"").decode().split("\n")
        first = lines[0].split()
        if rc is None:
            lower = first[1] if len(first) == 2 else f"> {args.timeout:.0f} (cut)"
            compile_cell = f"> {args.timeout:.0f} (cut)" if len(first) == 2 else ""
        elif rc or len(first) != 2 or first[0] != backend:
            why = " ".join((err or b"").decode().split()[-30:])[:200]
            got = f"on {first[0]}, not {backend}" if len(first) == 2 else f"rc {rc}"
            print(f"{cells} failed ({got}): {why} | |", flush=True)
            continue
        else:
            lower = first[1]
            compile_cell = lines[1].strip() if backend == "gpu" else "not on a GPU"
        print(f"{cells} {lower} | {compile_cell} |", flush=True)


if __name__ == "__main__":
    main()
