"""The command-line trainer: ``python -m fper_jax.train env=cartpole key=value ...``.

The whole grid (variant × mu × seeds) is one vmapped program (`fper_jax.loop.make_sweep`),
called in chunks of ``checkpoint_every`` env steps; between chunks the host shows progress,
saves an orbax checkpoint of the full sweep state and rewrites ``metrics.csv`` and
``summary.json``. ``resume=<run folder>`` continues from the last checkpoint and gives the same
metrics as an uninterrupted run; a bridged gymnasium env (whose host-side env state is not in
the checkpoint) continues with new training episodes instead. See `fper_jax.cli_config` for the
keys (``--help``).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from fper_jax import distributed, quiet, results
from fper_jax.cli_config import CONFIG_FILE, Plan, UsageError, help_text, one_line, resolve
from fper_jax.config import TrainConfig

if TYPE_CHECKING:
    from fper_jax.hparams import HParams

METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
CURVES_FILE = "curves.png"
FRESHNESS_FILE = "freshness.png"


@functools.lru_cache(maxsize=4)
def _cached_sweep(config: TrainConfig, devices: int, n_runs: int) -> tuple[Callable, Callable]:
    """`fper_jax.programs.staged_sweep`: its programs compiled in parallel, kept on disk."""
    from fper_jax import loop, programs, sharding

    mesh = sharding.runs_mesh(devices)
    n_padded = sharding.padded_size(n_runs, mesh)
    return programs.staged_sweep(
        config, mesh, n_padded, lambda: loop.make_sweep_parts(config, mesh=mesh)
    )


def _run_chunk(run: Callable, state, hps, chunk: int, bar, task, done: int):
    """``run(state, hps, chunk)``; a staged run moves the bar after each training call."""
    from fper_jax import programs

    def moved(steps: int) -> None:
        if done:
            bar.update(task, completed=done + steps)
        else:  # compiled; the first evaluation is still to come
            bar.update(task, completed=steps, description="eval: pending")

    return programs.run_chunk(run, state, hps, chunk, moved)


def _devices(plan: Plan) -> int:
    """Devices the sweep is sharded over: a bridged env steps one host pool, so one device."""
    return 1 if plan.bridged else int(plan.settings.get("devices", 0))


def build_sweep(plan: Plan) -> tuple[Callable, Callable]:
    """The jitted ``(init, run)`` of ``plan``'s sweep; host-side setup only, nothing compiles.

    Pure-JAX envs share one compiled sweep per `TrainConfig` within a process; a bridged env
    gets fresh host pools each time. Raises `UsageError` where the setting cannot be built
    (e.g. an agent that does not fit the env's action space).
    """
    from fper_jax import loop, sharding

    try:
        if plan.bridged:
            return loop.make_sweep(plan.config, mesh=sharding.runs_mesh(1))
        return _cached_sweep(plan.config, _devices(plan), len(plan.specs))
    except ValueError as e:
        raise UsageError(str(e).splitlines()[0]) from None


def _empty_metrics(n_runs: int, n_evals: int) -> dict[str, np.ndarray]:
    shape = (n_runs, n_evals)
    return {
        "step": np.zeros(shape, np.int32),
        "eval_return": np.zeros(shape, np.float32),
        "train_return": np.zeros(shape, np.float32),
        "loss": np.zeros(shape, np.float32),
        "finite": np.zeros(shape, bool),
        **{name: np.zeros(shape, np.float32) for name in results.FRESHNESS_COLUMNS},
        "nonfinite_td": np.zeros(shape, np.int32),
    }


class _MetricsView:
    """Attribute access to a dict of metric arrays, as `results.runs_from_metrics` expects."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.__dict__.update(arrays)


def _write_outputs(
    plan: Plan, metrics: dict[str, np.ndarray], curves: bool, board: Any = None
) -> dict[str, Any]:
    import jax

    runs = results.runs_from_metrics(plan.specs, _MetricsView(metrics))
    summary = results.summarize(plan.config.env, plan.config.threshold, runs)
    summary["execution"] = dataclasses.asdict(plan.config.execution)  # how the steps ran
    if jax.process_index() != 0:  # on several hosts, process 0 writes the run folder
        return summary
    results.write_metrics_csv(plan.out / METRICS_FILE, runs)
    if board is not None:  # logger=tensorboard: the rows not yet in the event streams
        board.write(runs)
    results.write_summary(plan.out / SUMMARY_FILE, summary)
    if curves:
        from fper_jax import plots

        title = f"{plan.config.env}: {plan.config.agent}, {len(plan.specs)} runs"
        plots.save_curves(plan.out / CURVES_FILE, runs, plan.config.threshold, title)
        plots.save_freshness(plan.out / FRESHNESS_FILE, runs, title)
    return summary


def _latest_returns(plan: Plan, metrics: dict[str, np.ndarray]) -> str:
    if metrics["eval_return"].shape[1] == 0:
        return "eval: -"
    runs = results.runs_from_metrics(plan.specs, _MetricsView(metrics))
    parts = []
    for label, group in results.group_runs(runs).items():
        parts.append(f"{label} {np.mean([run.eval_return[-1] for run in group]):.0f}")
    return "eval " + " ".join(parts)


def execute(
    plan: Plan,
    sweep: tuple[Callable, Callable] | None = None,
    transform_hparams: Callable[[HParams], HParams] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs (or resumes) ``plan`` and writes its run folder; returns the summary dict.

    Args:
      plan: from `fper_jax.cli_config.resolve`.
      sweep: ``(init, run)`` from `build_sweep` (built here if None).
      transform_hparams: maps the stacked [R] HParams before the run (a test hook, e.g. to
        make one run diverge); not recorded in config.yaml, so do not resume such a run.
      progress: show a rich progress bar on stderr.

    The run folder is locked for the whole call (`fper_jax.run_lock`); a resume restores the
    newest intact checkpoint made with the same config (`fper_jax.checkpoints.restore`).
    """
    import jax

    from fper_jax import run_lock

    distributed.barrier("fper_jax: every process has checked the run folder")  # then 0 makes it
    with run_lock.hold(plan.out, create=not plan.resume, primary=jax.process_index() == 0):
        return _execute_locked(plan, sweep, transform_hparams, progress)


def _check_memory(shapes: Any, config: TrainConfig, n_runs: int, n_devices: int) -> str:
    """Refuses (`UsageError`) a sweep that cannot fit, before anything compiles; else returns
    the line that says how big it is (printed at once, so a large sweep is never silent)."""
    import jax

    from fper_jax import resources

    found = resources.estimate(shapes, config.eval_episodes, config.hidden)
    limit, what = resources.memory_limit()
    split = 1 if jax.default_backend() == "cpu" else n_devices  # host devices share the RAM
    if refusal := resources.check(found, limit, what, split):
        raise UsageError(refusal)
    return f"{n_runs} runs, about {resources.human(found.total)} of memory"


def _execute_locked(plan: Plan, sweep, transform_hparams, progress: bool) -> dict[str, Any]:
    """`execute`, inside the run folder's lock."""
    import jax
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Column

    from fper_jax import checkpoints, sharding
    from fper_jax.hparams import sweep_inputs

    config, chunk = plan.config, plan.chunk_steps
    init, run = build_sweep(plan) if sweep is None else sweep
    keys, hps = sweep_inputs(plan.traced, plan.specs)
    if transform_hparams is not None:
        hps = transform_hparams(hps)
    n_runs = len(plan.specs)
    mesh = sharding.runs_mesh(_devices(plan))
    n_padded = sharding.padded_size(n_runs, mesh)
    keys, hps = sharding.put_runs(sharding.pad_runs((keys, hps), n_padded), mesh)
    width = sharding.resolve_run_width(config.run_width, plan.bridged)
    if note := sharding.width_note(width, n_runs, mesh.devices.size):
        print(note, file=sys.stderr)
    shapes = jax.eval_shape(init, keys, hps)
    size = _check_memory(shapes, config, n_runs, mesh.devices.size)  # the last input check
    if jax.process_index() == 0:
        print(f"{plan.header}; {size}", file=sys.stderr)
        for warning in plan.warnings:
            print(f"warning: {warning}", file=sys.stderr)

    config_path = plan.out / CONFIG_FILE
    if not plan.resume and jax.process_index() == 0:  # on several hosts, process 0 writes it
        from omegaconf import OmegaConf

        config_path.write_text(OmegaConf.to_yaml(OmegaConf.create(dict(plan.settings))))
    # several hosts: every process takes part in each checkpoint (its own shards; process 0
    # the metadata) and holds every run's metrics after `sharding.gather`
    manager = checkpoints.open_manager(plan.out)
    restored = None
    if plan.resume:
        restored = checkpoints.restore(
            manager,
            shapes=shapes,
            mesh=mesh,
            n_runs=n_runs,
            metrics_template=_empty_metrics(n_runs, 0),
            settings=plan.settings,
            chunk_steps=chunk,
            total_steps=config.total_steps,
            eval_every=config.eval_every,
        )
    board = None
    if "tensorboard" in plan.settings.get("logger", ()) and jax.process_index() == 0:
        from fper_jax import tensorboard

        board = tensorboard.RunWriters(plan.out, plan.specs, resumed=restored is not None)
    if restored is not None:
        done, state, metrics = restored.step, restored.state, restored.metrics
        if plan.bridged:
            state = restart_host_episodes(init, state, keys, hps, done)
        _write_outputs(plan, metrics, curves=False, board=board)
    else:
        done, state, metrics = 0, init(keys, hps), _empty_metrics(n_runs, 0)

    console = Console(stderr=True)
    # at 80 columns: steps, a short bar, elapsed time and speed first; the eval summary last,
    # where rich cuts it
    bar = Progress(
        TextColumn("{task.completed:>7,.0f}/{task.total:,.0f}"),
        BarColumn(bar_width=12),
        TimeElapsedColumn(),
        TextColumn("{task.fields[rate]}"),
        TextColumn("{task.description}", table_column=Column(no_wrap=True, overflow="ellipsis")),
        console=console,
        disable=not progress,
        transient=False,
    )
    with bar:
        task = bar.add_task(
            _latest_returns(plan, metrics), total=config.total_steps, completed=done, rate=""
        )
        timed = False
        while done < config.total_steps:
            start = time.perf_counter()
            state, chunk_metrics = _run_chunk(run, state, hps, chunk, bar, task, done)
            chunk_metrics = sharding.gather(chunk_metrics, n_runs)._asdict()
            seconds = time.perf_counter() - start
            metrics = {
                k: np.concatenate([metrics[k], np.asarray(chunk_metrics[k])], axis=1)
                for k in metrics
            }
            done += chunk
            checkpoints.save(manager, done, state, metrics, plan.settings)
            _write_outputs(plan, metrics, curves=False, board=board)
            # the first chunk of a process may include compiling: no rate from it
            rate = f"{chunk * n_runs / seconds:,.0f} steps/s" if timed else ""
            timed = True
            bar.update(task, completed=done, rate=rate, description=_latest_returns(plan, metrics))
    manager.close()
    if board is not None:
        board.close()
    return _write_outputs(plan, metrics, curves=True)


def run(*, progress: bool = False, table: bool = False, **settings: Any) -> results.Results:
    """Trains a sweep from Python and returns its results: the CLI's keys as keyword arguments.

    ``run(env="cartpole", variant=["per", "fper"], seeds=5, total_steps=20_000)`` is
    ``python -m fper_jax.train env=cartpole variant=[per,fper] seeds=5 total_steps=20000``:
    the same defaults, validation and outputs. Lists (or tuples) form the grid as on the command
    line. With ``out=<folder>`` (or ``resume=<folder>``) the run folder is written and kept;
    without, it is written to a temporary folder that is removed (``Results.out`` is None).

    Raises:
      ValueError (`fper_jax.cli_config.UsageError`): a bad setting, with the CLI's message.
    """
    import shutil
    import tempfile
    from pathlib import Path

    from fper_jax.cli_config import plan_of

    values = {
        k: list(v) if isinstance(v, tuple) else str(v) if isinstance(v, Path) else v
        for k, v in settings.items()
    }
    keep = values.get("out") is not None or values.get("resume") is not None
    scratch = None if keep else Path(tempfile.mkdtemp(prefix="fper_jax-"))
    try:
        if scratch is not None:
            values["out"] = str(scratch / "run")
        plan = plan_of(values)
        use_compile_cache(plan.settings["compile_cache"])
        summary = execute(plan, build_sweep(plan), progress=progress)
        if table:  # the CLI's results table on stdout
            print_table(summary, plan)
        loaded = results.load(plan.out)
        return dataclasses.replace(loaded, out=plan.out if keep else None)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def restart_host_episodes(init: Callable, state, keys, hps, step: int):
    """A restored sweep state whose bridged env starts new training episodes.

    The host-side gymnasium envs of a bridged env do not outlive their process, so on resume
    every run's training episode in flight at the checkpoint ends there (no transition is
    stored for the cut) and a new one begins, its host env seeded from the run's key and
    ``step``. Agent, replay, RNG key and step count are the checkpoint's.

    Args:
      init: the sweep's ``init(keys [R], hps [R])``; only its env reset is kept.
      state: the restored TrainState [R].
      keys, hps: the sweep's [R] keys and hyperparameters.
      step: the checkpoint's env step.
    """
    import jax
    import jax.numpy as jnp

    fresh = init(jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, step), hps)
    return state.replace(
        env_state=fresh.env_state,
        obs=fresh.obs,
        episode_return=jnp.zeros_like(state.episode_return),
    )


def _fmt(value: float | None, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


def print_table(summary: dict[str, Any], plan: Plan) -> None:
    """The per-variant results table on stdout."""
    from rich.console import Console
    from rich.table import Table

    config = plan.config
    judged = config.threshold is not None
    threshold = f"threshold {config.threshold:g}" if judged else "no threshold"
    table = Table(title=f"{config.env}: {config.total_steps:,} steps per run, {threshold}")
    for column in ("variant", "mu", "runs", "final return", "median steps to thr.", "reached"):
        table.add_column(column, justify="left" if column == "variant" else "right")
    table.add_column("diverged", justify="right")
    for label, v in summary["variants"].items():
        mean, std = v["mean_final_return"], v["std_final_return"]
        final = "-" if mean is None else f"{mean:.1f} ± {std:.1f}"
        median = v["median_steps_to_threshold"]
        table.add_row(
            label,
            f"{v['mu']:g}",
            str(v["n"]),
            final,
            "n/a" if not judged else "-" if median is None else f"{median:,.0f}",
            f"{v['n_reached']}/{v['n']}" if judged else "n/a",
            str(v["n_diverged"]),
        )
    console = Console()
    console.print(table)
    console.print(f"run folder: {plan.out}")


def use_compile_cache(setting: str) -> None:
    """Turns on JAX's persistent compilation cache in the folder ``setting`` names.

    ``auto`` (the user's cache folder) that cannot be written gives a one-line warning and a
    run without the cache; a folder named explicitly that cannot be written is a `UsageError`.
    """
    from fper_jax import compile_cache

    folder = compile_cache.resolve_dir(setting)
    if folder is None:
        return
    try:
        compile_cache.check_writable(folder)
    except OSError as e:
        reason = f"compile cache folder {str(folder)[:200]!r} is not writable ({e.strerror})"
        if setting != compile_cache.AUTO:
            raise UsageError(f"compile_cache: {reason}; pass another folder or none") from None
        print(f"warning: {reason}; running without it", file=sys.stderr)
        return
    compile_cache.enable(folder)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input, 130 interrupted)."""
    program = argv is None  # the program itself, not a caller of main(argv) in its own process
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        env = next((a.split("=", 1)[1] for a in argv if a.startswith("env=")), "cartpole")
        print(help_text(env))
        return 0
    try:
        quiet.ignore_noisy_warnings()
        # jax.distributed and the CPU's cores are set up before JAX's backend starts, after
        # every check that does not need it (so a bad argument fails at once)
        plan = resolve(argv, before_backend=lambda: distributed.start(argv, cpu_cores=program))
        use_compile_cache(plan.settings["compile_cache"])
        with quiet.known_noise():
            sweep = build_sweep(plan)
    except UsageError as e:
        print("error: " + one_line(str(e)), file=sys.stderr)
        distributed.exit_job(2)  # on several hosts, now: its peers stop on the lost connection
        return 2
    try:
        summary = execute(plan, sweep)
    except UsageError as e:  # the run folder (locked, damaged, changed config)
        print("error: " + one_line(str(e)), file=sys.stderr)
        distributed.exit_job(2)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted; continue with: resume={plan.out}", file=sys.stderr)
        return 130
    print_table(summary, plan)
    from fper_jax import compile_cache

    if compile_cache.hits():
        print(f"compile cache: {compile_cache.hits()} programs loaded", file=sys.stderr)
    if compile_cache.unreadable():
        n = compile_cache.unreadable()
        print(f"compile cache: {n} unreadable entries replaced", file=sys.stderr)
    from fper_jax import program_cache

    if program_cache.folder() is not None:
        counts = program_cache.counts()
        print(
            f"program cache: {counts['loaded']} loaded, {counts['traced']} traced, "
            f"{counts['unreadable']} unreadable",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
