"""Run width W: ``sharding.map_runs`` against a numpy reference, how W is chosen, the CLI's
``run_width=`` key and its note. Bit-identity of runs across sweeps: tests/test_sharding.py."""

import contextlib
import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from fper_jax import sharding, train
from fper_jax.cli_config import UsageError, resolve
from fper_jax.config import TrainConfig

RNG = np.random.default_rng(0)
X = RNG.normal(size=(5, 3, 4)).astype(np.float32)  # 5 runs
M = RNG.normal(size=(5, 4, 2)).astype(np.float32)


def one_run(x, m):
    """An unbatched per-run function with a pytree output and a scan inside."""
    total, _ = jax.lax.scan(lambda c, row: (c + row.sum(), None), jnp.zeros(()), x)
    return {"prod": x @ m, "total": total, "count": jnp.int32(x.shape[0])}


@pytest.mark.parametrize("width", [0, 1, 2, 3, 5, 8])
def test_map_runs_matches_numpy_and_drops_the_padding(width):
    out = jax.jit(lambda x, m: sharding.map_runs(one_run, width, x, m))(X, M)
    assert out["prod"].shape == (5, 3, 2) and out["total"].shape == (5,)
    np.testing.assert_allclose(out["prod"], np.einsum("rij,rjk->rik", X, M), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["total"], X.sum(axis=(1, 2)), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(out["count"], np.full(5, 3))


def test_map_runs_pads_with_the_last_run_only():
    """The padded slots of the last group see copies of the last run (never zeros: a zero
    key or buffer could raise in a run's code); the caller never sees them."""
    seen = []

    def record(x):
        jax.debug.callback(lambda v: seen.append(np.asarray(v).copy()), x)
        return x

    jax.jit(lambda x: sharding.map_runs(record, 3, x))(jnp.arange(4.0))
    jax.effects_barrier()
    np.testing.assert_array_equal(
        np.sort(np.concatenate([np.ravel(v) for v in seen])), [0, 1, 2, 3, 3, 3]
    )


def test_default_width_is_1_on_cpu_and_0_for_host_stepped_envs():
    assert jax.default_backend() == "cpu"
    assert sharding.resolve_run_width(None) == 1
    assert sharding.resolve_run_width(None, host_stepped=True) == 0
    assert sharding.resolve_run_width(0, host_stepped=True) == 0
    assert sharding.resolve_run_width(64) == 64


@pytest.mark.parametrize(
    ("value", "host_stepped", "message"),
    [
        (-1, False, "run_width must be an int >= 0 or None, got -1"),
        (True, False, "run_width must be an int >= 0 or None, got True"),
        (
            2,
            True,
            "run_width=2 needs a JAX env; a bridged gym env steps its host pool in one "
            "batch (run_width=0)",
        ),
    ],
)
def test_bad_widths_are_refused(value, host_stepped, message):
    with pytest.raises(ValueError) as e:
        sharding.resolve_run_width(value, host_stepped)
    assert str(e.value) == message


def test_train_config_refuses_a_negative_width():
    with pytest.raises(ValueError, match=r"^run_width must be an int >= 0 or None, got -3$"):
        TrainConfig(run_width=-3).validate()


def test_width_note_only_where_runs_share_a_device_in_one_batch():
    assert sharding.width_note(1, 6, 1) is None
    assert sharding.width_note(3, 6, 1) is None
    assert sharding.width_note(0, 4, 4) is None  # one run per device: each run is alone
    assert sharding.width_note(0, 6, 4) == (
        "note: run_width=0 vmaps 2 runs per device together, so a run's floats depend on "
        "this sweep's shape (seed=k seeds=1 need not reproduce run k; run_width=1 would)"
    )


def test_cli_records_the_resolved_width(tmp_path):
    plan = resolve(["total_steps=2000", f"out={tmp_path / 'a'}"])
    assert plan.config.run_width == 1 and plan.settings["run_width"] == 1
    plan = resolve(["total_steps=2000", "run_width=0", f"out={tmp_path / 'b'}"])
    assert plan.config.run_width == 0 and plan.settings["run_width"] == 0
    with pytest.raises(UsageError) as e:
        resolve(["env=lunarlander", "run_width=1", f"out={tmp_path / 'c'}"])
    assert str(e.value).startswith("run_width=1 needs a JAX env")
    with pytest.raises(UsageError) as e:
        resolve(["run_width=-1", f"out={tmp_path / 'd'}"])
    assert str(e.value) == "run_width must be an int >= 0 or None, got -1"


def test_resume_of_a_folder_from_before_run_width_keeps_one_batch(tmp_path):
    """Such a folder's runs were vmapped in one batch; the resumed chunks must be too."""
    folder = tmp_path / "old"
    settings = dict(resolve(["total_steps=2000", f"out={folder}"]).settings)
    folder.mkdir()
    del settings["run_width"]
    (folder / "config.yaml").write_text(yaml.safe_dump(settings))
    assert resolve([f"resume={folder}"]).config.run_width == 0
    settings["run_width"] = 1
    (folder / "config.yaml").write_text(yaml.safe_dump(settings))
    assert resolve([f"resume={folder}"]).config.run_width == 1


def test_cli_prints_the_note_for_a_one_batch_sweep(tmp_path):
    argv = [
        "hidden=[8]",
        "total_steps=20",
        "eval_every=20",
        "capacity=50",
        "batch_size=8",
        "learning_starts=10",
        "eval_episodes=1",
        "seeds=2",
        "variant=per",
        "devices=1",
    ]
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = train.main([*argv, "run_width=0", f"out={tmp_path / 'run'}"])
    assert code == 0
    notes = [line for line in err.getvalue().splitlines() if line.startswith("note: ")]
    assert notes == [sharding.width_note(0, 2, 1)], err.getvalue()[-500:]
