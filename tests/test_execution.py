"""`fper_jax.execution`: the command line resolves how a step is computed once, records it, and
refuses a choice the sweep cannot take in one line."""

import pytest

from fper_jax.cli_config import UsageError, resolve

SMALL = ["env=cartpole", "total_steps=2000", "eval_every=1000", "seeds=1"]


def test_the_plan_records_the_resolved_choices(tmp_path):
    plan = resolve([*SMALL, f"out={tmp_path / 'a'}"])
    chosen = {k: plan.settings[k] for k in ("update", "update_kernel", "act_ahead")}
    assert chosen == {"update": "xla", "update_kernel": "narrow", "act_ahead": False}  # a CPU
    assert (plan.settings["replay_ahead"], plan.settings["scan_unroll"]) == (False, 1)
    assert plan.config.execution.update == "xla" and plan.config.execution.resolved
    fused = resolve([*SMALL, "update=fused", "replay_kernels=pallas", f"out={tmp_path / 'b'}"])
    assert fused.config.execution.act_ahead and fused.config.execution.replay_ahead
    assert fused.settings["act_ahead"] is True and fused.settings["update"] == "fused"


@pytest.mark.parametrize(
    "args, message",
    [
        (["update=xla", "act_ahead=true"], "act_ahead=true needs update=fused"),
        (
            ["replay_ahead=true"],
            "replay_ahead=true needs replay_kernels=pallas and batch_size <= 32",
        ),
        (["update=sometimes"], "update='sometimes' is not allowed; expected auto, xla or fused"),
        (["replay_warps=3"], "replay_warps=3 is not allowed; expected a power of two"),
    ],
)
def test_a_choice_the_sweep_cannot_take_is_one_line(tmp_path, args, message):
    with pytest.raises(UsageError) as error:
        resolve([*SMALL, *args, f"out={tmp_path / 'c'}"])
    assert str(error.value) == message
