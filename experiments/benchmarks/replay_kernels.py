"""The sum tree's walk and write as Pallas kernels against the pure-JAX `sum_tree` (issue 22).

One scanned step = one batch write (B priorities, as `update_priorities`) and one sample walk
of B targets, on a tree of N leaves; the step is run ``--steps`` times inside one compiled
`lax.scan`, as the training loop runs it, so the time per step is what a step adds to the loop
(kernel launches included, no host dispatch). Before timing, the kernels' results are checked
on this backend against the reference: the walk's leaves on the reference's tree (mismatches
counted: the kernels may sum in another order; both walks are also counted against a float64
walk of the same float32 leaves) and the tree after a write (largest relative difference of
the sums; the other channels must be equal).

Usage::

    python experiments/benchmarks/replay_kernels.py --sizes 1e4,1e6 --batches 32
"""

from __future__ import annotations

import argparse

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import numpy as np

from fper_jax import replay_kernels
from fper_jax.replay import sum_tree


def make_tree(capacity: int, branching: int, seed: int = 0):
    tree_layout = sum_tree.layout(capacity, branching)
    rng = np.random.default_rng(seed)
    masses = jnp.asarray(rng.lognormal(0.0, 1.0, capacity).astype(np.float32))
    index = jnp.arange(capacity, dtype=jnp.int32)
    tree = jax.jit(sum_tree.update, static_argnums=1)(
        sum_tree.init(tree_layout), tree_layout, index, masses, masses
    )
    return tree, tree_layout


def step_fn(path: str, tree_layout, batch: int, interpret: bool, levels: str = "barrier"):
    """One write of B leaves and one walk of B draws, by ``path`` ('jax' or 'pallas'; the
    write's ``levels`` as in `replay_kernels.update`)."""

    def step(carry, _):
        tree, key = carry
        key, k_index, k_mass, k_target = jax.random.split(key, 4)
        index = jax.random.randint(k_index, (batch,), 0, tree_layout.capacity)
        scaled = jax.random.uniform(k_mass, (batch,), minval=0.1, maxval=2.0)
        if path == "jax":
            tree = sum_tree.update(tree, tree_layout, index, scaled, scaled)
        else:
            tree = replay_kernels.update(
                tree, tree_layout, index, scaled, scaled, interpret=interpret, levels=levels
            )
        total = sum_tree.root(tree)[sum_tree.SUM]
        target = jax.random.uniform(k_target, (batch,)) * total
        if path == "jax":
            leaf = sum_tree.find_prefix_sum(tree, tree_layout, target)
        else:
            leaf = replay_kernels.find_prefix_sum(tree, tree_layout, target, interpret=interpret)
        return (tree, key), leaf[0]

    return step


def exact_walk(tree, tree_layout, target) -> np.ndarray:
    """The leaves of ``target`` by float64 prefix sums of the float32 leaves (no rounding in
    the walk): S(i-1) <= u < S(i)."""
    leaves = np.asarray(tree)[tree_layout.leaf_offset :, sum_tree.SUM].astype(np.float64)
    prefix = np.cumsum(leaves[: tree_layout.capacity])
    leaf = np.searchsorted(prefix, np.asarray(target, np.float64), side="right")
    return np.minimum(leaf, tree_layout.capacity - 1)


def check(
    tree, tree_layout, batch: int, interpret: bool, levels: str = "barrier"
) -> tuple[str, float, bool]:
    """(walk mismatches of 4096 draws: kernel vs reference, reference vs float64, kernel vs
    float64; max relative sum difference after a write; other channels equal) of the kernels
    against the reference, on this backend."""
    key = jax.random.key(1)
    target = jax.random.uniform(key, (4096,)) * sum_tree.root(tree)[sum_tree.SUM]
    ref = jax.jit(sum_tree.find_prefix_sum, static_argnums=1)(tree, tree_layout, target)
    got = replay_kernels.find_prefix_sum(tree, tree_layout, target, interpret=interpret)
    exact = exact_walk(tree, tree_layout, target)
    ref, got = np.asarray(ref), np.asarray(got)
    mismatches = (
        f"{int(np.sum(ref != got))}; {int(np.sum(ref != exact))}; {int(np.sum(got != exact))}"
    )
    index = jax.random.randint(jax.random.key(2), (batch,), 0, tree_layout.capacity)
    scaled = jax.random.uniform(jax.random.key(3), (batch,), minval=0.1, maxval=2.0)
    expected = jax.jit(sum_tree.update, static_argnums=1)(tree, tree_layout, index, scaled, scaled)
    written = replay_kernels.update(
        jnp.array(tree), tree_layout, index, scaled, scaled, interpret=interpret, levels=levels
    )
    expected, written = np.asarray(expected), np.asarray(written)
    rel = np.max(np.abs(written[:, 0] - expected[:, 0]) / np.maximum(np.abs(expected[:, 0]), 1e-30))
    same = bool(np.array_equal(written[:, 1:], expected[:, 1:]))
    return mismatches, float(rel), same


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1e4,1e6", help="capacities N")
    p.add_argument("--batches", default="32", help="batch sizes B")
    p.add_argument("--branching", default="32", help="branching factors K")
    p.add_argument("--steps", type=int, default=1000, help="scanned steps per call")
    p.add_argument("--seconds", type=float, default=0.5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--interpret", action="store_true", help="Pallas interpreter (CPU)")
    p.add_argument("--levels", default="barrier", help="the Pallas write's levels: barrier,match")
    args = p.parse_args()
    interpret = args.interpret or jax.default_backend() == "cpu"
    for line in benchtools.machine_lines():
        print(line)
    print(f"pallas: {'interpreter' if interpret else 'compiled'}; {args.steps} steps per call")
    print(
        "| N | K | B | path | µs per step | walk mismatches / 4096: kernel-ref; ref-f64; "
        "kernel-f64 | max rel. sum diff | other channels equal | compile + first call (s) |"
    )
    print("|---:|---:|---:|---|---:|---:|---:|---|---:|")
    for size in (int(float(s)) for s in args.sizes.split(",")):
        for branching in (int(k) for k in args.branching.split(",")):
            tree, tree_layout = make_tree(size, branching)
            for batch in (int(b) for b in args.batches.split(",")):
                paths = ["jax"] + [f"pallas/{lv}" for lv in args.levels.split(",")]
                for path in paths:
                    cells = ["-", "-", "-"]
                    kind, _, levels = path.partition("/")
                    try:
                        if path != "jax":
                            mism, rel, same = check(tree, tree_layout, batch, interpret, levels)
                            cells = [mism, f"{rel:.1e}", str(same)]
                        step = step_fn(kind, tree_layout, batch, interpret, levels or "barrier")

                        @jax.jit
                        def run(carry, step=step):
                            return jax.lax.scan(step, carry, None, length=args.steps)[0]

                        timing = benchtools.time_calls(
                            run,
                            (jnp.array(tree), jax.random.key(0)),
                            args.steps,
                            args.seconds,
                            args.repeats,
                        )
                        us = 1e6 / timing.rate
                        print(
                            f"| {size:.0e} | {branching} | {batch} | {path} | {us:.1f} | "
                            f"{' | '.join(cells)} | {timing.first_call_s:.1f} |",
                            flush=True,
                        )
                    except Exception as err:  # a kernel that does not lower: say why, go on
                        msg = " ".join(str(err).split())[:300]
                        print(
                            f"| {size:.0e} | {branching} | {batch} | {path} | failed: "
                            f"{type(err).__name__}: {msg} | | | | |",
                            flush=True,
                        )


if __name__ == "__main__":
    main()
