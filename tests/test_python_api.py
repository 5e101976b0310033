"""`fper_jax.train.run`: the CLI's sweep from Python, with the CLI's keys, errors and results."""

import contextlib
import io

import numpy as np
import pytest

from fper_jax import results, train

TINY = dict(
    hidden=[32, 32],
    total_steps=400,
    eval_every=200,
    capacity=300,
    learning_starts=100,
    eval_episodes=2,
    seeds=2,
    variant=["per", "fper_lp"],
    compile_cache="none",
)
TINY_ARGV = [
    "hidden=[32,32]",
    "total_steps=400",
    "eval_every=200",
    "capacity=300",
    "learning_starts=100",
    "eval_episodes=2",
    "seeds=2",
    "variant=[per,fper_lp]",
    "compile_cache=none",
]


def test_run_returns_the_cli_runs_and_keeps_no_folder_without_out(tmp_path):
    got = train.run(**TINY)
    assert got.out is None
    assert [(r.variant, r.mu, r.seed) for r in got.runs] == [
        ("per", 1.0, 0),
        ("per", 1.0, 1),
        ("fper_lp", np.float32(0.9), 0),
        ("fper_lp", np.float32(0.9), 1),
    ]
    assert got.settings["total_steps"] == 400 and got.settings["hidden"] == [32, 32]
    assert set(got.summary["variants"]) == {"per", "fper_lp"}
    # the same sweep through the command line gives the same numbers
    folder = tmp_path / "cli"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert train.main([*TINY_ARGV, f"out={folder}"]) == 0
    cli = results.load(folder)
    assert cli.summary == got.summary
    for a, b in zip(cli.runs, got.runs, strict=True):
        np.testing.assert_array_equal(a.eval_return, b.eval_return)
        np.testing.assert_array_equal(a.loss, b.loss)
        np.testing.assert_array_equal(a.step, [200, 400])


def test_run_with_out_keeps_the_run_folder(tmp_path):
    folder = tmp_path / "kept"
    got = train.run(**{**TINY, "hidden": (32, 32)}, out=folder)  # tuples are lists
    assert got.out == folder
    assert (folder / "metrics.csv").is_file() and (folder / "config.yaml").is_file()
    assert results.load(folder).summary == got.summary


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        (dict(learning_rate=0.1), "unknown key 'learning_rate'; known keys: env, variant"),
        (dict(mu=1.5), "mu=1.5 is not allowed; expected a number in (0, 1]"),
        (dict(variant=["per", "nope"]), "unknown variant 'nope'; allowed: uniform, per"),
        (dict(seeds="two"), "bad value 'two' for seeds; expected an integer"),
        (dict(lr=-1.0), "lr=-1.0 is not allowed; expected a number in (0, inf)"),
    ],
)
def test_bad_settings_raise_the_cli_message_as_value_error(settings, message):
    with pytest.raises(ValueError) as e:
        train.run(**settings)
    assert str(e.value).startswith(message)
