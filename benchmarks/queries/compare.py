"""The comparisons bench-queries aggregates finished runs into, one results table each: the summary
(summary.csv), the mechanism against the outcome, the spread runs, the variants' decisions, the
schemes across tasks, DUO paired with each baseline, the control reruns and the methods part."""

from __future__ import annotations

import filecmp
import json
import math

import numpy as np

from . import paths
from .curves import (
    final_scores,
    groups,
    heldout_rows,
    late_scores,
    mean_or_blank,
    read_curve,
    return_at,
    run_accuracy,
    sac_numerics,
    scored_by_success,
    write_csv,
)
from .plots import plot, plot_mechanism
from .runner import (
    BASELINES,
    BUDGET,
    GYM_TASK,
    MAIN_SCHEMES,
    METHOD_TASKS,
    SEEDS,
    TASKS,
    TOTAL_STEPS,
    VARIANTS,
    Run,
    best_variant,
    method_run,
)
from .stats import (
    BOOTSTRAP_REPS,
    holm,
    interval,
    paired_stats,
    poi,
    probability_of_improvement,
    rank_correlation,
    sign_flip_p,
    verdict,
)


def aggregate(runs: list[Run]) -> list[dict]:
    paths.RESULTS.mkdir(parents=True, exist_ok=True)
    grouped = groups(runs)
    summary = []
    for (part, env, label), members in grouped.items():
        curves = [read_curve(r.result) for r in members]
        finals = final_scores(members)
        mean, mean_low, mean_high = interval(finals, "mean")
        iqm, iqm_low, iqm_high = interval(finals, "iqm")
        asked = [c[-1]["queries"] for c in curves]
        scheme = members[0].scheme
        accuracy = [run_accuracy(c) for c in curves]
        row = {
            "part": part,
            "env": env,
            "label": label,
            "scheme": scheme,
            "teacher": members[0].teacher,
            "budget": 0 if scheme == "sac" else members[0].budget,
            "queries_per_session": 0 if scheme == "sac" else members[0].queries_per_session,
            "seeds": len(members),
            "final_step": min(c[-1]["step"] for c in curves),
            # SAC's numerics per seed, from machine.json (bf16 autocast where the CPU is fast at it);
            # runs from before machine.json was kept are counted as unrecorded
            **sac_numerics(members),
            "metric": "success rate" if scored_by_success(env) else "return",
            "final_mean": round(mean, 3),
            "final_ci_low": round(mean_low, 3),
            "final_ci_high": round(mean_high, 3),
            "final_iqm": round(iqm, 3),
            "iqm_ci_low": round(iqm_low, 3),
            "iqm_ci_high": round(iqm_high, 3),
            "final_std": round(float(np.std(finals, ddof=1)), 3) if len(finals) > 1 else "",
            "queries_asked_min": min(asked),
            "queries_asked_max": max(asked),
            "budget_spent": "" if scheme == "sac" else all(a == members[0].budget for a in asked),
            "sessions_to_spend": round(float(np.mean([c[-1]["sessions"] for c in curves])), 1),
            "onpolicy_accuracy_mean": round(float(np.nanmean(accuracy)), 4) if np.isfinite(accuracy).any() else "",
            "onpolicy_accuracy_final": round(float(np.nanmean([c[-1]["onpolicy_accuracy"] for c in curves])), 4)
            if scheme != "sac"
            else "",
            "duo_p_improvement": "",
            "duo_p_low": "",
            "duo_p_high": "",
            # the mechanism on pairs no label or candidate touched (issue 37; runs since then)
            **{
                f"{key}_mean": mean_or_blank([run_accuracy(c, key=key) for c in curves]) if scheme != "sac" else ""
                for key in ("onpolicy_rank_corr", "heldout_accuracy", "heldout_rank_corr")
            },
            **heldout_summary(curves if scheme != "sac" else []),
            "p_over_duo": "",
            "p_over_duo_low": "",
            "p_over_duo_high": "",
            "p_over_qpa": "",
            "p_over_qpa_low": "",
            "p_over_qpa_high": "",
        }
        duo = [m for (p, e, lab), m in grouped.items() if e == env and lab == "duo"]
        if scheme not in ("duo", "sac") and duo:  # DUO's probability of improvement over this row
            p, low, high = probability_of_improvement(final_scores(duo[0]), finals)
            row |= {"duo_p_improvement": round(p, 3), "duo_p_low": round(low, 3), "duo_p_high": round(high, 3)}
        if part in ("methods", "gym"):  # against the float32 comparators of the same part and task
            for name, comparator in (("p_over_duo", "duo"), ("p_over_qpa", "qpa")):
                other = grouped.get((part, env, method_run(env, comparator, 0).label), [])
                if other and members[0].scheme != comparator:
                    p, low, high = probability_of_improvement(finals, final_scores(other))
                    row |= {name: round(p, 3), f"{name}_low": round(low, 3), f"{name}_high": round(high, 3)}
        summary.append(row)
    write_csv("summary.csv", summary, empty_header="part")
    (paths.RESULTS / "summary.json").write_text(json.dumps(summary, indent=2))
    plot(grouped)
    return summary


def heldout_summary(curves: list[list[dict]]) -> dict:
    """A cell's held-out accuracy at its runs' last evaluation, and how far its on-policy accuracy
    lies above it (each run's mean over the evaluations after its first label that have both;
    then over the runs) with how many runs lie above: the on-policy pool shares episodes with the
    labels, so the gap bounds what fitting to its own transitions adds to the old measure. Blank
    for runs from before the held-out columns."""
    kept = [c for c in curves if heldout_rows(c)]
    gaps = [
        float(np.mean([p["onpolicy_accuracy"] - p["heldout_accuracy"] for p in both]))
        for c in kept
        if (both := [p for p in c if p["queries"] > 0 and np.isfinite(p["onpolicy_accuracy"] + p["heldout_accuracy"])])
    ]
    return {
        "heldout_accuracy_final": mean_or_blank([c[-1]["heldout_accuracy"] for c in kept]),
        "onpolicy_minus_heldout_accuracy": mean_or_blank(gaps),
        "onpolicy_above_heldout_runs": f"{sum(g > 0 for g in gaps)}/{len(gaps)}" if gaps else "",
    }


def methods_comparison(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """Each new method and composition of the methods part against its two comparators, DUO and
    QPA at DUO's pace (float32 both, same part): seed by seed (the seeds share their first 5000
    steps on one host), the mean difference, the seeds ahead, the one-sided sign-flip p of being
    ahead and of being behind, both Holm-corrected over the two comparators, and the verdict
    (`verdict`). A row decides the default only where it is ahead, resolved, of both."""
    rows = []
    for env in METHOD_TASKS:
        comparators = {
            name: grouped.get(("methods", env, method_run(env, name, 0).label), []) for name in ("duo", "qpa")
        }
        for (part, e, _label), members in grouped.items():
            if part != "methods" or e != env or members[0].scheme in comparators:
                continue
            row = {
                "env": env,
                "method": members[0].scheme,
                "seeds": len(members),
                # three places: the table rounds again, and 143.477 once rounded to 143.5 printed as 144
                "mean": round(float(np.mean(final_scores(members))), 3),
            }
            found = {}
            for name, other in comparators.items():
                paired = paired_stats(members, other, env) if other else None
                if paired is None:
                    continue
                d, stats = paired
                found[name] = (d, stats, sign_flip_p(d), sign_flip_p(-d))
            ahead = holm([f[2] for f in found.values()]) if found else []
            behind = holm([f[3] for f in found.values()]) if found else []
            for (name, (d, stats, _, _)), p_ahead, p_behind in zip(found.items(), ahead, behind):
                row |= {
                    f"{name}_seeds": stats["seeds"],
                    f"{name}_differences": stats["differences"],
                    f"{name}_mean_difference": round(float(d.mean()), 3),
                    f"{name}_wins": stats["wins"],
                    f"{name}_first_5000_steps_shared": stats["first_5000_steps_shared"],
                    f"{name}_holm_p_ahead": round(p_ahead, 4),
                    f"{name}_holm_p_behind": round(p_behind, 4),
                    f"{name}_verdict": verdict(float(d.mean()), p_ahead, p_behind),
                }
            row["decides_default"] = all(row.get(f"{name}_verdict") == "ahead (resolved)" for name in comparators)
            rows.append(row)
    write_csv("methods.csv", rows, empty_header="env")
    return rows


def gym_comparison(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """The gym part (issue 41) against dm_control's answer. On the Gymnasium task: duo and qpa (both
    at 20 a session, float32) as fractions of SAC's mean on the true reward, DUO - QPA seed by seed
    (a seed fixes the start states and initial weights; QPA's runs share the seed with DUO's, not
    their steps), the one-sided sign-flip p each way and the verdict it earns (one comparison: no
    correction), P(DUO > QPA), and each scheme's mean held-out accuracy (the reward on pairs no
    label or candidate touched). The same DUO - QPA again on each run's mean over its last three
    evaluations (late_*), whether one evaluation's swing decides it. Beside it, the same DUO - QPA comparison on the main parts'
    dm_control tasks, each and pooled as fractions of SAC (both at 20 a session there too).

    The answer carries over when, with every seed in, the Gymnasium task's verdict is of the kind
    the pooled dm_control one is: both unresolved ("the data does not decide"), or both resolved
    the same way. Which way an unresolved comparison leans is noise, so it is not compared."""
    part, env = "gym", GYM_TASK
    members = {
        scheme: grouped.get((part, env, Run(part, env, scheme, "oracle", BUDGET, 0, pinned=True).label), [])
        for scheme in ("duo", "qpa", "sac")
    }
    if not members["duo"] or not members["qpa"]:
        write_csv("gym.csv", [], empty_header="env")
        return []
    sac = float(np.mean(final_scores(members["sac"]))) if members["sac"] else math.nan
    row = {"env": env, "sac_seeds": len(members["sac"]), "sac_mean": round(sac, 1)}
    for scheme in ("duo", "qpa"):
        finals = final_scores(members[scheme])
        mean, low, high = interval(finals, "mean")
        row |= {
            f"{scheme}_seeds": len(finals),
            f"{scheme}_mean": round(mean, 1),
            f"{scheme}_ci_low": round(low, 1),
            f"{scheme}_ci_high": round(high, 1),
            f"{scheme}_of_sac": round(mean / sac, 3) if sac > 0 else math.nan,
            f"{scheme}_heldout_accuracy": mean_or_blank(
                [run_accuracy(read_curve(r.result), key="heldout_accuracy") for r in members[scheme]]
            ),
        }
    p, low, high = probability_of_improvement(final_scores(members["duo"]), final_scores(members["qpa"]))
    row |= {"duo_p": round(p, 3), "duo_p_low": round(low, 3), "duo_p_high": round(high, 3)}

    def versus(d: np.ndarray | None) -> dict:
        if d is None:
            return {"mean_difference": "", "wins": "", "seeds": 0, "p_ahead": "", "p_behind": "", "verdict": ""}
        ahead, behind = sign_flip_p(d), sign_flip_p(-d)
        return {
            "mean_difference": round(float(d.mean()), 3),
            "wins": int((d > 0).sum()),
            "seeds": len(d),
            "p_ahead": round(ahead, 4),
            "p_behind": round(behind, 4),
            "verdict": verdict(float(d.mean()), ahead, behind),
        }

    paired = paired_stats(members["duo"], members["qpa"], env, min_seeds=1)  # shown from the first pair
    row["duo_minus_qpa_differences"] = paired[1]["differences"] if paired else ""
    row |= {f"duo_minus_qpa_{k}": v for k, v in versus(paired[0] if paired else None).items()}
    # the same on the mean of the last three evaluations: whether one evaluation's swing decides it
    late = {s: dict(zip((r.seed for r in members[s]), late_scores(members[s]))) for s in ("duo", "qpa", "sac")}
    common = sorted(set(late["duo"]) & set(late["qpa"]))
    d_late = np.array([late["duo"][s] - late["qpa"][s] for s in common]) if common else None
    row |= {f"{s}_late_mean": round(float(np.mean(list(late[s].values()))), 1) if late[s] else math.nan for s in late}
    row["late_duo_minus_qpa_differences"] = " ".join(f"{v:.0f}" for v in d_late) if common else ""
    row |= {f"late_duo_minus_qpa_{k}": v for k, v in versus(d_late).items()}
    tasks, pooled = [], []
    for main, task in TASKS.items():
        if task not in METHOD_TASKS:  # the two dm_control tasks whose main parts are complete
            continue
        dm = paired_stats(grouped.get((main, task, "duo"), []), grouped.get((main, task, "qpa"), []), task)
        scale = sac_scale(grouped, main, task)
        if dm is None or scale is None:
            continue
        v = versus(dm[0])
        tasks.append(f"{task}: {v['verdict']} ({v['mean_difference']:+.0f}, {v['wins']} of {v['seeds']})")
        pooled.append(dm[0] / scale)
    whole = versus(np.concatenate(pooled)) if len(pooled) == len(METHOD_TASKS) else versus(None)
    if whole["verdict"]:
        tasks.append(
            f"pooled: {whole['verdict']} ({whole['mean_difference']:+.2f} of SAC, {whole['wins']} of {whole['seeds']})"
        )
    row |= {"dm_control": "; ".join(tasks), "dm_control_verdict": whole["verdict"]}

    def kind(word: str) -> str:  # "ahead (resolved)", "behind (resolved)", or unresolved
        return word if "resolved" in word else "unresolved"

    done = row["duo_seeds"] >= len(SEEDS) and row["qpa_seeds"] >= len(SEEDS) and row["duo_minus_qpa_verdict"]
    row["carries_over"] = (
        (kind(row["duo_minus_qpa_verdict"]) == kind(whole["verdict"])) if done and whole["verdict"] else ""
    )
    write_csv("gym.csv", [row], empty_header="env")
    return [row]


def spread_comparison(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """The paper's second setting set against the first: per task and baseline, the runs asked at
    DUO's spread beside the same scheme at 20 a session. If spreading the labels alone lifts a
    baseline to DUO, DUO's lead was its timing; if DUO still leads the spread baseline, it was
    the selection. P(spread > 20 a session) and P(DUO > spread) with bootstrap intervals, and
    the mean on-policy accuracy of each (the mechanism: does a spread reward age less?)."""

    def accuracy(members: list[Run]) -> float:
        return round(float(np.nanmean([run_accuracy(read_curve(r.result)) for r in members])), 4)

    rows = []
    for (part, env, _), spread in grouped.items():
        if part != "spread":
            continue
        main_part = next(p for p, e in TASKS.items() if e == env)
        burst, duo = grouped.get((main_part, env, spread[0].scheme), []), grouped.get((main_part, env, "duo"), [])
        if not burst or not duo:
            continue
        row = {
            "env": env,
            "scheme": spread[0].scheme,
            "per_session": spread[0].per_session,
            "seeds": len(spread),
            "burst_seeds": len(burst),
            "metric": "success rate" if scored_by_success(env) else "return",
            "burst_mean": round(float(np.mean(final_scores(burst))), 3),
            "spread_mean": round(float(np.mean(final_scores(spread))), 3),
            "duo_mean": round(float(np.mean(final_scores(duo))), 3),
            "burst_accuracy": accuracy(burst),
            "spread_accuracy": accuracy(spread),
            "duo_accuracy": accuracy(duo),
        }
        for name, (x, y) in (("spread_p", (spread, burst)), ("duo_p", (duo, spread))):
            p, low, high = probability_of_improvement(final_scores(x), final_scores(y))
            row |= {name: round(p, 3), f"{name}_low": round(low, 3), f"{name}_high": round(high, 3)}
        # seed by seed, as in paired.csv: the spread run against the same seed at 20 a session,
        # and duo's seed against the spread run: duo's own run, or its rerun on a later host (the
        # control part) where that one, not duo's own, shared the spread run's first 5000 steps
        reruns = {r.seed: r for r in grouped.get(("control", env, "duo, rerun"), [])}
        spread_start = {r.seed: return_at(r, 5000) for r in spread}
        duo_beside = [
            reruns[r.seed]
            if r.seed in reruns
            and r.seed in spread_start
            and return_at(r, 5000) != spread_start[r.seed]
            and return_at(reruns[r.seed], 5000) == spread_start[r.seed]
            else r
            for r in duo
        ]
        for name, (x, y) in (("spread_minus_burst", (spread, burst)), ("duo_minus_spread", (duo_beside, spread))):
            _, stats = paired_stats(x, y, env, min_seeds=1) or (None, {})
            row |= {
                f"{name}_{key}": stats.get(key, "")
                for key in (
                    "differences",
                    "mean_difference",
                    "wins",
                    "sign_flip_p",
                    "first_5000_steps_shared",
                    "seeds_compared",
                    "other_host_seeds",
                    "one_host_pairs",
                    "one_host_wins",
                )
            }
        rows.append(row)
    write_csv("spread.csv", rows, empty_header="env")
    return rows


def across_tasks(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """The schemes over all tasks at once, as rliable aggregates: each run's final return as a
    fraction of SAC's mean on the true reward on its task (a Meta-World success rate as it is),
    the IQM and mean of those scores pooled over tasks, and DUO's probability of improvement
    averaged over tasks, with 95% stratified-bootstrap intervals (each task's seeds resampled
    within the task). A task counts once every main scheme has all its seeds there; DUO's best
    variant counts on the tasks where it ran (walker_walk among the variants, cheetah_run as
    `best`)."""
    from scipy import stats

    tasks = [
        (part, env)
        for part, env in TASKS.items()
        if all(
            len(grouped.get((part, env, "SAC, true reward" if s == "sac" else s), [])) >= len(SEEDS)
            for s in MAIN_SCHEMES
        )
    ]
    if not tasks:
        return []

    def normalised(members: list[Run], part: str, env: str) -> np.ndarray:
        return final_scores(members) / sac_scale(grouped, part, env)

    cells = {
        scheme: {env: normalised(grouped[(part, env, scheme)], part, env) for part, env in tasks}
        for scheme in MAIN_SCHEMES
        if scheme != "sac"
    }
    best = best_variant()
    if best:
        cells[f"{best} (DUO's best variant)"] = {
            env: normalised(members, main, env)
            for (part, env, label), members in grouped.items()
            for main, e in tasks
            if e == env and label == best and part in ("variants", "best") and len(members) >= len(SEEDS)
        }
    rng = np.random.default_rng(0)

    def resample(per_task: dict[str, np.ndarray]) -> dict[str, np.ndarray]:  # (reps, seeds) per task
        return {env: x[rng.integers(0, len(x), (BOOTSTRAP_REPS, len(x)))] for env, x in per_task.items()}

    rows = []
    for scheme, per_task in cells.items():
        if not per_task:
            continue
        pooled = np.concatenate(list(per_task.values()))
        draws = resample(per_task)
        drawn = np.concatenate(list(draws.values()), axis=1)
        iqm_draws, mean_draws = stats.trim_mean(drawn, 0.25, axis=1), drawn.mean(axis=1)
        row = {
            "scheme": scheme,
            "tasks": ",".join(per_task),
            "runs": len(pooled),
            "iqm": round(float(stats.trim_mean(pooled, 0.25)), 3),
            "iqm_low": round(float(np.percentile(iqm_draws, 2.5)), 3),
            "iqm_high": round(float(np.percentile(iqm_draws, 97.5)), 3),
            "mean": round(float(pooled.mean()), 3),
            "mean_low": round(float(np.percentile(mean_draws, 2.5)), 3),
            "mean_high": round(float(np.percentile(mean_draws, 97.5)), 3),
            "duo_p": "",
            "duo_p_low": "",
            "duo_p_high": "",
        }
        if scheme != "duo":
            duo, duo_draws = cells["duo"], resample(cells["duo"])
            p = np.mean([poi(duo[env], per_task[env]) for env in per_task])
            p_draws = np.mean([poi(duo_draws[env], draws[env]) for env in per_task], axis=0)
            row |= {
                "duo_p": round(float(p), 3),
                "duo_p_low": round(float(np.percentile(p_draws, 2.5)), 3),
                "duo_p_high": round(float(np.percentile(p_draws, 97.5)), 3),
            }
        rows.append(row)
    write_csv("across.csv", rows)
    return rows


def sac_scale(grouped: dict[tuple[str, str, str], list[Run]], part: str, env: str) -> float | None:
    """What a task's scores are divided by to pool tasks: SAC's mean final return on the true
    reward (None until all its seeds are in); 1 for a Meta-World success rate."""
    if scored_by_success(env):
        return 1.0
    sac = grouped.get((part, env, "SAC, true reward"), [])
    return float(np.mean(final_scores(sac))) if len(sac) >= len(SEEDS) else None


def paired_comparison(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """DUO against each baseline seed by seed. A seed fixes the task's start states and the
    networks' initial weights, and the trainer is deterministic on one host, so the preference
    schemes of one seed share their first 5000 steps (random and pre-training steps) exactly
    where they ran with the same numerics: the pairs are then common random numbers, and the
    seed-to-seed spread that the unpaired comparison must see through drops out. Per task and
    baseline: the per-seed differences DUO - baseline, their mean with a 95% bootstrap interval
    over seeds, the seeds DUO wins, the exact sign-flip p-value, and whether every pair's
    evaluation at 5000 steps is the same (the pairing was exact). Then over tasks: each
    difference as a fraction of the task's SAC mean, pooled."""
    rows, pooled = [], {}
    for part, env in TASKS.items():
        for scheme in BASELINES:
            paired = paired_stats(grouped.get((part, env, "duo"), []), grouped.get((part, env, scheme), []), env)
            if paired is None:
                continue
            d, stats = paired
            rows.append(
                {"env": env, "baseline": scheme}
                | {
                    {"wins": "duo_wins"}.get(key, key): value
                    for key, value in stats.items()
                    if key
                    in (
                        "seeds",
                        "differences",
                        "mean_difference",
                        "ci_low",
                        "ci_high",
                        "wins",
                        "sign_flip_p",
                        "first_5000_steps_shared",
                    )
                }
            )
            if (scale := sac_scale(grouped, part, env)) is not None:
                pooled.setdefault(scheme, []).append((env, d / scale))
    for scheme, parts in pooled.items():
        if len(parts) < 2:
            continue
        d = np.concatenate([x for _, x in parts])
        rng = np.random.default_rng(0)  # stratified: each task's seeds resampled within the task
        draws = np.concatenate([x[rng.integers(0, len(x), (BOOTSTRAP_REPS, len(x)))] for _, x in parts], axis=1).mean(1)
        rows.append(
            {
                "env": "all: " + ", ".join(env for env, _ in parts),
                "baseline": scheme,
                "seeds": len(d),
                "differences": "",
                "mean_difference": round(float(d.mean()), 3),
                "ci_low": round(float(np.percentile(draws, 2.5)), 3),
                "ci_high": round(float(np.percentile(draws, 97.5)), 3),
                "duo_wins": int((d > 0).sum()),
                "sign_flip_p": round(sign_flip_p(d), 4),
                "first_5000_steps_shared": "",
            }
        )
    for env in dict.fromkeys(r["env"] for r in rows):  # DUO is set against several baselines: Holm per task
        family = [r for r in rows if r["env"] == env]
        for r, adjusted in zip(family, holm([r["sign_flip_p"] for r in family])):
            r["holm_p"] = round(adjusted, 4)
    write_csv("paired.csv", rows, empty_header="env")
    return rows


def control_comparison(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """Per task and seed with a DUO variant's run or a rerun of duo: duo's run of the main part,
    duo's rerun on a later host (the control part, seeds CONTROL), and each variant's run of that
    seed (walker_walk's variants; cheetah_run's best variant), marked where it shares its first
    5000 steps with neither duo's rerun nor duo's own run (it ran on another host: the two differ
    by more than the variant), and where its evaluation curve is byte for byte that of the duo run
    whose start it shares."""
    rows = []
    for main, env in TASKS.items():
        duo = {r.seed: r for r in grouped.get((main, env, "duo"), [])}
        rerun = {r.seed: r for r in grouped.get(("control", env, "duo, rerun"), [])}
        variants = {
            scheme: {
                r.seed: r
                for (part, e, label), members in grouped.items()
                if e == env and label == scheme and part in ("variants", "best")
                for r in members
            }
            for scheme in VARIANTS
        }
        for seed in SEEDS:
            if seed not in rerun and not (seed in duo and any(seed in runs for runs in variants.values())):
                continue
            row = {
                "env": env,
                "seed": seed,
                "duo": float(final_scores([duo[seed]])[0]) if seed in duo else math.nan,
                "duo_rerun": float(final_scores([rerun[seed]])[0]) if seed in rerun else math.nan,
                "rerun_shares_duos_start": seed in rerun
                and seed in duo
                and return_at(duo[seed], 5000) == return_at(rerun[seed], 5000),
            }
            for scheme in VARIANTS:
                run = variants[scheme].get(seed)
                # set beside the duo run of its host: the rerun, or duo's own run, whichever shared its start
                beside = next(
                    (
                        r
                        for r in (rerun.get(seed), duo.get(seed))
                        if run and r and return_at(r, 5000) == return_at(run, 5000)
                    ),
                    None,
                )
                row[scheme] = float(final_scores([run])[0]) if run else math.nan
                row[f"{scheme}_shares_duos_start"] = beside is not None
                row[f"{scheme}_is_duos_curve"] = beside is not None and filecmp.cmp(
                    run.result, beside.result, shallow=False
                )
            rows.append(row)
    write_csv("control.csv", rows, empty_header="env")
    return rows


ADOPT_P = 0.75  # the bar a variant must clear against duo to become the default (see variant_decisions)


def variant_decisions(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """Item 4's decisions, by a rule fixed before any variant had run: a variant replaces the
    paper-faithful `duo` as the default only if it is the best variant on walker_walk (highest mean
    final return), its probability of improvement over duo there is at least ADOPT_P with the
    interval's low end above 0.5, and on cheetah_run (where it was not chosen) that probability is
    at least 0.5. Anything less keeps duo the default and the variant a named option. Also written:
    each variant's mean on-policy accuracy beside duo's, the mechanism the variant is meant to help."""
    best = best_variant()
    duo, cheetah_duo = (
        grouped.get(("walker", "walker_walk", "duo"), []),
        grouped.get(("cheetah", "cheetah_run", "duo"), []),
    )
    duo_accuracy = round(float(np.nanmean([run_accuracy(read_curve(r.result)) for r in duo])), 4) if duo else ""
    rows = []
    for scheme in VARIANTS:
        members = grouped.get(("variants", "walker_walk", scheme), [])
        row: dict = {
            "variant": scheme,
            "walker_seeds": len(members),
            "walker_mean": "",
            "walker_p": "",
            "walker_p_low": "",
            "walker_p_high": "",
            "onpolicy_accuracy_mean": "",
            "duo_onpolicy_accuracy_mean": "",
            "cheetah_seeds": 0,
            "cheetah_mean": "",
            "cheetah_p": "",
            "cheetah_p_low": "",
            "cheetah_p_high": "",
            "decision": "",
        }
        walker_low = math.nan
        if members and duo:
            p, walker_low, high = probability_of_improvement(final_scores(members), final_scores(duo))
            row |= {
                "walker_mean": round(float(np.mean(final_scores(members))), 1),
                "walker_p": round(p, 3),
                "walker_p_low": round(walker_low, 3),
                "walker_p_high": round(high, 3),
                "onpolicy_accuracy_mean": round(
                    float(np.nanmean([run_accuracy(read_curve(r.result)) for r in members])), 4
                ),
                "duo_onpolicy_accuracy_mean": duo_accuracy,
            }
        cheetah = grouped.get(("best", "cheetah_run", scheme), [])
        if cheetah and cheetah_duo:
            p, low, high = probability_of_improvement(final_scores(cheetah), final_scores(cheetah_duo))
            row |= {
                "cheetah_seeds": len(cheetah),
                "cheetah_mean": round(float(np.mean(final_scores(cheetah))), 1),
                "cheetah_p": round(p, 3),
                "cheetah_p_low": round(low, 3),
                "cheetah_p_high": round(high, 3),
            }
        if len(duo) < len(SEEDS):
            row["decision"] = f"waits: duo has {len(duo)} of {len(SEEDS)} seeds on walker_walk"
        elif len(members) < len(SEEDS):
            row["decision"] = f"waits: {len(members)} of {len(SEEDS)} seeds on walker_walk"
        elif best is None:
            row["decision"] = "waits for the other variants' seeds"
        elif scheme != best:
            row["decision"] = f"stays a named variant: {best} has the higher mean on walker_walk"
        elif not (row["walker_p"] >= ADOPT_P and walker_low > 0.5):  # the interval's end unrounded
            row["decision"] = (
                f"stays a named variant: P(> duo) {row['walker_p']:.2f} [{row['walker_p_low']:.2f}, "
                f"{row['walker_p_high']:.2f}] on walker_walk does not clear {ADOPT_P} with a low end above 0.5"
            )
        elif row["cheetah_seeds"] < len(SEEDS) or len(cheetah_duo) < len(SEEDS):
            row["decision"] = "clears the bar on walker_walk; waits for its cheetah_run seeds"
        elif row["cheetah_p"] < 0.5:
            row["decision"] = (
                f"stays a named variant: better on walker_walk, not on cheetah_run (P {row['cheetah_p']:.2f})"
            )
        else:
            row["decision"] = "becomes the default: clears the bar on walker_walk and holds on cheetah_run"
        rows.append(row)
    write_csv("variants.csv", rows)
    return rows


def mechanism_vs_outcome(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """Does the reward's accuracy where the policy goes predict the policy a run ends with? Per
    task, over every finished preference run (all schemes and parts): the rank correlation of a
    run's mean on-policy accuracy with its final score; of its accuracy in the first half of the
    run with the final score; and, as a check on the reverse reading (a better policy's pairs
    being easier to judge), of that first-half accuracy with the score at half time. Then the
    first again within each scheme of five or more seeds (its label: a spread run is not its
    scheme at 20 a session), which differences between schemes cannot make."""
    per_env: dict[str, list[tuple[str, list[dict]]]] = {}
    labels: dict[str, list[str]] = {}
    for (_, env, label), members in grouped.items():
        for run in members:
            if run.scheme != "sac":
                per_env.setdefault(env, []).append((label, read_curve(run.result)))
                labels.setdefault(env, []).append(label)
    rows = []
    for env, runs in per_env.items():
        metaworld = scored_by_success(env)
        half = TOTAL_STEPS // 2
        score = lambda p: p["success"] if metaworld else p["eval_return"]  # noqa: E731
        mean_acc = np.array([run_accuracy(c) for _, c in runs])
        early_acc = np.array([run_accuracy(c, half) for _, c in runs])
        final = np.array([score(c[-1]) for _, c in runs])
        at_half = np.array([next((score(p) for p in c if p["step"] >= half), math.nan) for _, c in runs])
        row = {"env": env, "runs": len(runs), "metric": "success rate" if metaworld else "return"}
        heldout_acc = np.array([run_accuracy(c, key="heldout_accuracy") for _, c in runs])
        row["heldout_runs"] = int(np.isfinite(heldout_acc).sum())
        for name, x, y in (
            ("mean_accuracy_vs_final", mean_acc, final),
            ("heldout_accuracy_vs_final", heldout_acc, final),
            ("early_accuracy_vs_final", early_acc, final),
            ("early_accuracy_vs_half_time", early_acc, at_half),
        ):
            keep = np.isfinite(x) & np.isfinite(y)
            rho, low, high, p = rank_correlation(x[keep], y[keep])
            row |= {
                f"{name}_rho": round(rho, 3),
                f"{name}_low": round(low, 3),
                f"{name}_high": round(high, 3),
                f"{name}_p": float(f"{p:.2g}") if np.isfinite(p) else math.nan,
            }
        within = []
        for label in dict.fromkeys(labels[env]):
            picked = np.array([x == label for x in labels[env]]) & np.isfinite(mean_acc) & np.isfinite(final)
            if picked.sum() >= len(SEEDS):
                within.append(f"{label} {rank_correlation(mean_acc[picked], final[picked], bootstrap=False)[0]:.2f}")
        row["within_schemes"] = "; ".join(within)
        rows.append(row)
        plot_mechanism(env, runs, mean_acc, final, row)
    write_csv("mechanism.csv", rows, empty_header="env")
    return rows
