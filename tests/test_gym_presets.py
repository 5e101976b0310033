"""`gym:<id>`: the preset by action space and the threshold from the env's own spec."""

import contextlib
import io
import json

import pytest

from fper_jax import train
from fper_jax.cli_config import resolve


@pytest.mark.parametrize(
    ("env", "agent", "threshold", "header"),
    [
        (
            "gym:Acrobot-v1",
            "dueling_dqn",
            -100.0,
            "gym:Acrobot-v1: discrete, Dueling DQN preset, threshold -100 from the env spec",
        ),
        (
            "gym:MountainCar-v0",
            "dueling_dqn",
            -110.0,
            "gym:MountainCar-v0: discrete, Dueling DQN preset, threshold -110 from the env spec",
        ),
        (
            "gym:Pendulum-v1",
            "ddpg",
            None,
            "gym:Pendulum-v1: continuous, DDPG preset, no threshold (the env spec has none)",
        ),
    ],
)
def test_gym_ids_take_their_threshold_from_the_env_spec(env, agent, threshold, header, tmp_path):
    plan = resolve([f"env={env}", f"out={tmp_path / 'run'}"])
    assert plan.config.agent == agent
    assert plan.config.threshold == threshold
    assert plan.header == header


def test_threshold_key_still_overrides_the_spec(tmp_path):
    plan = resolve(["env=gym:Acrobot-v1", "threshold=-250", f"out={tmp_path / 'run'}"])
    assert plan.config.threshold == -250.0
    assert plan.header.endswith("Dueling DQN preset, threshold -250")
    plan = resolve(["env=gym:Acrobot-v1", "threshold=null", f"out={tmp_path / 'run'}"])
    assert plan.config.threshold is None and plan.header.endswith("no threshold")


def test_a_run_without_threshold_is_not_judged(tmp_path):
    folder = tmp_path / "pendulum"
    argv = [
        "env=gym:Pendulum-v1",
        "hidden=[16,16]",
        "total_steps=200",
        "eval_every=100",
        "eval_episodes=1",
        "capacity=200",
        "random_steps=50",
        "learning_starts=50",
        "seeds=1",
        "variant=[fper]",
        "compile_cache=none",
        f"out={folder}",
    ]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        assert train.main(argv) == 0
    assert "Pendulum-v1: continuous, DDPG preset, no threshold" in err.getvalue()
    assert "no threshold" in out.getvalue() and "n/a" in out.getvalue()
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["threshold"] is None
    assert summary["runs"][0]["steps_to_threshold"] is None


def test_a_budget_that_learns_nothing_is_warned_about(tmp_path):
    plan = resolve(["total_steps=1000", f"out={tmp_path / 'run'}"])
    assert plan.warnings == (
        "total_steps=1000 is not above learning_starts=1000: no gradient update will run",
    )
    assert resolve([f"out={tmp_path / 'run'}"]).warnings == ()
