"""`make` rejects unknown names and gymnasium ids with one clear line."""

import pytest

from fper_jax import envs


@pytest.mark.parametrize("name", ["cartpol", "gym:", "LunarLander-v3"])
def test_unknown_name_lists_the_names(name):
    with pytest.raises(ValueError) as error:
        envs.make(name)
    message = str(error.value)
    for name in ("cartpole", "halfcheetah", "ant", "lunarlander", "gym:"):
        assert name in message
    assert set(envs.names()) >= {"cartpole", "halfcheetah", "ant", "lunarlander"}


@pytest.mark.parametrize("name", ["gym:NoSuchEnv-v0", "gym:CartPole-v99", "gym:ALE/Pong-v5"])
def test_bad_gymnasium_id_is_a_one_line_value_error(name):
    with pytest.raises(ValueError) as error:
        envs.make(name)
    message = str(error.value)
    assert name.removeprefix("gym:") in message and "\n" not in message
    assert error.value.__cause__ is None and error.value.__suppress_context__


def test_unsupported_action_space_is_a_value_error():
    with pytest.raises(ValueError, match="symmetric"):
        envs.make("gym:CarRacing-v3")
