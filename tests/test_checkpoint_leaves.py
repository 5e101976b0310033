"""Checkpointed states drop zero-size leaves (orbax refuses them) and get them back."""

import jax
import numpy as np

from fper_jax.train import _storable, _unstorable


def test_zero_size_leaves_round_trip():
    state = {
        "a": np.arange(6.0).reshape(2, 3),
        "act": np.zeros((2, 0), np.float32),
        "n": np.int32(3),
    }
    stored = _storable(state)
    assert all(np.size(v) for v in stored.values())
    assert len(stored) == 2
    rebuilt = _unstorable(stored, jax.eval_shape(lambda: state))
    assert jax.tree.structure(rebuilt) == jax.tree.structure(state)
    np.testing.assert_array_equal(rebuilt["a"], state["a"])
    assert rebuilt["act"].shape == (2, 0) and rebuilt["act"].dtype == np.float32
    assert int(rebuilt["n"]) == 3
