"""Regenerates the paper-vs-ours tables of experiments/README.md from the stats.json files.

    python experiments/report.py            # rewrites the marked blocks of experiments/README.md
    python experiments/report.py --print    # prints them instead

Each block between ``<!-- BEGIN report:<experiment> -->`` and ``<!-- END report:<experiment> -->``
is replaced by a table of the paper's number and ours per cell ("pending" where no
``experiments/results/<experiment>/stats.json`` exists yet), one sentence per comparison saying
whether the paper's ordering holds in our data, and how the numbers were made (commands,
devices, wall-clock time).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
README = HERE / "README.md"
PENDING = "pending"

# Steps to threshold read from the paper's Tables 1 and 2 (five seeds; how the paper derived a
# table entry from its runs is not stated, most likely from the mean curve).
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "table1_cartpole": {"cartpole": {"fper_lp": 35_000, "cer": 40_000, "per": 37_000}},
    "table1_lunarlander": {"lunarlander": {"fper_lp": 7_500, "cer": 20_000, "per": 35_000}},
    "table2_mjx": {
        "halfcheetah": {"fper": 75_000, "per": 150_000},
        "ant": {"fper": 45_000, "per": 85_000},
    },
    "table2_gym": {
        "halfcheetah": {"fper": 75_000, "per": 150_000},
        "ant": {"fper": 45_000, "per": 85_000},
    },
}
PAPER_ENV = {
    ("table1_cartpole", "cartpole"): "CartPole-v1 (gym)",
    ("table1_lunarlander", "lunarlander"): "LunarLander-v2",
    ("table2_mjx", "halfcheetah"): "HalfCheetah-v1 (MuJoCo)",
    ("table2_mjx", "ant"): "Ant-v1 (MuJoCo)",
    ("table2_gym", "halfcheetah"): "HalfCheetah-v1 (MuJoCo)",
    ("table2_gym", "ant"): "Ant-v1 (MuJoCo)",
    ("figure4_mu", "cartpole"): "CartPole-v1 (gym)",
}
OUR_ENV = {
    ("table1_cartpole", "cartpole"): "CartPole-v1 in JAX (step-equal to gymnasium's)",
    ("table1_lunarlander", "lunarlander"): "gymnasium LunarLander-v3 (bridge)",
    ("table2_mjx", "halfcheetah"): "brax MJX halfcheetah",
    ("table2_mjx", "ant"): "brax MJX ant",
    ("table2_gym", "halfcheetah"): "gymnasium HalfCheetah-v5 (bridge)",
    ("table2_gym", "ant"): "gymnasium Ant-v5 (bridge)",
    ("figure4_mu", "cartpole"): "CartPole-v1 in JAX (step-equal to gymnasium's)",
}
THRESHOLDS = {"cartpole": 300, "lunarlander": -100, "halfcheetah": 500, "ant": 500}
FIGURE4_MUS = (0.7, 0.8, 0.9, 0.95, 0.99)
EXPERIMENTS = ("table1_cartpole", "table1_lunarlander", "figure4_mu", "table2_mjx", "table2_gym")
ALPHA = 0.05


def num(value: Any) -> float | None:
    """A stats.json number ("inf" strings included) as float; None stays None."""
    return float(value) if isinstance(value, str) else value


def fmt_steps(value: Any) -> str:
    """Steps as "35k" / "7.5k", inf as "never", None as "-"."""
    value = num(value)
    if value is None:
        return "-"
    if math.isinf(value):
        return "never"
    return f"{value / 1000:.1f}k" if value % 1000 else f"{value / 1000:.0f}k"


def fmt_p(p: float | None) -> str:
    """A p-value with two significant digits."""
    return "-" if p is None else f"{p:.2g}"


def load_stats(name: str, results: Path = RESULTS) -> dict[str, Any] | None:
    """``results/<name>/stats.json`` or None."""
    path = results / name / "stats.json"
    return json.loads(path.read_text()) if path.is_file() else None


def ours_cell(cell: dict[str, Any] | None) -> list[str]:
    """[median [CI], censored, mean-curve crossing, final return] of one cell, or pending."""
    if cell is None:
        return [PENDING] * 4
    lo, hi = cell["ci95"]
    final = cell["final_return_mean"]
    return [
        f"{fmt_steps(cell['median_steps'])} [{fmt_steps(lo)}, {fmt_steps(hi)}]",
        f"{cell['n_censored']}/{cell['n']}",
        fmt_steps(cell["mean_curve_steps"]),
        "-" if final is None else f"{final:.1f} ± {cell['final_return_std']:.1f}",
    ]


def ordering_sentence(
    comp: dict[str, Any], cells: dict[str, Any], paper: dict[str, float], threshold: float
) -> str:
    """Whether the paper's ordering of ``comp["a"]`` vs ``comp["b"]`` holds in our data."""
    a, b = comp["a"], comp["b"]
    pa, pb = paper.get(a), paper.get(b)
    p = comp["steps_to_threshold"]["p"]
    auc = comp["steps_to_threshold"]["auc"]
    ma, mb = fmt_steps(cells[a]["median_steps"]), fmt_steps(cells[b]["median_steps"])
    pf = comp["final_return"]["p"]
    fa, fb = cells[a]["final_return_mean"], cells[b]["final_return_mean"]
    final = ""
    if fa is not None and fb is not None:
        final = f"; final return {fa:.0f} vs {fb:.0f} (p={fmt_p(pf)})"
    if p is None:
        ours = f"no test possible (median {ma} vs {mb})"
    elif p >= ALPHA:
        ours = f"no significant difference (median {ma} vs {mb}, p={fmt_p(p)})"
    else:
        word = "earlier" if auc < 0.5 else "later"
        ours = f"{a} reaches {threshold:g} {word} than {b} (median {ma} vs {mb}, p={fmt_p(p)})"
    if pa is None or pb is None:
        return f"- {a} vs {b}: {ours}{final}."
    paper_earlier = pa < pb
    if p is not None and p < ALPHA:
        verdict = "the paper's ordering holds" if (auc < 0.5) == paper_earlier else "reversed"
    else:
        verdict = "the paper's ordering is not confirmed"
    order = "before" if paper_earlier else "after"
    return (
        f"- {a} vs {b}: paper {a} {order} {b} ({fmt_steps(pa)} vs {fmt_steps(pb)}); ours: "
        f"{ours}{final} — {verdict}."
    )


def provenance(name: str, key: str, s: dict[str, Any]) -> list[str]:
    """Environment note, commands, devices and wall time of one setting."""
    t = s.get("timing", {})
    scripts = sorted({c["script"] for c in t.get("commands", [])})
    cli = sorted({c["cli"] for c in t.get("commands", []) if "resume=" not in c["cli"]})
    same = key == "cartpole"  # our CartPole is step-for-step gymnasium's CartPole-v1
    note = (
        "the same dynamics"
        if same
        else "they differ, so compare orderings, not values (other agent code too)"
    )
    lines = [
        f"Environment: ours {OUR_ENV.get((name, key), key)}, paper "
        f"{PAPER_ENV.get((name, key), '?')}: {note}. "
        f"{s['steps_done']:,} of {s['total_steps']:,} env steps per run done"
        + ("" if s["complete"] else " (INCOMPLETE)")
        + f"; evaluation every {s['eval_every']:,} steps.",
        f"Made by: {'; '.join(f'`python experiments/{c}`' for c in scripts) or '?'} "
        f"({len(t.get('commands', []))} command(s); CLI: "
        f"{'; '.join(f'`{_relative(c)}`' for c in cli)}).",
        f"Machine: {'; '.join(t.get('devices', [])) or '?'}; wall-clock "
        f"{t.get('wall_s_total', 0) / 60:.1f} min in all (compilation included).",
    ]
    return lines


def _relative(command: str) -> str:
    """A command line with this checkout's absolute path removed (it differs per machine)."""
    root = str(Path(__file__).resolve().parents[1]) + "/"
    return command.replace(root, "")


def table_block(name: str, stats: dict[str, Any] | None) -> list[str]:
    """The README block of a table experiment (Tables 1 and 2)."""
    lines = []
    for key, paper in PAPER[name].items():
        s = (stats or {}).get("settings", {}).get(key)
        threshold = s["threshold"] if s else THRESHOLDS[key]
        lines += [
            f"**{key}** (threshold {threshold:g}; steps to threshold)",
            "",
            "| cell | paper | ours: median [95% CI] | ours: censored | ours: mean-curve "
            "crossing | ours: final return |",
            "|---|---|---|---|---|---|",
        ]
        labels = list(paper) + [c for c in (s["cells"] if s else {}) if c not in paper]
        for label in labels:
            cell = s["cells"].get(label) if s else None
            lines.append(
                f"| {label} | {fmt_steps(paper.get(label))} | " + " | ".join(ours_cell(cell)) + " |"
            )
        lines.append("")
        if s is None:
            lines.append(f"Ours: {PENDING} (no stats.json yet).")
        else:
            lines += [ordering_sentence(c, s["cells"], paper, threshold) for c in s["comparisons"]]
            lines.append("")
            lines += provenance(name, key, s)
        lines.append("")
    return lines


def figure4_block(stats: dict[str, Any] | None) -> list[str]:
    """The README block of Figure 4 (mu sweep)."""
    s = (stats or {}).get("settings", {}).get("cartpole")
    threshold = s["threshold"] if s else THRESHOLDS["cartpole"]
    lines = [
        f"| μ | ours: median steps to {threshold:g} [95% CI] | censored | mean-curve crossing | "
        "final return | p vs μ=0.9 (steps) | p vs μ=0.9 (final) |",
        "|---|---|---|---|---|---|---|",
    ]
    by_mu = {round(c["mu"], 4): (label, c) for label, c in (s["cells"] if s else {}).items()}
    tests = {c["a"]: c for c in (s["comparisons"] if s else [])}
    for mu in FIGURE4_MUS:
        label, cell = by_mu.get(round(mu, 4), (None, None))
        comp = tests.get(label)
        ps = [PENDING, PENDING] if s is None else ["ref.", "ref."]
        if comp:
            ps = [fmt_p(comp["steps_to_threshold"]["p"]), fmt_p(comp["final_return"]["p"])]
        lines.append(f"| {mu:g} | " + " | ".join(ours_cell(cell) + ps) + " |")
    lines.append("")
    if s is None:
        lines.append(f"Paper: best performance at μ = 0.90 (no numbers given). Ours: {PENDING}.")
    else:
        cells = list(s["cells"].values())
        best_final = max(
            (c for c in cells if c["final_return_mean"] is not None),
            key=lambda c: c["final_return_mean"],
            default=None,
        )
        best_steps = min(cells, key=lambda c: num(c["median_steps"]))
        worse = [
            f"μ={s['cells'][c['a']]['mu']:g}"
            for c in s["comparisons"]
            if c["steps_to_threshold"]["p"] is not None
            and c["steps_to_threshold"]["p"] < ALPHA
            and c["steps_to_threshold"]["auc"] > 0.5
        ]
        better = [
            f"μ={s['cells'][c['a']]['mu']:g}"
            for c in s["comparisons"]
            if c["steps_to_threshold"]["p"] is not None
            and c["steps_to_threshold"]["p"] < ALPHA
            and c["steps_to_threshold"]["auc"] < 0.5
        ]
        holds = not better and math.isclose(best_steps["mu"], 0.9)
        fastest = f"{best_steps['mu']:g} ({fmt_steps(best_steps['median_steps'])})"
        highest = "-"
        if best_final:
            highest = f"{best_final['mu']:g} ({best_final['final_return_mean']:.1f})"
        lines.append(
            "Paper: best performance at μ = 0.90 (no numbers given). Ours: the lowest median "
            f"steps to {threshold:g} at μ = {fastest}, the highest final return at μ = {highest}"
            + f"; significantly slower than μ = 0.9 (p < {ALPHA}): {', '.join(worse) or 'none'}"
            + f"; significantly faster: {', '.join(better) or 'none'} — "
            + ("the paper's ordering holds." if holds else "the paper's ordering is not confirmed.")
        )
        lines.append("")
        lines += provenance("figure4_mu", "cartpole", s)
    lines.append("")
    return lines


def block(name: str, results: Path = RESULTS) -> str:
    """The generated Markdown of one experiment."""
    stats = load_stats(name, results)
    lines = figure4_block(stats) if name == "figure4_mu" else table_block(name, stats)
    if stats is not None:
        where = f"results/{name}"
        lines.append(f"Figure: `{where}/{name}.png`; statistics: `{where}/stats.json`.")
    return "\n".join(lines).rstrip() + "\n"


def render(readme: str, results: Path = RESULTS, names: Sequence[str] = EXPERIMENTS) -> str:
    """``readme`` with every marked block regenerated."""
    for name in names:
        pattern = re.compile(
            rf"(<!-- BEGIN report:{name} -->\n).*?(<!-- END report:{name} -->)", re.DOTALL
        )
        readme = pattern.sub(lambda m, n=name: m.group(1) + block(n, results) + m.group(2), readme)
    return readme


def main(argv: Sequence[str] | None = None) -> int:
    """Rewrites (or prints) the README's report blocks."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--print", action="store_true", help="print the blocks, write nothing")
    parser.add_argument("--results", default=str(RESULTS), help="folder of <experiment>/ dirs")
    parser.add_argument("--readme", default=str(README))
    args = parser.parse_args(argv)
    results = Path(args.results)
    if args.print:
        for name in EXPERIMENTS:
            print(f"## {name}\n\n{block(name, results)}")
        return 0
    path = Path(args.readme)
    path.write_text(render(path.read_text(), results))
    print(f"rewrote the report blocks of {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
