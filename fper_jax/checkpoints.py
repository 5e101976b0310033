"""Orbax checkpoints of a sweep: verified on resume, tied to their config, multi-process.

``<run folder>/checkpoints/<step>/`` holds two orbax items:

- ``sweep``: the sweep state's leaves by position (`storable`; every leaf [R_padded, ...],
  sharded over the runs mesh) and the metrics so far ([R, step / eval_every] numpy).
- ``run``: JSON (`FORMAT`): the step, the resolved config that made it (`result_config`) and
  its sha256, the process and device count, the padded run count, and per process the sha256
  of the rows of every leaf that process holds (`digest`).

Every process takes part in `save` and `restore` (orbax writes each process's shards, and the
metadata and the replicated metrics from process 0), so a sweep over several processes
checkpoints like one over one; a checkpoint restores onto the process count that wrote it.

`restore` verifies the newest checkpoint (it restores, and each process's digest must match)
and falls back to the newest intact one with a one-line warning, moving the damaged newer ones
to ``checkpoints_damaged/`` so the run can write those steps again. A config that differs from
the checkpoint's is refused (`UsageError` naming the changed keys): a run continues with the
settings that made it (β, for one, anneals over ``total_steps``: a longer run resumed from a
shorter one's checkpoint would match neither). Checkpoints from before this format (one
``default`` item, no ``run`` record) restore unverified on one process.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import sys
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from fper_jax import execution, sharding
from fper_jax.cli_config import SPEED_KEYS, UsageError

CHECKPOINT_DIR = "checkpoints"
DAMAGED_DIR = "checkpoints_damaged"
KEEP = 2  # checkpoints kept: the newest and one to fall back to
FORMAT = 1
# Settings that do not change what a run computes: a resume may differ in them.
NOT_RESULT_KEYS = ("out", "resume", *SPEED_KEYS)
# Result keys added after runs were saved without them: left out of a run's result config at
# these values (the behaviour before they existed), so those runs still resume.
LATER_KEYS = {"replay_kernels": "jax"}
# Keys of `fper_jax.execution.Execution`: a record from before them was computed as the same
# rules choose today (they were read at trace time then), so their absence is no change.
EXECUTION_KEYS = execution.KEYS
_SWEEP, _RUN = "sweep", "run"
_LEGACY = "default"  # the one item of checkpoints written before FORMAT 1
_SHOWN = 60  # characters of a value shown in a message


@dataclasses.dataclass(frozen=True)
class Restored:
    """A verified checkpoint: its env step, the sweep state placed on the runs mesh and the
    metrics ([R, step / eval_every] numpy per name)."""

    step: int
    state: Any
    metrics: dict[str, np.ndarray]


class _DamagedError(Exception):
    """A checkpoint that cannot be read or whose data does not match its digests."""


def open_manager(out: Path):
    """The orbax manager of ``out/checkpoints`` (synchronous saves, `KEEP` kept).

    Every process calls it; on several, they first wait for process 0 (which creates the run
    folder under its lock).
    """
    import orbax.checkpoint as ocp

    _sync("fper_jax: run folder ready")
    options = ocp.CheckpointManagerOptions(
        max_to_keep=KEEP, create=True, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager((out / CHECKPOINT_DIR).absolute(), options=options)


def storable(state: Any) -> dict[str, Any]:
    """The state's leaves by position, without zero-size ones (orbax refuses them; brax's
    pipeline state has some)."""
    leaves = jax.tree.leaves(state)
    return {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves) if np.size(leaf)}


def unstorable(stored: Mapping[str, Any], shapes: Any) -> Any:
    """Inverse of `storable`: rebuilds the state, zero-size leaves from ``shapes``."""
    leaves, treedef = jax.tree.flatten(shapes)
    rebuilt = [
        stored.get(f"leaf_{i:05d}", np.zeros(leaf.shape, leaf.dtype))
        for i, leaf in enumerate(leaves)
    ]
    return jax.tree.unflatten(treedef, rebuilt)


def result_config(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The resolved settings that determine a run's results (all but `NOT_RESULT_KEYS`, and
    `LATER_KEYS` at their old behaviour), as JSON values."""
    kept = {
        k: v
        for k, v in settings.items()
        if k not in NOT_RESULT_KEYS and not (k in LATER_KEYS and v == LATER_KEYS[k])
    }
    return json.loads(json.dumps(kept, sort_keys=True))


def config_sha256(config: Mapping[str, Any]) -> str:
    """sha256 of `result_config`'s canonical JSON."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def _owned_blocks(leaf: Any) -> list[np.ndarray]:
    """The rows of ``leaf`` this process holds, as host arrays in row order (each once)."""
    if not isinstance(leaf, jax.Array):
        return [np.asarray(leaf)]
    blocks = {}
    for shard in leaf.addressable_shards:
        rows = shard.index[0] if shard.index else slice(None)
        blocks.setdefault(rows.start or 0, shard)
    return [np.asarray(blocks[start].data) for start in sorted(blocks)]


def digest(tree: Mapping[str, Any]) -> str:
    """sha256 over every leaf of ``tree`` (sorted by path): its path, global shape, dtype and
    the C-order bytes of the rows this process holds.

    Rows split over several local devices hash like the whole block, so a single-process
    sweep's sharded arrays and the same data restored as one numpy array agree.
    """
    h = hashlib.sha256()
    for path, leaf in sorted(
        jax.tree_util.tree_flatten_with_path(tree)[0], key=lambda p: jax.tree_util.keystr(p[0])
    ):
        h.update(f"{jax.tree_util.keystr(path)}:{tuple(leaf.shape)}:{leaf.dtype};".encode())
        for block in _owned_blocks(leaf):
            h.update(np.ascontiguousarray(block).data)
    return h.hexdigest()


def _sync(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _every_process(value: str) -> list[str]:
    """Each process's hex digest ``value``, on every process (index = process index)."""
    if jax.process_count() == 1:
        return [value]
    from jax.experimental import multihost_utils

    mine = np.frombuffer(bytes.fromhex(value), np.uint8)
    return [bytes(row).hex() for row in np.asarray(multihost_utils.process_allgather(mine))]


def _all_agree(ok: bool) -> bool:
    """Whether ``ok`` holds on every process."""
    if jax.process_count() == 1:
        return ok
    from jax.experimental import multihost_utils

    return bool(np.all(multihost_utils.process_allgather(np.int32(ok))))


def save(
    manager, step: int, state: Any, metrics: Mapping[str, np.ndarray], settings: Mapping
) -> None:
    """Saves ``state`` (the sweep state, every leaf [R_padded, ...] on the runs mesh) and
    ``metrics`` ([R, n_evals] numpy, the same on every process) as checkpoint ``step``, with
    the `run` record. Every process calls it."""
    import orbax.checkpoint as ocp

    tree = {"state": storable(state), "metrics": dict(metrics)}
    config = result_config(settings)
    leaves = jax.tree.leaves(tree["state"])
    record = {
        "format": FORMAT,
        "step": int(step),
        "config": config,
        "config_sha256": config_sha256(config),
        "process_count": jax.process_count(),
        "device_count": jax.device_count(),
        "n_padded": int(leaves[0].shape[0]) if leaves else 0,
        "digests": _every_process(digest(tree)),
    }
    manager.save(
        step,
        args=ocp.args.Composite(
            **{_SWEEP: ocp.args.StandardSave(tree), _RUN: ocp.args.JsonSave(record)}
        ),
    )


def _cut(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= _SHOWN else text[:_SHOWN] + "..."


def _changed(saved: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    def value(config: Mapping[str, Any], k: str) -> Any:  # a later key left out: its old value
        if k in EXECUTION_KEYS and k not in config:  # chosen then by the rules that chose now's
            return now.get(k)
        return config.get(k, LATER_KEYS.get(k))

    keys = sorted(set(saved) | set(now))
    return [
        f"{k}: {_cut(value(saved, k))} -> {_cut(value(now, k))}"
        for k in keys
        if value(saved, k) != value(now, k)
    ]


def _read_record(step_dir: Path) -> dict[str, Any]:
    try:
        record = json.loads((step_dir / _RUN / "metadata").read_text())
    except (OSError, ValueError) as e:
        raise _DamagedError(f"its {_RUN} record cannot be read ({_reason(e)})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise _DamagedError(f"its {_RUN} record is not of format {FORMAT}")
    return record


def _reason(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    text = f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__
    return text if len(text) <= 120 else text[:120] + "..."


def _metrics_like(template: Mapping[str, np.ndarray], n_evals: int) -> dict[str, np.ndarray]:
    return {k: np.zeros((v.shape[0], n_evals), v.dtype) for k, v in template.items()}


def _place(stored_state: Mapping[str, Any], shapes: Any, n_runs: int, mesh) -> Any:
    """Host numpy leaves of any padded size -> the state padded for ``mesh``, placed on it."""
    state = unstorable(stored_state, shapes)
    n_padded = sharding.padded_size(n_runs, mesh)
    state = jax.tree.map(lambda x: np.asarray(x)[:n_runs], state)
    return sharding.put_runs(sharding.pad_runs(state, n_padded), mesh)


def _restore_step(
    manager,
    step: int,
    record: dict | None,
    shapes: Any,
    n_runs: int,
    mesh,
    template: Mapping[str, np.ndarray],
    eval_every: int,
) -> Restored:
    """Checkpoint ``step`` restored and verified (raises `_DamagedError`)."""
    import orbax.checkpoint as ocp

    metrics_target = _metrics_like(template, step // eval_every)
    state_shapes = storable(shapes)
    try:
        if record is None:  # a checkpoint from before FORMAT 1, one process
            target = {
                "state": {k: np.zeros(v.shape, v.dtype) for k, v in state_shapes.items()},
                "metrics": metrics_target,
            }
            step_dir = Path(manager.directory) / str(step) / _LEGACY
            restored = ocp.StandardCheckpointer().restore(step_dir, target)
            return Restored(
                step,
                _place(restored["state"], shapes, n_runs, mesh),
                {k: np.asarray(v)[:n_runs] for k, v in restored["metrics"].items()},
            )
        if jax.process_count() == 1:  # host arrays of the saved padded size; re-padded below
            n_saved = record["n_padded"]
            state_target = {
                k: np.zeros((n_saved, *v.shape[1:]), v.dtype) for k, v in state_shapes.items()
            }
        else:  # each process reads its own shards, as saved
            runs = sharding.runs_sharding(mesh)
            state_target = {
                k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=runs)
                for k, v in state_shapes.items()
            }
        target = {"state": state_target, "metrics": metrics_target}
        restored = manager.restore(
            step,
            args=ocp.args.Composite(**{_SWEEP: ocp.args.StandardRestore(target)}),
        )[_SWEEP]
        ok = digest(restored) == record["digests"][jax.process_index()]
    except _DamagedError:
        raise
    except Exception as e:  # orbax / tensorstore errors of a truncated or missing file
        if jax.process_count() > 1:
            _all_agree(False)
        raise _DamagedError(_reason(e)) from None
    if not _all_agree(ok):
        raise _DamagedError("its data does not match the digest saved with it")
    metrics = {k: np.asarray(v) for k, v in restored["metrics"].items()}
    if jax.process_count() == 1:
        state = _place(restored["state"], shapes, n_runs, mesh)
    else:  # restored as global arrays; the zero-size leaves, not stored, are placed too
        state = unstorable(restored["state"], shapes)
        state = jax.tree.map(
            lambda x: x if isinstance(x, jax.Array) else sharding.put_runs(x, mesh), state
        )
    return Restored(step, state, metrics)


def restore(
    manager,
    *,
    shapes: Any,
    mesh,
    n_runs: int,
    metrics_template: Mapping[str, np.ndarray],
    settings: Mapping[str, Any],
    chunk_steps: int,
    total_steps: int,
    eval_every: int,
    warn: Callable[[str], None] | None = None,
) -> Restored | None:
    """The newest intact checkpoint of ``manager``'s folder, or None if it holds none.

    Args:
      manager: from `open_manager`.
      shapes: the sweep state's shapes (``jax.eval_shape`` of its init), leaves [R_padded, ...].
      mesh: the runs mesh the state is placed on.
      n_runs: runs in the sweep (R, without padding).
      metrics_template: the metric arrays, [R, 0] each (names and dtypes).
      settings: the resolved settings of the resuming command (`Plan.settings`).
      chunk_steps, total_steps, eval_every: the run's chunking, to check a checkpoint fits.
      warn: prints the one-line fallback warning (stderr of process 0 by default).

    Raises `UsageError` (one line) when the config differs from the one that wrote the
    checkpoint, the process count differs, or no checkpoint is intact. A damaged newer
    checkpoint is moved to ``checkpoints_damaged/`` once an older one restores.
    """
    steps = sorted(manager.all_steps(), reverse=True)
    if not steps:
        return None
    _quiet_closed_loop()  # before the first read: a failed one's stray callbacks come at once
    folder = Path(manager.directory)
    _quiet_unretrieved_reads(folder)
    where = f"resume={str(folder.parent)[:200]!r}"
    config = result_config(settings)
    damaged: list[tuple[int, str]] = []
    for step in steps:
        step_dir = folder / str(step)
        legacy = (step_dir / _LEGACY).is_dir() and not (step_dir / _RUN).exists()
        try:
            record = None if legacy else _read_record(step_dir)
        except _DamagedError as e:
            damaged.append((step, str(e)))
            continue
        if record is not None:
            _check_record(record, config, step, where)
        if step % chunk_steps or step > total_steps or step % eval_every:
            raise UsageError(
                f"{where}: checkpoint at step {step} does not fit this run (chunks of "
                f"{chunk_steps}, total_steps={total_steps}); was {CHECKPOINT_DIR}/ edited?"
            )
        try:
            restored = _restore_step(
                manager, step, record, shapes, n_runs, mesh, metrics_template, eval_every
            )
        except _DamagedError as e:
            damaged.append((step, str(e)))
            continue
        if damaged:
            _set_aside(manager, [s for s, _ in damaged])
            listed = "; ".join(f"{s}: {why}" for s, why in damaged)
            message = (
                f"warning: damaged checkpoint{'s' if len(damaged) > 1 else ''} ({listed}) "
                f"moved to {DAMAGED_DIR}/; resuming from step {step}"
            )
            if jax.process_index() == 0:
                (warn or _print_err)(message)
        return restored
    listed = "; ".join(f"{s}: {why}" for s, why in damaged)
    raise UsageError(
        f"{where}: no intact checkpoint ({listed}); move {CHECKPOINT_DIR}/ away to start the "
        "run over"
    )


def _check_record(record: Mapping[str, Any], config: Mapping, step: int, where: str) -> None:
    if record.get("process_count") != jax.process_count():
        raise UsageError(
            f"{where}: checkpoint {step} was written by {record.get('process_count')} "
            f"processes; resume it with as many (this is {jax.process_count()})"
        )
    if jax.process_count() > 1 and record.get("device_count") != jax.device_count():
        raise UsageError(
            f"{where}: checkpoint {step} was written on {record.get('device_count')} devices; "
            f"resume it on as many (this is {jax.device_count()})"
        )
    if record.get("config_sha256") != config_sha256(config):
        changed = _changed(record.get("config", {}), config)
        raise UsageError(
            f"{where}: config.yaml differs from the config of checkpoint {step} "
            f"({'; '.join(changed)}); a run resumes with the config that made it: undo the "
            "change, or start a new run with out="
        )


def _set_aside(manager, steps: list[int]) -> None:
    """Moves damaged checkpoint ``steps`` to ``<run folder>/checkpoints_damaged/`` (process 0)
    so that they can be written again; every process's manager then rereads its steps."""
    folder = Path(manager.directory)
    if jax.process_index() == 0:
        aside = folder.parent / DAMAGED_DIR
        aside.mkdir(exist_ok=True)
        for step in steps:
            target = aside / str(step)
            n = 1
            while target.exists():
                target, n = aside / f"{step}.{n}", n + 1
            shutil.move(str(folder / str(step)), str(target))
    _sync("fper_jax: damaged checkpoints moved")
    manager.reload()


def _is_closed_loop(error: BaseException | None) -> bool:
    return isinstance(error, RuntimeError) and str(error) == "Event loop is closed"


def _quiet_closed_loop() -> None:
    """After a failed orbax restore, its event loop is closed while tensorstore callbacks are
    still pending; each later raises "RuntimeError: Event loop is closed", printed with a
    traceback at any moment up to the exit, through `sys.unraisablehook` or (a callback's
    error printed by the C++ side) `sys.excepthook`, or `threading.excepthook`. This installs
    hooks that drop exactly that error and pass every other one on."""
    if getattr(sys.unraisablehook, "_fper_jax_quiet", False):
        return
    unraisable_hook, except_hook, thread_hook = (
        sys.unraisablehook,
        sys.excepthook,
        threading.excepthook,
    )

    def on_unraisable(unraisable) -> None:
        if not _is_closed_loop(unraisable.exc_value):
            unraisable_hook(unraisable)

    def on_exception(kind, error, traceback) -> None:
        if not _is_closed_loop(error):
            except_hook(kind, error, traceback)

    def on_thread_exception(args) -> None:
        if not _is_closed_loop(args.exc_value):
            thread_hook(args)

    on_unraisable._fper_jax_quiet = True
    sys.unraisablehook, sys.excepthook = on_unraisable, on_exception
    threading.excepthook = on_thread_exception


_UNRETRIEVED = ("Task exception was never retrieved", "Future exception was never retrieved")
_quiet_folders: set[str] = set()


def _quiet_unretrieved_reads(folder: Path) -> None:
    """orbax reads a checkpoint's arrays in many asyncio tasks. When one read fails, the others'
    errors are never retrieved, and asyncio logs each with a traceback when its task is
    collected, after `restore` has already named the damage in one line. This drops exactly
    those records (a never-retrieved error whose message names a file under ``folder``) from
    the ``asyncio`` logger and passes every other one on."""
    first = not _quiet_folders
    names = (str(folder), os.path.abspath(folder), os.path.realpath(folder))
    _quiet_folders.update(name.rstrip(os.sep) + os.sep for name in names)

    def keep(record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        if error is None or not str(record.msg).startswith(_UNRETRIEVED):
            return True
        return not any(name in str(error) for name in _quiet_folders)

    if first:
        logging.getLogger("asyncio").addFilter(keep)


def _print_err(message: str) -> None:
    print(message, file=sys.stderr)
