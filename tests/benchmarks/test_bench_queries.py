"""The statistics the learning benchmarks report: bootstrap intervals, the probability of
improvement, the mechanism against the outcome, the variants' decisions, the pace runs' accuracy."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from queries import compare, curves, paths, plots, report, runner, stats  # noqa: E402


def test_probability_of_improvement_counts_pairs_and_ties():
    above = stats.probability_of_improvement(np.array([5.0, 6, 7]), np.array([1.0, 2, 3]))
    assert above[0] == 1.0 and above[1] == 1.0  # every resample is above too
    tied = stats.probability_of_improvement(np.array([1.0, 2, 3]), np.array([1.0, 2, 3]))
    assert tied[0] == pytest.approx(0.5) and tied[1] < 0.5 < tied[2]
    p, low, high = stats.probability_of_improvement(np.array([3.0, 4, 5, 6, 7]), np.array([0.0, 1, 2, 3, 4]))
    assert p == pytest.approx(23 / 25) and low < p <= high  # 22 pairs above, 2 ties, of 25


def test_intervals_hold_the_statistic_and_iqm_resists_an_outlier():
    mean, low, high = stats.interval(np.array([1.0, 2, 3, 4, 5]), "mean")
    assert mean == 3.0 and 1.0 <= low < 3.0 < high <= 5.0
    iqm, _, _ = stats.interval(np.array([1.0, 2, 3, 4, 500]), "iqm")
    assert iqm < 5.0  # the middle half: one wild seed does not carry it
    one = stats.interval(np.array([7.0]), "mean")
    assert one[0] == 7.0 and math.isnan(one[1])  # one seed: no interval
    assert stats.interval(np.array([0.0] * 5), "mean") == (0.0, 0.0, 0.0)  # five alike: a point


def test_rank_correlation_orders_and_refuses_too_few_pairs():
    x = np.arange(8.0)
    rho, low, high, p = stats.rank_correlation(x, x**3)
    assert rho == pytest.approx(1.0) and low == pytest.approx(1.0) and high == pytest.approx(1.0) and p < 0.01
    assert stats.rank_correlation(x, -x)[0] == pytest.approx(-1.0)
    assert all(math.isnan(v) for v in stats.rank_correlation(x[:3], x[:3]))


def test_spearman_rows_is_scipys_rho_row_by_row_with_ties_and_nan_for_a_constant_row():
    from scipy import stats as scipy_stats

    rng = np.random.default_rng(3)
    x = rng.integers(0, 5, (200, 9)).astype(float)  # small integers: many ties, as bootstrap draws repeat runs
    y = x + rng.normal(0, 2, x.shape)
    x[7] = 2.0  # one run drawn nine times: no rho
    rho = stats.spearman_rows(x, y)
    expected = [scipy_stats.spearmanr(a, b).statistic if np.ptp(a) else math.nan for a, b in zip(x, y)]
    assert math.isnan(rho[7]) and np.isnan(rho).sum() == sum(math.isnan(e) for e in expected)
    np.testing.assert_allclose(rho, expected, atol=1e-12)
    assert np.ptp(rho[np.isfinite(rho)]) > 0.5  # the rows differ, so a broadcast of one row would fail


def _curve(
    path: Path,
    steps: list[int],
    queries: list[int],
    accuracy: list[float],
    returns: list[float],
    sessions: int = 1,
    heldout: list[float] | None = None,
) -> None:
    """A run's eval.csv as bench-queries keeps it; with `heldout`, also the held-out columns that
    runs since issue 37 carry."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = (
        "step,eval_return,eval_success,queries,labels,reward_accuracy,sessions,onpolicy_accuracy,onpolicy_rank_corr"
    )
    lines = [header + (",heldout_accuracy,heldout_rank_corr" if heldout else "")]
    lines += [
        f"{s},{r},nan,{q},{q},1.0,{sessions},{a},0.5" + (f",{heldout[i]},0.25" if heldout else "")
        for i, (s, q, a, r) in enumerate(zip(steps, queries, accuracy, returns, strict=True))
    ]
    path.write_text("\n".join(lines) + "\n")


def test_mechanism_vs_outcome_correlates_each_runs_accuracy_with_its_return(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]
    runs = []
    for seed in range(5):
        for scheme, base in (("duo", 0.6), ("uniform", 0.5)):
            run = runner.Run("walker", "walker_walk", scheme, "oracle", 100, seed)
            accuracy = base + 0.02 * seed
            # before the first label the accuracy does not count (counted, it would reverse the
            # order); half time's return is the opposite order of the final one, so the third
            # correlation is negative
            _curve(
                run.result,
                steps,
                [0, 50, 100],
                [0.95 - 0.1 * seed, accuracy, accuracy],
                [0, 100 - 10 * accuracy, 1000 * accuracy],
            )
            runs.append(run)
    sac = runner.Run("walker", "walker_walk", "sac", "oracle", 100, 0)  # no learned reward: left out
    _curve(sac.result, steps, [0, 0, 0], [math.nan] * 3, [0, 500, 900])
    rows = compare.mechanism_vs_outcome(curves.groups([*runs, sac]))
    [row] = rows
    assert row["env"] == "walker_walk" and row["runs"] == 10
    assert row["mean_accuracy_vs_final_rho"] == 1.0 and row["early_accuracy_vs_final_rho"] == 1.0
    assert row["early_accuracy_vs_half_time_rho"] == -1.0
    assert row["within_schemes"] == "duo 1.00; uniform 1.00"
    # a scheme whose better rewards ended with worse policies shows it on its own
    for run in runs[1::2]:
        _curve(
            run.result,
            steps,
            [0, 50, 100],
            [0.95, 0.5 + 0.02 * run.seed, 0.5 + 0.02 * run.seed],
            [0, 0, 500 - 10 * run.seed],
        )
    [row] = compare.mechanism_vs_outcome(curves.groups([*runs, sac]))
    assert row["within_schemes"] == "duo 1.00; uniform -1.00"
    assert (tmp_path / "mechanism.csv").read_text().count("\n") == 2
    assert (tmp_path / "mechanism-walker_walk.png").stat().st_size > 0
    assert "| walker_walk | 10 | 1.00 [1.00, 1.00]" in report.mechanism_lines(rows)
    # the held-out column stays empty for runs from before it (none here has it)
    assert report.mechanism_lines([row]).endswith("| duo 1.00; uniform -1.00 | - (0) |")


def test_duo_spread_waits_for_all_five_duo_runs_of_the_task(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]
    for seed, sessions in zip(range(4), (10, 12, 14, 16), strict=True):
        run = runner.Run("walker", "walker_walk", "duo", "oracle", 100, seed)
        _curve(run.result, steps, [0, 100, 100], [0.5] * 3, [0, 1, 2], sessions)
    assert runner.duo_spread("walker_walk") is None  # seed 4 is not finished
    assert not [r for r in runner.plan(["spread"], list(runner.SEEDS)) if r.env == "walker_walk"]
    last = runner.Run("walker", "walker_walk", "duo", "oracle", 100, 4)
    _curve(last.result, steps, [0, 100, 100], [0.5] * 3, [0, 1, 2], 8)
    assert runner.duo_spread("walker_walk") == 8  # 100 / mean(10, 12, 14, 16, 8) = 100 / 12
    spread = [r for r in runner.plan(["spread"], list(runner.SEEDS)) if r.env == "walker_walk" and r.part == "spread"]
    assert len(spread) == 20 and {r.per_session for r in spread} == {8} and spread[0].name.endswith("-q8-s0")


def test_the_best_variant_runs_on_cheetah_once_every_variant_has_five_seeds(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]
    finals = {"duo-sign": 200, "duo-pretanh": 260, "duo-kq": 250, "duo-ev90": 100}
    variants = [
        runner.Run("variants", "walker_walk", scheme, "oracle", 100, seed)
        for scheme in runner.VARIANTS
        for seed in runner.SEEDS
    ]
    for run in variants[:-1]:
        _curve(run.result, steps, [0, 100, 100], [0.5] * 3, [0, 1, finals[run.scheme] + run.seed])
    assert runner.best_variant() is None and runner.plan(["best"], list(runner.SEEDS)) == []
    last = variants[-1]
    _curve(last.result, steps, [0, 100, 100], [0.5] * 3, [0, 1, 1000])  # lifts duo-ev90 to a mean of 281
    assert runner.best_variant() == "duo-ev90"  # above duo-pretanh's 262
    last.result.unlink()
    _curve(last.result, steps, [0, 100, 100], [0.5] * 3, [0, 1, 104])
    assert runner.best_variant() == "duo-pretanh"
    best = runner.plan(["best"], list(runner.SEEDS))
    assert [(r.env, r.scheme, r.seed) for r in best] == [("cheetah_run", "duo-pretanh", s) for s in runner.SEEDS]


def test_plot_sets_the_accuracy_against_steps_beside_when_the_budget_is_spent(tmp_path, monkeypatch):
    import matplotlib.figure

    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    saved = []
    real_savefig = matplotlib.figure.Figure.savefig
    monkeypatch.setattr(
        matplotlib.figure.Figure, "savefig", lambda fig, path, **kw: (saved.append(fig), real_savefig(fig, path, **kw))
    )
    steps = [0, 30_000, 60_000]
    runs = []
    for seed in range(2):
        duo = runner.Run("walker", "walker_walk", "duo", "oracle", 100, seed)
        _curve(duo.result, steps, [0, 40 + 20 * seed, 100], [0.5, 0.7, 0.6 + 0.1 * seed], [0, 100, 200])
        uniform = runner.Run("walker", "walker_walk", "uniform", "oracle", 100, seed)
        _curve(uniform.result, steps, [0, 100, 100], [0.5, 0.7, 0.5], [0, 100, 150])
        runs += [duo, uniform]
    sac = runner.Run("walker", "walker_walk", "sac", "oracle", 100, 0)
    _curve(sac.result, steps, [0, 0, 0], [math.nan] * 3, [0, 500, 900])
    plots.plot(curves.groups([*runs, sac]))
    assert (tmp_path / "walker-walker_walk.png").stat().st_size > 0
    [fig] = saved
    axes = {ax.get_title(): ax for ax in fig.axes}
    assert len(fig.axes) == 8
    # the held-out mechanism's row: these curves (from before it) have no such column, so nothing is drawn
    assert not axes["held out: pairs from rollouts no label or candidate touched (runs since issue 37)"].get_lines()
    spending, aging = axes["when the budget is spent"], axes["the same accuracy against steps: how the reward ages"]
    # one line per preference scheme (SAC asks nothing), the mean over seeds against env steps
    assert [list(line.get_ydata()) for line in spending.get_lines()] == [[0, 50, 100], [0, 100, 100]]
    assert [list(line.get_xdata()) for line in aging.get_lines()] == [steps, steps]
    assert list(aging.get_lines()[0].get_ydata()) == pytest.approx([0.5, 0.7, 0.65])


def test_variant_decisions_follow_the_rule_fixed_before_the_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]

    def runs(part: str, env: str, scheme: str, finals: list[float], accuracy: float = 0.6) -> None:
        for seed, final in enumerate(finals):
            run = runner.Run(part, env, scheme, "oracle", 100, seed)
            _curve(run.result, steps, [0, 100, 100], [0.5, accuracy, accuracy], [0, 1, final])

    def decisions() -> dict[str, dict]:
        plan = runner.plan(["walker", "cheetah", "variants", "best"], list(runner.SEEDS))
        return {r["variant"]: r for r in compare.variant_decisions(curves.groups(plan))}

    runs("walker", "walker_walk", "duo", [100, 101, 102, 103], accuracy=0.6)
    runs("variants", "walker_walk", "duo-sign", [200] * 5, accuracy=0.7)
    assert decisions()["duo-sign"]["decision"] == "waits: duo has 4 of 5 seeds on walker_walk"
    runs("walker", "walker_walk", "duo", [100, 101, 102, 103, 104], accuracy=0.6)
    (tmp_path / "runs" / "walker_walk").joinpath("duo-sign-oracle-b100-s1.csv").unlink()
    for seed in (2, 3, 4):
        (tmp_path / "runs" / "walker_walk").joinpath(
            f"duo-sign-oracle-b100-s{seed}.csv"
        ).unlink()  # one seed: a mean, no interval yet
    assert (
        "| duo-sign | 1 | 200 | - | 0.700 (0.600) | 0 | - | - | waits: 1 of 5 seeds on walker_walk |"
        in report.variant_lines(list(decisions().values()))
    )
    runs("variants", "walker_walk", "duo-sign", [200, 201, 202, 203, 204], accuracy=0.7)
    runs("variants", "walker_walk", "duo-pretanh", [150] * 5)
    runs("variants", "walker_walk", "duo-kq", [90] * 5)
    runs("variants", "walker_walk", "duo-ev90", [50] * 4)  # one seed short
    rows = decisions()
    assert rows["duo-ev90"]["decision"] == "waits: 4 of 5 seeds on walker_walk"
    assert rows["duo-sign"]["decision"] == "waits for the other variants' seeds"
    assert rows["duo-sign"]["walker_p"] == 1.0 and rows["duo-kq"]["walker_p"] == 0.0
    assert rows["duo-sign"]["onpolicy_accuracy_mean"] == pytest.approx(0.7)
    assert rows["duo-sign"]["duo_onpolicy_accuracy_mean"] == pytest.approx(0.6)
    runs("variants", "walker_walk", "duo-ev90", [50] * 5)
    rows = decisions()
    assert rows["duo-pretanh"]["decision"].startswith("stays a named variant: duo-sign has the higher mean")
    assert rows["duo-sign"]["decision"] == "clears the bar on walker_walk; waits for its cheetah_run seeds"
    runs("cheetah", "cheetah_run", "duo", [100, 101, 102, 103, 104])
    runs("best", "cheetah_run", "duo-sign", [90, 91, 92, 93, 94])  # chosen on walker, worse on cheetah
    assert decisions()["duo-sign"]["decision"].startswith(
        "stays a named variant: better on walker_walk, not on cheetah_run"
    )
    runs("best", "cheetah_run", "duo-sign", [120, 121, 122, 123, 124])
    rows = decisions()
    assert rows["duo-sign"]["decision"].startswith("becomes the default")
    assert rows["duo-sign"]["cheetah_seeds"] == 5 and rows["duo-sign"]["cheetah_p"] == 1.0
    assert "| duo-sign | 5 | 202 | 1.00 [1.00, 1.00] | 0.700 (0.600) | 5 | 122 |" in report.variant_lines(
        list(rows.values())
    )
    # the best variant only a little ahead of duo on walker: below the bar, duo stays the default
    runs("variants", "walker_walk", "duo-sign", [99, 103, 105, 100, 106])
    runs("variants", "walker_walk", "duo-pretanh", [98] * 5)
    row = decisions()["duo-sign"]
    assert row["walker_p"] < compare.ADOPT_P and row["decision"].startswith("stays a named variant: P(> duo)")
    assert (tmp_path / "variants.csv").read_text().count("\n") == 5


def test_bench_pace_reports_on_policy_accuracy_from_each_runs_kept_curve(tmp_path):
    import bench_pace

    runs = tmp_path / "runs" / "walker_walk"
    runs.mkdir(parents=True)
    base = {
        "env": "walker_walk",
        "preset": "cpu",
        "pace": "10",
        "final_step": 60_000,
        "asked": 100,
        "answered": 100,
        "withdrawn": 0,
        "sessions": 10,
        "sessions_deferred": 0,
        "labels_in_service": 100,
        "age_steps_mean": 500,
        "age_steps_median": 400,
        "age_updates_mean": 510,
        "age_s_mean": 10,
        "age_s_median": 8,
        "minutes": 20,
    }
    for seed, accuracy in enumerate((0.6, 0.7)):
        run = bench_pace.Run("cap", seed, "walker_walk", "cpu", "10", None, tmp_path)
        run.result.write_text(json.dumps(base | {"arm": "cap", "seed": seed, "final_return": 100.0 * seed}))
        # before the first label (0 queries) the accuracy is not the scheme's: left out
        _curve(
            run.result.with_suffix(".eval.csv"),
            [0, 30_000, 60_000],
            [0, 100, 100],
            [0.1, accuracy, accuracy],
            [0, 1, 2],
        )
    old = bench_pace.Run("no-cap", 0, "walker_walk", "cpu", "10", None, tmp_path)  # a result without its curve
    old.result.write_text(json.dumps(base | {"arm": "no-cap", "seed": 0, "final_return": 50.0}))
    rows = {r["arm"]: r for r in bench_pace.aggregate(tmp_path, "walker_walk")}
    assert rows["cap"]["onpolicy_accuracy_mean"] == pytest.approx(0.65) and rows["cap"]["onpolicy_accuracy_seeds"] == 2
    assert rows["no-cap"]["onpolicy_accuracy_seeds"] == 0
    table = bench_pace.markdown(list(rows.values()))
    assert "| 50 | 0.650 | 50 ± 50 |" in table and "| 50 | - | 50 ± 0 |" in table  # steps/s, accuracy, return


def test_bench_pace_keeps_a_finished_runs_curve_and_accuracy(tmp_path):
    import bench_pace

    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"queries": 100, "labels": 100, "sessions": 10}))
    _curve(out / "eval.csv", [0, 30_000, 60_000], [0, 100, 100], [0.1, 0.6, 0.8], [0, 1, 250])
    pace = {
        "labels": 100,
        "age_steps": {"mean": 500, "median": 400},
        "age_updates": {"mean": 510},
        "age_s": {"mean": 10, "median": 8},
    }
    run = bench_pace.Run("cap", 0, "walker_walk", "cpu", "10", None, tmp_path / "results")
    assert bench_pace.record(run, out, pace, 20.0)
    result = json.loads(run.result.read_text())
    assert result["onpolicy_accuracy_mean"] == pytest.approx(0.7) and result["final_return"] == 250
    assert run.result.with_suffix(".eval.csv").read_text() == (out / "eval.csv").read_text()


def test_spread_runs_are_set_beside_the_same_scheme_at_20_a_session_and_beside_duo(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 5000, 60_000]
    for seed in runner.SEEDS:
        for part, scheme, per_session, final, accuracy in (
            ("walker", "duo", 0, 300 + seed, 0.66),
            ("walker", "uniform", 0, 100 + 3 * seed, 0.55),
            ("spread", "uniform", 7, 200 + seed, 0.62),
        ):
            run = runner.Run(part, "walker_walk", scheme, "oracle", 100, seed, per_session=per_session)
            # duo spent its 100 in 14 sessions: the spread runs ask 100 / 14, 7 a session; a seed's
            # runs share their first 5000 steps
            _curve(run.result, steps, [0, 0, 100], [0.5, accuracy, accuracy], [0, seed, final], sessions=14)
    plan = runner.plan(["walker", "spread"], list(runner.SEEDS))
    # each seed's spread runs follow duo's rerun of the seed where the task has one, so the two
    # run on one host; a rerun that the control part names too is planned once
    spread = [(r.part, r.scheme, r.seed) for r in plan if r.part != "walker"]
    assert spread[:4] == [("spread", s, 0) for s in runner.BASELINES]  # walker_walk's seed 0 has no rerun
    assert spread[14:19] == [("control", "duo", 3)] + [("spread", s, 3) for s in runner.BASELINES]
    both = runner.plan(["spread", "control"], [3])
    assert len(spread) == 20 + 4 and both == runner.plan(["spread"], [3]) + [runner.control_run("cheetah_run", 3)]
    assert report.spread_lines([]).endswith("| no spread run has finished yet | | | | | | | | | | | |")
    [row] = compare.spread_comparison(curves.groups(plan))
    assert (row["env"], row["scheme"], row["per_session"], row["seeds"]) == ("walker_walk", "uniform", 7, 5)
    assert (row["burst_mean"], row["spread_mean"], row["duo_mean"]) == (106, 202, 302)
    assert row["spread_p"] == 1.0 and row["duo_p"] == 1.0  # spreading lifts uniform, DUO still ahead
    assert (row["burst_accuracy"], row["spread_accuracy"], row["duo_accuracy"]) == pytest.approx((0.55, 0.62, 0.66))
    # seed by seed: spread - 20 a session is 100 - 2 * seed, duo - spread 100 on every seed
    assert row["spread_minus_burst_differences"] == "100 98 96 94 92" and row["spread_minus_burst_wins"] == 5
    assert row["duo_minus_spread_differences"] == "100 100 100 100 100"
    assert row["duo_minus_spread_sign_flip_p"] == pytest.approx(1 / 32, abs=1e-4)
    assert row["spread_minus_burst_first_5000_steps_shared"] is True
    assert (
        "| walker_walk | uniform | 7 | 5 | 106 | 202 | 1.00 [1.00, 1.00] | 0.550, 0.620 (0.660) | 302 | "
        "1.00 [1.00, 1.00] | 100 98 96 94 92 (p 0.031) | 100 100 100 100 100 (p 0.031) |"
    ) in report.spread_lines([row])
    assert (tmp_path / "spread.csv").read_text().count("\n") == 2
    # one seed in, on another host than the run it is set beside: no p, and the host said
    other_host = runner.Run("spread", "walker_walk", "uniform", "oracle", 100, 0, per_session=7)
    for seed in range(1, 5):
        runner.Run("spread", "walker_walk", "uniform", "oracle", 100, seed, per_session=7).result.unlink()
    _curve(other_host.result, steps, [0, 0, 100], [0.5, 0.6, 0.6], [0, 99, 150], sessions=14)
    [one] = compare.spread_comparison(curves.groups(plan))
    assert one["seeds"] == 1 and math.isnan(one["duo_p"])
    assert "| - | 50* | 150* |" in report.spread_lines([one])
    # seed 1's spread run ran on a later host, where duo's control rerun of seed 1 also ran: DUO's
    # side of that seed is the rerun (the run that shared its start), not duo's own run
    rerun = runner.Run("control", "walker_walk", "duo", "oracle", 100, 1, rerun=True)
    _curve(rerun.result, steps, [0, 0, 100], [0.5, 0.6, 0.6], [0, 42, 400], sessions=14)
    later = runner.Run("spread", "walker_walk", "uniform", "oracle", 100, 1, per_session=7)
    _curve(later.result, steps, [0, 0, 100], [0.5, 0.6, 0.6], [0, 42, 250], sessions=14)
    [two] = compare.spread_comparison(curves.groups(runner.plan(["walker", "spread", "control"], list(runner.SEEDS))))
    assert two["duo_minus_spread_differences"] == "150 150"  # 300 - 150 on seed 0, 400 - 250 (not 301 - 250) on 1
    assert (
        two["spread_minus_burst_differences"] == "50 147" and two["duo_minus_spread_first_5000_steps_shared"] is False
    )
    # the pair on one host is told from the one that crossed: seed 1's spread run shares the
    # rerun's start, not the start of seed 1 at 20 a session
    assert "| 50* 147* (p 0.250) | 150* 150 (p 0.250; one host: 1 of 1 ahead) |" in report.spread_lines([two])
    # the figure's points: each seed's difference, filled where its pair shared the start
    points = {(p["comparison"], p["seed"]): (p["difference"], p["same_start"]) for p in plots.spread_points([two])}
    assert points == {
        ("duo_minus_spread", 0): (150.0, False),
        ("duo_minus_spread", 1): (150.0, True),
        ("spread_minus_burst", 0): (50.0, False),
        ("spread_minus_burst", 1): (147.0, False),
    }
    plots.plot_spread([two])
    assert (tmp_path / "spread-pairs.png").stat().st_size > 10_000
    # a Meta-World task's success rates keep their two digits
    drawer = row | {
        "env": "drawer-open",
        "metric": "success rate",
        "burst_mean": 0.2,
        "spread_mean": 0.6,
        "duo_mean": 0.4,
    }
    assert "| drawer-open | uniform | 7 | 5 | 0.20 | 0.60 |" in report.spread_lines([drawer])


def test_a_finished_run_keeps_its_machine_beside_its_curve(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"step": 4000, "machine": {"cpu": "AMD EPYC", "sac_bf16": False}}))
    header = "step,episode,return,success,queries,labels,reward_accuracy,steps_per_s"
    # the third episode held a 1000-second pause: the median rate over episodes does not see it
    (out / "train.csv").write_text(
        f"{header},wall_s\n1000,1,5,nan,0,0,nan,60.0,20.0\n2000,2,6,nan,0,0,nan,55.0,40.0\n"
        "3000,3,7,nan,0,0,nan,2.9,1040.0\n4000,4,7,nan,0,0,nan,3.8,1065.0\n"
    )
    run = runner.Run("walker", "walker_walk", "sac", "oracle", 100, 0)
    run.result.parent.mkdir(parents=True)
    runner.record_machine(out, run)
    kept = json.loads(run.result.with_suffix(".machine.json").read_text())
    assert kept == {"cpu": "AMD EPYC", "sac_bf16": False, "wall_s": 1065.0, "steps_per_s_median": 40.0}
    # a train.csv from before wall_s keeps the old figure, named as what it is
    (out / "train.csv").write_text(f"{header}\n1000,1,5,nan,0,0,nan,60.0\n2000,2,6,nan,0,0,nan,52.0\n")
    runner.record_machine(out, run)
    kept = json.loads(run.result.with_suffix(".machine.json").read_text())
    assert kept == {"cpu": "AMD EPYC", "sac_bf16": False, "steps_per_s_since_last_start": 52.0}
    # a run since issue 37 also keeps what its mechanisms cost it
    (out / "summary.json").write_text(
        json.dumps(
            {
                "machine": {"cpu": "AMD EPYC"},
                "method": "duo+mrn",
                "reward_fit_s": 31.5,
                "mrn_updates": 300,
                "mrn_s": 80.2,
            }
        )
    )
    runner.record_machine(out, run)
    kept = json.loads(run.result.with_suffix(".machine.json").read_text())
    assert kept["method"] == "duo+mrn" and kept["mrn_updates"] == 300 and kept["mrn_s"] == 80.2
    assert kept["reward_fit_s"] == 31.5


def test_the_status_counts_each_parts_finished_runs_and_says_what_a_part_waits_for(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]
    for scheme, seeds in (("duo", range(5)), ("entropy", range(2)), ("sac", [0, 2])):
        for seed in seeds:
            run = runner.Run("walker", "walker_walk", scheme, "oracle", 100, seed)
            _curve(run.result, steps, [0, 100, 100], [0.5] * 3, [0, 1, 2], sessions=14)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in runner.status_lines().splitlines()[2:]}
    assert rows["walker"] == "| walker | 9 of 30 | seeds 0-4 of duo; seeds 0-1 of entropy; seeds 0, 2 of SAC |"
    assert rows["spread, walker_walk"] == "| spread, walker_walk | 0 of 20 | 7 a session |"
    assert rows["spread, cheetah_run"] == "| spread, cheetah_run | 0 of 20 | waits for the task's five duo runs |"
    assert rows["best"] == "| best | 0 of 5 | waits for all the variants' runs |"
    assert rows["control"] == "| control | 0 of 9 |  |"
    assert rows["cheetah"] == "| cheetah | 0 of 30 |  |" and "spread, quadruped_walk" not in rows
    # the control part reruns duo on two tasks: its finished seeds are named task by task
    for env, seeds in (("walker_walk", (1, 2, 3, 4)), ("cheetah_run", (0,))):
        for seed in seeds:
            _curve(runner.control_run(env, seed).result, steps, [0, 100, 100], [0.5] * 3, [0, 1, 2], sessions=14)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in runner.status_lines().splitlines()[2:]}
    assert rows["control"] == "| control | 5 of 9 | seeds 1-4 of duo on walker_walk; seed 0 of duo on cheetah_run |"


def test_run_all_keeps_both_cores_busy_and_reads_the_plan_again_as_runs_end(tmp_path, monkeypatch):
    """Two at a time throughout: the best part's runs, which the plan holds only once the last
    variant has ended, start as soon as it has, on the core it freed; a failed run starts no more."""
    import threading

    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    finals = {"duo-sign": 200, "duo-pretanh": 260, "duo-kq": 250, "duo-ev90": 100}
    lock, going, log = threading.Lock(), set(), []
    slow = runner.Run("variants", "walker_walk", "duo-sign", "oracle", 100, 0)
    release_slow = threading.Event()

    def fake_execute(run, runs_dir):
        with lock:
            going.add(run)
            log.append(("start", run, len(going)))
        if run == slow:  # the first run outlasts the next many: its core's partner keeps going
            release_slow.wait(timeout=30)
        # as `execute` keeps a curve: written aside, then moved into place whole (the pool reads
        # every result each time a run ends, this one's too while it is being written)
        part = run.result.with_name(run.result.name + ".part")
        _curve(part, [0, 60_000], [0, 100], [0.5, 0.6], [0, finals.get(run.scheme, 0) + run.seed])
        part.replace(run.result)
        with lock:
            going.discard(run)
            log.append(("end", run, len(going)))
            ended = sum(1 for event, *_ in log if event == "end")
        if ended == 19:  # all the variants but the slow one are in
            release_slow.set()
        return True

    started = runner.run_all(
        ["variants", "best"], list(runner.SEEDS), 2, None, tmp_path / "runs", execute_run=fake_execute
    )
    assert started == 25 and all(r.result.exists() for r in runner.plan(["variants", "best"], [0, 1, 2, 3, 4]))
    starts = [(run, busy) for event, run, busy in log if event == "start"]
    assert len(starts) == 25 and len({run for run, _ in starts}) == 25  # each run once
    assert max(busy for _, busy in starts) == 2
    # while the slow run held one core, the other ran the 19 further variants one after another
    slow_end = next(i for i, (event, run, _) in enumerate(log) if event == "end" and run == slow)
    assert sum(1 for event, *_ in log[:slow_end] if event == "start") == 20
    # the best part (duo-pretanh, the highest mean) started only after the slow variant ended
    best = [i for i, (event, run, _) in enumerate(log) if event == "start" and run.part == "best"]
    assert [log[i][1].scheme for i in best] == ["duo-pretanh"] * 5 and min(best) > slow_end

    # a failed run: the one beside it finishes, nothing new starts
    for path in (tmp_path / "runs").rglob("*.csv"):
        path.unlink()
    log.clear()

    def failing(run, runs_dir):
        log.append(run)
        if len(log) == 1:
            return False  # the first run fails at once
        time.sleep(0.5)  # the one beside it ends after the failure is seen
        return True

    assert runner.run_all(["variants"], [0], 2, None, tmp_path / "runs", execute_run=failing) == 2
    assert runner.run_all(["variants"], [0], 2, 1, tmp_path / "runs", execute_run=failing) == 1

    # interrupted runs go on first, then the plan's order: here the plan's third and fourth
    for run in runner.plan(["variants"], [0])[2:]:
        (tmp_path / "runs" / run.env / run.name / "checkpoint").mkdir(parents=True)
        (tmp_path / "runs" / run.env / run.name / "checkpoint" / "state.pt").write_bytes(b"")
    log.clear()
    assert runner.run_all(["variants"], [0], 1, 2, tmp_path / "runs", execute_run=failing) == 1
    assert log == [runner.plan(["variants"], [0])[2]]


def test_list_says_how_long_the_runs_left_take_from_their_kinds_and_tasks_finished_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]

    def finish(part: str, env: str, scheme: str, seed: int, machine: dict | None) -> None:
        run = runner.Run(part, env, scheme, "oracle", 100, seed)
        _curve(run.result, steps, [0, 100, 100], [0.5, 0.6, 0.6], [0, 1, 2])
        if machine is not None:
            run.result.with_suffix(".machine.json").write_text(json.dumps(machine))

    # walker: two runs with the trainer's seconds, one with only the older rate (60k / 50 = 1200 s)
    finish("walker", "walker_walk", "duo", 0, {"wall_s": 1000.0})
    finish("walker", "walker_walk", "duo", 1, {"wall_s": 1400.0})
    finish("walker", "walker_walk", "duo", 2, {"steps_per_s_since_last_start": 50.0})
    finish("walker", "walker_walk", "duo", 3, None)  # kept no record: not counted
    finish("cheetah", "cheetah_run", "duo", 0, {"wall_s": 600.0, "steps_per_s_median": 100.0})
    runs = runner.plan(["walker"], list(runner.SEEDS))  # 30 runs, 4 finished
    # 26 walker runs at the median 1200 s, two at a time: 26 * 1200 / 2 s = 4.33 h; cheetah's
    # finished run counts for nothing here since no cheetah run is asked
    assert runner.time_left(runs, 2) == (
        "26 runs to go: about 4.3 h at --jobs 2 (walker_walk 20 min a run (median of 3)); "
        "1 of them at their own kind's median"
    )
    # a slower kind (SURF's fits, say) times its own runs: entropy's four left at its 3600 s, duo's
    # one at its 1200, the other twenty at the task's median of four, 1300 s:
    # (1200 + 4 * 3600 + 20 * 1300) / 2 s = 5.78 h
    finish("walker", "walker_walk", "entropy", 0, {"wall_s": 3600.0})
    assert runner.time_left(runs, 2) == (
        "25 runs to go: about 5.8 h at --jobs 2 (walker_walk 22 min a run (median of 4)); "
        "5 of them at their own kind's median"
    )
    runs = runner.plan(["cheetah", "quadruped"], [0])  # cheetah: 5 left at 600 s; quadruped untimed
    assert runner.time_left(runs, 1) == (
        "11 runs to go: about 0.8 h at --jobs 1 (cheetah_run 10 min a run "
        "(median of 1)); 6 more on quadruped_walk, not yet timed"
    )
    for r in runner.plan(["cheetah"], [0]):
        _curve(r.result, steps, [0, 100, 100], [0.5, 0.6, 0.6], [0, 1, 2])
    assert runner.time_left(runner.plan(["cheetah"], [0]), 2) == "nothing left to run"


def test_the_summary_holds_each_cells_seeds_spent_budget_interval_and_duos_probability(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]

    def finish(scheme: str, finals: list[float], asked: int = 100, bf16: list[bool | None] | None = None) -> None:
        for seed, final in enumerate(finals):
            run = runner.Run("walker", "walker_walk", scheme, "oracle", 100, seed)
            _curve(run.result, steps, [0, asked, asked], [0.5, 0.7, 0.7], [0, 1, final], sessions=5 + seed)
            if bf16 is not None and bf16[seed] is not None:
                run.result.with_suffix(".machine.json").write_text(json.dumps({"cpu": "x", "sac_bf16": bf16[seed]}))

    finish("duo", [200, 210, 220, 230, 240], bf16=[True, True, False, None, None])
    finish("uniform", [100, 110, 120, 130, 240])  # one tie with duo's best seed
    finish("entropy", [150, 150, 150, 150, 150], asked=60)  # stopped short of its budget
    summary = {r["label"]: r for r in compare.aggregate(runner.plan(["walker"], list(runner.SEEDS)))}
    assert set(summary) == {"duo", "uniform", "entropy"}  # no cell for the runs that have not finished
    duo, uniform, entropy = summary["duo"], summary["uniform"], summary["entropy"]
    assert duo["seeds"] == 5 and duo["final_mean"] == 220 and duo["final_ci_low"] < 220 < duo["final_ci_high"]
    assert duo["budget_spent"] is True and duo["queries_asked_min"] == duo["queries_asked_max"] == 100
    assert duo["sessions_to_spend"] == 7.0 and duo["duo_p_improvement"] == ""
    assert (duo["sac_bf16_runs"], duo["sac_float32_runs"], duo["sac_numerics_unrecorded"]) == (2, 1, 2)
    assert uniform["duo_p_improvement"] == pytest.approx(20.5 / 25)  # 20 pairs above, one tie, four below
    assert entropy["budget_spent"] is False and entropy["queries_asked_max"] == 60
    assert entropy["duo_p_improvement"] == 1.0 and entropy["final_ci_low"] == entropy["final_ci_high"] == 150
    table = report.markdown(list(summary.values()))
    assert (
        "| walker | walker_walk | entropy | 5 | 150 [150, 150] | 150 [150, 150] | 60 | 0.700 | 1.00 [1.00, 1.00] |"
        in table
    )
    written = (tmp_path / "summary.csv").read_text().splitlines()
    assert len(written) == 4 and "sac_float32_runs" in written[0]


def test_across_tasks_pools_scores_as_fractions_of_sac_and_averages_duos_probability(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 30_000, 60_000]

    def finish(part: str, env: str, scheme: str, finals: list[float]) -> None:
        for seed, final in enumerate(finals):
            run = runner.Run(part, env, scheme, "oracle", 100, seed)
            _curve(run.result, steps, [0, 100, 100], [0.5, 0.6, 0.6], [0, 1, final])

    def rows() -> dict[str, dict]:
        plan = runner.plan(["walker", "cheetah", "variants", "best"], list(runner.SEEDS))
        return {r["scheme"]: r for r in compare.across_tasks(curves.groups(plan))}

    # walker's SAC mean is 100, cheetah's 200: a return of 50 on walker and of 100 on cheetah are both 0.5
    for part, env, scale in (("walker", "walker_walk", 1), ("cheetah", "cheetah_run", 2)):
        finish(part, env, "sac", [100 * scale] * 5)
        finish(part, env, "duo", [scale * x for x in (50, 50, 50, 50, 50)])
        for scheme in ("entropy", "disagreement", "uniform"):
            finish(part, env, scheme, [scale * x for x in (10, 20, 30, 40, 50)])  # one seed ties duo's
        if part == "walker":
            finish(part, env, "qpa", [60] * 5)  # above duo on walker
    assert compare.across_tasks(curves.groups(runner.plan(["walker"], [0]))) == []
    assert set(rows()["duo"]["tasks"].split(",")) == {"walker_walk"}  # cheetah lacks qpa: not counted yet
    finish("cheetah", "cheetah_run", "qpa", [40] * 5)  # below duo on cheetah (0.2 of its SAC)
    got = rows()
    assert got["duo"]["tasks"] == "walker_walk,cheetah_run" and got["duo"]["runs"] == 10
    assert got["duo"]["mean"] == got["duo"]["iqm"] == got["duo"]["mean_low"] == got["duo"]["mean_high"] == 0.5
    assert got["uniform"]["mean"] == pytest.approx(0.3) and got["uniform"]["duo_p"] == pytest.approx(0.9)
    assert got["qpa"]["mean"] == pytest.approx(0.4) and got["qpa"]["duo_p"] == 0.5  # 0 on walker, 1 on cheetah
    assert got["qpa"]["duo_p_low"] == got["qpa"]["duo_p_high"] == 0.5  # no spread within a task: none to resample
    assert (
        "| qpa | walker_walk, cheetah_run | 10 | 0.40 [0.40, 0.40] | 0.40 [0.40, 0.40] | 0.50 [0.50, 0.50] |"
        in report.across_lines(list(got.values()))
    )
    # DUO's best variant joins once chosen, over the tasks it ran on
    for scheme in runner.VARIANTS:
        finish("variants", "walker_walk", scheme, [70 if scheme == "duo-kq" else 30] * 5)
    finish("best", "cheetah_run", "duo-kq", [100] * 5)
    variant = rows()["duo-kq (DUO's best variant)"]
    assert variant["tasks"] == "walker_walk,cheetah_run" and variant["mean"] == pytest.approx(0.6)
    assert variant["duo_p"] == 0.25  # duo below it on walker_walk (0), level on cheetah_run (0.5)


FAKE_TRAINER = """#!{python}
# stands in for `python -m server train ... --out DIR`: writes what the trainer leaves in DIR
import json, sys
from pathlib import Path
args = sys.argv[1:]
out = Path(args[args.index("--out") + 1])
if "--seed" in args and args[args.index("--seed") + 1] == "1":
    sys.exit(3)  # a run that fails
import torch
(out / "checkpoint").mkdir(parents=True, exist_ok=True)
torch.save({{"labels": {{"answers": [0.0, 1.0, 1.0, 0.5, float("nan")]}}}}, out / "checkpoint" / "state.pt")
(out / "summary.json").write_text(json.dumps({{"machine": {{"cpu": "fake", "sac_bf16": False}}}}))
(out / "train.csv").write_text("step,steps_per_s,wall_s\\n1000,50,20\\n2000,50,40\\n3000,25,80\\n4000,50,100\\n")
(out / "eval.csv").write_text("step,eval_return,eval_success,queries,labels,reward_accuracy,sessions,"
                              "onpolicy_accuracy,onpolicy_rank_corr\\n0,1,nan,0,0,nan,0,nan,nan\\n"
                              "3000,9,nan,5,5,1.0,1,0.6,0.2\\n")
"""


def test_execute_keeps_a_finished_runs_curve_answers_and_machine_and_nothing_of_a_failed_one(tmp_path, monkeypatch):
    """`execute`'s bookkeeping around the trainer's subprocess (here a stand-in that writes what
    the trainer leaves in its folder; the trainer itself is tested in test_loop): a finished run's
    curve, answers and machine are kept beside each other with nothing half-written left; a
    failed one keeps nothing and says so."""
    monkeypatch.setattr(paths, "RESULTS", tmp_path / "results")
    fake = tmp_path / "python"
    fake.write_text(FAKE_TRAINER.format(python=sys.executable))
    fake.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(fake))
    run = runner.Run("walker", "walker_walk", "uniform", "oracle", 5, 0)
    assert runner.execute(run, tmp_path / "runs")
    assert curves.read_curve(run.result)[-1]["queries"] == 5
    assert json.loads(runner.answers_path(run).read_text()) == {
        "answers": 5,
        "skip": 1,
        "equal": 1,
        "first": 1,
        "second": 2,
    }
    assert json.loads(run.result.with_suffix(".machine.json").read_text()) == {
        "cpu": "fake",
        "sac_bf16": False,
        "wall_s": 100.0,
        "steps_per_s_median": 50.0,
    }
    assert sorted(p.name for p in run.result.parent.iterdir()) == [
        f"{run.name}.answers.json",
        f"{run.name}.csv",
        f"{run.name}.machine.json",
    ]
    failed = runner.Run("walker", "walker_walk", "uniform", "oracle", 5, 1)
    assert not runner.execute(failed, tmp_path / "runs")
    assert not failed.result.exists() and len(list(run.result.parent.iterdir())) == 3


def test_sign_flip_p_counts_the_sign_patterns_at_least_as_favourable():
    assert stats.sign_flip_p(np.array([1.0, 2.0, 3.0])) == 1 / 8  # only the observed signs
    assert stats.sign_flip_p(np.array([1.0, -1.0])) == 3 / 4  # means 0, 1, 0 of four are >= 0
    assert stats.sign_flip_p(np.array([5.0, 4.0, 3.0, 2.0, -1.0])) == 2 / 32  # flipping the -1 too
    # beyond 16 pairs, sampled patterns: twenty wins is far out, a symmetric set sits at the middle
    assert stats.sign_flip_p(np.ones(20)) < 1e-3
    assert 0.45 < stats.sign_flip_p(np.array([1.0, -1.0] * 10)) < 0.65


def test_paired_comparison_sets_each_seed_of_duo_beside_the_same_seed_of_a_baseline(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 5000, 60_000]

    def finish(part: str, env: str, scheme: str, finals: list[float], at_5000: list[float]) -> None:
        for seed, (final, early) in enumerate(zip(finals, at_5000)):
            run = runner.Run(part, env, scheme, "oracle", 100, seed)
            _curve(run.result, steps, [0, 0, 100], [0.5, 0.5, 0.6], [0, early, final])

    shared = [10, 20, 30, 40, 50]  # one seed's first 5000 steps are the same whatever the scheme
    finish("walker", "walker_walk", "duo", [300, 110, 200, 320, 340], shared)
    finish("walker", "walker_walk", "uniform", [200, 100, 100, 200, 180], shared)
    finish("walker", "walker_walk", "qpa", [310, 100, 150, 250, 220], [11, 21, 31, 41, 51])  # its own start
    finish("walker", "walker_walk", "sac", [1000] * 5, [0] * 5)
    finish("cheetah", "cheetah_run", "duo", [100] * 5, shared)
    finish("cheetah", "cheetah_run", "uniform", [150] * 5, shared)
    finish("cheetah", "cheetah_run", "sac", [500] * 5, [0] * 5)
    plan = runner.plan(["walker", "cheetah"], list(runner.SEEDS))
    rows = {(r["env"], r["baseline"]): r for r in compare.paired_comparison(curves.groups(plan))}
    uniform = rows[("walker_walk", "uniform")]
    assert uniform["differences"] == "100 10 100 120 160" and uniform["mean_difference"] == 98
    assert uniform["duo_wins"] == 5 and uniform["sign_flip_p"] == pytest.approx(1 / 32, abs=1e-4)
    assert (
        uniform["first_5000_steps_shared"] is True and rows[("walker_walk", "qpa")]["first_5000_steps_shared"] is False
    )
    assert rows[("walker_walk", "qpa")]["duo_wins"] == 4  # seed 0: 300 against 310
    assert uniform["ci_low"] <= 98 <= uniform["ci_high"]
    # pooled over the two tasks as fractions of SAC: walker's +0.098 a seed on average, cheetah's -0.1
    pooled = rows[("all: walker_walk, cheetah_run", "uniform")]
    assert pooled["seeds"] == 10 and pooled["mean_difference"] == pytest.approx((0.098 - 0.1) / 2, abs=1e-3)
    assert pooled["duo_wins"] == 5 and ("all: walker_walk, cheetah_run", "qpa") not in rows  # qpa: one task only
    table = report.paired_lines(list(rows.values()))
    assert "| walker_walk | uniform | 5 | yes | 100 10 100 120 160 | 98 [" in table and "| 5 of 5 | 0.031 |" in table


def test_list_names_the_step_an_unfinished_run_resumes_from(tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(paths, "RESULTS", tmp_path / "results")
    run = runner.Run("walker", "walker_walk", "duo", "oracle", 100, 2)
    assert runner.checkpoint_note(run, tmp_path / "runs") == ""  # none: it starts from the beginning
    state = tmp_path / "runs" / "walker_walk" / run.name / "checkpoint" / "state.pt"
    state.parent.mkdir(parents=True)
    torch.save({"counters": {"step": 15_000, "queries": 60}}, state)
    assert runner.checkpoint_note(run, tmp_path / "runs") == "  (resumes from step 15,000)"
    state.write_bytes(b"not a checkpoint")
    assert "does not read" in runner.checkpoint_note(run, tmp_path / "runs")


def test_the_control_part_runs_duo_again_under_names_of_its_own(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    control = runner.plan(["control"], list(runner.SEEDS))
    assert [(r.env, r.scheme, r.seed) for r in control] == [("walker_walk", "duo", s) for s in (1, 2, 3, 4)] + [
        ("cheetah_run", "duo", s) for s in range(5)
    ]
    duo = runner.Run("walker", "walker_walk", "duo", "oracle", 100, 1)
    assert control[0].command() == duo.command()  # the same run, again
    assert control[0].name == "duo-oracle-b100-s1-rerun" and control[0].result != duo.result
    _curve(duo.result, [0, 60_000], [0, 100], [0.5, 0.6], [0, 250])
    assert not control[0].result.exists()  # duo's finished run does not count as its rerun
    assert set(curves.groups([duo, *control])) == {("walker", "walker_walk", "duo")}
    _curve(control[0].result, [0, 60_000], [0, 100], [0.5, 0.6], [0, 150])
    assert ("control", "walker_walk", "duo, rerun") in curves.groups(control)


def test_the_control_table_sets_duos_rerun_beside_the_variants_of_its_seed_and_host(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    steps = [0, 5000, 60_000]

    def finish(run: runner.Run, at_5000: float, final: float) -> None:
        _curve(run.result, steps, [0, 0, 100], [0.5, 0.5, 0.6], [0, at_5000, final])

    for seed in runner.SEEDS:
        finish(runner.Run("walker", "walker_walk", "duo", "oracle", 100, seed), 98.0, 300 + seed)
    runs = runner.plan(["walker", "variants", "control"], list(runner.SEEDS))
    assert compare.control_comparison(curves.groups(runs)) == []  # no rerun yet
    finish(runner.Run("control", "walker_walk", "duo", "oracle", 100, 1, rerun=True), 160.0, 180)
    finish(runner.Run("variants", "walker_walk", "duo-kq", "oracle", 100, 1), 160.0, 190)  # the rerun's host
    finish(runner.Run("variants", "walker_walk", "duo-sign", "oracle", 100, 1), 120.0, 150)  # another host
    [row] = compare.control_comparison(curves.groups(runs))
    assert (row["seed"], row["duo"], row["duo_rerun"], row["rerun_shares_duos_start"]) == (1, 301, 180, False)
    assert row["duo-kq_shares_duos_start"] and not row["duo-sign_shares_duos_start"]
    assert (
        report.control_lines([row]).splitlines()[-1]
        == "| walker_walk | 1 | 301 | 180 | 150 (other host) | - | 190 | - |"
    )
    # a seed with no rerun: its variants are set beside duo's own run, and one whose curve is
    # duo's byte for byte says so
    finish(runner.Run("variants", "walker_walk", "duo-ev90", "oracle", 100, 4), 98.0, 250)
    pretanh = runner.Run("variants", "walker_walk", "duo-pretanh", "oracle", 100, 4)
    pretanh.result.write_bytes(runner.Run("walker", "walker_walk", "duo", "oracle", 100, 4).result.read_bytes())
    finish(runner.Run("variants", "walker_walk", "duo-kq", "oracle", 100, 4), 120.0, 200)
    one, four = compare.control_comparison(curves.groups(runs))
    assert (one["seed"], four["seed"]) == (1, 4) and math.isnan(four["duo_rerun"])
    assert (
        four["duo-pretanh_is_duos_curve"] and not four["duo-ev90_is_duos_curve"] and four["duo-ev90_shares_duos_start"]
    )
    assert (
        report.control_lines([four]).splitlines()[-1]
        == "| walker_walk | 4 | 304 | - | - | 304 (= duo) | 200 (other host) | 250 |"
    )
    # a rerun of seed 4 on a third host: duo-kq shares its start; the variants that share duo's
    # own start are still set beside duo's own run
    finish(runner.Run("control", "walker_walk", "duo", "oracle", 100, 4, rerun=True), 120.0, 220)
    _, four = compare.control_comparison(curves.groups(runs))
    assert (
        report.control_lines([four]).splitlines()[-1] == "| walker_walk | 4 | 304 | 220 | - | 304 (= duo) | 200 | 250 |"
    )
    # cheetah_run: its best variant beside duo's rerun of the seed, on the variant's host
    for seed in runner.SEEDS:
        finish(runner.Run("cheetah", "cheetah_run", "duo", "oracle", 100, seed), 8.0, 140 + seed)
    best = runner.Run("best", "cheetah_run", "duo-pretanh", "oracle", 100, 2)
    finish(best, 17.0, 90)
    finish(runner.Run("control", "cheetah_run", "duo", "oracle", 100, 2, rerun=True), 17.0, 120)
    runs = runner.plan(["walker", "variants", "control", "cheetah"], list(runner.SEEDS)) + [best]
    cheetah = [r for r in compare.control_comparison(curves.groups(runs)) if r["env"] == "cheetah_run"]
    assert [r["seed"] for r in cheetah] == [2]
    assert report.control_lines(cheetah).splitlines()[-1] == "| cheetah_run | 2 | 142 | 120 | - | 90 | - | - |"


def test_saturation_counts_the_steps_where_atanh_of_the_stored_action_misses_its_sample(tmp_path):
    from trainer.buffer import ReplayBuffer

    buffer = ReplayBuffer(capacity=8, obs_dim=1, action_dim=2, sim_state_dim=1)
    # u = 2 and 7 come back from atanh of tanh(u) (float32's clamp at 1 - 1e-6 is atanh 7.25);
    # u = 9 and -11 do not; the random warm-up step has no sample of its own (u = atanh(a))
    for u in ([2.0, 0.0], [9.0, 0.5], [0.0, -11.0], [7.0, 7.0], [0.3, 0.1]):
        u = np.array(u, np.float32)
        buffer.add([0.0], np.tanh(u), 0.0, 0.0, [0.0], False, [0.0], pre_tanh=u)
    buffer.add([0.0], np.array([1.0, -1.0], np.float32), 0.0, 0.0, [0.0], False, [0.0])
    run = tmp_path / "cheetah_run" / "duo-oracle-b100-s0" / "checkpoint"
    run.mkdir(parents=True)
    buffer.save(run / "buffer.npz")
    assert runner.saturated_steps(run / "buffer.npz") == (2, 6, pytest.approx(11.0))
    table = runner.saturation_lines(tmp_path)
    assert "| cheetah_run | duo-oracle-b100-s0 | 2 | 6 | 11.0 |" in table
    assert "no run checkpoint" in runner.saturation_lines(tmp_path / "none")


def test_holm_adjusts_a_family_step_down_and_keeps_its_order():
    assert stats.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert stats.holm([0.5]) == [0.5]
    assert stats.holm([0.2, 0.9]) == pytest.approx([0.4, 0.9])  # monotone, capped at 1
    assert stats.verdict(10.0, 0.03, 0.99) == "ahead (resolved)"
    assert stats.verdict(10.0, 0.06, 0.99) == "leans ahead"
    assert stats.verdict(-3.0, 0.9, 0.2) == "leans behind"
    assert stats.verdict(-3.0, 0.99, 0.01) == "behind (resolved)"


def test_method_runs_are_float32_and_compose_by_name():
    run = runner.Run("methods", "walker_walk", "duo+surf", "oracle", 100, 3, pinned=True)
    command = run.command()
    assert command[command.index("--scheme") + 1] == "duo" and "--surf" in command and "--no-bf16" in command
    assert run.name == "duo+surf-oracle-b100-s3-f32" and run.label == "duo+surf, float32"
    plain = runner.Run("walker", "walker_walk", "duo", "oracle", 100, 3)
    assert "--no-bf16" not in plain.command() and plain.name == "duo-oracle-b100-s3"  # old runs keep their names


def _five(env: str, scheme: str, finals: list[float], part: str = "methods", **kw) -> list:
    runs = []
    for seed, final in enumerate(finals):
        run = (
            runner.method_run(env, scheme, seed)
            if part == "methods"
            else runner.Run(part, env, scheme, "oracle", 100, seed, **kw)
        )
        _curve(run.result, [0, 5000, 60_000], [0, 0, 100], [0.5, 0.5, 0.6], [1.0, 50.0 + seed, final], sessions=14)
        runs.append(run)
    return runs


def test_the_methods_part_waits_for_duos_pace_and_adds_mrn_and_qpa_compositions_by_their_rules(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    assert runner.plan(["methods"], [0]) == []  # QPA's pace is DUO's: no duo runs, no pace
    _five("walker_walk", "duo", [100] * 5, part="walker")  # 14 sessions to spend 100: 7 a session
    planned = {r.name for r in runner.plan(["methods"], [0])}
    assert planned == {
        "duo-oracle-b100-s0-f32",
        "qpa-oracle-b100-q7-s0-f32",
        "surf-oracle-b100-s0-f32",
        "rune-oracle-b100-s0-f32",
        "mrn-oracle-b100-s0-f32",
        "duo+surf-oracle-b100-s0-f32",
        "duo+rune-oracle-b100-s0-f32",
    }
    for scheme in ("entropy", "disagreement", "uniform"):
        _five("walker_walk", scheme, [200, 210, 220, 230, 240], part="walker")
    _five("walker_walk", "mrn", [100, 100, 100, 100, 100])
    assert runner.mrn_beats_pebble("walker_walk") is False and "duo+mrn" not in runner.compositions("walker_walk")
    _five("walker_walk", "mrn", [300, 300, 300, 300, 300])
    assert runner.mrn_beats_pebble("walker_walk") is True
    assert "duo+mrn-oracle-b100-s0-f32" in {r.name for r in runner.plan(["methods"], [0])}
    assert runner.best_composition() is None  # waits for every composition's five seeds
    _five("walker_walk", "duo", [100] * 5)
    _five("walker_walk", "duo+surf", [150] * 5)
    _five("walker_walk", "duo+rune", [90] * 5)
    _five("walker_walk", "duo+mrn", [120] * 5)
    assert runner.helped_duo("walker_walk") == ["surf", "mrn"]  # rune lowered DUO's mean: QPA does not get it
    names = {r.name for r in runner.plan(["methods"], [0])}
    assert {"qpa+surf-oracle-b100-q7-s0-f32", "qpa+mrn-oracle-b100-q7-s0-f32"} <= names
    assert "qpa+rune-oracle-b100-q7-s0-f32" not in names
    assert runner.best_composition() == "duo+surf"
    headline = runner.plan(["headline"], [0])
    assert {(r.scheme, r.seed) for r in headline} == {
        (s, seed) for s in ("duo+surf", "duo", "qpa") for seed in range(5, 10)
    }
    assert all(r.part == "methods" and r.pinned for r in headline)  # they join the five-seed cells


def test_a_cell_that_a_rule_brought_in_stays_once_a_seed_of_it_has_finished(tmp_path, monkeypatch):
    # a seed run again (on other kernels, say) can move a rule's means back across its line
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    _five("walker_walk", "duo", [100] * 5, part="walker")
    for scheme in ("entropy", "disagreement", "uniform"):
        _five("walker_walk", scheme, [200] * 5, part="walker")
    _five("walker_walk", "mrn", [300] * 5)
    _five("walker_walk", "duo", [100] * 5)
    _five("walker_walk", "duo+surf", [150] * 5)
    _five("walker_walk", "duo+rune", [90] * 5)
    _five("walker_walk", "duo+mrn", [120] * 5)
    _five("walker_walk", "qpa+surf", [140])  # its seed 0 finished while duo+surf led DUO
    runner.method_run("walker_walk", "mrn", 0).result.unlink()  # MRN's seed 0 to be run again
    assert runner.mrn_beats_pebble("walker_walk") is None
    assert "duo+mrn" in runner.compositions("walker_walk")
    assert runner.best_composition() == "duo+surf"  # duo+mrn's five seeds are in: nothing to wait for
    _five("walker_walk", "mrn", [100] * 5)  # below PEBBLE's schemes now
    _five("walker_walk", "duo+surf", [90] * 5)  # and duo+surf below DUO
    assert runner.mrn_beats_pebble("walker_walk") is False and runner.helped_duo("walker_walk") == ["mrn"]
    names = {r.name for r in runner.plan(["methods"], [0, 1])}
    assert {"duo+mrn-oracle-b100-s1-f32", "qpa+surf-oracle-b100-q7-s1-f32", "qpa+mrn-oracle-b100-q7-s1-f32"} <= names
    assert "qpa+rune-oracle-b100-q7-s1-f32" not in names
    assert runner.best_composition() == "duo+mrn"
    assert runner.started("walker_walk", "qpa+rune") is False


def test_the_methods_table_sets_each_method_beside_duo_and_qpa_with_holm(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    _five("walker_walk", "duo", [100] * 5, part="walker")
    runs = (
        _five("walker_walk", "duo", [100, 110, 120, 130, 140])
        + _five("walker_walk", "qpa", [150, 160, 170, 180, 190])
        + _five("walker_walk", "surf", [200, 210, 220, 230, 240])
        + _five("walker_walk", "rune", [101, 109, 121, 129, 257.385])  # mean 143.477
    )
    rows = compare.methods_comparison(curves.groups(runs))
    by = {r["method"]: r for r in rows}
    assert set(by) == {"surf", "rune"}  # the comparators are not rows of their own
    surf = by["surf"]
    assert surf["duo_differences"] == "100 100 100 100 100" and surf["duo_wins"] == 5
    # five of five ahead: one-sided p 1/32, Holm over the two comparators: 2/32
    assert surf["duo_holm_p_ahead"] == pytest.approx(0.0625) and surf["duo_verdict"] == "leans ahead"
    assert surf["qpa_holm_p_ahead"] == pytest.approx(0.0625) and surf["decides_default"] is False
    assert by["rune"]["qpa_verdict"] == "leans behind"
    lines = report.methods_lines(rows)
    assert "leans ahead: mean +100" in lines and lines.count("\n") == len(rows) + 1
    assert "| walker_walk | rune | 5 | 143 |" in lines  # rounded once (twice, 143.5 printed 144)
    summary = compare.aggregate(runs)
    surf_row = next(r for r in summary if r["label"] == "surf, float32")
    assert surf_row["p_over_duo"] == 1.0 and surf_row["p_over_qpa"] == 1.0
    duo_row = next(r for r in summary if r["label"] == "duo, float32")
    assert duo_row["p_over_duo"] == "" and duo_row["p_over_qpa"] == 0.0


def test_the_summary_sets_the_on_policy_accuracy_beside_the_held_out_one_run_by_run(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    runs = []
    for seed in range(5):
        run = runner.method_run("walker_walk", "surf", seed)
        # before the first label neither measure counts; seed 4 scores its reward higher on the
        # held-out pool than on the on-policy one
        held = [0.2, 0.6, 0.5 + 0.02 * seed] if seed < 4 else [0.2, 0.9, 0.9]
        _curve(run.result, [0, 5000, 60_000], [0, 50, 100], [0.9, 0.7, 0.7], [1.0, 50.0, 200.0], 14, held)
        runs.append(run)
    old = runner.Run("walker", "walker_walk", "duo", "oracle", 100, 0)  # from before the columns
    _curve(old.result, [0, 5000, 60_000], [0, 50, 100], [0.5, 0.6, 0.6], [1.0, 50.0, 200.0])
    summary = {r["label"]: r for r in compare.aggregate([*runs, old])}
    surf = summary["surf, float32"]
    per_run = [((0.6 + 0.5 + 0.02 * s) / 2) for s in range(4)] + [0.9]
    assert surf["heldout_accuracy_mean"] == pytest.approx(np.mean(per_run), abs=1e-4)
    assert surf["heldout_accuracy_final"] == pytest.approx(np.mean([0.5, 0.52, 0.54, 0.56, 0.9]), abs=1e-4)
    gaps = [0.7 - h for h in per_run]
    assert surf["onpolicy_minus_heldout_accuracy"] == pytest.approx(np.mean(gaps), abs=1e-4)
    assert surf["onpolicy_above_heldout_runs"] == "4/5"
    duo = summary["duo"]
    assert duo["heldout_accuracy_final"] == "" and duo["onpolicy_above_heldout_runs"] == ""
    table = report.heldout_lines(list(summary.values())).splitlines()
    assert len(table) == 3  # the header, its rule and surf's row: the old run has no held-out columns
    assert table[2] == "| walker_walk | surf, float32 | 5 | 200 | 0.632 | 0.604 | 0.700 | +0.068 (4/5) |"


def test_the_gym_part_sets_duo_and_qpa_beside_sac_on_a_gymnasium_task_in_float32(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    runs = runner.plan(["gym"], [0, 1])
    assert {(r.env, r.scheme, r.seed) for r in runs} == {
        ("Hopper-v5", s, seed) for s in ("duo", "qpa", "sac") for seed in (0, 1)
    }
    duo = next(r for r in runs if r.scheme == "duo")
    assert (
        duo.pinned and "--no-bf16" in duo.command() and duo.command()[duo.command().index("--env") + 1] == "Hopper-v5"
    )


def test_the_gym_table_sets_duo_against_qpa_on_hopper_beside_the_same_comparison_on_dm_control(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    assert compare.gym_comparison(curves.groups(runner.plan(["gym"], list(runner.SEEDS)))) == []  # nothing in yet
    hopper = "Hopper-v5"
    # the main parts as the data has them: DUO - QPA leans ahead on walker_walk (4 of 5, p 2/32)
    # and leans behind on cheetah_run, unresolved pooled
    dm_control = (
        _five("walker_walk", "duo", [200, 210, 220, 230, 240], part="walker")
        + _five("walker_walk", "qpa", [100, 250, 120, 130, 140], part="walker")
        + _five("walker_walk", "sac", [500] * 5, part="walker")
        + _five("cheetah_run", "duo", [100, 100, 100, 100, 300], part="cheetah")
        + _five("cheetah_run", "qpa", [150] * 5, part="cheetah")
        + _five("cheetah_run", "sac", [400] * 5, part="cheetah")
    )
    # one seed of each on Hopper and no SAC yet: no nan in the table, and no answer before every seed
    first = _five(hopper, "duo", [400], part="gym", pinned=True) + _five(hopper, "qpa", [300], part="gym", pinned=True)
    (row,) = compare.gym_comparison(curves.groups(dm_control + first))
    assert row["carries_over"] == "" and row["sac_seeds"] == 0  # no answer before every seed
    assert row["duo_minus_qpa_differences"] == "100" and row["duo_minus_qpa_verdict"] == "leans ahead"  # p 1/2
    lines = report.gym_lines([row])
    assert "nan" not in lines and "- (every seed first)" in lines and "| 400 [-, -] (1), - |" in lines
    runs = (
        dm_control
        + _five(hopper, "duo", [400, 500, 600, 700, 800], part="gym", pinned=True)
        + _five(hopper, "qpa", [300, 400, 500, 600, 700], part="gym", pinned=True)
        + _five(hopper, "sac", [1000] * 5, part="gym", pinned=True)
    )
    (row,) = compare.gym_comparison(curves.groups(runs))
    assert (row["duo_mean"], row["qpa_mean"], row["sac_mean"]) == (600, 500, 1000)
    assert (row["duo_of_sac"], row["qpa_of_sac"]) == (0.6, 0.5)
    assert row["duo_minus_qpa_differences"] == "100 100 100 100 100" and row["duo_minus_qpa_wins"] == 5
    assert row["duo_minus_qpa_p_ahead"] == pytest.approx(1 / 32, abs=1e-4)
    assert row["duo_minus_qpa_verdict"] == "ahead (resolved)"  # one comparison: no correction
    assert row["duo_p"] == 0.68 and row["duo_heldout_accuracy"] == ""  # 17 of 25 pairs, ties half; no held-out column
    assert row["dm_control"].startswith(
        "walker_walk: leans ahead (+72, 4 of 5); cheetah_run: leans behind (-10, 1 of 5); pooled: leans ahead"
    )
    assert row["dm_control_verdict"] == "leans ahead"
    # dm_control's answer is "the data does not decide"; a resolved lead on Hopper is not that answer
    assert row["carries_over"] is False and "| no |" in report.gym_lines([row])
    assert (tmp_path / "gym.csv").read_text().splitlines()[0].startswith("env,sac_seeds,sac_mean")
    # unresolved on Hopper too, whichever way it leans: the answer carries over
    mixed = _five(hopper, "qpa", [300, 550, 470, 720, 790], part="gym", pinned=True)  # DUO +100 -50 +130 -20 +10
    (row,) = compare.gym_comparison(curves.groups([r for r in runs if r.env != hopper or r.scheme != "qpa"] + mixed))
    assert row["duo_minus_qpa_verdict"] == "leans ahead" and row["carries_over"] is True
    assert "| yes |" in report.gym_lines([row])
    # Hopper-v5's name has a hyphen as Meta-World's do, but it is scored by its return
    hopper_duo = next(r for r in compare.aggregate(runs) if r["env"] == hopper and r["scheme"] == "duo")
    assert hopper_duo["metric"] == "return" and hopper_duo["final_mean"] == 600
    assert curves.scored_by_success("drawer-open") and not curves.scored_by_success("Hopper-v5")


def test_the_gym_table_reads_duo_against_qpa_again_on_the_last_three_evaluations(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS", tmp_path)
    hopper, steps, flat = "Hopper-v5", [0, 5000, 50_000, 55_000, 60_000], [0, 0, 100, 100, 100]
    runs = []
    for seed in range(5):
        # duo's last evaluation is a lucky swing above qpa's; over the last three qpa is 100 ahead
        for scheme, late in (("duo", [300, 300, 700]), ("qpa", [600, 600, 400])):
            run = runner.Run("gym", hopper, scheme, "oracle", 100, seed, pinned=True)
            _curve(run.result, steps, flat, [0.5] * 5, [1.0, 50.0 + seed, *late], sessions=14)
            runs.append(run)
    (row,) = compare.gym_comparison(curves.groups(runs))
    assert (
        row["duo_minus_qpa_differences"] == "300 300 300 300 300" and row["duo_minus_qpa_verdict"] == "ahead (resolved)"
    )
    assert (row["duo_late_mean"], row["qpa_late_mean"]) == (433.3, 533.3) and math.isnan(row["sac_late_mean"])
    assert row["late_duo_minus_qpa_differences"] == "-100 -100 -100 -100 -100"
    assert row["late_duo_minus_qpa_verdict"] == "behind (resolved)" and row["late_duo_minus_qpa_wins"] == 0
    line = report.gym_lines([row]).splitlines()[-1]
    assert "| 433, 533, -; -100 -100 -100 -100 -100, behind (resolved) |" in line and "nan" not in line


def test_a_pinned_run_gets_torchs_avx2_kernels_on_every_host():
    pinned, native = (
        runner.method_run("walker_walk", "duo", 0),
        runner.Run("walker", "walker_walk", "duo", "oracle", 100, 0),
    )
    assert pinned.pinned and pinned.environment() == {"ATEN_CPU_CAPABILITY": "avx2"}
    assert native.environment() == {}  # the main parts' runs keep the host's kernels, as they ran
    # what the trainer's process is given takes: torch dispatches to AVX2 kernels, not AVX-512's,
    # even where the CPU has AVX-512 (a CPU without AVX2 falls back to the default kernels)
    probe = "import torch; print(torch.backends.cpu.get_cpu_capability())"
    got = subprocess.run(
        [sys.executable, "-c", probe], env=os.environ | pinned.environment(), capture_output=True, text=True, check=True
    )
    assert got.stdout.strip() in ("AVX2", "DEFAULT")
