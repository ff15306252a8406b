"""bench-queries' figures: per part and task the curves with their bootstrap bands (plot), the
mechanism against the outcome (plot_mechanism) and the spread pairs seed by seed (plot_spread)."""

from __future__ import annotations

import numpy as np

from . import paths
from .curves import read_curve, scored_by_success
from .runner import BUDGET, TASKS, Run

SPREAD_PAIRS = (
    ("duo_minus_spread", "DUO - baseline at DUO's pace"),
    ("spread_minus_burst", "at DUO's pace - at 20 a session"),
)


def spread_points(rows: list[dict]) -> list[dict]:
    """spread.csv's seed-by-seed differences as points: per task, baseline and comparison, each
    seed's difference and whether its two runs shared their first 5000 steps (a clean pair)."""
    points = []
    for row in rows:
        for name, _ in SPREAD_PAIRS:
            if not row[f"{name}_differences"]:
                continue
            other = set(str(row[f"{name}_other_host_seeds"]).split())
            for d, seed in zip(row[f"{name}_differences"].split(), str(row[f"{name}_seeds_compared"]).split()):
                points.append(
                    {
                        "env": row["env"],
                        "scheme": row["scheme"],
                        "comparison": name,
                        "seed": int(seed),
                        "difference": float(d),
                        "same_start": seed not in other,
                    }
                )
    return points


def plot_spread(rows: list[dict]) -> None:
    """spread-pairs.png: every spread pair, seed by seed, one column per task: filled where the
    two runs shared their start, hollow where they did not (the host alone moves a seed)."""
    points = spread_points(rows)
    if not points:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(dict.fromkeys(p["env"] for p in points))
    fig, axes = plt.subplots(len(SPREAD_PAIRS), len(envs), figsize=(6.5 * len(envs), 8), squeeze=False)
    for j, env in enumerate(envs):
        schemes = list(dict.fromkeys(p["scheme"] for p in points if p["env"] == env))
        metric = next(r["metric"] for r in rows if r["env"] == env)
        for i, (name, title) in enumerate(SPREAD_PAIRS):
            ax = axes[i][j]
            ax.axhline(0, color="black", lw=0.8)
            for k, scheme in enumerate(schemes):
                mine = [p for p in points if (p["env"], p["scheme"], p["comparison"]) == (env, scheme, name)]
                for p in mine:
                    x = k + (p["seed"] - 2) * 0.12
                    ax.scatter(
                        [x], [p["difference"]], s=36, color=f"C{k}", facecolors=f"C{k}" if p["same_start"] else "none"
                    )
                    ax.annotate(
                        str(p["seed"]), (x, p["difference"]), fontsize=7, xytext=(3, 3), textcoords="offset points"
                    )
                if mine:
                    ax.hlines(np.mean([p["difference"] for p in mine]), k - 0.3, k + 0.3, color=f"C{k}", lw=2)
            ax.set_xticks(range(len(schemes)), schemes)
            ax.set(title=f"{env}: {title}", ylabel=f"difference in final {metric}")
            ax.grid(alpha=0.3, axis="y")
    fig.suptitle(
        "spread pairs seed by seed (label: seed; filled: the pair shared its start; hollow: it did not; bar: mean)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(paths.RESULTS / "spread-pairs.png", dpi=110)
    plt.close(fig)


def plot_mechanism(
    env: str, runs: list[tuple[str, list[dict]]], accuracy: np.ndarray, final: np.ndarray, row: dict
) -> None:
    """One point per preference run: its mean on-policy accuracy against its final score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    schemes = list(dict.fromkeys(scheme for scheme, _ in runs))
    for scheme in schemes:
        picked = np.array([s == scheme for s, _ in runs])
        ax.scatter(accuracy[picked], final[picked], label=f"{scheme} ({picked.sum()})", s=28)
    ax.set(
        xlabel="reward's accuracy on fresh on-policy pairs (mean over the run, after the first label)",
        ylabel=f"final {row['metric']}",
        title=f"{env}: Spearman rho {row['mean_accuracy_vs_final_rho']:.2f} "
        f"[{row['mean_accuracy_vs_final_low']:.2f}, {row['mean_accuracy_vs_final_high']:.2f}], "
        f"{row['runs']} runs",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(paths.RESULTS / f"mechanism-{env}.png", dpi=110)
    plt.close(fig)


def plot(grouped: dict[tuple[str, str, str], list[Run]]) -> None:
    """Per task: the return against env steps and against queries asked, the mechanism's two
    curves against queries asked, the on-policy accuracy against env steps (how the reward ages
    once the labels stop) and the queries asked against env steps; mean over seeds with a 95%
    bootstrap band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures: dict[tuple[str, str], list[tuple[str, list[Run]]]] = {}
    for (part, env, label), members in grouped.items():
        figures.setdefault((part, env), []).append((label, members))
    for (part, env), series in figures.items():
        metric, metric_name = ("success", "success rate") if scored_by_success(env) else ("eval_return", "true return")
        if part in ("variants", "control", "best", "spread"):  # beside DUO and the baselines of the main part
            series = series + [
                (label, m)
                for (p, e, label), m in grouped.items()
                if e == env and p in TASKS and (label == "duo" or part == "spread")
            ]
        fig, axes = plt.subplots(4, 2, figsize=(13, 17))
        (by_steps, by_queries), (accuracy, rank_corr), (accuracy_by_steps, spending), (heldout, heldout_rank) = axes
        for label, members in series:
            curves = [read_curve(r.result) for r in members]
            steps = np.array([p["step"] for p in curves[0]])
            n = min(len(c) for c in curves)
            returns = np.array([[p[metric] for p in c][:n] for c in curves])
            queries = np.array([[p["queries"] for p in c][:n] for c in curves]).mean(0)
            (line,) = by_steps.plot(steps[:n], returns.mean(0), label=f"{label} (n={len(members)})")
            low, high = _band(returns)
            by_steps.fill_between(steps[:n], low, high, alpha=0.12, color=line.get_color())
            if members[0].scheme == "sac":
                continue  # SAC asks nothing and has no learned reward
            style = dict(color=line.get_color(), marker=".")
            by_queries.plot(queries, returns.mean(0), **style)
            spending.plot(steps[:n], queries, **style)
            for ax, x, key in (
                (accuracy, queries, "onpolicy_accuracy"),
                (rank_corr, queries, "onpolicy_rank_corr"),
                (accuracy_by_steps, steps[:n], "onpolicy_accuracy"),
                (heldout, queries, "heldout_accuracy"),
                (heldout_rank, queries, "heldout_rank_corr"),
            ):
                values = np.array([[p[key] for p in c][:n] for c in curves])
                if np.isfinite(values).any():
                    ax.plot(x, np.nanmean(values, 0), **style)
                    low, high = _band(values)
                    ax.fill_between(x, low, high, alpha=0.12, color=line.get_color())
        by_steps.set(
            xlabel="environment steps",
            ylabel=f"{metric_name} (deterministic evaluation)",
            title=f"{env}: {part}, budget {BUDGET} (band: 95% bootstrap CI of the mean)",
        )
        by_queries.set(xlabel="queries asked so far", ylabel=metric_name, title="the same runs against queries asked")
        accuracy.set(
            xlabel="queries asked so far",
            ylabel="accuracy on fresh on-policy pairs",
            title="the reward where the policy goes: preference accuracy",
        )
        rank_corr.set(
            xlabel="queries asked so far",
            ylabel="Spearman rank correlation",
            title="predicted against true per-step reward, on-policy",
        )
        accuracy_by_steps.set(
            xlabel="environment steps",
            ylabel="accuracy on fresh on-policy pairs",
            title="the same accuracy against steps: how the reward ages",
        )
        spending.set(
            xlabel="environment steps",
            ylabel="queries asked so far (mean over seeds)",
            title="when the budget is spent",
        )
        heldout.set(
            xlabel="queries asked so far",
            ylabel="accuracy on held-out pairs",
            title="held out: pairs from rollouts no label or candidate touched (runs since issue 37)",
        )
        heldout_rank.set(
            xlabel="queries asked so far",
            ylabel="Spearman rank correlation",
            title="held out: predicted against true per-step reward",
        )
        for ax in axes.flat:
            ax.grid(alpha=0.3)
        by_steps.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(paths.RESULTS / f"{part}-{env}.png", dpi=110)
        plt.close(fig)


def _band(values: np.ndarray, reps: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """A 95% bootstrap interval of the mean over seeds (rows), point by point."""
    rng = np.random.default_rng(0)
    if len(values) < 2:
        return values[0], values[0]
    draws = rng.integers(0, len(values), size=(reps, len(values)))
    means = np.nanmean(values[draws], axis=1)
    return np.nanpercentile(means, 2.5, axis=0), np.nanpercentile(means, 97.5, axis=0)
