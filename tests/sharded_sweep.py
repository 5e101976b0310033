"""Run by tests/test_sharding.py in a subprocess with 4 forced host devices."""

import dataclasses
import json
import sys

import jax
import numpy as np

from fper_jax import loop, presets, sharding

config = dataclasses.replace(
    presets.CARTPOLE,
    hidden=(128, 128),
    total_steps=400,
    eval_every=200,
    eval_episodes=2,
    capacity=200,
    learning_starts=50,
    target_period=50,
)
specs = loop.sweep_specs(["per", "fper_lp"], [0.9], range(3))  # 6 runs: padding on 4 devices
keys, hps = loop.sweep_inputs(config, specs)
out = {"n_devices": len(jax.devices())}
for n_devices in (1, 4):
    mesh = sharding.runs_mesh(n_devices)
    n_padded = sharding.padded_size(len(specs), mesh)
    init, run = loop.make_sweep(config, mesh=mesh)
    keys_in, hps_in = sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh)
    states, metrics = run(init(keys_in, hps_in), hps_in, config.total_steps)
    leaf = jax.tree.leaves(states.replay)[0]
    out[n_devices] = {
        "padded": n_padded,
        "shards": len(leaf.sharding.device_set),
        "shard_rows": [s.data.shape[0] for s in leaf.addressable_shards],
        "eval_return": sharding.gather(metrics, len(specs)).eval_return.tolist(),
        "loss": sharding.gather(metrics, len(specs)).loss.tolist(),
        "params": float(np.sum(sharding.gather(states.agent, len(specs)).update_count)),
    }
json.dump(out, sys.stdout)
