"""The runs axis sharded over 4 (forced) CPU devices gives the per-run results of 1 device.

The subprocess is needed because the device count is fixed when jax starts.
"""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np


def test_sweep_on_4_devices_equals_1_device_and_is_sharded():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    script = pathlib.Path(__file__).with_name("sharded_sweep.py")
    root = pathlib.Path(__file__).parents[1]
    done = subprocess.run(
        [sys.executable, str(script)],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout)
    assert out["n_devices"] == 4
    one, four = out["1"], out["4"]
    assert one["padded"] == 6 and one["shards"] == 1
    assert four["padded"] == 8 and four["shards"] == 4 and four["shard_rows"] == [2, 2, 2, 2]
    np.testing.assert_allclose(four["eval_return"], one["eval_return"], rtol=1e-6)
    # bit-identical: with 128-wide layers XLA:CPU reduces each run's batch in the same order
    # whatever the number of runs per device (at some widths, e.g. 32, it does not)
    assert four["eval_return"] == one["eval_return"]
    assert four["loss"] == one["loss"]
    assert four["params"] == one["params"]
    assert np.asarray(one["eval_return"]).shape == (6, 2)
