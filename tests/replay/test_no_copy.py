"""No call pattern makes XLA copy a buffer-sized array in the scanned step (issue 24).

A read of the buffer that a later in-place write does not depend on forces XLA's copy insertion
to copy the whole array at every step (1e6 slots: ~130 steps/s instead of thousands). These tests
compile scanned steps at N = 1e6 (compile only, nothing runs) and look for such copies in the
optimized HLO of the loop body.
"""

import math
import re

import jax
import jax.numpy as jnp
import pytest

from fper_jax import replay

CAPACITY = 1_000_000
HP = replay.make_hparams(mu=0.9, alpha=0.6, eps=1e-6, lifetime_pointer=True)


def item(i):
    return {
        "obs": jnp.full(4, i, jnp.float32),
        "action": (i % 2).astype(jnp.int32),
        "reward": jnp.float32(1),
        "done": jnp.float32(0),
    }


def big_copies_in_loop_bodies(hlo: str, min_elements: int) -> list[str]:
    """Copy ops of >= ``min_elements`` elements inside the bodies of while loops."""
    computations, name = {}, None
    for line in hlo.splitlines():
        header = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if header:
            name = header.group(1)
            computations[name] = []
        elif name is not None:
            computations[name].append(line)
    found = []
    for body in set(re.findall(r"body=%?([\w.\-]+)", hlo)):
        for line in computations[body]:
            op = re.search(r"= \w+\[([\d,]*)\]\S* copy(?:-start)?\(", line)
            if op and math.prod(int(d) for d in op.group(1).split(",") if d) >= min_elements:
                found.append(line.strip())
    return found


def td_from_items(smp, state):
    return jnp.abs(smp.items["obs"][:, 0]) * 1e-3 + 1e-3


def td_constant(smp, state):
    return jnp.full(smp.indices.shape, 0.5, jnp.float32)


def td_from_network(smp, state):
    w = jnp.linspace(-1.0, 1.0, 4 * 8).reshape(4, 8)
    return jnp.tanh(smp.items["obs"] @ w).sum(-1) * smp.weights


def scanned_step(with_add, td_fn):
    def step(carry, i):
        s, key = carry
        key, k = jax.random.split(key)
        if with_add:
            s = replay.add(s, item(i), HP)
        smp = replay.sample(s, k, 32, HP, jnp.float32(0.4))
        td = td_fn(smp, s)
        return (replay.update(s, smp.indices, td, HP), key), smp.weights.sum()

    return lambda s, k: jax.lax.scan(step, (s, k), jnp.arange(10))


def compiled_hlo(fn, donate, *args):
    return jax.jit(fn, donate_argnums=0 if donate else ()).lower(*args).compile().as_text()


def test_the_checker_sees_a_copy():
    """An array kept in the carry beside its own updated self is copied in the loop body on
    every backend: the checker must see it. (A read of the array that the write does not depend
    on is copied by XLA:CPU; XLA:GPU orders the read before the write instead.)"""

    def step(carry, i):
        x, _ = carry
        return (x.at[(i * 7) % 1000].set(1.0), x), x[i]

    fn = jax.jit(lambda carry: jax.lax.scan(step, carry, jnp.arange(10)))
    hlo = fn.lower((jnp.zeros(1000), jnp.zeros(1000))).compile().as_text()
    assert big_copies_in_loop_bodies(hlo, 1000)
    assert big_copies_in_loop_bodies(hlo, 1001) == []  # by size


@pytest.mark.parametrize(
    ("with_add", "td_fn", "donate"),
    [
        (True, td_from_items, False),  # the harness
        (True, td_from_items, True),
        (False, td_from_items, False),
        (True, td_constant, False),
        (False, td_constant, True),
        (True, td_from_network, False),
    ],
)
def test_scanned_step_has_no_buffer_copy(with_add, td_fn, donate):
    state = jax.eval_shape(lambda: replay.init(CAPACITY, item(jnp.int32(0))))
    fn = scanned_step(with_add, td_fn)
    hlo = compiled_hlo(fn, donate, state, jax.random.PRNGKey(0))
    assert big_copies_in_loop_bodies(hlo, CAPACITY) == []


def test_vmapped_step_has_no_buffer_copy():
    capacity, runs = 10_000, 4
    state = jax.eval_shape(
        lambda: jax.vmap(lambda _: replay.init(capacity, item(jnp.int32(0))))(jnp.arange(runs))
    )
    fn = jax.vmap(scanned_step(True, td_constant))
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    hlo = compiled_hlo(fn, False, state, keys)
    assert big_copies_in_loop_bodies(hlo, capacity) == []
