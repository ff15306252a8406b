"""`make bench-queries`: query efficiency of DUO against the other schemes (issue 4).

Parts, run in this order (each a list of `rlhf train --preset cpu` runs, one per seed):

  walker        duo, entropy, disagreement, uniform and sac (true reward) on walker_walk, budget B
  entropy-2b    entropy with budget 2B (and twice the queries per session) on walker_walk:
                does DUO with B reach what entropy reaches with 2B?
  cheetah       the same five on cheetah_run, budget B
  teachers      duo and entropy with each irrational B-Pref teacher on walker_walk
  ablations     duo-no-o, duo-no-u, duo-no-d on walker_walk
  duo-batch     duo with twice the queries per session (40) at the same budget B on walker_walk:
                the elbow asks fewer than a session's batch, so at 20 DUO does not spend B by
                60k steps; the paper's sensitivity study (its figure 4c-d) varies this batch size

Hours of CPU: resumable, in parts, across sessions. A finished run's evaluation curve is kept
in the repository (benchmarks/results/queries/runs/<env>/<run>.csv) and never run again; an
interrupted run continues from its checkpoint under --runs-dir. `--max-runs` stops after that
many new runs, so that a session can do a slice. Every call aggregates whatever is finished:
summary.csv, one PNG per part, and the Markdown table for the README.

Runs go `--jobs` at a time with one torch thread each (seeds at two threads slow each other
5-7x). The final return is the last evaluation (5 deterministic episodes at 60k steps); the mean
return over the run averages every evaluation (every 5k steps, 13 points): an area under the
learning curve, less noisy than the last point alone.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "queries"
BUDGET = 400  # the cpu preset's
QUERIES_PER_SESSION = 20
TOTAL_STEPS = 60_000  # the cpu preset's
PROGRESS_EVERY_S = 300  # a line per running run this often
MAIN_SCHEMES = ("duo", "entropy", "disagreement", "uniform", "sac")
IRRATIONAL = ("noisy", "mistake", "skip", "myopic", "equal")
ABLATIONS = ("duo-no-o", "duo-no-u", "duo-no-d")
PARTS = ("walker", "entropy-2b", "cheetah", "teachers", "ablations", "duo-batch")


@dataclass(frozen=True)
class Run:
    part: str
    env: str
    scheme: str
    teacher: str
    budget: int
    seed: int
    per_session: int = 0  # queries per session; 0: QUERIES_PER_SESSION scaled with the budget

    @property
    def queries_per_session(self) -> int:
        return self.per_session or QUERIES_PER_SESSION * self.budget // BUDGET

    @property
    def name(self) -> str:
        if self.scheme == "sac":
            return f"sac-s{self.seed}"
        batch = f"-q{self.per_session}" if self.per_session else ""
        return f"{self.scheme}-{self.teacher}-b{self.budget}{batch}-s{self.seed}"

    @property
    def label(self) -> str:
        if self.scheme == "sac":
            return "SAC, true reward"
        teacher = "" if self.teacher == "oracle" else f", {self.teacher}"
        budget = "" if self.budget == BUDGET else f", budget {self.budget}"
        batch = f", {self.per_session} per session" if self.per_session else ""
        return f"{self.scheme}{teacher}{budget}{batch}"

    @property
    def result(self) -> Path:
        return RESULTS / "runs" / self.env / f"{self.name}.csv"

    def command(self) -> list[str]:
        cmd = ["--preset", "cpu", "--env", self.env, "--scheme", self.scheme, "--seed", str(self.seed),
               "--threads", "1", "--no-progress"]
        if self.scheme != "sac":
            cmd += ["--teacher", self.teacher, "--budget", str(self.budget),
                    "--queries-per-session", str(self.queries_per_session)]
        return cmd


def plan(parts: list[str], seeds: list[int]) -> list[Run]:
    runs: list[Run] = []
    for part in parts:
        for seed in seeds:
            if part in ("walker", "cheetah"):
                env = "walker_walk" if part == "walker" else "cheetah_run"
                runs += [Run(part, env, s, "oracle", BUDGET, seed) for s in MAIN_SCHEMES]
            elif part == "entropy-2b":
                runs.append(Run(part, "walker_walk", "entropy", "oracle", 2 * BUDGET, seed))
            elif part == "teachers":
                runs += [Run(part, "walker_walk", s, t, BUDGET, seed) for t in IRRATIONAL for s in ("duo", "entropy")]
            elif part == "ablations":
                runs += [Run(part, "walker_walk", s, "oracle", BUDGET, seed) for s in ABLATIONS]
            elif part == "duo-batch":
                runs.append(Run(part, "walker_walk", "duo", "oracle", BUDGET, seed, per_session=2 * QUERIES_PER_SESSION))
            else:
                raise SystemExit(f"unknown part {part!r}; choose from {', '.join(PARTS)}")
    return runs


def execute(run: Run, runs_dir: Path) -> bool:
    """Train one run (resuming its checkpoint); on success keep its curve under RESULTS."""
    out = runs_dir / run.env / run.name
    cmd = [sys.executable, "-m", "server", "train", *run.command(), "--out", str(out)]
    resumed = (out / "checkpoint" / "state.pt").exists()
    if resumed:
        cmd.append("--resume")
    out.mkdir(parents=True, exist_ok=True)
    print(f"[bench-queries] start {run.env} {run.name}{' (resume)' if resumed else ''}", flush=True)
    started = time.monotonic()
    with open(out / "log.txt", "a") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        while True:
            try:
                code = proc.wait(timeout=PROGRESS_EVERY_S)
                break
            except subprocess.TimeoutExpired:
                print(f"[bench-queries] {run.env} {run.name}: {progress(out / 'train.csv')}", flush=True)
    minutes = (time.monotonic() - started) / 60
    if code != 0 or not (out / "summary.json").exists():
        print(f"[bench-queries] FAILED ({code}) {run.env} {run.name} after {minutes:.1f} min; see {out / 'log.txt'}",
              flush=True)
        return False
    run.result.parent.mkdir(parents=True, exist_ok=True)
    if run.scheme != "sac":
        record_answers(out, run)
    shutil.copyfile(out / "eval.csv", run.result)
    print(f"[bench-queries] done {run.env} {run.name} in {minutes:.1f} min", flush=True)
    return True


def answers_path(run: Run) -> Path:
    return run.result.with_suffix(".answers.json")


def record_answers(out: Path, run: Run) -> None:
    """How the teacher answered over the run (from the final checkpoint): an irrational teacher's
    skips and equal answers, which its curve alone does not show."""
    import torch

    try:
        state = torch.load(out / "checkpoint" / "state.pt", map_location="cpu", weights_only=False)
        answers = np.asarray(state["labels"]["answers"], dtype=np.float64)
    except (OSError, KeyError, RuntimeError) as error:  # the curve is kept all the same
        print(f"[bench-queries] {run.env} {run.name}: answers not recorded ({error})", flush=True)
        return
    counts = {"answers": int(answers.size), "skip": int(np.isnan(answers).sum()), "equal": int((answers == 0.5).sum()),
              "first": int((answers == 0.0).sum()), "second": int((answers == 1.0).sum())}
    answers_path(run).write_text(json.dumps(counts) + "\n")


def progress(train_csv: Path) -> str:
    """Where a running run stands, from the last row of its train.csv."""
    try:
        with open(train_csv) as handle:
            rows = list(csv.DictReader(handle))
    except FileNotFoundError:
        rows = []
    if not rows:
        return "starting"
    last = rows[-1]
    return f"step {int(last['step']):,} of {TOTAL_STEPS:,}, {float(last['steps_per_s']):.0f} steps/s, {last['queries']} queries"


def read_curve(path: Path) -> list[dict]:
    with open(path) as handle:
        return [{"step": int(r["step"]), "eval_return": float(r["eval_return"]), "queries": int(r["queries"])}
                for r in csv.DictReader(handle)]


def groups(runs: list[Run]) -> dict[tuple[str, str, str], list[Run]]:
    """Finished runs grouped by (part, env, label), in plan order."""
    grouped: dict[tuple[str, str, str], list[Run]] = {}
    for run in runs:
        if run.result.exists():
            grouped.setdefault((run.part, run.env, run.label), []).append(run)
    return grouped


def aggregate(runs: list[Run]) -> list[dict]:
    RESULTS.mkdir(parents=True, exist_ok=True)
    summary = []
    for (part, env, label), members in groups(runs).items():
        curves = [read_curve(r.result) for r in members]
        finals = [c[-1]["eval_return"] for c in curves]
        answers = [json.loads(answers_path(r).read_text()) for r in members if answers_path(r).exists()]
        overall = [np.mean([p["eval_return"] for p in c]) for c in curves]  # the area under the curve, per step
        summary.append({
            "part": part, "env": env, "label": label, "scheme": members[0].scheme, "teacher": members[0].teacher,
            "budget": 0 if members[0].scheme == "sac" else members[0].budget, "seeds": len(members),
            "final_step": curves[0][-1]["step"], "final_mean": round(float(np.mean(finals)), 1),
            "final_std": round(float(np.std(finals)), 1),
            "curve_mean": round(float(np.mean(overall)), 1), "curve_std": round(float(np.std(overall)), 1),
            "queries_asked": round(float(np.mean([c[-1]["queries"] for c in curves])), 1),
            # means over the seeds whose answers are recorded; blank where none is (their
            # checkpoints were gone when this was added)
            "answers_recorded": len(answers),
            "skipped": round(float(np.mean([a["skip"] for a in answers])), 1) if answers else "",
            "equal": round(float(np.mean([a["equal"] for a in answers])), 1) if answers else "",
        })
    with open(RESULTS / "summary.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(summary[0]) if summary else ["part"])
        writer.writeheader()
        writer.writerows(summary)
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=2))
    plot(runs)
    return summary


def plot(runs: list[Run]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grouped = groups(runs)
    figures: dict[tuple[str, str], list[tuple[str, list[Run]]]] = {}
    for (part, env, label), members in grouped.items():
        figure = "walker" if part == "entropy-2b" else part  # the 2B curve belongs beside the main ones
        figures.setdefault((figure, env), []).append((label, members))
    for (figure, env), series in figures.items():
        if figure == "teachers":  # beside the oracle's runs of the walker part
            oracle = [(label, m) for (p, e, label), m in grouped.items() if p == "walker" and label in ("duo", "entropy")]
            plot_teachers(plt, oracle + series)
            continue
        if figure in ("ablations", "duo-batch"):
            series += [(label, m) for (p, e, label), m in grouped.items() if p == "walker" and label in ("duo", "entropy")]
        fig, (ax, by_queries) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
        for label, members in series:
            curves = [read_curve(r.result) for r in members]
            steps = [p["step"] for p in curves[0]]
            returns = np.array([[p["eval_return"] for p in c][: len(steps)] for c in curves])
            queries = np.array([[p["queries"] for p in c][: len(steps)] for c in curves]).mean(0)
            mean, std = returns.mean(0), returns.std(0)
            seeds = f"{len(members)} seed{'s' if len(members) > 1 else ''}"
            line, = ax.plot(steps, mean, label=f"{label} ({seeds})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.15)
            if members[0].scheme != "sac":  # SAC asks nothing
                by_queries.plot(queries, mean, color=line.get_color(), marker=".")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("true episode return (deterministic evaluation)")
        ax.set_title(f"{env}: {figure}, cpu profile, budget {BUDGET}")
        by_queries.set_xlabel("queries asked so far")
        by_queries.set_title("the same runs against queries asked")
        for a in (ax, by_queries):
            a.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(RESULTS / f"{figure}-{env}.png", dpi=120)
        plt.close(fig)


def plot_teachers(plt, series: list[tuple[str, list[Run]]]) -> None:
    """Final return of duo and entropy for each teacher (the oracle first), with the seeds and
    the queries asked written on each bar."""
    finals = {}
    for _, members in series:
        curves = [read_curve(r.result) for r in members]
        values = [c[-1]["eval_return"] for c in curves]
        queries = np.mean([c[-1]["queries"] for c in curves])
        finals[(members[0].teacher, members[0].scheme)] = (np.mean(values), np.std(values), len(values), queries)
    teachers = [t for t in ("oracle", *IRRATIONAL) if any((t, s) in finals for s in ("duo", "entropy"))]
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    for offset, scheme in ((-0.2, "duo"), (0.2, "entropy")):
        xs = [i + offset for i, t in enumerate(teachers) if (t, scheme) in finals]
        values = [finals[(t, scheme)] for t in teachers if (t, scheme) in finals]
        ax.bar(xs, [v[0] for v in values], 0.4, yerr=[v[1] for v in values], label=scheme, capsize=3)
        for x, (mean, std, seeds, queries) in zip(xs, values):
            ax.annotate(f"n={seeds}\n{queries:.0f} q", (x, mean + std), textcoords="offset points", xytext=(0, 3),
                        ha="center", fontsize=7)
    ax.set_xticks(range(len(teachers)), teachers)
    ax.set_ylabel("final true return (mean ± std over seeds)")
    ax.set_title(f"walker_walk, B-Pref teachers, budget {BUDGET} (on each bar: seeds n, queries asked q)")
    ax.grid(alpha=0.3, axis="y")
    top = max(mean + std for mean, std, _, _ in finals.values())
    ax.set_ylim(0, top * 1.3)  # room for the notes and the legend
    ax.legend(loc="upper center", ncol=2)
    fig.tight_layout()
    fig.savefig(RESULTS / "teachers-walker_walk.png", dpi=120)
    plt.close(fig)


def markdown(summary: list[dict]) -> str:
    lines = ["| part | env | run | seeds | return at 60k steps (mean ± std) | mean return over the run | queries asked |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for s in summary:
        lines.append(f"| {s['part']} | {s['env']} | {s['label']} | {s['seeds']} | "
                     f"{s['final_mean']:.0f} ± {s['final_std']:.0f} | {s['curve_mean']:.0f} ± {s['curve_std']:.0f} | "
                     f"{s['queries_asked']:.0f} |")
    return "\n".join(lines)


README_START = "<!-- bench-queries table: written by `benchmarks/bench_queries.py --readme` -->"
README_END = "<!-- end of bench-queries table -->"


def write_readme(table: str) -> None:
    path = ROOT / "README.md"
    text = path.read_text()
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    path.write_text(f"{head}{README_START}\n{table}\n{README_END}{tail}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default=",".join(PARTS), help="comma-separated, from: " + ", ".join(PARTS))
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs")
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "bench-queries")
    parser.add_argument("--aggregate-only", action="store_true")
    parser.add_argument("--list", action="store_true", help="print the plan with what is finished, and stop")
    parser.add_argument("--readme", action="store_true", help="also write the table into README.md")
    args = parser.parse_args()
    runs = plan(args.parts.split(","), [int(s) for s in args.seeds.split(",")])
    todo = [r for r in runs if not r.result.exists()]
    if args.list:
        for r in runs:
            print(f"{'done' if r.result.exists() else 'todo'}  {r.part:<11} {r.env:<12} {r.name}")
        print(f"{len(runs) - len(todo)} of {len(runs)} finished")
        return
    if not args.aggregate_only and todo:
        todo = todo[: args.max_runs] if args.max_runs is not None else todo
        print(f"[bench-queries] {len(runs) - len(todo)} of {len(runs)} runs finished or skipped; "
              f"running {len(todo)}, {args.jobs} at a time", flush=True)
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(lambda run: execute(run, args.runs_dir), todo))
    # the summary, plots and table cover every part, whichever this call ran
    everything = plan(list(PARTS), sorted({0, 1, 2} | {r.seed for r in runs}))
    for run in everything:  # answers of finished runs whose checkpoints are still here
        checkpoint = args.runs_dir / run.env / run.name
        if run.scheme != "sac" and run.result.exists() and not answers_path(run).exists() \
                and (checkpoint / "summary.json").exists():
            record_answers(checkpoint, run)
    summary = aggregate(everything)
    print(markdown(summary))
    if args.readme:
        write_readme(markdown(summary))
    print(f"results: {RESULTS}")


if __name__ == "__main__":
    main()
