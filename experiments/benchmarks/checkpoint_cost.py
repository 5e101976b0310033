"""What a checkpoint costs: the old save (gather to host numpy, one orbax item) against
`fper_jax.checkpoints.save` (the sharded arrays as they are, the run record and a sha256 of
every leaf), and what resume's verification adds (`checkpoints.digest` of the restored data).

The state is a CartPole-like sweep state of ``--runs`` runs whose replay buffer holds
``--capacity`` transitions of a 4-float observation (obs, next obs, action, reward, done,
priority, stamps: about 60 bytes per slot), plus ``--params`` float32 parameters per run (twice
over for an optimizer state). One device, synchronous saves; median of ``--repeats``.

Usage::

    python experiments/benchmarks/checkpoint_cost.py --runs 4 --capacity 10000
    python experiments/benchmarks/checkpoint_cost.py --runs 64 --capacity 100000
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np


def sweep_state(runs: int, capacity: int, params: int) -> dict:
    rng = np.random.default_rng(0)

    def f32(*shape):
        return rng.normal(size=(runs, *shape)).astype(np.float32)

    return {
        "params": f32(params),
        "opt": {"mu": f32(params), "nu": f32(params)},
        "replay": {
            "obs": f32(capacity, 4),
            "next_obs": f32(capacity, 4),
            "action": rng.integers(0, 2, size=(runs, capacity), dtype=np.int32),
            "reward": f32(capacity),
            "done": np.zeros((runs, capacity), bool),
            "priority": f32(capacity),
            "added": rng.integers(0, 10**6, size=(runs, capacity), dtype=np.int32),
            "count": rng.integers(0, 9, size=(runs, capacity), dtype=np.int32),
        },
        "key": rng.integers(0, 2**32, size=(runs, 2), dtype=np.uint32),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--capacity", type=int, default=10_000)
    parser.add_argument("--params", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    import orbax.checkpoint as ocp

    from fper_jax import checkpoints, sharding

    mesh = sharding.runs_mesh(1)
    state = sharding.put_runs(sweep_state(args.runs, args.capacity, args.params), mesh)
    metrics = {"eval_return": np.zeros((args.runs, 10), np.float32)}
    settings = {"env": "cartpole", "total_steps": 20_000}
    nbytes = sum(x.nbytes for x in jax.tree.leaves(state))
    times: dict[str, list[float]] = {"old save": [], "new save": [], "digest": []}
    with tempfile.TemporaryDirectory() as scratch:
        options = ocp.CheckpointManagerOptions(
            max_to_keep=2, create=True, enable_async_checkpointing=False
        )
        old = ocp.CheckpointManager(Path(scratch, "old").absolute(), options=options)
        new = checkpoints.open_manager(Path(scratch, "new"))
        for step in range(1, args.repeats + 1):
            start = time.perf_counter()
            host = sharding.gather(state, args.runs)
            tree = {"state": checkpoints.storable(host), "metrics": metrics}
            old.save(step, args=ocp.args.StandardSave(tree))
            times["old save"].append(time.perf_counter() - start)

            start = time.perf_counter()
            checkpoints.save(new, step, state, metrics, settings)
            times["new save"].append(time.perf_counter() - start)

            start = time.perf_counter()
            checkpoints.digest({"state": checkpoints.storable(host), "metrics": metrics})
            times["digest"].append(time.perf_counter() - start)
        old.close()
        new.close()
    print(f"state: {args.runs} runs, capacity {args.capacity}: {nbytes / 2**20:.1f} MiB")
    for name, seconds in times.items():
        print(f"{name:>9}: median {1e3 * statistics.median(seconds):8.1f} ms of {args.repeats}")


if __name__ == "__main__":
    main()
