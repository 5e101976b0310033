"""The staged sweep (training steps, block metrics and evaluation as programs of their own,
compiled in parallel) gives the fused ``run``'s metrics bit for bit, and the program cache's
keys and damaged entries behave. The two-launch CLI test (no tracing on the second) is in
test_compile_cache.py."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import compile_cache, loop, program_cache, programs, sharding
from fper_jax.config import TracedConfig, TrainConfig, sweep_specs
from fper_jax.hparams import sweep_inputs

TINY = TrainConfig(
    env="cartpole",
    total_steps=200,
    eval_every=100,
    eval_episodes=2,
    hidden=(8,),
    capacity=100,
    learning_starts=50,
)


def _inputs(config, mesh):
    specs = sweep_specs(["per", "fper_lp"], [0.9], [0, 1])[:3]  # 3 runs
    keys, hps = sweep_inputs(TracedConfig(), specs)
    n_padded = sharding.padded_size(len(specs), mesh)
    return sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh), n_padded


@pytest.mark.parametrize("run_width", [1, 2])
def test_staged_run_equals_the_fused_run(run_width):
    config = TrainConfig(**{**TINY.__dict__, "run_width": run_width})
    mesh = sharding.runs_mesh(1)
    (keys, hps), n_padded = _inputs(config, mesh)
    fused_init, fused_run = loop.make_sweep(config, mesh=mesh)
    fused_state, fused_metrics = fused_run(fused_init(keys, hps), hps, 200)

    built = []

    def build():
        built.append(1)
        return loop.make_sweep_parts(config, mesh=mesh)

    init, run = programs.staged_sweep(config, mesh, n_padded, build)
    assert built == [1]  # the program cache is off here: the env and programs are built
    shapes = jax.eval_shape(init, keys, hps)
    assert jax.tree.structure(shapes) == jax.tree.structure(fused_state)
    assert [s.shape for s in jax.tree.leaves(shapes)] == [
        x.shape for x in jax.tree.leaves(fused_state)
    ]
    moved = []
    state, metrics = run(init(keys, hps), hps, 200, moved.append)
    if run_width == 1:  # one progress update per train_steps call, a tenth of a block
        assert moved == list(range(10, 201, 10))
    else:  # one per train_block
        assert moved == [100, 200]
    for name in loop.Metrics._fields:
        np.testing.assert_array_equal(
            np.asarray(getattr(metrics, name)), np.asarray(getattr(fused_metrics, name)), name
        )
    assert metrics.eval_return.shape == (3, 2) and np.all(np.isfinite(metrics.eval_return))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(fused_state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="n_steps=150 must be a multiple of eval_every=100"):
        run(state, hps, 150)


def test_progress_steps_divide_the_evaluation_interval():
    assert programs.progress_steps(1000) == 100
    assert programs.progress_steps(100) == 10
    assert programs.progress_steps(90) == 90  # a tenth would be under 10 steps
    assert programs.progress_steps(1005) == 1005  # a tenth would not divide it


@pytest.mark.parametrize(
    ("platform", "n_programs", "cpus", "threads"),
    [
        ("cpu", 4, 64, 1),  # XLA:CPU compiles with threads of its own: one program at a time
        ("gpu", 4, 16, 4),  # one per program
        ("gpu", 3, 16, 3),
        ("gpu", 4, 6, 3),  # two cores per compile
        ("gpu", 4, 2, 1),
        ("gpu", 4, 1, 1),
    ],
)
def test_compile_threads_follow_the_backend_and_the_hosts_cores(
    platform, n_programs, cpus, threads
):
    assert programs.compile_threads(platform, n_programs, cpus) == threads


def test_program_key_covers_config_runs_and_name():
    devices = jax.devices()[:1]
    key = program_cache.program_key("init", TINY, 4, devices)
    assert key == program_cache.program_key("init", TrainConfig(**TINY.__dict__), 4, devices)
    assert key != program_cache.program_key("train_block", TINY, 4, devices)
    assert key != program_cache.program_key("init", TINY, 5, devices)
    other = TrainConfig(**{**TINY.__dict__, "capacity": 101})
    assert key != program_cache.program_key("init", other, 4, devices)


def test_a_damaged_entry_is_removed_and_the_program_compiled_anew(tmp_path):
    compile_cache.enable(tmp_path)
    try:
        compiled = jax.jit(lambda x: {"y": x * 2}).lower(jnp.ones(3)).compile()
        devices = jax.devices()[:1]
        assert program_cache.store("k", compiled)
        entry = tmp_path / "programs" / "k.bin"
        loaded = program_cache.load("k", devices)
        np.testing.assert_array_equal(loaded(jnp.arange(3.0))["y"], [0.0, 2.0, 4.0])

        before = program_cache.counts()["unreadable"]
        data = entry.read_bytes()
        entry.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # one flipped bit
        assert program_cache.load("k", devices) is None and not entry.exists()
        assert program_cache.store("k", compiled)
        entry.write_bytes(entry.read_bytes()[:100])  # truncated
        assert program_cache.load("k", devices) is None and not entry.exists()
        assert program_cache.counts()["unreadable"] == before + 2
        assert program_cache.load("missing", devices) is None
    finally:
        compile_cache.disable()
    assert program_cache.folder() is None and not program_cache.store("k", compiled)


_STORE_AND_LOAD = """
import sys
from pathlib import Path
import jax, jax.numpy as jnp, numpy as np
from fper_jax import compile_cache, program_cache
compile_cache.enable(Path(sys.argv[2]))
if sys.argv[1] == "store":
    f = jax.jit(lambda a: jnp.linalg.cholesky(a @ a.T + 3.0 * jnp.eye(3)))
    compiled, fresh = program_cache.compile_program(f.lower(jnp.ones((3, 3))))
    assert fresh and program_cache.store("chol", compiled)
else:  # a fresh process that has traced no linalg op
    loaded = program_cache.load("chol", jax.devices()[:1])
    print(np.asarray(loaded(jnp.eye(3))).round(4).tolist())
"""


def test_a_loaded_program_that_calls_lapack_runs_in_a_fresh_process(tmp_path):
    """MJX's solver calls LAPACK (Cholesky) through XLA:CPU custom calls; a program loaded
    from the cache in a process that traced no linalg op crashed (SIGSEGV) until the cache
    loaded those kernels first."""

    def launch(mode):
        return subprocess.run(
            [sys.executable, "-c", _STORE_AND_LOAD, mode, str(tmp_path)],
            env={**os.environ, "JAX_PLATFORMS": "cpu"},
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )

    stored = launch("store")
    assert stored.returncode == 0, stored.stderr[-2000:]
    loaded = launch("load")
    assert loaded.returncode == 0, (loaded.returncode, loaded.stderr[-2000:])
    expected = np.linalg.cholesky(np.eye(3) + 3.0 * np.eye(3)).round(4).tolist()
    assert loaded.stdout.strip() == str(expected)
