"""TensorBoard event streams for ``logger=tensorboard``: one per run of a sweep.

``<run folder>/tensorboard/<variant>/mu<mu>/seed<seed>/`` holds a run's events (so TensorBoard
lists every run and its search box groups them by variant or μ), written by tensorboardX after
each chunk: the greedy eval return, the training return, the critic loss and the freshness
diagnostics, against env steps. Non-finite points (no episode ended, no update yet) are left
out. A resumed run purges its streams and writes them again from the restored metrics, so they
hold exactly the rows of ``metrics.csv``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from fper_jax.results import FRESHNESS_COLUMNS, RunCurve

FOLDER = "tensorboard"
LOGGERS = ("csv", "tensorboard")
TAGS = {
    "eval_return": "return/eval",
    "train_return": "return/train",
    "loss": "learn/loss",
    **{name: f"replay/{name}" for name in FRESHNESS_COLUMNS},
    "nonfinite_td": "replay/nonfinite_td",
}


def run_folder(out: Path, variant: str, mu: float, seed: int) -> Path:
    """Where run (variant, mu, seed) of the sweep in ``out`` writes its events."""
    return out / FOLDER / variant / f"mu{mu:g}" / f"seed{seed}"


class RunWriters:
    """One ``tensorboardX.SummaryWriter`` per run; `write` adds the rows not yet written."""

    def __init__(self, out: Path, specs: Sequence, resumed: bool = False):
        from tensorboardX import SummaryWriter

        purge = 1 if resumed else None  # every event at step >= 1, i.e. all of them
        self._writers = [
            SummaryWriter(str(run_folder(out, s.variant, s.mu, s.seed)), purge_step=purge)
            for s in specs
        ]
        self._rows = 0

    def write(self, runs: Sequence[RunCurve]) -> None:
        """Rows of ``runs`` (the whole curves so far) from the first one not yet written."""
        for writer, run in zip(self._writers, runs, strict=True):
            columns = {
                "eval_return": run.eval_return,
                "train_return": run.train_return,
                "loss": run.loss,
                **(run.freshness or {}),
                **({} if run.nonfinite_td is None else {"nonfinite_td": run.nonfinite_td}),
            }
            for i in range(self._rows, len(run.step)):
                for name, values in columns.items():
                    value = float(values[i])
                    if math.isfinite(value):
                        writer.add_scalar(TAGS[name], value, int(run.step[i]))
            writer.flush()
        self._rows = len(runs[0].step) if runs else 0

    def close(self) -> None:
        for writer in self._writers:
            writer.close()
