"""Shared driver of the paper-reproduction scripts in this folder (tables and figures).

Each script names its *settings* (one env each: one vmapped sweep of variants × mu × seeds, run
by `fper_jax.train.run` with the command line's keys) and calls `run_experiment`. Per setting
the sweep is written to ``<out>/<setting>/run/`` (a CLI run folder); an existing, unfinished
folder is resumed (``resume=``), a finished one is left alone, so the same command can be
repeated across time-limited jobs until everything is done. Bridged gymnasium envs run in seed
groups, ``<out>/<setting>/run_seeds<a>-<b>/``; a group left unfinished by a killed job resumes
from its checkpoint with new training episodes (the host envs do not survive the job). Any
unfinished folder without a checkpoint (killed before its first, or its git-ignored checkpoints
gone with the machine) is moved aside (``.incomplete-<n>``) and rerun from the start.

Afterwards the script pools each setting's run folders into ``<out>/stats.json``
(`stats.folder_stats` plus wall-clock time and devices of every command, from
``<out>/<setting>/timing.json``) and draws ``<out>/<name>.png`` in the paper's style.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import fcntl
import json
import os
import platform
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import stats as st

RESULTS = Path(__file__).resolve().parent / "results"
PAPER_SEEDS_HERE = 20  # seeds per cell in these scripts (the paper used five)
BRIDGED_GROUP_SIZE = 5  # seeds per run folder of a bridged env (host stepping; one job each)
DISPLAY = {
    "per": "PER",
    "cer": "CER",
    "fper": "FPER",
    "fper_lp": "FPER + lifetime pointer",
    "per_lp": "PER + lifetime pointer",
    "fper_lpp": "FPER + pointer (priority rule)",
    "uniform": "uniform",
}
TIMING_FILE = "timing.json"
# comparisons of a setting: cells -> [(a, b) or (a, b, family)], or one such map per setting key
PairsArg = (
    Callable[[dict[str, Any]], list[tuple[str, ...]]]
    | dict[str, Callable[[dict[str, Any]], list[tuple[str, ...]]]]
    | None
)


@dataclasses.dataclass(frozen=True)
class Setting:
    """One env of an experiment: one CLI sweep.

    key: sub-folder name under the experiment's folder.
    settings: `fper_jax.train.run` keys other than seed, seeds, total_steps, out (e.g.
      ``dict(env="cartpole", variant=["per", "fper"])``).
    title: panel title, e.g. "CartPole-v1 (native JAX)".
    total_steps: the paper's budget for this env.
    bridged: a gymnasium env stepped on the host (no resume: run in seed groups).
    extra: further sweeps of the same setting, (tag, settings) each, written to ``run_<tag>``
      folders (``run_<tag>_seeds<a>-<b>`` in groups) and pooled with ``run``'s runs: cells a
      grid over ``settings`` would repeat needlessly (they must not repeat one of its cells).
    pooled: other experiments' setting folders, relative to ``experiments/results`` (e.g.
      ``"ablation_freshness/cartpole"``), whose run folders join this setting's statistics and
      figure (their cells must not repeat one of this setting's).
    first_seed: added to ``--seed``: a setting whose seeds must not overlap another's (a
      replication on fresh seeds).
    """

    key: str
    settings: dict[str, Any]
    title: str
    total_steps: int
    bridged: bool = False
    extra: tuple[tuple[str, dict[str, Any]], ...] = ()
    pooled: tuple[str, ...] = ()
    first_seed: int = 0


def label_of(cell_label: str) -> str:
    """Display name of a cell label, e.g. "fper_lp(mu=0.9)" -> "FPER + lifetime pointer (μ=0.9)"."""
    variant, _, rest = cell_label.partition("(")
    name = DISPLAY.get(variant, variant)
    return f"{name} (μ={rest.removeprefix('mu=').rstrip(')')})" if rest else name


def parse_args(
    description: str, argv: Sequence[str] | None, settings: Sequence[Setting], name: str
) -> argparse.Namespace:
    """The common flags of every experiment script."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--seeds", type=int, default=PAPER_SEEDS_HERE, help="seeds per cell")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument(
        "--total-steps", type=int, default=None, help="env steps per run (default: the paper's)"
    )
    p.add_argument("--out", default=str(RESULTS / name), help="experiment folder")
    p.add_argument(
        "--resume",
        action="store_true",
        help="only continue existing run folders (fail where there is none); without it an "
        "existing folder is resumed and a missing one started",
    )
    p.add_argument(
        "--only",
        choices=[s.key for s in settings],
        action="append",
        help="run only this setting (repeatable); statistics still cover all that exist",
    )
    tags = sorted({tag for s in settings for tag, _ in s.extra})
    p.add_argument(
        "--sweep",
        choices=["main", *tags],
        action="append",
        help="run only this sweep of a setting: 'main' (the run* folders) or an extra sweep's "
        "tag (run_<tag>* folders); repeatable; parallel jobs may each take one",
    )
    p.add_argument(
        "--group-size",
        type=int,
        default=None,
        help="seeds per run folder run_seeds<a>-<b> (default: 5 for bridged envs, which step on "
        "the host; all seeds in one folder 'run' otherwise)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra CLI override, e.g. --set hidden=[32,32] (repeatable); a resumed folder "
        "takes only the speed keys (--set host_workers=8)",
    )
    p.add_argument("--stats-only", action="store_true", help="no training; statistics only")
    p.add_argument("--resamples", type=int, default=st.N_RESAMPLES, help="bootstrap resamples")
    return p.parse_args(argv)


def read_steps_done(folder: Path) -> int:
    """Env steps every run of a run folder has completed (0 without metrics.csv)."""
    path = folder / "metrics.csv"
    if not path.is_file():
        return 0
    from fper_jax.results import read_metrics_csv

    runs = read_metrics_csv(path)
    return min((int(r.step[-1]) for r in runs if len(r.step)), default=0) if runs else 0


def saved_total_steps(folder: Path) -> int | None:
    """``total_steps`` from a run folder's config.yaml, or None without one."""
    path = folder / "config.yaml"
    if not path.is_file():
        return None
    from omegaconf import OmegaConf

    return int(OmegaConf.load(path)["total_steps"])


def is_complete(folder: Path) -> bool:
    """Whether a run folder has finished its budget (summary and every evaluation written)."""
    total = saved_total_steps(folder)
    return (
        total is not None
        and (folder / "summary.json").is_file()
        and (read_steps_done(folder) >= total)
    )


def has_checkpoint(folder: Path) -> bool:
    """Whether a run folder holds an orbax checkpoint step to resume from."""
    checkpoints = folder / "checkpoints"
    return checkpoints.is_dir() and any(p.name.isdigit() for p in checkpoints.iterdir())


def seed_groups(first: int, n: int, size: int) -> list[tuple[int, int]]:
    """(first seed, count) of consecutive groups of at most ``size`` covering n seeds."""
    return [(s, min(size, first + n - s)) for s in range(first, first + n, size)]


def job_folders(
    setting_dir: Path,
    bridged: bool,
    first: int,
    n: int,
    group_size: int | None,
    prefix: str = "run",
) -> list[tuple[Path, int, int]]:
    """(run folder, first seed, seed count) of each job of a setting.

    One folder ``run`` holding all seeds, unless a group size is given (or the env is bridged,
    whose host stepping makes a smaller job the unit: ``BRIDGED_GROUP_SIZE``): then one folder
    ``run_seeds<a>-<b>`` per group of consecutive seeds (``prefix`` replaces ``run``).
    """
    size = group_size or (BRIDGED_GROUP_SIZE if bridged else None)
    if size is None:
        return [(setting_dir / prefix, first, n)]
    return [
        (setting_dir / f"{prefix}_seeds{s}-{s + k - 1}", s, k)
        for s, k in seed_groups(first, n, size)
    ]


def is_set_aside(folder_name: str) -> bool:
    """Whether a run folder was moved aside (``run.incomplete-<n>``): out of stats and times."""
    return "." in folder_name


def run_folders(setting_dir: Path) -> list[Path]:
    """The run folders of a setting that have a summary.json (``run`` or ``run_seeds*``).

    Where some have finished their budget, only those: a seed group still running (or killed)
    would otherwise enter the statistics as runs censored at its last evaluation. A lone
    unfinished folder is kept, and its statistics say how far it got.
    """
    if not setting_dir.is_dir():
        return []
    folders = sorted(
        p
        for p in setting_dir.iterdir()
        if p.is_dir() and p.name.startswith("run") and not is_set_aside(p.name)
        if (p / "summary.json").is_file()
    )
    complete = [p for p in folders if is_complete(p)]
    return complete or folders


def device_description() -> list[str]:
    """``jax.devices()`` as strings, e.g. ["cuda:0 NVIDIA H100 80GB HBM3"]."""
    import jax

    return [f"{d} {getattr(d, 'device_kind', '')}".strip() for d in jax.devices()]


@contextlib.contextmanager
def _timing_records(setting_dir: Path):
    """``<setting_dir>/timing.json``'s records, locked: seed groups may run as parallel jobs."""
    setting_dir.mkdir(parents=True, exist_ok=True)
    path = setting_dir / TIMING_FILE
    with open(setting_dir / (TIMING_FILE + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        records = json.loads(path.read_text()) if path.is_file() else []
        yield records
        path.write_text(json.dumps(records, indent=2) + "\n")


def append_timing(setting_dir: Path, record: dict[str, Any]) -> None:
    """Adds one command's record to ``<setting_dir>/timing.json``."""
    with _timing_records(setting_dir) as records:
        records.append(record)


def replace_timing(setting_dir: Path, started: dict[str, Any], record: dict[str, Any]) -> None:
    """Replaces the record ``started`` (the placeholder `_train` wrote) by ``record``."""
    with _timing_records(setting_dir) as records:
        records[records.index(started)] = record


def relabel_timing(setting_dir: Path, folder: str, new_folder: str) -> None:
    """Points the records of run folder ``folder`` at ``new_folder`` (it was moved aside)."""
    with _timing_records(setting_dir) as records:
        for record in records:
            if record.get("folder") == folder:
                record["folder"] = new_folder


def _train(
    folder: Path, settings: dict[str, Any], setting_dir: Path, script_argv: list[str]
) -> int:
    """Runs one sweep through `fper_jax.train.run` and records wall time, devices and steps
    before/after, with the equivalent command line (to rerun it by hand)."""
    import jax

    from fper_jax import train
    from fper_jax.cli_config import command_line

    before = read_steps_done(folder)
    cli = "python -m fper_jax.train " + command_line(settings)
    print(f"$ {cli}", flush=True)
    # recorded first with wall_s None, so a job killed mid-run still leaves its command
    started = {
        "cli": cli,
        "rc": None,
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "folder": folder.name,
        "pid": os.getpid(),
    }
    append_timing(setting_dir, started)
    start = time.perf_counter()
    try:
        train.run(progress=True, table=True, **settings)
        rc = 0
    except ValueError as e:  # a bad setting (`UsageError`): the CLI's one line
        print(f"error: {e}", file=sys.stderr)
        rc = 2
    except KeyboardInterrupt:
        print(f"interrupted; continue by running the script again ({folder})", file=sys.stderr)
        rc = 130
    except Exception:  # a library error: report it, let the other settings go on
        traceback.print_exc()
        rc = 1
    wall = time.perf_counter() - start
    replace_timing(
        setting_dir,
        started,
        {
            "started": started["started"],
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "script": " ".join(script_argv),
            "cli": cli,
            "folder": folder.name,
            "rc": rc,
            "wall_s": round(wall, 1),
            "steps_before": before,
            "steps_after": read_steps_done(folder),
            "devices": device_description(),
            "host": platform.node(),
            "python": platform.python_version(),
            "jax": jax.__version__,
        },
    )
    return rc


def train_setting(
    setting: Setting, args: argparse.Namespace, out: Path, script_argv: list[str]
) -> int:
    """Runs (or resumes, or skips when finished) one setting's sweep(s); returns an exit code."""
    setting_dir = out / setting.key
    total = args.total_steps or setting.total_steps
    jobs = []
    from fper_jax.cli_config import SPEED_KEYS, parse_overrides

    overrides = parse_overrides(args.overrides)  # this script's --set key=value
    for tag, settings in ((None, setting.settings), *setting.extra):
        if args.sweep and (tag or "main") not in args.sweep:
            continue
        base = {**settings, "total_steps": total, **overrides}
        prefix = "run" if tag is None else f"run_{tag}"
        first = args.seed + setting.first_seed
        folders = job_folders(
            setting_dir, setting.bridged, first, args.seeds, args.group_size, prefix
        )
        jobs += [(folder, first, n, base) for folder, first, n in folders]
    for folder, first, n, base in jobs:
        if folder.exists() and is_complete(folder):
            print(f"{folder}: finished, skipped")
            continue
        if folder.exists() and (folder / "config.yaml").is_file():
            if not has_checkpoint(folder):
                k = 1
                while folder.with_name(f"{folder.name}.incomplete-{k}").exists():
                    k += 1
                aside = folder.with_name(f"{folder.name}.incomplete-{k}")
                print(f"{folder}: unfinished and no checkpoint to resume; moved to {aside.name}")
                shutil.move(str(folder), str(aside))
                relabel_timing(setting_dir, folder.name, aside.name)
            else:
                saved = saved_total_steps(folder)
                if saved != total:
                    print(f"{folder}: resuming with its saved total_steps={saved} (not {total})")
                speed = {k: v for k, v in overrides.items() if k in SPEED_KEYS}
                rc = _train(folder, {"resume": str(folder), **speed}, setting_dir, script_argv)
                if rc:
                    return rc
                continue
        if args.resume:
            print(f"error: --resume but {folder} has no run to continue", file=sys.stderr)
            return 2
        job = {**base, "seed": first, "seeds": n, "out": str(folder)}
        rc = _train(folder, job, setting_dir, script_argv)
        if rc:
            return rc
    return 0


def timing_summary(setting_dir: Path) -> dict[str, Any]:
    """Commands, total wall time and devices from a setting's timing.json."""
    path = setting_dir / TIMING_FILE
    records = json.loads(path.read_text()) if path.is_file() else []
    set_aside = [r for r in records if is_set_aside(r.get("folder", ""))]
    records = [r for r in records if r not in set_aside]
    killed = [r for r in records if r.get("wall_s") is None]
    records = [r for r in records if r.get("wall_s") is not None]
    return {
        "wall_s_total": round(sum(r["wall_s"] for r in records), 1),
        "killed_commands": len(killed),  # jobs killed mid-run: their time is not counted
        "set_aside_commands": len(set_aside),
        "devices": sorted({", ".join(r["devices"]) for r in records}),
        "commands": [
            {k: r[k] for k in ("date", "script", "cli", "wall_s", "steps_before", "steps_after")}
            for r in records
        ],
    }


def pooled_folders(setting: Setting, own: Path) -> list[Path]:
    """The run folders of ``setting.pooled`` whose env, threshold, budget and evaluation
    interval equal those of ``own`` (one of the setting's folders); the others are named on
    stderr and left out (e.g. under a quick check's smaller budget)."""
    from omegaconf import OmegaConf

    def key(folder: Path) -> tuple:
        cfg = OmegaConf.load(folder / "config.yaml")
        return tuple(cfg[k] for k in ("env", "threshold", "total_steps", "eval_every"))

    reference = key(own)
    found = [f for pooled in setting.pooled for f in run_folders(RESULTS / pooled)]
    kept = [f for f in found if key(f) == reference]
    for f in found:
        if f not in kept:
            print(f"{setting.key}: {f} not pooled (another budget or env)", file=sys.stderr)
    return kept


def experiment_stats(
    name: str,
    settings: Sequence[Setting],
    out: Path,
    pairs: PairsArg = None,
    resamples: int = st.N_RESAMPLES,
) -> dict[str, Any]:
    """Statistics of every setting that has run folders; ``{"experiment", "settings"}``."""
    result: dict[str, Any] = {"experiment": name, "settings": {}}
    for setting in settings:
        folders = run_folders(out / setting.key)
        if not folders:
            continue
        folders += pooled_folders(setting, folders[0])
        chosen = None
        choose = pairs.get(setting.key) if isinstance(pairs, dict) else pairs
        if choose is not None:
            chosen = choose(st.folder_stats(folders, pairs=[], n_resamples=10)["cells"])
        s = st.folder_stats(folders, pairs=chosen, n_resamples=resamples)
        s["title"] = setting.title
        s["timing"] = timing_summary(out / setting.key)
        result["settings"][setting.key] = s
    return result


def curves_axes(ax, runs, threshold: float, title: str) -> None:
    """One panel: mean ± std (shaded) of the eval return per cell, threshold dashed."""
    from fper_jax.plots import group_curve
    from fper_jax.results import group_runs

    for label, group in group_runs(runs).items():
        steps, mean, std = group_curve(group)
        (line,) = ax.plot(steps, mean, label=f"{label_of(label)} (n={len(group)})", lw=1.5)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.axhline(threshold, color="grey", ls="--", lw=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("average evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def load_runs(setting_dir: Path, pooled: Sequence[str] = ()) -> list:
    """Pooled `RunCurve`s of a setting's run folders (and of ``pooled``'s, see `Setting`)."""
    from fper_jax.results import read_metrics_csv

    runs = []
    dirs = [setting_dir, *(RESULTS / p for p in pooled)]
    for folder in (f for d in dirs for f in run_folders(d)):
        runs.extend(read_metrics_csv(folder / "metrics.csv"))
    return runs


def curves_figure(settings: Sequence[Setting], out: Path, stats: dict[str, Any], path: Path):
    """The paper's style: one panel per setting ((a), (b), ...), mean ± std over seeds."""
    from matplotlib.figure import Figure

    present = [s for s in settings if s.key in stats["settings"]]
    if not present:
        return None
    fig = Figure(figsize=(6.0 * len(present), 4.5), layout="constrained")
    axes = fig.subplots(1, len(present), squeeze=False)[0]
    for i, (ax, setting) in enumerate(zip(axes, present, strict=True)):
        threshold = stats["settings"][setting.key]["threshold"]
        title = f"({chr(97 + i)}) {setting.title}" if len(present) > 1 else setting.title
        curves_axes(ax, load_runs(out / setting.key, setting.pooled), threshold, title)
    fig.savefig(path, dpi=130)
    return path


def print_tables(stats: dict[str, Any]) -> None:
    """Each setting's cells and comparison sentences, plus wall time and devices."""
    for s in stats["settings"].values():
        print()
        print(st.format_table(s))
        t = s["timing"]
        print(f"  wall time {t['wall_s_total']:.0f} s on {'; '.join(t['devices']) or '?'}")


def run_experiment(
    name: str,
    description: str,
    settings: Sequence[Setting],
    argv: Sequence[str] | None = None,
    pairs: PairsArg = None,
    figure: Callable[[Sequence[Setting], Path, dict[str, Any], Path], Any] = curves_figure,
) -> int:
    """Trains (resuming where possible), then writes ``stats.json`` and ``<name>.png``.

    Args:
      name: experiment name (default folder ``experiments/results/<name>``).
      description: the script's one-line description (for --help).
      settings: its sweeps.
      argv: flags (default ``sys.argv[1:]``), see `parse_args`.
      pairs: maps a setting's cells to the (a, b) or (a, b, family) labels to compare, or
        a dict of such maps by setting key; default: FPER vs PER and CER
        (`stats.default_pairs`).
      figure: draws the figure from (settings, out, stats, path).
    """
    script_argv = [Path(sys.argv[0]).name, *(sys.argv[1:] if argv is None else argv)]
    args = parse_args(description, argv, settings, name)
    out = Path(args.out)
    failed = 0
    if not args.stats_only:
        for setting in settings:
            if args.only and setting.key not in args.only:
                continue
            rc = train_setting(setting, args, out, script_argv)
            if rc:  # go on with the other settings; statistics cover what exists
                print(f"{setting.key}: exit status {rc}", file=sys.stderr)
                failed = failed or rc
    result = experiment_stats(name, settings, out, pairs, args.resamples)
    if not result["settings"]:
        print(f"no run folders under {out} yet")
        return failed
    st.write_json(out / "stats.json", result)
    png = figure(settings, out, result, out / f"{name}.png")
    print_tables(result)
    print(f"\nwrote {out / 'stats.json'}" + (f" and {png}" if png else ""))
    return failed


def finite_or_nan(value: Any) -> float:
    """A stats.json number ("inf" strings included) as float, None as nan."""
    value = st.from_json_number(value)
    return np.nan if value is None else float(value)
