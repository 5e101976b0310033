"""Sensitivity of the paper's silent choices on CartPole-v1 (issue 18): PER and FPER under each.

Four sweeps of ``per`` and ``fper`` (mu 0.9, no lifetime pointer) × 20 seeds, 50k steps each,
the CartPole preset otherwise (Double DQN off, learning from step 1k, beta annealed 0.4 -> 1):

- ``baseline``: the preset;
- ``double``: Double-DQN targets (Eq. 8's inner argmax by the online network), ``double=true``;
- ``learning_starts_10k``: learning once the buffer is full (Algorithm 1's t > N),
  ``learning_starts=10000``;
- ``beta_fixed``: beta held at 0.4, ``anneal_beta=false``.

The factors are static settings of the CLI (not traced), so each level is its own vmapped
sweep of 40 runs. Besides each sweep's FPER-vs-PER test, ``stats.json`` gets
``factor_comparisons``: FPER vs PER under every level and each variant under every level
against the baseline, on AUC, steps to 300 and final return, Holm-corrected together.

    python experiments/sensitivity_cartpole.py
    python experiments/sensitivity_cartpole.py --seeds 2 --total-steps 2000 --out /tmp/sens \\
      --set hidden=[32,32] --set eval_every=500 --set eval_episodes=2 --only baseline
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import stats as st
from common import RESULTS, Setting, run_experiment

NAME = "sensitivity_cartpole"
BASE = dict(env="cartpole", variant=["per", "fper"], mu=[0.9])
FACTORS = {  # setting key: (the override, a short description of the level)
    "double": (dict(double=True), "Double-DQN targets on (preset: off)"),
    "learning_starts_10k": (dict(learning_starts=10_000), "learning from step 10k (preset: 1k)"),
    "beta_fixed": (dict(anneal_beta=False), "β fixed at 0.4 (preset: annealed to 1)"),
}
BASELINE = "baseline"


def make_settings(keys: Sequence[str]) -> tuple[Setting, ...]:
    """The baseline sweep and one per factor whose CLI key is in ``keys``."""
    settings = [Setting(BASELINE, BASE, "CartPole-v1: the preset", 50_000)]
    for key, (override, title) in FACTORS.items():
        if set(override) <= set(keys):
            settings.append(Setting(key, {**BASE, **override}, f"CartPole-v1: {title}", 50_000))
    return tuple(settings)


def factor_comparisons(stats: dict[str, Any], n_resamples: int) -> list[dict[str, Any]]:
    """FPER vs PER in every setting, then per and fper of every factor against the baseline;
    `stats.compare_cells` each, Holm-corrected as one family ("sensitivity")."""
    settings = stats["settings"]
    comps = []
    for key, s in settings.items():
        a, b = st.find_cell(s["cells"], "fper"), st.find_cell(s["cells"], "per")
        if a and b:
            test = st.compare_cells(s["cells"][a], s["cells"][b], n_resamples=n_resamples)
            comps.append({"a": f"{key}/{a}", "b": f"{key}/{b}", "family": "sensitivity", **test})
    base = settings.get(BASELINE)
    for key, s in settings.items():
        if key == BASELINE or base is None:
            continue
        for variant in ("per", "fper"):
            a, b = st.find_cell(s["cells"], variant), st.find_cell(base["cells"], variant)
            if a and b:
                test = st.compare_cells(s["cells"][a], base["cells"][b], n_resamples=n_resamples)
                comps.append(
                    {"a": f"{key}/{a}", "b": f"{BASELINE}/{b}", "family": "sensitivity", **test}
                )
    st.add_holm(comps)
    return comps


def main(argv: Sequence[str] | None = None) -> int:
    """Runs (or resumes) the sweeps, statistics, the figure, then the factor comparisons.

    ``--skip-missing`` leaves out a factor whose CLI key the library lacks yet (``anneal_beta``
    until it exists); without it a missing key is an error.
    """
    from fper_jax.cli_config import KEYS

    argv = list(sys.argv[1:] if argv is None else argv)
    skip = "--skip-missing" in argv
    argv = [a for a in argv if a != "--skip-missing"]
    missing = [o.split("=")[0] for o, _ in FACTORS.values() if o.split("=")[0] not in KEYS]
    if missing and not skip:
        print(
            f"error: CLI key(s) {', '.join(missing)} not in fper_jax yet; --skip-missing runs "
            "without those factors (a test)",
            file=sys.stderr,
        )
        return 2
    settings = make_settings(KEYS)
    rc = run_experiment(NAME, __doc__.splitlines()[0], settings, argv)
    out = Path(RESULTS / NAME)
    for i, a in enumerate(argv):  # where run_experiment wrote (its --out)
        if a == "--out":
            out = Path(argv[i + 1])
        elif a.startswith("--out="):
            out = Path(a.split("=", 1)[1])
    resamples = st.N_RESAMPLES
    if "--resamples" in argv:
        resamples = int(argv[argv.index("--resamples") + 1])
    path = out / "stats.json"
    if path.is_file():
        stats = json.loads(path.read_text())
        stats["factor_comparisons"] = factor_comparisons(stats, resamples)
        st.write_json(path, stats)
        for c in stats["factor_comparisons"]:
            t = c.get("auc_return")
            auc = "" if t is None else f"AUC {t['diff']:+.1f}, Holm p={t['p_holm']:.2g}"
            print(f"  {c['a']} vs {c['b']}: {auc}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
