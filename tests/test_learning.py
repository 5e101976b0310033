"""Dueling DQN + FPER + lifetime pointer learns CartPole on the paper's settings."""

import jax
import numpy as np
import pytest

from fper_jax import loop, presets


@pytest.mark.slow  # ~7 min on 2 cores; CI runs it, `-m 'not slow'` skips it locally
def test_fper_pointer_reaches_300_on_cartpole_within_50k_steps_for_4_of_5_seeds():
    config = presets.CARTPOLE.config  # paper settings: 512-128 torso, RMSprop 5e-4, B 32, N 1e4
    specs = loop.sweep_specs(["fper_lp"], [0.9], range(5))
    keys, hps = loop.sweep_inputs(presets.CARTPOLE.traced, specs)
    init, run = loop.make_sweep(config)
    states = init(keys, hps)
    reached = np.zeros(len(specs), bool)
    chunk = 5_000
    for _ in range(config.total_steps // chunk):
        states, metrics = run(states, hps, chunk)
        eval_return = np.asarray(jax.device_get(metrics.eval_return))
        assert np.isfinite(eval_return).all()
        reached |= (eval_return >= config.threshold).any(axis=1)
        if reached.sum() >= 4:
            break
    assert reached.sum() >= 4, f"only seeds {np.flatnonzero(reached)} reached 300"
