"""`make bench-parity`: does the fast SAC path learn what the float32 path learned?

The `cpu` preset's SAC runs its network passes under bfloat16 autocast and steps Adam with
torch's fused kernel (issue 15; about 1.5x on the update on this CPU). Both change the
numerics, so the preset takes them only if learning holds. This runs, on walker_walk with the
`cpu` preset (60k steps, seeds 0-2):

  sac       SAC on the true reward
  entropy   PEBBLE with entropy queries, budget 400 (the preset's)

each on the old path (`--no-bf16 --no-fused-adam`: float32 and torch's per-tensor Adam) and on
the new one (the preset's default). The old path's runs are bench-queries' walker runs of the
same seeds and settings (its budget-400 profile, kept in benchmarks/results/queries-b400/runs/):
the old path is the code
they were made with (a run with `--no-bf16 --no-fused-adam` reproduces their evaluations
exactly; `--check-old` re-runs the first 15k steps of seed 0 and compares). Missing ones are
run here. The verdict: the new path's mean final return lies within the old path's mean ± its
standard deviation over the seeds (the seeds' spread), for both schemes.

Writes benchmarks/results/parity-walker_walk.{json,txt,png} and the new runs' curves under
benchmarks/results/parity/runs/. Resumable like bench-queries (a finished run is kept, an
interrupted one continues from its checkpoint under --runs-dir). `--seeds 3,4 --schemes entropy`
adds seeds to one scheme (old and new path); every call aggregates every seed run so far.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from queries.curves import read_curve
from queries.paths import ROOT
from queries.runner import execute

RESULTS = ROOT / "benchmarks" / "results"
OLD_RUNS = RESULTS / "queries-b400" / "runs"  # bench-queries' runs of the budget-400 profile
ENV = "walker_walk"
BUDGET = 400  # the cpu preset's own budget, sessions (20 every 2500 steps) and 60k steps
STEPS = 60_000
SCHEMES = ("sac", "entropy")
PATHS = ("old", "new")
OLD_FLAGS = ("--no-bf16", "--no-fused-adam")
CHECK_STEPS = 15_000


@dataclass(frozen=True)
class ParityRun:
    env: str
    scheme: str
    seed: int
    path: str = "new"
    teacher: str = "oracle"
    budget: int = BUDGET

    @property
    def name(self) -> str:
        return f"sac-s{self.seed}" if self.scheme == "sac" else f"{self.scheme}-oracle-b{BUDGET}-s{self.seed}"

    @property
    def result(self) -> Path:
        kept = OLD_RUNS / self.env / f"{self.name}.csv"
        if self.path == "old" and kept.exists():  # bench-queries' run of the same seed and settings
            return kept
        folder = "runs-old" if self.path == "old" else "runs"  # seeds bench-queries did not run
        return RESULTS / "parity" / folder / self.env / f"{self.name}.csv"

    def command(self) -> list[str]:
        cmd = [
            "--preset",
            "cpu",
            "--env",
            self.env,
            "--scheme",
            self.scheme,
            "--seed",
            str(self.seed),
            "--threads",
            "1",
            "--no-progress",
        ]
        return cmd + (list(OLD_FLAGS) if self.path == "old" else [])


def plan(seeds: list[int], schemes: tuple[str, ...] = SCHEMES) -> list[ParityRun]:
    return [ParityRun(ENV, scheme, seed, path=path) for path in PATHS for scheme in schemes for seed in seeds]


def finished(max_seed: int = 10) -> list[ParityRun]:
    """Every run with a kept curve, whichever call ran it."""
    return [r for r in plan(list(range(max_seed))) if r.result.exists()]


def steps_per_s(run: ParityRun, runs_dir: Path) -> float | None:
    """The run's median env steps/s over its episodes, where its folder is still here."""
    path = runs_dir / run.env / run.name / "train.csv"
    if run.path == "old" or not path.exists():
        return None
    with open(path) as handle:
        rates = [float(r["steps_per_s"]) for r in csv.DictReader(handle)]
    return statistics.median(rates) if rates else None


def aggregate(runs: list[ParityRun], runs_dir: Path) -> dict:
    cells = {}
    for scheme in SCHEMES:
        for path in PATHS:
            members = [r for r in runs if r.scheme == scheme and r.path == path and r.result.exists()]
            curves = [read_curve(r.result) for r in members]
            finals = [c[-1]["eval_return"] for c in curves]
            rates = [x for x in (steps_per_s(r, runs_dir) for r in members) if x is not None]
            cells[f"{scheme}/{path}"] = {
                "scheme": scheme,
                "path": path,
                "seeds": [r.seed for r in members],
                "final_returns": [round(f, 1) for f in finals],
                "final_mean": float(np.mean(finals)) if finals else None,
                "final_std": float(np.std(finals)) if finals else None,
                "curve_mean": float(np.mean([np.mean([p["eval_return"] for p in c]) for c in curves]))
                if curves
                else None,
                "queries": [c[-1]["queries"] for c in curves],
                "median_steps_per_s": statistics.median(rates) if rates else None,
                "curves": [
                    {"step": [p["step"] for p in c], "eval_return": [p["eval_return"] for p in c]} for c in curves
                ],
            }
    verdicts = {}
    for scheme in SCHEMES:
        old, new = cells[f"{scheme}/old"], cells[f"{scheme}/new"]
        if old["final_mean"] is None or new["final_mean"] is None or old["seeds"] != new["seeds"]:
            verdicts[scheme] = None
            continue
        gap = new["final_mean"] - old["final_mean"]
        verdicts[scheme] = {"gap": gap, "old_std": old["final_std"], "within_spread": abs(gap) <= old["final_std"]}
    complete = all(v is not None for v in verdicts.values())
    result = {
        "env": ENV,
        "preset": "cpu",
        "steps": STEPS,
        "old_flags": list(OLD_FLAGS),
        "cells": cells,
        "verdicts": verdicts,
        "new_path_is_default": complete and all(v["within_spread"] for v in verdicts.values()),
    }
    (RESULTS / f"parity-{ENV}.json").write_text(json.dumps(result, indent=2) + "\n")
    (RESULTS / f"parity-{ENV}.txt").write_text(report(result) + "\n")
    plot(result)
    return result


def report(result: dict) -> str:
    lines = [
        f"learning parity, {result['env']}, cpu preset, {result['steps']:,} steps: old path "
        f"({' '.join(result['old_flags'])}) against new (bf16 autocast + fused Adam)",
        f"{'run':<16}{'seeds':>6}  {'final return per seed':<28}{'mean ± std':>16}{'mean over run':>15}{'steps/s':>9}",
    ]
    for cell in result["cells"].values():
        if not cell["seeds"]:
            lines.append(f"{cell['scheme'] + ' / ' + cell['path']:<16}{0:>6}  (not run yet)")
            continue
        rate = f"{cell['median_steps_per_s']:.0f}" if cell["median_steps_per_s"] else "-"
        per_seed = ", ".join(f"{f:.0f}" for f in cell["final_returns"])
        lines.append(
            f"{cell['scheme'] + ' / ' + cell['path']:<16}{len(cell['seeds']):>6}  {per_seed:<28}"
            f"{cell['final_mean']:>8.0f} ± {cell['final_std']:<5.0f}{cell['curve_mean']:>15.0f}{rate:>9}"
        )
    for scheme, verdict in result["verdicts"].items():
        if verdict is None:
            lines.append(f"{scheme}: not all seeds finished")
        else:
            lines.append(
                f"{scheme}: new - old = {verdict['gap']:+.0f}, the old seeds' std {verdict['old_std']:.0f}: "
                f"{'within' if verdict['within_spread'] else 'OUTSIDE'} the spread"
            )
    lines.append(f"new path is the cpu preset's default: {'yes' if result['new_path_is_default'] else 'no'}")
    return "\n".join(lines)


def plot(result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SCHEMES), figsize=(12, 4.5), sharey=True)
    for ax, scheme in zip(axes, SCHEMES):
        for path, style in (("old", "--"), ("new", "-")):
            cell = result["cells"][f"{scheme}/{path}"]
            if not cell["curves"]:
                continue
            steps = cell["curves"][0]["step"]
            returns = np.array([c["eval_return"][: len(steps)] for c in cell["curves"]])
            mean, std = returns.mean(0), returns.std(0)
            (line,) = ax.plot(steps, mean, style, label=f"{path} path ({len(cell['seeds'])} seeds)")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.15, color=line.get_color())
        ax.set_title(f"{ENV}, {scheme}" + (f", budget {BUDGET}" if scheme != "sac" else ", true reward"))
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("true return (deterministic evaluation, mean ± std)")
    fig.tight_layout()
    fig.savefig(RESULTS / f"parity-{ENV}.png", dpi=120)
    plt.close(fig)


def check_old(runs_dir: Path) -> bool:
    """Re-run the first CHECK_STEPS of seed 0 on the old path and compare with the kept curves."""
    ok = True
    for scheme in SCHEMES:
        run = ParityRun(ENV, scheme, 0, path="old")
        out = runs_dir / "check-old" / run.name
        cmd = [sys.executable, "-m", "server", "train", *run.command(), "--steps", str(CHECK_STEPS), "--out", str(out)]
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        fresh = read_curve(out / "eval.csv")
        kept = [p for p in read_curve(run.result) if p["step"] < CHECK_STEPS]
        same = [round(a["eval_return"], 6) for a in fresh[: len(kept)]] == [round(b["eval_return"], 6) for b in kept]
        print(
            f"[bench-parity] {scheme}: old path re-run, {len(kept)} evaluations "
            f"{'identical to' if same else 'DIFFERENT from'} {run.result.relative_to(ROOT)}",
            flush=True,
        )
        ok &= same
    return ok


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--schemes", default=",".join(SCHEMES), help="comma-separated, from: " + ", ".join(SCHEMES))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "bench-parity")
    parser.add_argument("--aggregate-only", action="store_true")
    parser.add_argument(
        "--check-old", action="store_true", help=f"re-run {CHECK_STEPS:,} old-path steps of seed 0 first"
    )
    args = parser.parse_args()
    if args.check_old and not check_old(args.runs_dir):
        raise SystemExit("bench-parity: the old path no longer reproduces the kept runs")
    runs = plan([int(s) for s in args.seeds.split(",")], tuple(args.schemes.split(",")))
    todo = [r for r in runs if not r.result.exists()]
    if todo and not args.aggregate_only:
        print(f"[bench-parity] running {len(todo)} of {len(runs)}, {args.jobs} at a time", flush=True)
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(lambda run: execute(run, args.runs_dir / run.path, tag="bench-parity"), todo))
    result = aggregate(finished(), args.runs_dir / "new")  # every seed run so far, by any call
    print(report(result))


if __name__ == "__main__":
    main()
