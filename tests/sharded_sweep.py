"""Run by tests/test_sharding.py in a subprocess with 4 forced host devices.

Prints JSON: for each case (a sweep of some runs at a run width on some devices), every run's
metric rows and a hash of its final agent parameters, plus how the runs axis was sharded.
Usage: ``python tests/sharded_sweep.py [width ...]`` ("null": the platform's default), or
``python tests/sharded_sweep.py width0``: what run width 0 on 4 devices gives `width0`'s probe
and sweeps.
"""

import dataclasses
import hashlib
import json
import sys

import jax
import numpy as np

from fper_jax import loop, presets, sharding
from fper_jax.agents.base import any_run

BASE = dataclasses.replace(
    presets.CARTPOLE.config,
    hidden=(64, 64),  # at this width XLA:CPU's bias-gradient sum depends on the vmap width
    total_steps=300,
    eval_every=150,
    eval_episodes=2,
    capacity=200,
    learning_starts=50,
    target_period=50,
)
SPECS = loop.sweep_specs(["per", "fper"], [0.9], range(3))  # 6 runs: padding on 4 devices


def params_hash(agent_state, i: int) -> str:
    """sha256 over the bytes of every leaf of run i's agent state (params, targets, optimizer)."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(agent_state):
        digest.update(np.ascontiguousarray(np.asarray(leaf)[i]).tobytes())
    return digest.hexdigest()


def run_sweep(config, specs, n_devices: int) -> dict:
    mesh = sharding.runs_mesh(n_devices)
    n_padded = sharding.padded_size(len(specs), mesh)
    init, run = sweep_fns(config, n_devices)
    keys, hps = loop.sweep_inputs(presets.CARTPOLE.traced, specs)
    keys, hps = sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh)
    states, metrics = run(init(keys, hps), hps, config.total_steps)
    leaf = jax.tree.leaves(states.replay)[0]
    metrics = sharding.gather(metrics, len(specs))
    agent = sharding.gather(states.agent, len(specs))
    return {
        "padded": n_padded,
        "shards": len(leaf.sharding.device_set),
        "shard_rows": [s.data.shape[0] for s in leaf.addressable_shards],
        "runs": {
            f"{s.variant}/{s.seed}": {
                "eval_return": metrics.eval_return[i].tolist(),
                "train_return": metrics.train_return[i].tolist(),
                "loss": metrics.loss[i].tolist(),
                "params": params_hash(agent, i),
            }
            for i, s in enumerate(specs)
        },
    }


_SWEEPS: dict = {}


def sweep_fns(config, n_devices: int):
    """One compiled (init, run) per (config, devices): sweeps of the same size share it."""
    key = (config, n_devices)
    if key not in _SWEEPS:
        _SWEEPS[key] = loop.make_sweep(config, mesh=sharding.runs_mesh(n_devices))
    return _SWEEPS[key]


def main(widths: list[int | None]) -> dict:
    """Per width: the 6-run sweep on 1 device, in reverse order, on 4 devices (default width
    only), every run alone, and two runs together.

    Compiled programs are few (each compile takes tens of seconds on 2 cores): a lone run on 4
    devices pads to 4 runs, the same program as the two-run sweep on 4 devices.
    """
    out = {"n_devices": len(jax.devices()), "widths": {}}
    pair = [s for s in SPECS if s.seed == 1]  # seed=1 seeds=1 variant=[per,fper]
    for width in widths:
        config = dataclasses.replace(BASE, run_width=width)
        alone_devices = 1 if width is None else 4  # the default width also on one device
        alone = {}
        for spec in SPECS:  # seed=k seeds=1 variant=v: a sweep of one run
            alone.update(run_sweep(config, [spec], alone_devices)["runs"])
        cases = {
            "six_1": run_sweep(config, SPECS, 1),
            "six_1_reversed": run_sweep(config, SPECS[::-1], 1),  # same program, other slots
            "two_4": run_sweep(config, pair, 4),
        }
        if width is None:
            cases["six_4"] = run_sweep(config, SPECS, 4)
        out["widths"][str(width)] = {**cases, "alone": alone}
    return out


def width0() -> dict:
    """Run width 0 on 4 devices: what a run's vmap sees (its axis size, and "some run of the
    batch" where only run 0 of 8 has the predicate), and the 8-run sweep at widths 0 and 2
    (both a vmap of the 2 runs of each device)."""
    mesh = sharding.runs_mesh(4)

    def probe(pred):
        def one(p):
            return jax.lax.axis_size(sharding.BATCH_AXIS), any_run(p, sharding.BATCH_AXIS)

        return sharding.map_runs(one, 0, pred, axis_name=sharding.BATCH_AXIS)

    pred = sharding.put_runs(np.arange(8) == 0, mesh)
    sizes, some = jax.device_get(sharding.jit_runs(probe, 0, mesh)(pred))
    specs = loop.sweep_specs(["per", "fper"], [0.9], range(4))
    sweeps = {
        str(width): run_sweep(dataclasses.replace(BASE, run_width=width), specs, 4)
        for width in (0, 2)
    }
    return {"axis_size": np.asarray(sizes).tolist(), "any": np.asarray(some).tolist(), **sweeps}


if __name__ == "__main__":
    args = sys.argv[1:] or ["null"]
    if args == ["width0"]:
        json.dump(width0(), sys.stdout)
    else:
        json.dump(main([None if a == "null" else int(a) for a in args]), sys.stdout)
