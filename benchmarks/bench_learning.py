"""`make bench-learning`: learning curves of SAC (true reward), PEBBLE-entropy and PEBBLE-uniform.

Runs `rlhf train --preset cpu` for every (scheme, seed), `--jobs` at a time with one torch
thread each (2-thread torch slows 5-7x when another process is busy). Resumable: a finished run
(summary.json) is skipped, an interrupted one continues from its checkpoint. Then writes the
curves as CSV and PNG under benchmarks/results/learning/ and prints the summary table.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "learning"


def run_one(env: str, scheme: str, seed: int, runs_dir: Path, extra: list[str]) -> tuple[str, int, float]:
    out = runs_dir / env / f"{scheme}-s{seed}"
    if (out / "summary.json").exists():
        return scheme, seed, 0.0
    cmd = [
        sys.executable,
        "-m",
        "server",
        "train",
        "--preset",
        "cpu",
        "--env",
        env,
        "--scheme",
        scheme,
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--threads",
        "1",
        "--no-progress",
        *extra,
    ]
    if (out / "checkpoint" / "state.pt").exists():
        cmd.append("--resume")
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    with open(out / "log.txt", "a") as log:
        print(
            f"[bench-learning] start {env} {scheme} seed {seed}{' (resume)' if '--resume' in cmd else ''}", flush=True
        )
        code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT).returncode
    elapsed = time.monotonic() - started
    print(
        f"[bench-learning] {'done' if code == 0 else f'FAILED ({code})'} {env} {scheme} seed {seed} in {elapsed / 60:.1f} min",
        flush=True,
    )
    return scheme, seed, elapsed


def aggregate(env: str, schemes: list[str], seeds: list[int], runs_dir: Path) -> list[dict]:
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows, summary = [], []
    for scheme in schemes:
        curves = {}
        for seed in seeds:
            path = runs_dir / env / f"{scheme}-s{seed}" / "eval.csv"
            if not path.exists():
                continue
            with open(path) as handle:
                for r in csv.DictReader(handle):
                    rows.append(
                        {
                            "env": env,
                            "scheme": scheme,
                            "seed": seed,
                            "step": int(r["step"]),
                            "eval_return": float(r["eval_return"]),
                            "eval_success": r["eval_success"],
                            "queries": int(r["queries"]),
                        }
                    )
                    curves.setdefault(seed, []).append((int(r["step"]), float(r["eval_return"]), int(r["queries"])))
        finished = [s for s in seeds if (runs_dir / env / f"{scheme}-s{s}" / "summary.json").exists()]
        if finished:
            finals = [curves[s][-1][1] for s in finished]
            queries = [curves[s][-1][2] for s in finished]
            summary.append(
                {
                    "scheme": scheme,
                    "seeds": len(finished),
                    "final_mean": float(np.mean(finals)),
                    "final_std": float(np.std(finals)),
                    "queries": int(np.mean(queries)),
                    "final_step": curves[finished[0]][-1][0],
                }
            )
    with open(RESULTS / f"{env}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(
            handle, fieldnames=["env", "scheme", "seed", "step", "eval_return", "eval_success", "queries"]
        )
        writer.writeheader()
        writer.writerows(rows)
    (RESULTS / f"{env}-summary.json").write_text(json.dumps(summary, indent=2))
    plot(env, rows, schemes)
    return summary


def plot(env: str, rows: list[dict], schemes: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for scheme in schemes:
        by_step: dict[int, list[float]] = {}
        for r in rows:
            if r["scheme"] == scheme:
                by_step.setdefault(r["step"], []).append(r["eval_return"])
        if not by_step:
            continue
        steps = sorted(by_step)
        mean = np.array([np.mean(by_step[s]) for s in steps])
        std = np.array([np.std(by_step[s]) for s in steps])
        n = max(len(v) for v in by_step.values())
        label = {"sac": "SAC, true reward"}.get(scheme, f"PEBBLE-{scheme}") + f" ({n} seeds)"
        ax.plot(steps, mean, label=label)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("true episode return (deterministic evaluation)")
    ax.set_title(f"{env}, cpu profile, oracle teacher")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / f"{env}.png", dpi=120)
    plt.close(fig)


def print_summary(summary: list[dict]) -> None:
    reference = next((s["final_mean"] for s in summary if s["scheme"] == "sac"), None)
    print(f"{'scheme':<14}{'seeds':>6}{'final return':>22}{'of SAC':>9}{'queries':>9}")
    for s in summary:
        ratio = f"{s['final_mean'] / reference:.0%}" if reference else "-"
        print(
            f"{s['scheme']:<14}{s['seeds']:>6}{s['final_mean']:>14.1f} ± {s['final_std']:<5.1f}{ratio:>9}{s['queries']:>9}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="walker_walk")
    parser.add_argument("--schemes", default="sac,entropy,uniform")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "bench-learning")
    parser.add_argument("--aggregate-only", action="store_true")
    parser.add_argument("extra", nargs="*", help="further `rlhf train` options, after --")
    args = parser.parse_args()
    schemes, seeds = args.schemes.split(","), [int(s) for s in args.seeds.split(",")]
    if not args.aggregate_only:
        jobs = [(scheme, seed) for seed in seeds for scheme in schemes]
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(lambda job: run_one(args.env, job[0], job[1], args.runs_dir, args.extra), jobs))
    print_summary(aggregate(args.env, schemes, seeds, args.runs_dir))
    print(f"curves: {RESULTS / (args.env + '.csv')}, plot: {RESULTS / (args.env + '.png')}")


if __name__ == "__main__":
    main()
