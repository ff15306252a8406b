"""bench-queries' Markdown: a table per comparison, and writing them between the marker lines
of docs/benchmarks/queries.md and methods.md (`--readme`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import paths
from .compare import (
    across_tasks,
    aggregate,
    control_comparison,
    gym_comparison,
    mechanism_vs_outcome,
    methods_comparison,
    paired_comparison,
    spread_comparison,
    variant_decisions,
)
from .curves import groups
from .plots import plot_spread
from .runner import PARTS, SEEDS, TOTAL_STEPS, VARIANTS, plan, status_lines


def markdown(summary: list[dict]) -> str:
    lines = [
        "| part | env | run | seeds | final return, mean [95% CI] | IQM [95% CI] | queries asked | "
        "on-policy accuracy (mean over the run) | P(DUO > this) [95% CI] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in summary:
        digits = 2 if s["metric"] == "success rate" else 0
        fmt = lambda v: "-" if v in ("", None) or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"  # noqa: E731
        asked = (
            "-"
            if s["scheme"] == "sac"
            else (
                f"{s['queries_asked_min']}"
                if s["queries_asked_min"] == s["queries_asked_max"]
                else f"{s['queries_asked_min']}-{s['queries_asked_max']}"
            )
        )
        p = (
            ""
            if s["duo_p_improvement"] == ""
            else (
                "-"
                if math.isnan(s["duo_p_improvement"])
                else f"{s['duo_p_improvement']:.2f} [{s['duo_p_low']:.2f}, {s['duo_p_high']:.2f}]"
            )
        )
        accuracy = "" if s["onpolicy_accuracy_mean"] == "" else f"{s['onpolicy_accuracy_mean']:.3f}"
        lines.append(
            f"| {s['part']} | {s['env']} | {s['label']} | {s['seeds']} | {fmt(s['final_mean'])} "
            f"[{fmt(s['final_ci_low'])}, {fmt(s['final_ci_high'])}] | {fmt(s['final_iqm'])} "
            f"[{fmt(s['iqm_ci_low'])}, {fmt(s['iqm_ci_high'])}] | {asked} | {accuracy} | {p} |"
        )
    return "\n".join(lines)


def methods_lines(rows: list[dict]) -> str:
    lines = [
        "| env | method | seeds | final return, mean | - DUO per seed | vs DUO (Holm) | - QPA at DUO's pace per seed "
        "| vs QPA (Holm) | changes the default |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        cells = []
        for name in ("duo", "qpa"):
            if f"{name}_verdict" not in r:
                cells += ["-", "-"]
                continue
            cells += [
                r[f"{name}_differences"],
                f"{r[f'{name}_verdict']}: mean {r[f'{name}_mean_difference']:+.0f}, "
                f"p ahead {r[f'{name}_holm_p_ahead']:.3f}, p behind {r[f'{name}_holm_p_behind']:.3f}",
            ]
        lines.append(
            f"| {r['env']} | {r['method']} | {r['seeds']} | {r['mean']:.0f} | {' | '.join(cells)} | "
            f"{'yes' if r['decides_default'] else 'no'} |"
        )
    if not rows:
        lines.append("| no method run has finished yet | | | | | | | | |")
    return "\n".join(lines)


def heldout_lines(summary: list[dict]) -> str:
    """The methods part's cells by their reward's accuracy (each run's mean over its evaluations
    after its first label, then over the seeds; and at the last evaluation), on the on-policy pool
    and on the held-out one, best held-out first, beside the final return."""
    cells = sorted(
        (s for s in summary if s["part"] == "methods" and s["heldout_accuracy_mean"] != ""),
        key=lambda s: (s["env"], -s["heldout_accuracy_mean"]),
    )
    lines = [
        "| env | cell | seeds | final return, mean | held-out accuracy, over the run | at the end "
        "| on-policy accuracy, over the run | on-policy - held-out (runs above) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {s['env']} | {s['label']} | {s['seeds']} | {s['final_mean']:.0f} | {s['heldout_accuracy_mean']:.3f} "
        f"| {s['heldout_accuracy_final']:.3f} | {s['onpolicy_accuracy_mean']:.3f} "
        f"| {s['onpolicy_minus_heldout_accuracy']:+.3f} ({s['onpolicy_above_heldout_runs']}) |"
        for s in cells
    ]
    if not cells:
        lines.append("| no run with the held-out measure has finished yet | | | | | | | |")
    return "\n".join(lines)


def gym_lines(rows: list[dict]) -> str:
    def num(value: float | str, spec: str = ".0f") -> str:  # blank or nan (too few seeds yet): "-"
        return "-" if value == "" or not np.isfinite(value) else format(value, spec)

    lines = [
        "| env | SAC, true reward: mean (seeds) | duo: mean [95% CI] (seeds), of SAC | qpa: mean [95% CI] (seeds), "
        "of SAC | DUO - QPA per seed | DUO vs QPA (one comparison) | P(DUO > QPA) [95% CI] | "
        "held-out accuracy: duo, qpa | last three evaluations (50-60k): duo, qpa, SAC; DUO - QPA per seed, verdict "
        "| the same on dm_control, 20 a session | carries over |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        cells = [
            f"{num(r[f'{s}_mean'])} [{num(r[f'{s}_ci_low'])}, {num(r[f'{s}_ci_high'])}] ({r[f'{s}_seeds']}), "
            f"{num(r[f'{s}_of_sac'], '.2f')}"
            for s in ("duo", "qpa")
        ]
        accuracy = ", ".join(num(r[f"{s}_heldout_accuracy"], ".3f") for s in ("duo", "qpa"))
        versus = (
            f"{r['duo_minus_qpa_verdict']}: mean {r['duo_minus_qpa_mean_difference']:+.0f}, {r['duo_minus_qpa_wins']} "
            f"of {r['duo_minus_qpa_seeds']}, p ahead {r['duo_minus_qpa_p_ahead']:.3f}, "
            f"p behind {r['duo_minus_qpa_p_behind']:.3f}"
            if r["duo_minus_qpa_verdict"]
            else "-"
        )
        late = (
            f"{num(r['duo_late_mean'])}, {num(r['qpa_late_mean'])}, {num(r['sac_late_mean'])}; "
            f"{r['late_duo_minus_qpa_differences']}, {r['late_duo_minus_qpa_verdict']}"
        )
        carries = {True: "yes", False: "no"}.get(r["carries_over"], "- (every seed first)")
        lines.append(
            f"| {r['env']} | {num(r['sac_mean'])} ({r['sac_seeds']}) | {cells[0]} | {cells[1]} | "
            f"{r['duo_minus_qpa_differences'] or '-'} | {versus} | {num(r['duo_p'], '.2f')} "
            f"[{num(r['duo_p_low'], '.2f')}, {num(r['duo_p_high'], '.2f')}] | {accuracy} | {late} | "
            f"{r['dm_control'] or '-'} | {carries} |"
        )
    if not rows:
        lines.append("| no gym run pair has finished yet | | | | | | | | | | |")
    return "\n".join(lines)


def spread_lines(rows: list[dict]) -> str:
    def p(row: dict, name: str) -> str:
        if math.isnan(row[name]):
            return "-"
        return f"{row[name]:.2f} [{row[f'{name}_low']:.2f}, {row[f'{name}_high']:.2f}]"

    lines = [
        "| env | baseline | per session at DUO's spread | seeds | final return (success on Meta-World): 20 a session | at DUO's spread "
        "| P(spread > 20 a session) | on-policy accuracy: 20 a session, spread (DUO's) | DUO's final return "
        "| P(DUO > spread) | spread - 20 a session, per seed (sign-flip p; * did not share its start) "
        "| DUO - spread, per seed (sign-flip p; * did not share its start) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def seeds(row: dict, name: str) -> str:
        if not row[f"{name}_differences"]:
            return "-"
        # a pair that did not share its first 5000 steps (it crossed hosts) is starred
        other = set(str(row[f"{name}_other_host_seeds"]).split())
        marked = " ".join(
            d + ("*" if seed in other else "")
            for d, seed in zip(row[f"{name}_differences"].split(), str(row[f"{name}_seeds_compared"]).split())
        )
        # one pair's p (0.5 or 1) says nothing
        p = f"p {row[f'{name}_sign_flip_p']:.3f}" if " " in row[f"{name}_differences"] else ""
        pairs = row[f"{name}_one_host_pairs"]
        one_host = f"one host: {row[f'{name}_one_host_wins']} of {pairs} ahead" if other and pairs else ""
        note = "; ".join(x for x in (p, one_host) if x)
        return marked + (f" ({note})" if note else "")

    for r in rows:
        d = 2 if r["metric"] == "success rate" else 0
        lines.append(
            f"| {r['env']} | {r['scheme']} | {r['per_session']} | {r['seeds']} | {r['burst_mean']:.{d}f} | "
            f"{r['spread_mean']:.{d}f} | {p(r, 'spread_p')} | {r['burst_accuracy']:.3f}, "
            f"{r['spread_accuracy']:.3f} ({r['duo_accuracy']:.3f}) | {r['duo_mean']:.{d}f} | {p(r, 'duo_p')} | "
            f"{seeds(r, 'spread_minus_burst')} | {seeds(r, 'duo_minus_spread')} |"
        )
    if not rows:
        lines.append("| no spread run has finished yet | | | | | | | | | | | |")
    return "\n".join(lines)


def across_lines(rows: list[dict]) -> str:
    lines = [
        "| scheme | tasks | runs | final return as a fraction of SAC's: IQM [95% CI] | mean [95% CI] | "
        "P(DUO > this), averaged over tasks [95% CI] |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        p = "" if r["duo_p"] == "" else f"{r['duo_p']:.2f} [{r['duo_p_low']:.2f}, {r['duo_p_high']:.2f}]"
        lines.append(
            f"| {r['scheme']} | {r['tasks'].replace(',', ', ')} | {r['runs']} | {r['iqm']:.2f} "
            f"[{r['iqm_low']:.2f}, {r['iqm_high']:.2f}] | {r['mean']:.2f} [{r['mean_low']:.2f}, "
            f"{r['mean_high']:.2f}] | {p} |"
        )
    if not rows:
        lines.append("| no task has all its main runs yet | | | | | |")
    return "\n".join(lines)


def paired_lines(rows: list[dict]) -> str:
    lines = [
        "| env | baseline | seeds | first 5000 steps shared | DUO - baseline per seed | mean [95% CI] | "
        "DUO better on | sign-flip p (one-sided) | Holm-corrected over the task's baselines |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        shared = {True: "yes", False: "no", "": ""}[r["first_5000_steps_shared"]]
        pooled = r["env"].startswith("all")
        lines.append(
            f"| {r['env']} | {r['baseline']} | {r['seeds']} | {shared} | {r['differences'] or '-'} | "
            f"{r['mean_difference']:.{2 if pooled else 0}f} [{r['ci_low']:.{2 if pooled else 0}f}, "
            f"{r['ci_high']:.{2 if pooled else 0}f}]{' of SAC' if pooled else ''} | "
            f"{r['duo_wins']} of {r['seeds']} | {r['sign_flip_p']:.3f} | {r['holm_p']:.3f} "
            f"({'resolved' if r['holm_p'] < 0.05 else 'leans'}) |"
        )
    if not rows:
        lines.append("| no pair of runs yet | | | | | | | | |")
    return "\n".join(lines)


def control_lines(rows: list[dict]) -> str:
    def cell(row: dict, scheme: str) -> str:
        if math.isnan(row[scheme]):
            return "-"
        return f"{row[scheme]:.0f}" + (
            " (= duo)"
            if row[f"{scheme}_is_duos_curve"]
            else ""
            if row[f"{scheme}_shares_duos_start"]
            else " (other host)"
        )

    lines = [
        "| env | seed | duo | duo again, a later host | " + " | ".join(VARIANTS) + " |",
        "| --- | --- | --- | --- | " + " | ".join("---" for _ in VARIANTS) + " |",
    ]
    for r in rows:
        duo, again = ("-" if math.isnan(r[k]) else f"{r[k]:.0f}" for k in ("duo", "duo_rerun"))
        lines.append(
            f"| {r['env']} | {r['seed']} | {duo} | {again} | " + " | ".join(cell(r, v) for v in VARIANTS) + " |"
        )
    if not rows:
        lines.append("| no control run has finished yet | | | | " + " | ".join("" for _ in VARIANTS) + " |")
    return "\n".join(lines)


def variant_lines(rows: list[dict]) -> str:
    def p(row: dict, task: str) -> str:
        if row[f"{task}_p"] == "" or math.isnan(row[f"{task}_p"]):  # none yet, or one seed: no interval
            return "-"
        return f"{row[f'{task}_p']:.2f} [{row[f'{task}_p_low']:.2f}, {row[f'{task}_p_high']:.2f}]"

    def mean(value: float | str) -> str:
        return "-" if value == "" else f"{value:.0f}"

    lines = [
        "| variant | walker_walk seeds | final return | P(variant > duo) | on-policy accuracy (duo's) | "
        "cheetah_run seeds | final return | P(variant > duo) | decision |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        accuracy = (
            "-"
            if r["onpolicy_accuracy_mean"] == ""
            else f"{r['onpolicy_accuracy_mean']:.3f} ({r['duo_onpolicy_accuracy_mean']:.3f})"
        )
        lines.append(
            f"| {r['variant']} | {r['walker_seeds']} | {mean(r['walker_mean'])} | {p(r, 'walker')} | "
            f"{accuracy} | {r['cheetah_seeds']} | {mean(r['cheetah_mean'])} | {p(r, 'cheetah')} | "
            f"{r['decision']} |"
        )
    return "\n".join(lines)


def mechanism_lines(rows: list[dict]) -> str:
    def cell(row: dict, name: str) -> str:
        rho = row[f"{name}_rho"]
        return (
            "-"
            if not np.isfinite(rho)
            else (f"{rho:.2f} [{row[f'{name}_low']:.2f}, {row[f'{name}_high']:.2f}], p {row[f'{name}_p']:.2g}")
        )

    lines = [
        "| env | preference runs | mean on-policy accuracy vs final | first-half accuracy vs final | "
        "first-half accuracy vs half-time | mean accuracy vs final within each scheme's seeds | "
        "held-out accuracy vs final (runs with it) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['env']} | {row['runs']} | {cell(row, 'mean_accuracy_vs_final')} | "
            f"{cell(row, 'early_accuracy_vs_final')} | {cell(row, 'early_accuracy_vs_half_time')} | "
            f"{row['within_schemes'] or '-'} | {cell(row, 'heldout_accuracy_vs_final')} "
            f"({row['heldout_runs']}) |"
        )
    return "\n".join(lines)


README_START = "<!-- bench-queries table: written by `benchmarks/bench_queries.py --readme` -->"
README_END = "<!-- end of bench-queries table -->"
MECHANISM_START = "<!-- bench-queries mechanism: written by `benchmarks/bench_queries.py --readme` -->"
MECHANISM_END = "<!-- end of bench-queries mechanism -->"
STATUS_START = "<!-- bench-queries status: written by `benchmarks/bench_queries.py --readme` -->"
STATUS_END = "<!-- end of bench-queries status -->"
SPREAD_START = "<!-- bench-queries spread: written by `benchmarks/bench_queries.py --readme` -->"
SPREAD_END = "<!-- end of bench-queries spread -->"
VARIANTS_START = "<!-- bench-queries variants: written by `benchmarks/bench_queries.py --readme` -->"
VARIANTS_END = "<!-- end of bench-queries variants -->"
ACROSS_START = "<!-- bench-queries across tasks: written by `benchmarks/bench_queries.py --readme` -->"
ACROSS_END = "<!-- end of bench-queries across tasks -->"
PAIRED_START = "<!-- bench-queries paired: written by `benchmarks/bench_queries.py --readme` -->"
PAIRED_END = "<!-- end of bench-queries paired -->"
CONTROL_START = "<!-- bench-queries control: written by `benchmarks/bench_queries.py --readme` -->"
CONTROL_END = "<!-- end of bench-queries control -->"
METHODS_START = "<!-- bench-queries methods: written by `benchmarks/bench_queries.py --readme` -->"
METHODS_END = "<!-- end of bench-queries methods -->"
HELDOUT_START = "<!-- bench-queries held-out: written by `benchmarks/bench_queries.py --readme` -->"
HELDOUT_END = "<!-- end of bench-queries held-out -->"
GYM_START = "<!-- bench-queries gym: written by `benchmarks/bench_queries.py --readme` -->"
GYM_END = "<!-- end of bench-queries gym -->"


def write_readme(table: str, start: str = README_START, end: str = README_END, path: Path | None = None) -> None:
    """Put `table` between a docs page's two marker lines (bench-pace writes its own this way);
    by default docs/benchmarks/queries.md (paths.QUERIES_PAGE)."""
    path = paths.QUERIES_PAGE if path is None else path
    text = path.read_text()
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{start}\n{table}\n{end}{tail}")


def report(readme: bool = False) -> None:
    """Aggregate whatever is finished into the results' tables and figures, print the Markdown
    tables, and with `readme` write them into docs/benchmarks/queries.md and methods.md."""
    # by part, as PARTS orders them (the spread part plans the control reruns among its own runs)
    everything = sorted(plan(list(PARTS), list(SEEDS)), key=lambda r: PARTS.index(r.part))
    summary = aggregate(everything)
    print(markdown(summary))
    unspent = [s for s in summary if s["budget_spent"] is False]
    for s in unspent:
        print(
            f"[bench-queries] NOT a same-budget comparison: {s['env']} {s['label']} asked "
            f"{s['queries_asked_min']}-{s['queries_asked_max']} of {s['budget']}"
        )
    for s in summary:
        if s["final_step"] < TOTAL_STEPS:
            print(
                f"[bench-queries] {s['env']} {s['label']}: a run ended at step {s['final_step']}, "
                f"short of {TOTAL_STEPS}; its final score is not the others'"
            )
    mechanism = mechanism_vs_outcome(groups(everything))
    print(mechanism_lines(mechanism))
    spread = spread_comparison(groups(everything))
    print(spread_lines(spread))
    plot_spread(spread)
    decisions = variant_decisions(groups(everything))
    print(variant_lines(decisions))
    across = across_tasks(groups(everything))
    print(across_lines(across))
    paired = paired_comparison(groups(everything))
    print(paired_lines(paired))
    control = control_comparison(groups(everything))
    print(control_lines(control))
    methods = methods_comparison(groups(everything))
    print(methods_lines(methods))
    print(heldout_lines(summary))
    gym = gym_comparison(groups(everything))
    print(gym_lines(gym))
    print(status_lines())
    if readme:
        write_readme(status_lines(), STATUS_START, STATUS_END)
        write_readme(markdown(summary))
        write_readme(mechanism_lines(mechanism), MECHANISM_START, MECHANISM_END)
        write_readme(spread_lines(spread), SPREAD_START, SPREAD_END)
        write_readme(variant_lines(decisions), VARIANTS_START, VARIANTS_END)
        write_readme(across_lines(across), ACROSS_START, ACROSS_END)
        write_readme(paired_lines(paired), PAIRED_START, PAIRED_END)
        write_readme(control_lines(control), CONTROL_START, CONTROL_END)
        write_readme(methods_lines(methods), METHODS_START, METHODS_END, paths.METHODS_PAGE)
        write_readme(heldout_lines(summary), HELDOUT_START, HELDOUT_END, paths.METHODS_PAGE)
        write_readme(gym_lines(gym), GYM_START, GYM_END)
    print(f"results: {paths.RESULTS}")
