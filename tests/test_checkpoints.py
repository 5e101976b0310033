"""`fper_jax.checkpoints` on a small fake sweep state: round trip, damaged checkpoints and the
fallback to the newest intact one, the config and process-count checks, old-format folders."""

import asyncio
import gc
import json
import logging
import shutil
import sys
import threading
import types
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from fper_jax import checkpoints, sharding
from fper_jax.cli_config import UsageError

N_RUNS, EVAL_EVERY, CHUNK, TOTAL = 3, 100, 100, 400
SETTINGS = {
    "env": "cartpole",
    "total_steps": TOTAL,
    "hidden": [32, 32],
    "lr": 5e-4,
    "out": "somewhere",
    "resume": None,
    "host_workers": 0,
    "compile_cache": "auto",
}


def fake_state(step: int, n_padded: int = N_RUNS) -> dict:
    """A sweep-like state [n_padded, ...] whose values depend on ``step``."""
    rng = np.random.default_rng(step)
    return {
        "params": {"w": rng.normal(size=(n_padded, 4, 2)).astype(np.float32)},
        "replay": rng.integers(0, 100, size=(n_padded, 16), dtype=np.int32),
        "empty": np.zeros((n_padded, 0), np.float32),  # zero-size: not stored
        "step": np.full((n_padded,), step, np.int32),
    }


def fake_metrics(step: int) -> dict:
    n_evals = step // EVAL_EVERY
    return {
        "eval_return": np.arange(N_RUNS * n_evals, dtype=np.float32).reshape(N_RUNS, n_evals)
        + step,
        "finite": np.ones((N_RUNS, n_evals), bool),
    }


@pytest.fixture
def mesh():
    return sharding.runs_mesh(1)


def write_run(out: Path, mesh, steps=(100, 200, 300), settings=SETTINGS) -> None:
    manager = checkpoints.open_manager(out)
    for step in steps:
        state = sharding.put_runs(fake_state(step), mesh)
        checkpoints.save(manager, step, state, fake_metrics(step), settings)
    manager.close()


def restore(out: Path, mesh, settings=SETTINGS, n_runs=N_RUNS, warnings=None):
    manager = checkpoints.open_manager(out)
    try:
        return checkpoints.restore(
            manager,
            shapes=jax.eval_shape(lambda: fake_state(0, sharding.padded_size(n_runs, mesh))),
            mesh=mesh,
            n_runs=n_runs,
            metrics_template={k: v[:, :0] for k, v in fake_metrics(0).items()},
            settings=settings,
            chunk_steps=CHUNK,
            total_steps=TOTAL,
            eval_every=EVAL_EVERY,
            warn=(warnings.append if warnings is not None else None),
        )
    finally:
        manager.close()


def assert_restored(restored, step: int, n_runs: int = N_RUNS) -> None:
    assert restored.step == step
    expected = jax.tree.map(lambda x: x[:n_runs], fake_state(step))
    got = jax.device_get(restored.state)
    assert jax.tree.structure(got) == jax.tree.structure(expected)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    for name, value in fake_metrics(step).items():
        np.testing.assert_array_equal(restored.metrics[name], value)


def data_files(step_dir: Path, item: str = "sweep") -> list[Path]:
    """The sweep item's OCDBT data files (small arrays sit inline in the B-tree nodes of the
    merged database, larger ones in each process's data files)."""
    return sorted(p for p in (step_dir / item).rglob("*") if p.parent.name == "d")


def test_zero_size_leaves_round_trip():
    state = {
        "a": np.arange(6.0).reshape(2, 3),
        "act": np.zeros((2, 0), np.float32),
        "n": np.int32(3),
    }
    stored = checkpoints.storable(state)
    assert all(np.size(v) for v in stored.values())
    assert len(stored) == 2
    rebuilt = checkpoints.unstorable(stored, jax.eval_shape(lambda: state))
    assert jax.tree.structure(rebuilt) == jax.tree.structure(state)
    np.testing.assert_array_equal(rebuilt["a"], state["a"])
    assert rebuilt["act"].shape == (2, 0) and rebuilt["act"].dtype == np.float32
    assert int(rebuilt["n"]) == 3


def test_round_trip_restores_the_newest(tmp_path, mesh):
    write_run(tmp_path, mesh)
    assert sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir()) == [200, 300]
    warnings = []
    assert_restored(restore(tmp_path, mesh, warnings=warnings), 300)
    assert warnings == []


def test_no_checkpoint_gives_none(tmp_path, mesh):
    assert restore(tmp_path, mesh) is None


def test_record_holds_config_hash_and_digest(tmp_path, mesh):
    write_run(tmp_path, mesh, steps=(100,))
    record = json.loads((tmp_path / "checkpoints/100/run/metadata").read_text())
    config = checkpoints.result_config(SETTINGS)
    assert set(config) == {"env", "total_steps", "hidden", "lr"}  # no out, resume, speed keys
    assert record["config"] == config
    assert record["config_sha256"] == checkpoints.config_sha256(config)
    assert record["process_count"] == 1 and record["n_padded"] == N_RUNS
    stored = {"state": checkpoints.storable(fake_state(100)), "metrics": fake_metrics(100)}
    assert record["digests"] == [checkpoints.digest(stored)]


def test_digest_sees_one_changed_value():
    tree = {"state": checkpoints.storable(fake_state(100)), "metrics": fake_metrics(100)}
    before = checkpoints.digest(tree)
    replay = tree["state"]["leaf_00002"] = tree["state"]["leaf_00002"].copy()
    replay[2, 5] += 1
    assert checkpoints.digest(tree) != before


@pytest.mark.parametrize("damage", ["truncate", "delete data", "delete manifest", "digest"])
def test_damaged_newest_falls_back_with_one_warning(tmp_path, mesh, damage):
    write_run(tmp_path, mesh)
    newest = tmp_path / "checkpoints" / "300"
    if damage == "truncate":
        for path in data_files(newest):
            with open(path, "r+b") as f:
                f.truncate(path.stat().st_size // 2)
    elif damage == "delete data":
        for path in data_files(newest):
            path.unlink()
    elif damage == "delete manifest":
        (newest / "sweep" / "manifest.ocdbt").unlink()
    else:  # readable data that is not what was saved
        path = newest / "run" / "metadata"
        record = json.loads(path.read_text())
        record["digests"] = ["0" * 64]
        path.write_text(json.dumps(record))
    warnings = []
    assert_restored(restore(tmp_path, mesh, warnings=warnings), 200)
    assert len(warnings) == 1 and "\n" not in warnings[0]
    assert warnings[0].startswith("warning: damaged checkpoint (300: ")
    assert warnings[0].endswith("moved to checkpoints_damaged/; resuming from step 200")
    if damage == "digest":
        assert "does not match the digest" in warnings[0]
    # set aside, so that the resumed run can write step 300 again
    assert (tmp_path / "checkpoints_damaged" / "300").is_dir()
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["200"]
    write_run(tmp_path, mesh, steps=(300,))
    assert_restored(restore(tmp_path, mesh), 300)


def test_unreadable_record_falls_back(tmp_path, mesh):
    write_run(tmp_path, mesh)
    (tmp_path / "checkpoints/300/run/metadata").write_text('{"format": 1, "st')
    warnings = []
    assert_restored(restore(tmp_path, mesh, warnings=warnings), 200)
    assert "record cannot be read" in warnings[0]


def test_no_intact_checkpoint_is_one_usage_error(tmp_path, mesh):
    write_run(tmp_path, mesh)
    for step in ("200", "300"):
        for path in data_files(tmp_path / "checkpoints" / step):
            path.write_bytes(b"")
    with pytest.raises(UsageError) as e:
        restore(tmp_path, mesh)
    message = str(e.value)
    assert message.startswith(f"resume={str(tmp_path)!r}: no intact checkpoint (300: ")
    assert "; 200: " in message and "\n" not in message
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["200", "300"]


def test_changed_config_is_refused_naming_the_keys(tmp_path, mesh):
    write_run(tmp_path, mesh)
    changed = {**SETTINGS, "total_steps": 800, "hidden": [64, 64]}
    with pytest.raises(UsageError) as e:
        restore(tmp_path, mesh, settings=changed)
    assert str(e.value) == (
        f"resume={str(tmp_path)!r}: config.yaml differs from the config of checkpoint 300 "
        "(hidden: [32, 32] -> [64, 64]; total_steps: 400 -> 800); a run resumes with the "
        "config that made it: undo the change, or start a new run with out="
    )


def test_long_changed_values_are_cut(tmp_path, mesh):
    write_run(tmp_path, mesh, steps=(100,))
    with pytest.raises(UsageError) as e:
        restore(tmp_path, mesh, settings={**SETTINGS, "env": "x" * 100_000})
    assert len(str(e.value)) < 400 and '"xxxx' in str(e.value)


def test_speed_keys_and_folder_may_change(tmp_path, mesh):
    write_run(tmp_path, mesh)
    moved = {**SETTINGS, "out": "elsewhere", "host_workers": 4, "compile_cache": "none"}
    assert_restored(restore(tmp_path, mesh, settings=moved), 300)


def test_other_process_count_is_refused(tmp_path, mesh):
    write_run(tmp_path, mesh, steps=(100,))
    path = tmp_path / "checkpoints/100/run/metadata"
    record = json.loads(path.read_text())
    path.write_text(json.dumps({**record, "process_count": 2}))
    with pytest.raises(
        UsageError, match=r"written by 2 processes; resume it with as many \(this is 1\)"
    ):
        restore(tmp_path, mesh)


def test_checkpoint_of_other_padding_is_re_padded(tmp_path, mesh):
    """Saved from 4 devices (3 runs padded to 4), restored on 1 (no padding)."""
    manager = checkpoints.open_manager(tmp_path)
    padded = sharding.pad_runs(fake_state(100), 4)
    checkpoints.save(manager, 100, padded, fake_metrics(100), SETTINGS)
    manager.close()
    restored = restore(tmp_path, mesh)
    assert_restored(restored, 100)
    assert jax.tree.leaves(restored.state)[0].shape[0] == N_RUNS


def test_checkpoint_outside_the_chunks_is_refused(tmp_path, mesh):
    write_run(tmp_path, mesh, steps=(100,))
    shutil.move(tmp_path / "checkpoints/100", tmp_path / "checkpoints/150")
    with pytest.raises(UsageError, match="checkpoint at step 150 does not fit this run"):
        restore(tmp_path, mesh)


def test_old_format_restores(tmp_path, mesh):
    """A folder from before the run record: one unnamed StandardSave item, numpy leaves."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=2, create=True, enable_async_checkpointing=False
    )
    manager = ocp.CheckpointManager((tmp_path / "checkpoints").absolute(), options=options)
    for step in (100, 200):
        tree = {"state": checkpoints.storable(fake_state(step)), "metrics": fake_metrics(step)}
        manager.save(step, args=ocp.args.StandardSave(tree))
    manager.close()
    assert_restored(restore(tmp_path, mesh), 200)
    for path in data_files(tmp_path / "checkpoints/200", item="default"):
        path.write_bytes(b"")
    warnings = []
    assert_restored(restore(tmp_path, mesh, warnings=warnings), 100)
    assert "300" not in warnings[0] and "200: " in warnings[0]


def test_closed_loop_noise_is_dropped_and_other_errors_pass(monkeypatch):
    """After a failed restore, orbax's late callbacks on its closed event loop would print a
    traceback (as unraisable, through sys.excepthook, or in a thread); only that one error is
    dropped."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: seen.append(unraisable.exc_value))
    monkeypatch.setattr(sys, "excepthook", lambda kind, error, tb: seen.append(error))
    monkeypatch.setattr(threading, "excepthook", lambda args: seen.append(args.exc_value))
    checkpoints._quiet_closed_loop()
    checkpoints._quiet_closed_loop()  # installed once
    closed, other = RuntimeError("Event loop is closed"), RuntimeError("something else")
    sys.unraisablehook(types.SimpleNamespace(exc_value=other))
    sys.unraisablehook(types.SimpleNamespace(exc_value=closed))
    sys.excepthook(RuntimeError, closed, None)
    sys.excepthook(ValueError, ValueError("x"), None)
    threading.excepthook(types.SimpleNamespace(exc_value=closed))
    threading.excepthook(types.SimpleNamespace(exc_value=other))
    assert [str(e) for e in seen] == ["something else", "x", "something else"]


def test_unretrieved_read_errors_under_the_folder_are_dropped_and_others_pass(tmp_path, caplog):
    """orbax reads arrays in many asyncio tasks; after one fails, the others' errors are never
    retrieved and asyncio would log each with a traceback. Only those naming the folder go."""
    folder = tmp_path / "checkpoints"
    checkpoints._quiet_unretrieved_reads(folder)
    installed = list(logging.getLogger("asyncio").filters)
    checkpoints._quiet_unretrieved_reads(folder)
    checkpoints._quiet_unretrieved_reads(tmp_path / "another")
    assert logging.getLogger("asyncio").filters == installed  # installed once

    async def fail(message):
        raise ValueError(message)

    def leave_unretrieved(message):
        loop = asyncio.new_event_loop()
        task = loop.create_task(fail(message))
        loop.run_until_complete(asyncio.sleep(0))  # the task runs and fails; nobody awaits it
        loop.close()
        del task
        gc.collect()

    with caplog.at_level(logging.ERROR, logger="asyncio"):
        leave_unretrieved(f'Error reading "{folder}/2000/sweep/d/0a1b"')
        leave_unretrieved(f'Error reading "{folder}_other/2000/sweep/d/0a1b"')
        leave_unretrieved("Error reading /elsewhere/x")
    records = caplog.records
    assert [str(r.exc_info[1]) for r in records] == [
        f'Error reading "{folder}_other/2000/sweep/d/0a1b"',
        "Error reading /elsewhere/x",
    ]
    assert all(r.getMessage().startswith("Task exception was never retrieved") for r in records)
