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

from stats import VERDICT_ROWS, fmt_steps  # one formatter for both
from stats import find_cell as find_label  # one grouping helper for both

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
for _key, _paper in (
    ("cartpole", "CartPole-v1 (gym)"),
    ("lunarlander", "LunarLander-v2"),
    ("halfcheetah", "HalfCheetah-v1 (MuJoCo)"),
    ("ant", "Ant-v1 (MuJoCo)"),
):
    PAPER_ENV[("ablation_freshness", _key)] = _paper
    OUR_ENV[("ablation_freshness", _key)] = OUR_ENV.get(
        ("table1_" + _key, _key), OUR_ENV.get(("table2_mjx", _key))
    )
for _key in ("baseline", "double", "learning_starts_10k", "beta_fixed"):
    PAPER_ENV[("sensitivity_cartpole", _key)] = PAPER_ENV[("table1_cartpole", "cartpole")]
    OUR_ENV[("sensitivity_cartpole", _key)] = OUR_ENV[("table1_cartpole", "cartpole")]
THRESHOLDS = {"cartpole": 300, "lunarlander": -100, "halfcheetah": 500, "ant": 500}
FIGURE4_MUS = (0.7, 0.8, 0.9, 0.95, 0.99)
EXPERIMENTS = (
    "table1_cartpole",
    "table1_lunarlander",
    "figure4_mu",
    "table2_mjx",
    "table2_gym",
    "ablation_freshness",
    "sensitivity_cartpole",
)
# the ablation's tasks and the mu of their FPER cells
ABLATION_TASKS = {"cartpole": 0.90, "lunarlander": 0.90, "halfcheetah": 0.98, "ant": 0.95}
ALPHA = 0.05


def num(value: Any) -> float | None:
    """A stats.json number ("inf" strings included) as float; None stays None."""
    return float(value) if isinstance(value, str) else value


def fmt_p(p: float | None) -> str:
    """A p-value with two significant digits."""
    return "-" if p is None else f"{p:.2g}"


def load_stats(name: str, results: Path = RESULTS) -> dict[str, Any] | None:
    """``results/<name>/stats.json`` or None."""
    path = results / name / "stats.json"
    return json.loads(path.read_text()) if path.is_file() else None


def fmt_auc(cell: dict[str, Any] | None) -> str:
    """A cell's mean AUC (mean eval return over the run) with its 95 % CI, or "-"."""
    if cell is None or cell.get("auc_return_mean") is None:
        return "-"
    lo, hi = cell["auc_return_ci95"]
    return f"{cell['auc_return_mean']:.1f} [{lo:.1f}, {hi:.1f}]"


def fmt_diff(test: dict[str, Any] | None) -> str:
    """A comparison's AUC difference (a - b) with its 95 % CI, or "-"."""
    if test is None:
        return "-"
    return f"{test['diff']:+.1f} [{test['ci95'][0]:+.1f}, {test['ci95'][1]:+.1f}]"


def fmt_p2(test: dict[str, Any] | None) -> str:
    """ "raw / Holm" p of one test, or "-"."""
    if test is None or test.get("p") is None:
        return "-"
    return f"{fmt_p(test['p'])} / {fmt_p(test.get('p_holm'))}"


def judged_p(test: dict[str, Any]) -> float | None:
    """The p a sentence is judged by: Holm-corrected where present, else raw."""
    return test.get("p_holm", test.get("p")) if test.get("p") is not None else None


def ours_cell(cell: dict[str, Any] | None) -> list[str]:
    """[median [CI], censored, mean-curve crossing, final return, AUC [CI]] of one cell."""
    if cell is None:
        return [PENDING] * 5
    lo, hi = cell["ci95"]
    final = cell["final_return_mean"]
    return [
        f"{fmt_steps(cell['median_steps'])} [{fmt_steps(lo)}, {fmt_steps(hi)}]",
        f"{cell['n_censored']}/{cell['n']}",
        fmt_steps(cell["mean_curve_steps"]),
        "-" if final is None else f"{final:.1f} ± {cell['final_return_std']:.1f}",
        fmt_auc(cell),
    ]


def comparison_table(comparisons: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown rows of a setting's comparisons: AUC difference, raw / Holm p of the three
    measures, and the paper's 5-seed reading."""
    lines = [
        "| comparison (a vs b) | AUC a − b [95% CI] | p AUC (raw / Holm) | p steps (raw / Holm) "
        "| p final (raw / Holm) | 5-seed draws: a first / b first / tie / neither |",
        "|---|---|---|---|---|---|",
    ]
    for c in comparisons:
        r = c.get("paper_reading")
        reading = "-"
        if r:
            reading = (
                f"{r['a_first']:.2f} / {r['b_first']:.2f} / {r['tie']:.2f} / {r['neither']:.2f}"
            )
        lines.append(
            f"| {c['a']} vs {c['b']} | {fmt_diff(c.get('auc_return'))} | "
            f"{fmt_p2(c.get('auc_return'))} | {fmt_p2(c['steps_to_threshold'])} | "
            f"{fmt_p2(c['final_return'])} | {reading} |"
        )
    return lines


def ordering_sentence(
    comp: dict[str, Any], cells: dict[str, Any], paper: dict[str, float], threshold: float
) -> str:
    """Whether the paper's ordering of ``comp["a"]`` vs ``comp["b"]`` holds in our data."""
    a, b = comp["a"], comp["b"]
    pa, pb = paper.get(a), paper.get(b)
    p = judged_p(comp["steps_to_threshold"])
    auc = comp["steps_to_threshold"]["auc"]
    ma, mb = fmt_steps(cells[a]["median_steps"]), fmt_steps(cells[b]["median_steps"])
    pf = comp["final_return"]["p"]
    fa, fb = cells[a]["final_return_mean"], cells[b]["final_return_mean"]
    final = ""
    if fa is not None and fb is not None:
        final = f"; final return {fa:.0f} vs {fb:.0f} (p={fmt_p(pf)})"
    ps = f"p={fmt_p(comp['steps_to_threshold']['p'])}"
    if "p_holm" in comp["steps_to_threshold"]:
        ps += f", Holm p={fmt_p(p)}"
    if p is None:
        ours = f"no test possible (median {ma} vs {mb})"
    elif p >= ALPHA:
        ours = f"no significant difference (median {ma} vs {mb}, {ps})"
    else:
        word = "earlier" if auc < 0.5 else "later"
        ours = f"{a} reaches {threshold:g} {word} than {b} (median {ma} vs {mb}, {ps})"
    t = comp.get("auc_return")
    if t is not None:
        pt = judged_p(t)
        word = (
            "no significant difference"
            if pt is None or pt >= ALPHA
            else ("higher" if t["diff"] > 0 else "lower")
        )
        final += f"; AUC {word} ({fmt_diff(t)}, Holm p={fmt_p(pt)})"
    r = comp.get("paper_reading")
    if r is not None:
        final += (
            f"; in {r['k']}-seed draws {a}'s mean curve crosses first in {r['a_first']:.0%}, "
            f"{b}'s in {r['b_first']:.0%} (tie {r['tie']:.0%}, neither {r['neither']:.0%})"
        )
    if pa is None or pb is None:
        return f"- {a} vs {b}: {ours}{final}."
    paper_earlier = pa < pb
    if p is not None and p < ALPHA:  # p: Holm-corrected where the stats have it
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
    same = s.get("env", key) == "cartpole"  # ours is step-for-step gymnasium's CartPole-v1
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
            "crossing | ours: final return | ours: AUC [95% CI] |",
            "|---|---|---|---|---|---|---|",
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
            lines += comparison_table(s["comparisons"])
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
        "final return | AUC [95% CI] | AUC − μ=0.9's [95% CI] | p vs μ=0.9 AUC (raw / Holm) | "
        "p vs μ=0.9 steps (raw / Holm) | p vs μ=0.9 final (raw / Holm) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    by_mu = {round(c["mu"], 4): (label, c) for label, c in (s["cells"] if s else {}).items()}
    tests = {c["a"]: c for c in (s["comparisons"] if s else [])}
    for mu in FIGURE4_MUS:
        label, cell = by_mu.get(round(mu, 4), (None, None))
        comp = tests.get(label)
        ps = [PENDING] * 4 if s is None else ["ref."] * 4
        if comp:
            ps = [
                fmt_diff(comp.get("auc_return")),
                fmt_p2(comp.get("auc_return")),
                fmt_p2(comp["steps_to_threshold"]),
                fmt_p2(comp["final_return"]),
            ]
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
        significant = [
            c
            for c in s["comparisons"]
            if judged_p(c["steps_to_threshold"]) is not None
            and judged_p(c["steps_to_threshold"]) < ALPHA
        ]
        worse = [
            f"μ={s['cells'][c['a']]['mu']:g}"
            for c in significant
            if c["steps_to_threshold"]["auc"] > 0.5
        ]
        better = [
            f"μ={s['cells'][c['a']]['mu']:g}"
            for c in significant
            if c["steps_to_threshold"]["auc"] < 0.5
        ]
        holds = not better and math.isclose(best_steps["mu"], 0.9)
        fastest = f"{best_steps['mu']:g} ({fmt_steps(best_steps['median_steps'])})"
        highest = "-"
        if best_final:
            highest = f"{best_final['mu']:g} ({best_final['final_return_mean']:.1f})"
        lines.append(
            "Paper: best performance at μ = 0.90 (no numbers given). Ours: the lowest median "
            f"steps to {threshold:g} at μ = {fastest}, the highest final return at μ = {highest}"
            + f"; significantly slower than μ = 0.9 (Holm p < {ALPHA}): "
            + (", ".join(worse) or "none")
            + f"; significantly faster: {', '.join(better) or 'none'} — "
            + ("the paper's ordering holds." if holds else "the paper's ordering is not confirmed.")
        )
        lines.append("")
        lines += provenance("figure4_mu", "cartpole", s)
    lines.append("")
    return lines


def verdict_word(test: dict[str, Any] | None) -> str:
    """helps / hurts / indistinguishable here, from the AUC difference at the Holm p."""
    if test is None or judged_p(test) is None:
        return "no test"
    if judged_p(test) >= ALPHA:
        return "indistinguishable here"
    return "helps" if test["diff"] > 0 else "hurts"


def fmt_diag(cells: dict[str, Any], labels: Sequence[str], column: str) -> str:
    """ "a / b" of a final freshness diagnostic (e.g. buffer_age) of two cells, "-" if absent."""
    values = [cells[label].get("diagnostics_final", {}).get(column) for label in labels]
    if all(v is None for v in values):
        return "-"
    return " / ".join("-" if v is None else f"{v:.3g}" for v in values)


def verdict_rows(s: dict[str, Any], mu: float) -> list[str]:
    """The verdict table of one task of the ablation and one sentence per row."""
    cells = s["cells"]
    by_pair = {(c["a"], c["b"]): c for c in s["comparisons"] if c.get("family") == "verdict"}
    lines = [
        "| row | a vs b | AUC a − b [95% CI] | p AUC (raw / Holm) | median steps a / b | "
        "buffer age a / b | sampled age a / b | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    sentences = []
    for name, va, vb in VERDICT_ROWS:
        a, b = find_label(cells, va, mu), find_label(cells, vb, mu)
        comp = by_pair.get((a, b))
        if comp is None:
            lines.append(f"| {name} | {va} vs {vb} | not run | | | | | |")
            continue
        t = comp.get("auc_return")
        word = verdict_word(t)
        steps = f"{fmt_steps(cells[a]['median_steps'])} / {fmt_steps(cells[b]['median_steps'])}"
        lines.append(
            f"| {name} | {a} vs {b} | {fmt_diff(t)} | {fmt_p2(t)} | {steps} | "
            f"{fmt_diag(cells, (a, b), 'buffer_age')} | {fmt_diag(cells, (a, b), 'sampled_age')} "
            f"| {word} |"
        )
        if t is not None:
            sentences.append(
                f"- {name}: {a} against {b} {word} (AUC {fmt_diff(t)}, Holm p={fmt_p(judged_p(t))}"
                f"; steps to {s['threshold']:g}, median {steps}, Holm "
                f"p={fmt_p(judged_p(comp['steps_to_threshold']))})."
            )
    return [*lines, "", *sentences]


def ablation_block(stats: dict[str, Any] | None) -> list[str]:
    """The README block of the ablation: per task the verdict table, its sentences, the cells
    and the mu sweep of fper."""
    lines = []
    for key, mu in ABLATION_TASKS.items():
        s = (stats or {}).get("settings", {}).get(key)
        lines += [f"**{key}** (FPER cells at μ = {mu:g})", ""]
        if s is None:
            lines += [
                f"Ours: {PENDING} (`python experiments/ablation_freshness.py --only {key}`).",
                "",
            ]
            continue
        lines += verdict_rows(s, mu)
        lines += [
            "",
            "| cell | median steps [95% CI] | censored | mean-curve crossing | final return | "
            "AUC [95% CI] |",
            "|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {label} | " + " | ".join(ours_cell(c)) + " |" for label, c in s["cells"].items()
        ]
        mu_comps = [c for c in s["comparisons"] if c.get("family") == "mu"]
        if mu_comps:
            lines += ["", f"fper at each μ against μ = {mu:g} (Holm across these):", ""]
            lines += comparison_table(mu_comps)
        lines += ["", *provenance("ablation_freshness", key, s), ""]
    return lines


def sensitivity_block(stats: dict[str, Any] | None) -> list[str]:
    """The README block of the CartPole sensitivity sweeps (``factor_comparisons``)."""
    if stats is None or "factor_comparisons" not in stats:
        return [f"Ours: {PENDING} (`python experiments/sensitivity_cartpole.py`)."]
    comps = {(c["a"], c["b"]): c for c in stats["factor_comparisons"]}
    lines = [
        "| setting | AUC per | AUC fper | fper − per [95% CI], Holm p | per − baseline per, "
        "Holm p | fper − baseline fper, Holm p | median steps per / fper |",
        "|---|---|---|---|---|---|---|",
    ]

    def entry(a: str, b: str) -> str:
        t = comps.get((a, b), {}).get("auc_return")
        return "-" if t is None else f"{fmt_diff(t)}, {fmt_p(judged_p(t))}"

    for key, s in stats["settings"].items():
        cells = s["cells"]
        per, fper = find_label(cells, "per", 0.9), find_label(cells, "fper", 0.9)
        if per is None or fper is None:
            continue
        steps = (
            f"{fmt_steps(cells[per]['median_steps'])} / {fmt_steps(cells[fper]['median_steps'])}"
        )
        lines.append(
            f"| {s.get('title', key)} | {fmt_auc(cells[per])} | {fmt_auc(cells[fper])} | "
            f"{entry(f'{key}/{fper}', f'{key}/{per}')} | "
            f"{entry(f'{key}/{per}', f'baseline/{per}')} | "
            f"{entry(f'{key}/{fper}', f'baseline/{fper}')} | {steps} |"
        )
    lines += ["", "Holm's correction runs across every AUC test of this table."]
    for key, s in stats["settings"].items():
        lines += ["", *provenance("sensitivity_cartpole", key, s)]
    return lines + [""]


def block(name: str, results: Path = RESULTS) -> str:
    """The generated Markdown of one experiment."""
    stats = load_stats(name, results)
    if name == "figure4_mu":
        lines = figure4_block(stats)
    elif name == "ablation_freshness":
        lines = ablation_block(stats)
    elif name == "sensitivity_cartpole":
        lines = sensitivity_block(stats)
    else:
        lines = table_block(name, stats)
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
