"""bench-teach (issue 40): the plan waits for the ceiling, a run's final evaluation scores the
objective by its success rule, and the table reports each scheme with its interval."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_teach  # noqa: E402


def _final(run, success_rate: float, objective_return: float = 100.0, queries: int = 150) -> None:
    run.final.parent.mkdir(parents=True, exist_ok=True)
    run.final.write_text(
        json.dumps(
            {
                "episodes": 10,
                "success_rate": success_rate,
                "objective_return": objective_return,
                "step": 60_000,
                "queries": queries,
            }
        )
    )


def test_the_study_is_taught_on_the_first_objective_whose_ceiling_succeeds(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_teach, "RESULTS", tmp_path)
    assert [r.objective for r in bench_teach.plan(["ceiling"])] == list(bench_teach.OBJECTIVES)
    assert bench_teach.plan(["teach"]) == []  # waits for the ceiling's runs
    ceiling = {r.objective: r for r in bench_teach.plan(["ceiling"])}
    _final(ceiling["quadruped-raise-leg"], 0.0)  # the paper's behaviour not learnt, even on itself
    _final(ceiling["walker-backward"], 0.0)
    assert bench_teach.chosen_objective() is None  # cheetah's not in yet
    _final(ceiling["cheetah-backward"], 0.3)
    assert bench_teach.chosen_objective() == "cheetah-backward"
    _final(ceiling["walker-backward"], 0.6)
    assert bench_teach.chosen_objective() == "walker-backward"  # the first in the order that succeeds
    teach = bench_teach.plan(["teach"])
    assert {(r.scheme, r.seed) for r in teach} == {(s, seed) for s in ("duo", "entropy", "sac") for seed in range(5)}
    assert all(r.objective == "walker-backward" for r in teach)
    assert ceiling["walker-backward"] in teach  # SAC's seed 0 is the ceiling's own run
    command = next(r for r in teach if r.scheme == "duo").command()
    assert command[command.index("--objective") + 1] == "walker-backward" and "--no-bf16" in command
    assert command[command.index("--budget") + 1] == "150"


def test_the_table_has_each_scheme_with_its_interval_and_duos_probability(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_teach, "RESULTS", tmp_path)
    for seed, (duo, pebble) in enumerate([(1.0, 0.0), (0.9, 0.1), (1.0, 0.0), (0.8, 0.2), (1.0, 0.0)]):
        _final(bench_teach.TeachRun("teach", "walker-backward", "duo", seed), duo)
        _final(bench_teach.TeachRun("teach", "walker-backward", "entropy", seed), pebble)
    _final(bench_teach.TeachRun("ceiling", "walker-backward", "sac", 0), 1.0, queries=0)
    rows = bench_teach.summary(
        bench_teach.plan(["ceiling", "teach"])
        + [bench_teach.TeachRun("teach", "walker-backward", s, seed) for s in ("duo", "entropy") for seed in range(5)]
    )
    by = {r["scheme"]: r for r in rows if r["objective"] == "walker-backward"}
    assert by["duo"]["seeds"] == 5 and by["duo"]["success_rate"] == pytest.approx(0.94)
    assert by["duo"]["success_low"] <= 0.94 <= by["duo"]["success_high"]
    assert by["duo"]["p_duo_over_pebble"].startswith("1.00")
    assert by["sac"]["seeds"] == 1
    table = bench_teach.lines(rows)
    assert "SAC on the objective (ceiling)" in table and (tmp_path / "summary.csv").exists()


def test_learnt_by_is_the_first_evaluation_from_which_every_later_one_succeeds(tmp_path):
    curve = tmp_path / "run.csv"

    def write(successes):
        rows = ["step,eval_return,eval_success"] + [f"{5000 * i},1.0,{x}" for i, x in enumerate(successes)]
        curve.write_text("\n".join(rows) + "\n")
        return bench_teach.learnt_by(curve)

    assert write([0.0, 0.2, 1.0, 1.0, 1.0]) == 10_000
    assert write([0.0, 1.0, 0.0, 0.6, 1.0]) == 15_000  # learnt at 5k, lost at 10k: counted from 15k
    assert write([0.0, 1.0, 1.0, 0.4]) is None  # not learnt at the end
    assert write([0.5, 0.5]) == 0


def test_a_runs_final_evaluation_scores_its_policy_on_ten_episodes_of_the_objective(tmp_path):
    from trainer.config import preset
    from trainer.loop import train

    config = replace(preset("tiny", "cheetah_run", "sac"), objective="cheetah-backward", steps=600)
    train(config, tmp_path, progress=False)
    final = bench_teach.final_evaluation(tmp_path, episodes=2)
    assert final["episodes"] == 2 and final["success_rate"] in (0.0, 0.5, 1.0)
    assert 0.0 <= final["objective_return"] <= 1000.0 and final["step"] == 600
