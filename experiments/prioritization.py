"""Does prioritization matter on the paper's tasks? Uniform baselines and a replication.

The pre-registered plan is in experiments/README.md ("Does prioritization matter here?").
Cells, 20 seeds each, the presets and the paper's budgets otherwise:

- ``cartpole``, ``lunarlander``, ``halfcheetah`` (line-search cap 8), ``ant``: a ``uniform``
  cell, pooled with the existing PER and FPER cells of the same settings
  (``ablation_freshness/<task>``; MJX ant: ``table2_mjx/ant``);
- ``ant_replication``: ``uniform``, ``per``, ``fper`` (μ .95) on fresh seeds 20–39, one sweep;
- ``halfcheetah_replication``: ``per`` at Table 2's settings, seeds 0–19, on the current code,
  compared with Table 2's PER cell (H4).

Per task the comparisons PER − uniform and FPER − PER (AUC, Mann-Whitney, Holm within the
task). Writes ``experiments/results/prioritization/<task>/run*/``, ``stats.json`` (with
``replications``: H4) and ``prioritization.png``; repeat the command until all is finished.

    python experiments/prioritization.py --only cartpole
    python experiments/prioritization.py --only cartpole --seeds 2 --total-steps 2000 \\
      --out /tmp/prio --set hidden=[32,32] --set eval_every=500 --set learning_starts=200
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import stats as st
from common import RESULTS, Setting, run_experiment, run_folders

NAME = "prioritization"
CHUNK = 5000  # checkpoint_every of the MJX sweeps: a killed job loses little
# task -> (title, budget, FPER's mu, settings beyond env and variant, pooled folder, bridged)
TASKS: dict[str, tuple[str, int, float, dict[str, Any], str, bool]] = {
    "cartpole": (
        "CartPole-v1 (native JAX, Dueling DQN)",
        50_000,
        0.90,
        {},
        "ablation_freshness/cartpole",
        False,
    ),
    "lunarlander": (
        "LunarLander-v3 (gymnasium bridge, Dueling DQN)",
        100_000,
        0.90,
        {},
        "ablation_freshness/lunarlander",
        True,
    ),
    "halfcheetah": (
        "halfcheetah (brax MJX, DDPG)",
        150_000,
        0.98,
        {"mjx_ls_iterations": 8, "checkpoint_every": CHUNK},
        "ablation_freshness/halfcheetah",
        False,
    ),
    "ant": (
        "ant (brax MJX, DDPG)",
        150_000,
        0.95,
        {"checkpoint_every": CHUNK},
        "table2_mjx/ant",
        False,
    ),
}
REPLICATION_SEED = 20  # the ant replication's first seed: seeds 0-19 made the original cells
TABLE2_HALFCHEETAH = "table2_mjx/halfcheetah"
FAMILY = "task"


def make_settings() -> tuple[Setting, ...]:
    """The uniform cells of the four tasks, then the two replications."""
    uniform = tuple(
        Setting(
            key=task,
            settings=dict(env=task, variant=["uniform"], mu=[mu], **extra),
            title=title,
            total_steps=budget,
            bridged=bridged,
            pooled=(pooled,),
        )
        for task, (title, budget, mu, extra, pooled, bridged) in TASKS.items()
    )
    ant_title, ant_budget, ant_mu, ant_extra, _, _ = TASKS["ant"]
    hc_title, hc_budget, hc_mu, hc_extra, _, _ = TASKS["halfcheetah"]
    return (
        *uniform,
        Setting(
            key="ant_replication",
            settings=dict(env="ant", variant=["uniform", "per", "fper"], mu=[ant_mu], **ant_extra),
            title=f"{ant_title}, seeds 20-39",
            total_steps=ant_budget,
            first_seed=REPLICATION_SEED,
        ),
        Setting(
            key="halfcheetah_replication",
            settings=dict(env="halfcheetah", variant=["per"], mu=[hc_mu], **hc_extra),
            title=f"{hc_title}: PER rerun",
            total_steps=hc_budget,
        ),
    )


def task_pairs(mu: float):
    """PER − uniform and FPER (at ``mu``) − PER, one Holm family, where the cells exist."""

    def pairs(cells: dict[str, Any]) -> list[tuple[str, str, str]]:
        uniform, per = st.find_cell(cells, "uniform"), st.find_cell(cells, "per")
        fper = st.find_cell(cells, "fper", mu)
        wanted = ((per, uniform), (fper, per))
        return [(a, b, FAMILY) for a, b in wanted if a is not None and b is not None]

    return pairs


PAIRS = {task: task_pairs(spec[2]) for task, spec in TASKS.items()}
PAIRS["ant_replication"] = task_pairs(TASKS["ant"][2])
PAIRS["halfcheetah_replication"] = lambda cells: []


def replication_h4(out: Path, resamples: int) -> dict[str, Any] | None:
    """H4: the rerun PER cell against Table 2's (and, for reference, the ablation's) PER cell;
    None before the rerun has run folders."""
    new = run_folders(out / "halfcheetah_replication")
    if not new:
        return None
    rerun = st.folder_stats(new, pairs=[], n_resamples=resamples)["cells"]["per"]
    result: dict[str, Any] = {"rerun": rerun, "against": {}}
    for name, pooled in (("table2", TABLE2_HALFCHEETAH), ("ablation", TASKS["halfcheetah"][4])):
        folders = run_folders(RESULTS / pooled)
        if not folders:
            continue
        cells = st.folder_stats(folders, pairs=[], n_resamples=resamples)["cells"]
        old = cells[st.find_cell(cells, "per")]
        comp = st.compare_cells(rerun, old, n_resamples=resamples)
        comp["auc_old"] = old.get("auc_return_mean")
        comp["folders"] = [str(Path(f).relative_to(RESULTS)) for f in folders]
        result["against"][name] = comp
    st.add_holm(list(result["against"].values())[:1])  # H4 is a family of one: Table 2's
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Runs (or resumes) the sweeps, then statistics (with H4), the figure and the tables."""
    import argparse

    settings = make_settings()
    rc = run_experiment(NAME, __doc__.splitlines()[0], settings, argv, pairs=PAIRS)
    known = argparse.ArgumentParser(add_help=False)
    known.add_argument("--out", default=str(RESULTS / NAME))
    known.add_argument("--resamples", type=int, default=st.N_RESAMPLES)
    args, _ = known.parse_known_args(sys.argv[1:] if argv is None else argv)
    path = Path(args.out) / "stats.json"
    h4 = replication_h4(Path(args.out), args.resamples)
    if h4 is not None and path.is_file():
        import json

        data = json.loads(path.read_text())
        data["replications"] = {"halfcheetah_per": h4}
        st.write_json(path, data)
        for name, comp in h4["against"].items():
            t = comp.get("auc_return", {})
            print(
                f"halfcheetah PER rerun vs {name}: AUC {h4['rerun'].get('auc_return_mean')} vs "
                f"{comp['auc_old']}, diff {t.get('diff')} {t.get('ci95')}, p {t.get('p')}"
            )
    return rc


if __name__ == "__main__":
    sys.exit(main())
