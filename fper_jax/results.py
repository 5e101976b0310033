"""Metrics rows, per-run and per-variant summaries: pure functions over lists of runs.

A run is a `RunCurve`: its labels (variant, mu, seed) and one entry per evaluation. The CLI
builds them from a sweep's ``Metrics`` with `runs_from_metrics`; experiment scripts can read
them back from a run folder's ``metrics.csv`` with `read_metrics_csv` and summarise or plot
runs of several folders together.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# Freshness diagnostics per evaluation (`fper_jax.loop.Metrics`): buffer_age, the mean age in
# env steps of the filled slots; sampled_age and sampled_count, the mean age and replay count C
# of the transitions replayed since the last evaluation; newest_mass, the sampling mass on the
# newest 10% of filled slots.
FRESHNESS_COLUMNS = ("buffer_age", "sampled_age", "newest_mass", "sampled_count")
LEGACY_METRICS_COLUMNS = (
    "variant",
    "mu",
    "seed",
    "step",
    "eval_return",
    "train_return",
    "loss",
    "status",
)
# nonfinite_td: the run's count, so far, of non-finite |δ| the buffer ignored (issue 20)
FRESHNESS_METRICS_COLUMNS = LEGACY_METRICS_COLUMNS[:-1] + FRESHNESS_COLUMNS + ("status",)
METRICS_COLUMNS = FRESHNESS_METRICS_COLUMNS[:-1] + ("nonfinite_td", "status")
FLOAT_COLUMNS = ("mu", "eval_return", "train_return", "loss", *FRESHNESS_COLUMNS)
OK, DIVERGED = "ok", "diverged"


@dataclasses.dataclass(frozen=True, eq=False)
class RunCurve:
    """One run's learning curve."""

    variant: str
    mu: float
    seed: int
    step: np.ndarray  # [E] int64, env steps at each evaluation
    eval_return: np.ndarray  # [E] float32, mean greedy return
    train_return: np.ndarray  # [E] float32, mean training-episode return (nan if none ended)
    loss: np.ndarray  # [E] float32, mean critic loss (nan if no update)
    finite: np.ndarray  # [E] bool, loss and parameters finite at that evaluation
    freshness: dict[str, np.ndarray] | None = None  # FRESHNESS_COLUMNS -> [E] float32
    nonfinite_td: np.ndarray | None = None  # [E] int64, non-finite |δ| ignored by the buffer so far


def runs_from_metrics(specs: Sequence[Any], metrics: Any) -> list[RunCurve]:
    """Splits a sweep's metrics into runs.

    Args:
      specs: R objects with ``variant``, ``mu`` and ``seed`` (e.g. `fper_jax.loop.RunSpec`).
      metrics: anything with ``step, eval_return, train_return, loss, finite`` arrays of shape
        [R, E] (e.g. `fper_jax.loop.Metrics` from a sweep's ``run``), and optionally the
        `FRESHNESS_COLUMNS`.
    """
    fields = ("step", "eval_return", "train_return", "loss", "finite")
    fields += tuple(f for f in (*FRESHNESS_COLUMNS, "nonfinite_td") if hasattr(metrics, f))
    arrays = {f: np.asarray(getattr(metrics, f)) for f in fields}
    has_freshness = all(f in arrays for f in FRESHNESS_COLUMNS)
    for name, array in arrays.items():
        if array.ndim != 2 or array.shape[0] != len(specs):
            raise ValueError(f"metrics.{name} has shape {array.shape}; expected [{len(specs)}, E]")
    return [
        RunCurve(
            variant=spec.variant,
            mu=float(spec.mu),
            seed=int(spec.seed),
            step=arrays["step"][i].astype(np.int64),
            eval_return=arrays["eval_return"][i].astype(np.float32),
            train_return=arrays["train_return"][i].astype(np.float32),
            loss=arrays["loss"][i].astype(np.float32),
            finite=arrays["finite"][i].astype(bool),
            freshness={f: arrays[f][i].astype(np.float32) for f in FRESHNESS_COLUMNS}
            if has_freshness
            else None,
            nonfinite_td=arrays["nonfinite_td"][i].astype(np.int64)
            if "nonfinite_td" in arrays
            else None,
        )
        for i, spec in enumerate(specs)
    ]


def diverged_index(finite: np.ndarray) -> int | None:
    """Index of the first evaluation whose ``finite`` flag is False, or None."""
    bad = np.flatnonzero(~np.asarray(finite, bool))
    return int(bad[0]) if bad.size else None


def statuses(run: RunCurve) -> list[str]:
    """Per evaluation: "ok", or "diverged" from the first non-finite evaluation on."""
    first = diverged_index(run.finite)
    n = len(run.step)
    return [OK if first is None or i < first else DIVERGED for i in range(n)]


def steps_to_threshold(
    steps: Sequence[int], returns: Sequence[float], threshold: float | None
) -> int | None:
    """Env steps of the first evaluation at or above ``threshold``, or None if none is (or
    there is no threshold)."""
    if threshold is None:
        return None
    for step, value in zip(steps, returns, strict=True):
        if value >= threshold:
            return int(step)
    return None


def _finite_or_none(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def run_summary(run: RunCurve, threshold: float | None) -> dict[str, Any]:
    """One run's entry of ``summary.json``.

    ``final_return`` is the last evaluation's return (None if not finite), also for a diverged
    run: a diverged agent is scored by what its broken policy gets. ``steps_to_threshold``
    only counts evaluations before the divergence.
    """
    first_bad = diverged_index(run.finite)
    valid = len(run.step) if first_bad is None else first_bad
    entry = {
        "variant": run.variant,
        "mu": run.mu,
        "seed": run.seed,
        "final_return": _finite_or_none(run.eval_return[-1]) if len(run.step) else None,
        "steps_to_threshold": steps_to_threshold(
            run.step[:valid], run.eval_return[:valid], threshold
        ),
        "status": OK if first_bad is None else DIVERGED,
        "diverged_at_step": None if first_bad is None else int(run.step[first_bad]),
    }
    if run.freshness is not None and len(run.step):
        entry["final_freshness"] = {
            name: _finite_or_none(run.freshness[name][-1]) for name in FRESHNESS_COLUMNS
        }
    if run.nonfinite_td is not None and len(run.step):
        entry["nonfinite_td"] = int(run.nonfinite_td[-1])
    return entry


def group_label(variant: str, mu: float, several_mus: bool) -> str:
    """Name of a variant group: ``variant``, or ``variant(mu=0.9)`` when it ran at several mu."""
    return f"{variant}(mu={mu:g})" if several_mus else variant


def group_runs(runs: Iterable[RunCurve]) -> dict[str, list[RunCurve]]:
    """Runs grouped by variant (and mu, where one variant ran at several), in first-seen order."""
    runs = list(runs)
    mus: dict[str, set[float]] = {}
    for run in runs:
        mus.setdefault(run.variant, set()).add(run.mu)
    groups: dict[str, list[RunCurve]] = {}
    for run in runs:
        label = group_label(run.variant, run.mu, len(mus[run.variant]) > 1)
        groups.setdefault(label, []).append(run)
    return groups


def median_steps(values: Sequence[int | None]) -> float | None:
    """Median steps to threshold, a run that never reached it counting as infinitely many.

    None when at least half the runs did not reach it (or there are no runs).
    """
    if not values:
        return None
    median = float(np.median([math.inf if v is None else float(v) for v in values]))
    return median if math.isfinite(median) else None


def variant_summary(run_summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Statistics over the runs (seeds) of one group, from their `run_summary` entries.

    mean / std (population, ddof 0) over the runs with a finite final return; ``n`` counts
    all runs of the group.
    """
    finals = [r["final_return"] for r in run_summaries if r["final_return"] is not None]
    steps = [r["steps_to_threshold"] for r in run_summaries]
    return {
        "variant": run_summaries[0]["variant"],
        "mu": run_summaries[0]["mu"],
        "median_steps_to_threshold": median_steps(steps),
        "n_reached": sum(s is not None for s in steps),
        "mean_final_return": float(np.mean(finals)) if finals else None,
        "std_final_return": float(np.std(finals)) if finals else None,
        "n": len(run_summaries),
        "n_diverged": sum(r["status"] == DIVERGED for r in run_summaries),
    }


def summarize(env: str, threshold: float | None, runs: Sequence[RunCurve]) -> dict[str, Any]:
    """The ``summary.json`` dict of a list of runs.

    ``{"env", "threshold", "runs": [run_summary ...], "variants": {label: variant_summary}}``.
    """
    per_run = {id(run): run_summary(run, threshold) for run in runs}
    return {
        "env": env,
        "threshold": None if threshold is None else float(threshold),
        "runs": [per_run[id(run)] for run in runs],
        "variants": {
            label: variant_summary([per_run[id(run)] for run in group])
            for label, group in group_runs(runs).items()
        },
    }


def _number(value: Any) -> str:
    return str(np.float32(value))


def metrics_rows(runs: Iterable[RunCurve]) -> list[dict[str, Any]]:
    """One dict per run × evaluation with the `METRICS_COLUMNS` keys, runs in order."""
    rows = []
    for run in runs:
        for i, status in enumerate(statuses(run)):
            rows.append(
                {
                    "variant": run.variant,
                    "mu": run.mu,
                    "seed": run.seed,
                    "step": int(run.step[i]),
                    "eval_return": float(run.eval_return[i]),
                    "train_return": float(run.train_return[i]),
                    "loss": float(run.loss[i]),
                    "status": status,
                    **{
                        name: float(run.freshness[name][i]) if run.freshness else math.nan
                        for name in FRESHNESS_COLUMNS
                    },
                    # unknown (a run from before the counter): an empty cell
                    "nonfinite_td": "" if run.nonfinite_td is None else int(run.nonfinite_td[i]),
                }
            )
    return rows


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_metrics_csv(path: str | os.PathLike, runs: Iterable[RunCurve]) -> None:
    """Writes ``metrics.csv`` (replacing it atomically); floats keep their float32 value."""
    path = Path(path)
    lines = [",".join(METRICS_COLUMNS)]
    for row in metrics_rows(runs):
        cells = []
        for column in METRICS_COLUMNS:
            value = row[column]
            cells.append(_number(value) if column in FLOAT_COLUMNS else str(value))
        lines.append(",".join(cells))
    _write_atomic(path, "\n".join(lines) + "\n")


def read_metrics_csv(path: str | os.PathLike) -> list[RunCurve]:
    """Reads a ``metrics.csv`` back into runs (in file order of first appearance)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        columns = tuple(reader.fieldnames or ())
        # older files: before the freshness diagnostics, before nonfinite_td
        if columns not in (METRICS_COLUMNS, FRESHNESS_METRICS_COLUMNS, LEGACY_METRICS_COLUMNS):
            raise ValueError(f"{path}: columns {reader.fieldnames}, expected {METRICS_COLUMNS}")
        by_run: dict[tuple[str, float, int], list[dict[str, str]]] = {}
        for row in reader:
            by_run.setdefault((row["variant"], float(row["mu"]), int(row["seed"])), []).append(row)
    runs = []
    for (variant, mu, seed), rows in by_run.items():
        runs.append(
            RunCurve(
                variant=variant,
                mu=mu,
                seed=seed,
                step=np.array([int(r["step"]) for r in rows], np.int64),
                eval_return=np.array([float(r["eval_return"]) for r in rows], np.float32),
                train_return=np.array([float(r["train_return"]) for r in rows], np.float32),
                loss=np.array([float(r["loss"]) for r in rows], np.float32),
                finite=np.array([r["status"] == OK for r in rows], bool),
                freshness={
                    name: np.array([float(r[name]) for r in rows], np.float32)
                    for name in FRESHNESS_COLUMNS
                }
                if columns != LEGACY_METRICS_COLUMNS
                else None,
                nonfinite_td=np.array([int(r["nonfinite_td"]) for r in rows], np.int64)
                if columns == METRICS_COLUMNS and all(r["nonfinite_td"] for r in rows)
                else None,
            )
        )
    return runs


def float32_rounded(tree: Any) -> Any:
    """``tree`` with every float written as its shortest float32 repr (241.10000610351562 ->
    241.1), the precision of the metrics it comes from, so the file and the table agree."""
    if isinstance(tree, float):
        return float(str(np.float32(tree))) if math.isfinite(tree) else tree
    if isinstance(tree, dict):
        return {k: float32_rounded(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return [float32_rounded(v) for v in tree]
    return tree


def write_summary(path: str | os.PathLike, summary: dict[str, Any]) -> None:
    """Writes ``summary.json`` (atomically, floats at float32 precision; non-finite numbers
    must already be None)."""
    text = json.dumps(float32_rounded(summary), indent=2, allow_nan=False)
    _write_atomic(Path(path), text + "\n")


@dataclasses.dataclass(frozen=True)
class Results:
    """A finished (or partly run) sweep as Python objects: what `fper_jax.train.run` returns.

    ``runs``: one `RunCurve` per run, in the sweep's order (variant × mu × seed);
    ``summary``: the ``summary.json`` dict (per-run and per-variant results);
    ``settings``: every key of the run, as in ``config.yaml``; ``out``: the run folder, or None
    where none was kept.
    """

    runs: list[RunCurve]
    summary: dict[str, Any]
    settings: dict[str, Any]
    out: Path | None


def load(folder: str | os.PathLike) -> Results:
    """The `Results` of a run folder (``metrics.csv``, ``summary.json``, ``config.yaml``)."""
    import yaml

    folder = Path(folder)
    return Results(
        runs=read_metrics_csv(folder / "metrics.csv"),
        summary=json.loads((folder / "summary.json").read_text()),
        settings=yaml.safe_load((folder / "config.yaml").read_text()),
        out=folder,
    )
