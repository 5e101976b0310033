"""A run's result depends on its own setting only, not on the sweep it ran in.

What users compare: per-run eval_return, train_return and loss rows and a hash of every leaf of
the final agent state, for a 6-run sweep on 1 vs 4 (forced CPU) devices, in reverse order, each
run alone (``seed=k seeds=1``) and two runs on their own, at the default run width (1 on CPU)
and at 3 (groups of 3 with padding, runs in every slot of a group); at run width 0 a device's
vmap spans its own runs only. The subprocess is needed because the device count is fixed when
jax starts; XLA_FLAGS is replaced, so the forced count is ours.
"""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

FIELDS = ("eval_return", "train_return", "loss", "params")


def on_four_devices(*args: str) -> dict:
    """tests/sharded_sweep.py's JSON, run with 4 forced CPU devices."""
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    script = pathlib.Path(__file__).with_name("sharded_sweep.py")
    root = pathlib.Path(__file__).parents[1]
    done = subprocess.run(
        [sys.executable, str(script), *args],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def sweeps():
    out = on_four_devices("null", "3")
    assert out["n_devices"] == 4
    return out["widths"]


def test_run_width_0_vmaps_each_device_s_runs_on_that_device():
    """At W = 0 on 4 devices, 8 runs: a run's vmap spans its device's 2 runs (not all 8), a
    collective over it stays on the device (only run 0 has the predicate: only its device's
    runs see "some run"), and the sweep equals W = 2's (the same vmap of 2 a device) bit for
    bit, sharded 2 runs a device."""
    out = on_four_devices("width0")
    assert out["axis_size"] == [2] * 8
    assert out["any"] == [True, True] + [False] * 6
    width0, width2 = out["0"], out["2"]
    assert width0["shard_rows"] == [2, 2, 2, 2]
    assert sorted(width0["runs"]) == sorted(width2["runs"])
    assert_same_runs(width2["runs"], width0["runs"])


def assert_same_runs(reference: dict, got: dict) -> None:
    """Every run of ``got`` has ``reference``'s rows and parameter hash, bit for bit."""
    assert got, "no runs to compare"
    for run, rows in got.items():
        for field in FIELDS:
            want, have = np.asarray(reference[run][field]), np.asarray(rows[field])
            if field == "params":
                assert have == want, f"{run}: final agent state differs"
            else:  # NaN rows (no episode ended, no update yet) compare equal
                np.testing.assert_array_equal(have, want, err_msg=f"{run}.{field}")


@pytest.mark.parametrize("width", ["None", "3"])
def test_sweep_of_6_on_4_devices_equals_1_device(sweeps, width):
    cases = sweeps[width]
    one = cases["six_1"]
    assert one["padded"] == 6 and one["shards"] == 1 and one["shard_rows"] == [6]
    runs = one["runs"]
    assert len(runs) == 6 and all(np.shape(r["eval_return"]) == (2,) for r in runs.values())
    # the learner ran: finite losses in the second block, and the runs differ from each other
    assert all(np.isfinite(r["loss"][1]) for r in runs.values())
    assert len({r["params"] for r in runs.values()}) == 6
    if "six_4" in cases:
        four = cases["six_4"]
        assert four["padded"] == 8 and four["shards"] == 4 and four["shard_rows"] == [2, 2, 2, 2]
        assert_same_runs(runs, four["runs"])


@pytest.mark.parametrize("width", ["None", "3"])
def test_a_run_does_not_depend_on_its_place_in_the_sweep(sweeps, width):
    reversed_runs = sweeps[width]["six_1_reversed"]["runs"]
    assert list(reversed_runs) == list(sweeps[width]["six_1"]["runs"])[::-1]
    assert_same_runs(sweeps[width]["six_1"]["runs"], reversed_runs)


@pytest.mark.parametrize("width", ["None", "3"])
def test_run_alone_equals_the_run_in_a_sweep_of_6(sweeps, width):
    cases = sweeps[width]
    assert sorted(cases["alone"]) == sorted(cases["six_1"]["runs"])
    assert_same_runs(cases["six_1"]["runs"], cases["alone"])


@pytest.mark.parametrize("width", ["None", "3"])
def test_sweep_of_2_equals_its_runs_in_a_sweep_of_6(sweeps, width):
    two = sweeps[width]["two_4"]
    assert two["padded"] == 4 and two["shard_rows"] == [1, 1, 1, 1]
    assert sorted(two["runs"]) == ["fper/1", "per/1"]
    assert_same_runs(sweeps[width]["six_1"]["runs"], two["runs"])
