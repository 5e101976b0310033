"""Benchmark of one DQN replay step: add 1 transition, sample B, update B priorities.

Buffers compared, each on a pre-filled buffer of N slots (prefill time not counted):

* ``fper_jax``: FPER + lifetime pointer (``make_hparams(mu=0.9, lifetime_pointer=True)``) inside
  a jitted ``lax.scan``; optionally for several tree branchings K (``--branching``).
* ``fper_jax xR``: the same step ``vmap``-ed over R independent runs (``--runs``); steps/s is the
  aggregate over the R runs.
* ``flashbax``: flashbax 0.1.3 ``make_prioritised_flat_buffer`` (add / sample / set_priorities)
  inside a jitted ``lax.scan``, with ``device`` set to the JAX backend in use.
* ``cpprb``: cpprb 11.0 ``PrioritizedReplayBuffer`` in a Python loop (add, sample,
  update_priorities).

The transition is a CartPole DQN one: obs f32[4], action i32, reward f32, terminated bool,
next_obs f32[4]. The TD error fed back is a cheap function of the sampled items, times the IS
weights, so nothing in the step is dead code. Prefills are built directly (vectorised), with the
same random priorities for all three buffers.

Every JAX program is compiled and run once before timing. A timing is ``k`` back-to-back calls of
a scan of ``--chunk`` steps (the buffer state is donated, so it never leaves the device), ended by
``block_until_ready``; ``k`` is picked so one timing lasts >= ``--seconds``; the best of
``--repeats`` timings is reported.

Usage::

    python experiments/benchmarks/replay.py                   # full default run
    python experiments/benchmarks/replay.py --quick           # small, for a 2-core CPU
    python experiments/benchmarks/replay.py --branching 2,8,32,128 --substeps
    python experiments/benchmarks/replay.py --sizes 1e4,1e6 --batches 32 --patterns all

``--patterns`` times call patterns of fper_jax (``PATTERNS``: parts of the step and the ways a
caller computes delta), so that a slowdown that depends on the caller's code shows as a row.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import sys
import time
from collections.abc import Callable
from typing import Any

import benchtools  # this folder's timing helpers (the script's folder is on sys.path)
import jax
import jax.numpy as jnp
import numpy as np

from fper_jax import replay
from fper_jax.replay import sum_tree

ALPHA = 0.6
BETA = 0.4
EPS = 1e-6
MU = 0.9
GAMMA = 0.99


# ----------------------------------------------------------------------------- transitions


def example_transition() -> dict[str, jax.Array]:
    """One CartPole DQN transition (shapes and dtypes only)."""
    return {
        "obs": jnp.zeros((4,), jnp.float32),
        "action": jnp.zeros((), jnp.int32),
        "reward": jnp.zeros((), jnp.float32),
        "terminated": jnp.zeros((), bool),
        "next_obs": jnp.zeros((4,), jnp.float32),
    }


def step_transition(t: jax.Array) -> dict[str, jax.Array]:
    """A cheap, step-dependent transition, so each add writes fresh values."""
    tf = t.astype(jnp.float32)
    obs = jnp.sin(0.01 * tf + jnp.arange(4, dtype=jnp.float32))
    return {
        "obs": obs,
        "action": (t % 2).astype(jnp.int32),
        "reward": jnp.ones((), jnp.float32),
        "terminated": t % 200 == 199,
        "next_obs": obs + 0.01,
    }


def random_transitions(key: jax.Array, n: int) -> dict[str, jax.Array]:
    """``n`` random transitions, every leaf [n, ...]."""
    k_obs, k_act, k_rew, k_term, k_next = jax.random.split(key, 5)
    return {
        "obs": jax.random.normal(k_obs, (n, 4), jnp.float32),
        "action": jax.random.randint(k_act, (n,), 0, 2, jnp.int32),
        "reward": jax.random.uniform(k_rew, (n,), jnp.float32),
        "terminated": jax.random.bernoulli(k_term, 0.05, (n,)),
        "next_obs": jax.random.normal(k_next, (n, 4), jnp.float32),
    }


def td_error(items: dict[str, Any], xp: Any = jnp) -> Any:
    """A stand-in TD error, [B]: r + gamma (1 - d) sum(s') - sum(s) / 2 (jnp or numpy)."""
    reward = xp.reshape(items["reward"], (-1,))
    not_done = 1.0 - xp.reshape(items["terminated"], (-1,)).astype(xp.float32)
    return reward + GAMMA * not_done * items["next_obs"].sum(-1) - 0.5 * items["obs"].sum(-1)


def prefill_data(n: int, seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Host copies of the prefill: transitions, |td| and FPER priorities mu^1 |td| + eps."""
    items = jax.device_get(
        jax.jit(random_transitions, static_argnums=1)(jax.random.PRNGKey(seed), n)
    )
    td_abs = np.abs(np.asarray(td_error(items, np))).astype(np.float32)
    priority = (MU * td_abs + EPS).astype(np.float32)
    return items, td_abs, priority


# ----------------------------------------------------------------------------- timing


# `benchtools.time_calls`: one warm-up call, then the best of ``repeats`` timings of ``k``
# back-to-back calls ended by ``block_until_ready``


# ----------------------------------------------------------------------------- fper_jax


def fper_hparams() -> replay.ReplayHParams:
    return replay.make_hparams(mu=MU, alpha=ALPHA, eps=EPS, lifetime_pointer=True)


def fper_build(
    items: Any,
    td_abs: jax.Array,
    priority: jax.Array,
    capacity: int,
    branching: int,
    chunk: int = 4096,
) -> replay.ReplayState:
    """A full buffer, as if ``capacity`` adds each had one TD update; trees via ``sum_tree``.

    Traceable (jit / vmap it); the trees are written ``chunk`` leaves at a time.
    """
    state = replay.init(capacity, example_transition(), branching)
    lay = state.layout
    scaled = priority**ALPHA
    chunk = min(chunk, capacity)
    n_chunks = -(-capacity // chunk)
    # pad with the last leaf: duplicates carry equal values, as the tree functions require
    index = jnp.minimum(jnp.arange(n_chunks * chunk, dtype=jnp.int32), capacity - 1)

    def write(tree, idx):
        return sum_tree.update(tree, lay, idx, scaled[idx], td_abs[idx]), None

    tree, _ = jax.lax.scan(write, state.tree, index.reshape(n_chunks, chunk))
    stamps = {}
    if hasattr(state, "inserted"):  # absent before the stamps: lets a copy of old code run here
        stamps = dict(
            inserted=jnp.arange(1, capacity + 1, dtype=jnp.int32),
            added=jnp.asarray(capacity, jnp.int32),
        )
    return state.replace(
        items=items,
        priority=priority,
        td_abs=td_abs,
        count=jnp.ones((capacity,), jnp.int32),
        tree=tree,
        max_priority=jnp.maximum(1.0, jnp.max(priority)),
        max_td_abs=jnp.maximum(1.0, jnp.max(td_abs)),
        pointer=sum_tree.pointer(tree),
        cursor=jnp.zeros((), jnp.int32),
        size=jnp.asarray(capacity, jnp.int32),
        newest=jnp.asarray(capacity - 1, jnp.int32),
        **stamps,
    )


def fper_step(
    state: replay.ReplayState, key: jax.Array, t: jax.Array, batch: int, hp: replay.ReplayHParams
) -> tuple[replay.ReplayState, jax.Array]:
    """add 1, sample ``batch``, update ``batch``; returns the new state and sum(td)."""
    state, sample = replay.add_and_sample(state, step_transition(t), key, batch, hp, BETA)
    td = td_error(sample.items) * sample.weights
    state = replay.update(state, sample.indices, td, hp)
    return state, jnp.sum(td)


def make_fper_run(batch: int, chunk: int, runs: int | None) -> Callable[[Any], Any]:
    """Jitted ``carry -> carry`` doing ``chunk`` steps (vmapped over ``runs`` if not None)."""
    hp = fper_hparams()

    def run(carry):
        def body(c, _):
            state, key, t, acc = c
            key, k_sample = jax.random.split(key)
            state, td_sum = fper_step(state, k_sample, t, batch, hp)
            return (state, key, t + 1, acc + td_sum), None

        carry, _ = jax.lax.scan(body, carry, None, length=chunk)
        return carry

    if runs is not None:
        run = jax.vmap(run)
    return jax.jit(run, donate_argnums=0)


def with_kernels(state: replay.ReplayState, kernels: str) -> replay.ReplayState:
    """The buffer with its tree's write and walk run by ``kernels`` (built by the jax path)."""
    return state.replace(layout=dataclasses.replace(state.layout, kernels=kernels))


def bench_fper(
    capacity: int, batch: int, branching: int, args: argparse.Namespace, runs: int | None = None
) -> float:
    items, td_abs, priority = prefill_data(capacity)
    if runs is None:
        build = jax.jit(fper_build, static_argnums=(3, 4))
        state = with_kernels(build(items, td_abs, priority, capacity, branching), args.kernels)
        carry = (state, jax.random.PRNGKey(1), jnp.zeros((), jnp.int32), jnp.zeros(()))
    else:
        # every run gets its own permutation of the same prefill, and its own key
        perms = jax.vmap(lambda k: jax.random.permutation(k, capacity))(
            jax.random.split(jax.random.PRNGKey(2), runs)
        )

        def build_one(perm):
            return fper_build(
                jax.tree.map(lambda x: jnp.asarray(x)[perm], items),
                jnp.asarray(td_abs)[perm],
                jnp.asarray(priority)[perm],
                capacity,
                branching,
            )

        state = jax.jit(jax.vmap(build_one))(perms)
        state = with_kernels(state, args.kernels)
        carry = (
            state,
            jax.random.split(jax.random.PRNGKey(1), runs),
            jnp.zeros((runs,), jnp.int32),
            jnp.zeros((runs,)),
        )
    benchtools.block(carry)
    run = make_fper_run(batch, args.chunk, runs)
    rate = benchtools.time_calls(
        run, carry, args.chunk * (runs or 1), args.seconds, args.repeats
    ).rate
    return rate


# ----------------------------------------------------------------------------- call patterns

# A caller's step is some of add / sample / update in this order, with delta from one of:
#   items: a cheap function of the sampled items (the issue-24 harness); const: a constant,
#   so update depends on sample only through the indices; weighted: items x IS weights;
#   mlp: a small Q-network's TD error on the sampled items, after one SGD step on them (as
#   our loop does). "update" alone writes random slots. Every pattern is a scan body
#   ``(state, key, t, acc, params) -> same``; a cliff in any of them shows as a row.
PATTERNS = (
    "add",
    "sample",
    "update",
    "add+sample",
    "add+update",
    "sample+update:items",
    "sample+update:const",
    "add+sample+update:items",
    "add+sample+update:const",
    "add+sample+update:weighted",
    "add+sample+update:mlp",
)
MLP_HIDDEN = 32


def mlp_init(key: jax.Array) -> dict[str, jax.Array]:
    """A 4 -> MLP_HIDDEN -> 2 Q-network's parameters."""
    k1, k2 = jax.random.split(key)
    return {
        "w1": jax.random.normal(k1, (4, MLP_HIDDEN)) * 0.5,
        "b1": jnp.zeros((MLP_HIDDEN,)),
        "w2": jax.random.normal(k2, (MLP_HIDDEN, 2)) * 0.1,
        "b2": jnp.zeros((2,)),
    }


def mlp_td(params: dict[str, jax.Array], items: dict[str, Any]) -> jax.Array:
    """DQN TD errors [B] of the Q-network on the sampled items."""

    def q(obs):
        return jnp.tanh(obs @ params["w1"] + params["b1"]) @ params["w2"] + params["b2"]

    not_done = 1.0 - items["terminated"].astype(jnp.float32)
    target = items["reward"] + GAMMA * not_done * jnp.max(q(items["next_obs"]), -1)
    q_taken = jnp.take_along_axis(q(items["obs"]), items["action"][:, None], -1)[:, 0]
    return jax.lax.stop_gradient(target) - q_taken


def pattern_body(pattern: str, capacity: int, batch: int, hp: replay.ReplayHParams):
    """The scan body of one call pattern (see ``PATTERNS``)."""
    parts, _, td_kind = pattern.partition(":")
    parts = parts.split("+")

    def body(c, _):
        state, key, t, acc, params = c
        key, k_sample, k_idx = jax.random.split(key, 3)
        if "add" in parts:
            state = replay.add(state, step_transition(t), hp)
        if "sample" in parts:
            s = replay.sample(state, k_sample, batch, hp, BETA)
            acc = acc + jnp.sum(s.weights)
            if td_kind == "items":
                td = jnp.abs(s.items["obs"][:, 0]) * 1e-3 + 1e-3
            elif td_kind == "const":
                td = jnp.full((batch,), 0.5, jnp.float32)
            elif td_kind == "weighted":
                td = td_error(s.items) * s.weights
            elif td_kind == "mlp":

                def loss(p):
                    return jnp.mean(s.weights * mlp_td(p, s.items) ** 2)

                grads = jax.grad(loss)(params)
                params = jax.tree.map(lambda p, g: p - 1e-3 * g, params, grads)
                td = mlp_td(params, s.items)
            else:
                td = td_error(s.items)
                acc = acc + jnp.sum(td)
            indices = s.indices
        else:
            indices = jax.random.randint(k_idx, (batch,), 0, capacity)
            td = jnp.sin(indices.astype(jnp.float32) + acc)
            acc = acc + 1e-3
        if "update" in parts:
            state = replay.update(state, indices, td, hp)
        return (state, key, t + 1, acc, params), None

    return body


def make_pattern_run(
    pattern: str, capacity: int, batch: int, chunk: int, donate: bool = True
) -> Callable[[Any], Any]:
    """Jitted ``carry -> carry`` doing ``chunk`` steps of ``pattern``."""
    body = pattern_body(pattern, capacity, batch, fper_hparams())

    def run(carry):
        return jax.lax.scan(body, carry, None, length=chunk)[0]

    return jax.jit(run, donate_argnums=0 if donate else ())


def pattern_carry(state: replay.ReplayState) -> tuple:
    return (
        state,
        jax.random.PRNGKey(1),
        jnp.zeros((), jnp.int32),
        jnp.zeros(()),
        mlp_init(jax.random.PRNGKey(7)),
    )


def bench_patterns(
    capacity: int, batch: int, branching: int, args: argparse.Namespace, patterns: list[str]
) -> dict[str, float]:
    """Steps/s of each call pattern on a full buffer of ``capacity`` slots."""
    items, td_abs, priority = prefill_data(capacity)
    build = jax.jit(fper_build, static_argnums=(3, 4))
    out = {}
    for pattern in patterns:
        state = build(items, td_abs, priority, capacity, branching)
        run = make_pattern_run(pattern, capacity, batch, args.chunk, donate=not args.no_donate)
        out[pattern] = benchtools.time_calls(
            run, pattern_carry(state), args.chunk, args.seconds, args.repeats
        ).rate
    return out


# ----------------------------------------------------------------------------- flashbax


def flashbax_buffer(capacity: int, batch: int):
    import flashbax as fbx

    device = jax.default_backend()
    device = device if device in ("cpu", "gpu", "tpu") else "cpu"
    return fbx.make_prioritised_flat_buffer(
        max_length=capacity,
        min_length=1,
        sample_batch_size=batch,
        priority_exponent=ALPHA,
        device=device,
    )


def flashbax_build(buffer, items: dict[str, np.ndarray], priority: np.ndarray):
    """A full flashbax state after ``capacity`` adds, built directly (O(N), no adds).

    After exactly N single adds the cursor is back at 0 and the item starting at slot N - 1 (it
    would wrap onto the oldest slot 0) is invalid, with priority 0; every other item i holds
    p_i^alpha. ``check_flashbax_build`` verifies this layout against real adds.
    """
    capacity = priority.shape[0]
    state = buffer.init(jax.tree.map(lambda x: x[0], items))
    tree = state.sum_tree_state
    depth = tree.tree_depth
    level = np.zeros(2**depth, np.float64)
    level[:capacity] = priority.astype(np.float64) ** ALPHA
    level[capacity - 1] = 0.0
    levels = [level]
    while levels[-1].shape[0] > 1:
        levels.append(levels[-1].reshape(-1, 2).sum(-1))
    nodes = np.concatenate(levels[::-1]).astype(np.asarray(tree.nodes).dtype)
    assert nodes.shape == tree.nodes.shape, (nodes.shape, tree.nodes.shape)
    tree = tree.replace(
        nodes=jnp.asarray(nodes),
        max_recorded_priority=jnp.asarray(
            max(1.0, float(priority.max())), tree.max_recorded_priority.dtype
        ),
    )
    experience = jax.tree.map(
        lambda buf, x: jnp.asarray(x, buf.dtype)[None], state.experience, items
    )
    return state.replace(
        experience=experience,
        sum_tree_state=tree,
        current_index=jnp.zeros_like(state.current_index),
        is_full=jnp.ones_like(state.is_full),
        running_index=jnp.asarray(capacity, state.running_index.dtype),
    )


def check_flashbax_build(capacity: int = 40) -> None:
    """The direct flashbax prefill equals ``capacity`` real adds (all priorities = 1)."""
    buffer = flashbax_buffer(capacity, 4)
    items = jax.device_get(random_transitions(jax.random.PRNGKey(3), capacity))
    state = buffer.init(jax.tree.map(lambda x: x[0], items))

    def add(s, x):
        return buffer.add(s, x), None

    real, _ = jax.jit(lambda s, xs: jax.lax.scan(add, s, xs))(state, items)
    direct = flashbax_build(buffer, items, np.ones(capacity, np.float32))
    for a, b in zip(jax.tree.leaves(real), jax.tree.leaves(direct), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def make_flashbax_run(buffer, chunk: int, capacity: int) -> Callable[[Any], Any]:
    def run(carry):
        def body(c, _):
            state, key, t, acc = c
            key, k_sample = jax.random.split(key)
            state = buffer.add(state, step_transition(t))
            sample = buffer.sample(state, k_sample)
            weights = (capacity * sample.probabilities) ** -BETA
            weights = weights / jnp.max(weights)
            td = td_error(sample.experience.first) * weights
            state = buffer.set_priorities(state, sample.indices, jnp.abs(td) + EPS)
            return (state, key, t + 1, acc + jnp.sum(td)), None

        carry, _ = jax.lax.scan(body, carry, None, length=chunk)
        return carry

    return jax.jit(run, donate_argnums=0)


def bench_flashbax(capacity: int, batch: int, args: argparse.Namespace) -> float | str:
    start = time.perf_counter()
    items, _, priority = prefill_data(capacity)
    buffer = flashbax_buffer(capacity, batch)
    state = flashbax_build(buffer, items, priority)
    benchtools.block(state)
    prefill_s = time.perf_counter() - start
    if prefill_s > args.peer_cap:
        return f"skipped (prefill > {args.peer_cap:.0f} s)"
    carry = (state, jax.random.PRNGKey(1), jnp.zeros((), jnp.int32), jnp.zeros(()))
    run = make_flashbax_run(buffer, args.chunk, capacity)
    rate = benchtools.time_calls(run, carry, args.chunk, args.seconds, args.repeats).rate
    return rate


# ----------------------------------------------------------------------------- cpprb


def bench_cpprb(capacity: int, batch: int, args: argparse.Namespace) -> float:
    import cpprb

    items, _, priority = prefill_data(capacity)
    rb = cpprb.PrioritizedReplayBuffer(
        capacity,
        {
            "obs": {"shape": 4, "dtype": np.float32},
            "act": {"dtype": np.int32},
            "rew": {"dtype": np.float32},
            "next_obs": {"shape": 4, "dtype": np.float32},
            "done": {"dtype": np.bool_},
        },
        alpha=ALPHA,
        eps=EPS,
    )
    rb.add(
        obs=items["obs"],
        act=items["action"],
        rew=items["reward"],
        next_obs=items["next_obs"],
        done=items["terminated"],
        priorities=priority,
    )
    fresh = jax.device_get(jax.vmap(step_transition)(jnp.arange(1024)))
    stream = [
        {
            k: fresh[name][i]
            for k, name in (
                ("obs", "obs"),
                ("act", "action"),
                ("rew", "reward"),
                ("next_obs", "next_obs"),
                ("done", "terminated"),
            )
        }
        for i in range(1024)
    ]

    def step(i: int) -> None:
        rb.add(**stream[i % 1024])
        s = rb.sample(batch, beta=BETA)
        items = {
            "obs": s["obs"],
            "reward": s["rew"],
            "terminated": s["done"],
            "next_obs": s["next_obs"],
        }
        td = td_error(items, np) * s["weights"]
        rb.update_priorities(s["indexes"], np.abs(td) + EPS)

    return benchtools.time_python_steps(step, args.seconds, args.repeats, calibrate=200)


# ----------------------------------------------------------------------------- report


def _fmt_rate(x: float | str) -> str:
    return x if isinstance(x, str) else f"{x:,.0f}"


def _fmt_ratio(x: float | str, ref: float | str | None) -> str:
    if isinstance(x, str) or ref is None or isinstance(ref, str):
        return "–"
    return f"{x / ref:.2f}x"


def header() -> str:
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", str(dev))
    lines = [
        "# Replay step benchmark: add 1, sample B, update B",
        "",
        f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"- device: {jax.default_backend()} / {kind} (x{jax.device_count()}); host "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        f"- jax {jax.__version__}, jaxlib {getattr(jax.lib, '__version__', '?')}, "
        f"python {platform.python_version()}, fper_jax from {os.path.dirname(replay.__file__)}",
        f"- command: {' '.join(sys.argv)}",
    ]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1e3,1e4,1e5,1e6", help="buffer capacities N")
    p.add_argument("--batches", default="32,256", help="batch sizes B")
    p.add_argument("--peers", default="flashbax,cpprb", help="comma list, '' for none")
    p.add_argument(
        "--branching",
        default=str(sum_tree.DEFAULT_BRANCHING),
        help="fper_jax tree branchings K, e.g. 2,8,32,128",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="R for the vmapped fper_jax row (default 1024 on GPU/TPU, 64 on CPU; 0 to skip)",
    )
    p.add_argument("--runs-at", default="1e4x32", help="NxB settings for the vmapped row")
    p.add_argument(
        "--kernels", default="jax", choices=("jax", "pallas"), help="fper_jax tree kernels"
    )
    p.add_argument("--seconds", type=float, default=0.5, help="min length of one timing")
    p.add_argument("--repeats", type=int, default=3, help="timings per setting; best reported")
    p.add_argument("--chunk", type=int, default=128, help="steps per jitted scan call")
    p.add_argument(
        "--peer-cap",
        type=float,
        default=60.0,
        help="skip flashbax where its prefill takes longer (s)",
    )
    p.add_argument(
        "--patterns",
        default="",
        help="also time fper_jax call patterns (comma list of PATTERNS, or 'all') for each K",
    )
    p.add_argument(
        "--substeps", action="store_true", help="shorthand for --patterns add,sample,update"
    )
    p.add_argument(
        "--no-donate", action="store_true", help="run the pattern scans without donation"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="short timings and small R (a smoke run on a small CPU)",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.seconds, args.repeats, args.chunk = 0.1, 1, 32
        if args.runs is None:
            args.runs = 8
    if args.runs is None:
        args.runs = 64 if jax.default_backend() == "cpu" else 1024
    if args.substeps and not args.patterns:
        args.patterns = "add,sample,update"
    args.patterns = list(PATTERNS) if args.patterns == "all" else _names(args.patterns)
    unknown = sorted(set(args.patterns) - set(PATTERNS))
    if unknown:
        p.error(f"unknown patterns {unknown}; choose from {', '.join(PATTERNS)}")
    return args


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def _ints(text: str) -> list[int]:
    return [int(float(x)) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    sizes, batches, ks = _ints(args.sizes), _ints(args.batches), _ints(args.branching)
    peers = [x.strip() for x in args.peers.split(",") if x.strip()]
    runs_at = [tuple(_ints(s.replace("x", ","))) for s in args.runs_at.split(",") if s]
    print(header(), flush=True)
    print(flush=True)
    if "flashbax" in peers:
        check_flashbax_build()

    rows: list[tuple[str, int, int, float | str]] = []

    def log(name, n, b, rate):
        rows.append((name, n, b, rate))
        print(f"  {name:>18} N={n:>8,} B={b:>4}: {_fmt_rate(rate)} steps/s", flush=True)

    for n in sizes:
        for b in batches:
            if "cpprb" in peers:
                log("cpprb", n, b, bench_cpprb(n, b, args))
            if "flashbax" in peers:
                log("flashbax", n, b, bench_flashbax(n, b, args))
            for k in ks:
                log(f"fper_jax K={k}", n, b, bench_fper(n, b, k, args))
            if args.runs and (n, b) in runs_at:
                k = sum_tree.DEFAULT_BRANCHING if sum_tree.DEFAULT_BRANCHING in ks else ks[0]
                log(f"fper_jax K={k} x{args.runs}", n, b, bench_fper(n, b, k, args, runs=args.runs))

    print()
    print("| buffer | N | B | steps/s | vs cpprb | vs flashbax |")
    print("|---|---:|---:|---:|---:|---:|")
    refs = {(name, n, b): r for name, n, b, r in rows}
    for name, n, b, rate in rows:
        print(
            f"| {name} | {n:,} | {b} | {_fmt_rate(rate)} | "
            f"{_fmt_ratio(rate, refs.get(('cpprb', n, b)))} | "
            f"{_fmt_ratio(rate, refs.get(('flashbax', n, b)))} |"
        )
    print("\nfper_jax xR rows are aggregate steps/s over R vmapped runs.")

    fper = [r for r in rows if r[0].startswith("fper_jax") and " x" not in r[0]]
    if fper and len(sizes) > 1:
        print("\nScaling, steps/s at the smallest N over steps/s at the largest N:")
        for name in dict.fromkeys(r[0] for r in fper):
            for b in batches:
                got = {n: r for nm, n, bb, r in fper if nm == name and bb == b}
                lo, hi = min(got), max(got)
                print(f"  {name} B={b}: N={lo:,} -> N={hi:,}: {got[lo] / got[hi]:.2f}x slower")

    if args.patterns:
        donation = "not donated" if args.no_donate else "donated"
        print(f"\nCall patterns, fper_jax steps/s ({donation} state; see PATTERNS):")
        lo, hi = min(sizes), max(sizes)
        print("| K | B | pattern | " + " | ".join(f"N={n:,}" for n in sizes) + " | slowdown |")
        print("|---:|---:|---|" + "---:|" * len(sizes) + "---:|")
        for k in ks:
            for b in batches:
                got = {n: bench_patterns(n, b, k, args, args.patterns) for n in sizes}
                for pattern in args.patterns:
                    cells = " | ".join(f"{got[n][pattern]:,.0f}" for n in sizes)
                    ratio = got[lo][pattern] / got[hi][pattern]
                    print(f"| {k} | {b} | {pattern} | {cells} | {ratio:.2f}x |", flush=True)
        if len(sizes) > 1:
            print(f"\nslowdown: steps/s at N={lo:,} over steps/s at N={hi:,}.")


if __name__ == "__main__":
    main()
