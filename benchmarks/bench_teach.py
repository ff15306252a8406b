"""`make bench-teach`: the DUO paper's user study (its section 5.6) with a stand-in for the person.

A person wants a behaviour that no reward function of the task describes, and teaches it with 150
answers; DUO's agent learnt it where PEBBLE's hardly stood up. Here the person is a scripted teacher
that judges by a hidden objective (trainer/objectives.py): the trainer learns it only through the
teacher's labels, and the objective scores the policy at the end.

Parts, in this order (resumable like bench-queries: a finished run's curve is kept under
benchmarks/results/teach/runs/ and never run again; an interrupted run resumes from --runs-dir):

  ceiling   SAC trained on each objective itself for the fair profile's 60k steps, seed 0: which
            behaviours can be learnt here at all. The paper's (quadruped-raise-leg) comes first;
            quadruped_walk did not learn at this profile even on its own reward (bench-queries),
            so the study is taught on the first objective whose ceiling run succeeds in at least
            one of its 10 final episodes (`chosen_objective`), and the page says which and why
  teach     on the chosen objective: duo and entropy (PEBBLE's default) with 150 queries at 20 a
            session every 2000 steps (the fair profile's spacing), and SAC on the objective (the
            ceiling's row), five seeds each, SAC's numerics pinned to float32

Every finished run is evaluated at its end on 10 deterministic episodes by the objective's success
rule (as the paper's 10 evaluations), and a video of its final policy's first episode is kept next
to the results (benchmarks/results/teach/videos/). The table (summary.csv, and the docs page with
`--readme`): per scheme, the success rate over the 10 final episodes, mean over seeds with a 95%
bootstrap interval, the objective's return, and P(DUO > PEBBLE).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from queries import report, runner, stats  # noqa: E402  (this folder is on the path when run as a script)

RESULTS = ROOT / "benchmarks" / "results" / "teach"
PAGE = ROOT / "docs" / "benchmarks" / "teach.md"
PAGE_START = "<!-- bench-teach table: written by `benchmarks/bench_teach.py --readme` -->"
PAGE_END = "<!-- end of bench-teach table -->"
OBJECTIVES = {
    "quadruped-raise-leg": "quadruped_walk",
    "walker-backward": "walker_walk",
    "cheetah-backward": "cheetah_run",
}  # the paper's first, then behaviours of tasks that learn here
BUDGET, PER_SESSION, SESSION_EVERY, STEPS = 150, 20, 2000, 60_000
SCHEMES = ("duo", "entropy", "sac")
SEEDS = (0, 1, 2, 3, 4)
FINAL_EPISODES = 10
VIDEO_SIZE, VIDEO_STEPS = 128, 250


@dataclass(frozen=True)
class TeachRun:
    part: str
    objective: str
    scheme: str
    seed: int
    teacher: str = "oracle"
    budget: int = BUDGET

    @property
    def env(self) -> str:
        return OBJECTIVES[self.objective]

    @property
    def name(self) -> str:
        return f"{self.objective}-{self.scheme}-s{self.seed}"

    @property
    def result(self) -> Path:
        return RESULTS / "runs" / f"{self.name}.csv"

    @property
    def final(self) -> Path:
        return self.result.with_suffix(".final.json")

    def command(self) -> list[str]:
        cmd = [
            "--preset",
            "cpu",
            "--env",
            self.env,
            "--objective",
            self.objective,
            "--scheme",
            self.scheme,
            "--seed",
            str(self.seed),
            "--threads",
            "1",
            "--no-progress",
            "--steps",
            str(STEPS),
            "--no-bf16",
        ]
        if self.scheme != "sac":
            cmd += [
                "--teacher",
                self.teacher,
                "--budget",
                str(self.budget),
                "--queries-per-session",
                str(PER_SESSION),
                "--session-every-steps",
                str(SESSION_EVERY),
            ]
        return cmd


def final_evaluation(run_dir: Path, episodes: int = FINAL_EPISODES) -> dict:
    """The run's final policy on `episodes` deterministic episodes of its objective (seeds of their
    own, unseen in training and evaluation): the success rate by the objective's rule, and the
    objective's mean return."""
    from trainer.result import load_run

    run = load_run(run_dir)
    successes, returns = [], []
    for episode in range(episodes):
        env = run.make_env(seed=900_000 + episode)
        obs, done, total, success = env.reset(), False, 0.0, 0.0
        while not done:
            result = env.step(run.act(obs))
            total, success = total + result.reward, max(success, result.success)
            obs, done = result.obs, result.terminated or result.truncated
        successes.append(success)
        returns.append(total)
    return {
        "episodes": episodes,
        "success_rate": float(np.mean(successes)),
        "objective_return": float(np.mean(returns)),
        "step": run.step,
        "queries": run.queries,
    }


def keep_final(run: TeachRun, run_dir: Path) -> None:
    """The final evaluation beside the run's curve, and a video of its policy's first episode."""
    from trainer.result import load_run, render_policy

    run.final.write_text(json.dumps(final_evaluation(run_dir)) + "\n")
    video = RESULTS / "videos" / f"{run.name}.mp4"
    video.parent.mkdir(parents=True, exist_ok=True)
    render_policy(load_run(run_dir), video, episodes=1, seed=900_000, max_steps=VIDEO_STEPS, size=VIDEO_SIZE)


def chosen_objective() -> str | None:
    """The first objective (the paper's first) whose ceiling run succeeded in any final episode;
    None until the ceiling runs are in, or where none succeeded."""
    ceiling = [TeachRun("ceiling", objective, "sac", 0) for objective in OBJECTIVES]
    if not all(r.final.exists() for r in ceiling):
        return None
    return next((r.objective for r in ceiling if json.loads(r.final.read_text())["success_rate"] > 0), None)


def plan(parts: list[str]) -> list[TeachRun]:
    runs: list[TeachRun] = []
    for part in parts:
        if part == "ceiling":
            runs += [TeachRun("ceiling", objective, "sac", 0) for objective in OBJECTIVES]
        elif part == "teach":
            objective = chosen_objective()
            if objective is not None:  # waits for the ceiling
                # seed 0 of SAC is the ceiling's own run
                runs += [
                    TeachRun("ceiling" if s == "sac" and seed == 0 else "teach", objective, s, seed)
                    for seed in SEEDS
                    for s in SCHEMES
                ]
        else:
            raise SystemExit(f"unknown part {part!r}; choose from ceiling, teach")
    return list(dict.fromkeys(runs))


def execute(run: TeachRun, runs_dir: Path) -> bool:
    out = runs_dir / run.env / run.name
    if not runner.execute(run, runs_dir, tag="bench-teach"):
        return False
    keep_final(run, out)
    return True


def run_all(parts: list[str], jobs: int, runs_dir: Path) -> None:
    """`jobs` runs at a time until the plan is done, reading it again as runs end (the teach part
    waits for the ceiling's). A failed run stops the rest."""
    while True:
        todo = [r for r in plan(parts) if not r.final.exists()]
        if not todo:
            return
        batch = todo[:jobs]
        with ThreadPoolExecutor(jobs) as pool:
            if not all(pool.map(lambda r: execute(r, runs_dir), batch)):
                raise SystemExit("a run failed; see its log.txt")


# an evaluation (the curve's, every 5000 steps) shows the behaviour learnt: half its episodes succeed
LEARNT_SUCCESS = 0.5


def learnt_by(curve: Path) -> int | None:
    """The env step from which the run stays learnt: the first evaluation from which every later
    one has a success rate of at least LEARNT_SUCCESS; None where the last one has not. Where every
    scheme's final success is 1.0, this is what still tells them apart: how soon it was taught."""
    with open(curve, newline="") as handle:
        points = sorted((int(r["step"]), float(r["eval_success"])) for r in csv.DictReader(handle))
    since = None
    for step, success in points:
        if success >= LEARNT_SUCCESS:
            since = step if since is None else since
        else:
            since = None
    return since


def summary(runs: list[TeachRun]) -> list[dict]:
    """Per part, objective and scheme: the final success rate (mean over seeds, 95% bootstrap
    interval), the objective's return, and P(DUO > entropy) on the success rate."""
    cells: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        if run.final.exists():
            part = "teach" if run.scheme != "sac" or run.seed else "ceiling"
            learnt = learnt_by(run.result) if run.result.exists() else None
            cells.setdefault((run.objective, run.scheme), []).append(
                {"part": part, **json.loads(run.final.read_text()), "learnt_by": learnt}
            )
    rows = []
    for (objective, scheme), finals in cells.items():
        success = np.array([f["success_rate"] for f in finals])
        returns = np.array([f["objective_return"] for f in finals])
        mean, low, high = stats.interval(success, "mean")
        r_mean, r_low, r_high = stats.interval(returns, "mean")
        row = {
            "objective": objective,
            "env": OBJECTIVES[objective],
            "scheme": scheme,
            "seeds": len(finals),
            "queries": min(f["queries"] for f in finals),
            "success_rate": round(mean, 3),
            "success_low": round(low, 3),
            "success_high": round(high, 3),
            "objective_return": round(r_mean, 1),
            "return_low": round(r_low, 1),
            "return_high": round(r_high, 1),
            "p_duo_over_pebble": "",
            # per seed, the env step from which it stayed learnt ("-": not by the end)
            "learnt_by": " ".join("-" if f["learnt_by"] is None else f"{f['learnt_by'] // 1000}k" for f in finals),
        }
        rows.append(row)
    by = {(r["objective"], r["scheme"]): r for r in rows}
    for (objective, scheme), row in by.items():
        if scheme == "duo" and (objective, "entropy") in by:
            duo = np.array([f["success_rate"] for f in cells[(objective, "duo")]])
            pebble = np.array([f["success_rate"] for f in cells[(objective, "entropy")]])
            p, low, high = stats.probability_of_improvement(duo, pebble)
            row["p_duo_over_pebble"] = "-" if math.isnan(p) else f"{p:.2f} [{low:.2f}, {high:.2f}]"
    RESULTS.mkdir(parents=True, exist_ok=True)
    with open(RESULTS / "summary.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else ["objective"])
        writer.writeheader()
        writer.writerows(rows)
    return rows


def lines(rows: list[dict]) -> str:
    out = [
        "| objective | task | scheme | seeds | queries | success rate over 10 final episodes [95% CI] | "
        "objective's return [95% CI] | P(DUO > PEBBLE) | learnt for good from, per seed |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        scheme = "SAC on the objective (ceiling)" if r["scheme"] == "sac" else r["scheme"]
        ci = lambda v, lo, hi, d: f"{v:.{d}f}" + ("" if math.isnan(lo) else f" [{lo:.{d}f}, {hi:.{d}f}]")  # noqa: E731
        out.append(
            f"| {r['objective']} | {r['env']} | {scheme} | {r['seeds']} | {r['queries']} | "
            f"{ci(r['success_rate'], r['success_low'], r['success_high'], 2)} | "
            f"{ci(r['objective_return'], r['return_low'], r['return_high'], 0)} | {r['p_duo_over_pebble'] or '-'} | "
            f"{r['learnt_by'] or '-'} |"
        )
    if not rows:
        out.append("| no run has finished yet | | | | | | | | |")
    return "\n".join(out)


def write_page(table: str) -> None:
    """The table between the docs page's two marker lines."""
    report.write_readme(table, PAGE_START, PAGE_END, PAGE)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default="ceiling,teach")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "bench-teach")
    parser.add_argument("--aggregate-only", action="store_true")
    parser.add_argument("--list", action="store_true", help="print the plan with what is finished, and stop")
    parser.add_argument("--readme", action="store_true", help="also write the table into docs/benchmarks/teach.md")
    args = parser.parse_args()
    parts = args.parts.split(",")
    if args.list:
        for run in plan(parts):
            print(f"{'done' if run.final.exists() else 'todo'}  {run.part:<8} {run.env:<15} {run.name}")
        if "teach" in parts and chosen_objective() is None:
            print("teach: waits for the ceiling's runs (or none of them succeeded)")
        return
    if not args.aggregate_only:
        run_all(parts, args.jobs, args.runs_dir)
    table = lines(summary(plan(["ceiling", "teach"])))
    print(table)
    if args.readme:
        write_page(table)


if __name__ == "__main__":
    main()
