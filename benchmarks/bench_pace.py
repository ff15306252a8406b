"""`make bench-pace`: on-policy queries at a person's pace (issue 17).

A scripted teacher that answers at a person's pace (`rlhf teacher --pace`, 3 s an answer by
default) labels for DUO on walker_walk through the real service, as a person in the browser
would, while the trainer goes on training (`--no-wait`). The arms:

  no-cap            every session is asked when it falls due (`--max-unanswered 0`: the old
                    `--no-wait`), so queries queue up and are old when answered
  cap               at most one session's worth unanswered (the default): a session due at the
                    cap is deferred until answers come
  no-cap-withdraw   no cap, and each session withdraws the earlier queries nobody was handed yet
  cap-withdraw      both

Per run: queries asked (withdrawn ones given back) and answered, how old the answers were
(env steps, policy updates and seconds since the pair was selected, from the service's labels),
the reward's mean on-policy accuracy over the run (eval.csv's `onpolicy_accuracy`, as
bench-queries reports it: is the reward right where the policy goes?) and the final return (the
last deterministic evaluation). Each run has a service, a trainer and
a teacher of its own (launcher/processes.py: they end with this script, however it ends).

Resumable like bench_queries.py: a finished run's result is kept in
benchmarks/results/pace/runs/<env>/<run>.json, its eval.csv beside it as <run>.eval.csv, and never
run again; an interrupted run resumes
from its checkpoint under --runs-dir, with its service's database kept there. Every call
aggregates what is finished into summary.csv and the Markdown table (`--readme` writes it into
docs/benchmarks/pace.md). `--preset tiny --steps 6000 --seeds 0 --arms cap` checks the whole path in a few
minutes (its results go under --results, the default's only with the default preset).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from launcher.processes import Child, admin_token, make_token, spawn, stop, wait_healthy  # noqa: E402
from queries import curves, report, runner  # noqa: E402  (this folder is on the path when run as a script)
from trainer.stopping import Stopped, stop_on_signals  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "pace"
ARMS = {
    "no-cap": ["--max-unanswered", "0"],
    "cap": [],
    "no-cap-withdraw": ["--max-unanswered", "0", "--withdraw-superseded"],
    "cap-withdraw": ["--withdraw-superseded"],
}
SEEDS = (0, 1, 2)
PROGRESS_EVERY_S = 300
STOPPING = threading.Event()  # set on SIGTERM/SIGINT: every run ends its processes and returns


@dataclass(frozen=True)
class Run:
    arm: str
    seed: int
    env: str
    preset: str
    pace: str
    steps: int | None
    results: Path

    @property
    def name(self) -> str:
        return f"duo-{self.arm}-pace{self.pace.replace(':', '_')}-s{self.seed}"

    @property
    def result(self) -> Path:
        return self.results / "runs" / self.env / f"{self.name}.json"


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def execute(run: Run, runs_dir: Path) -> bool:
    """One run: its service (kept under the run folder, for a resume), trainer and paced teacher."""
    folder = runs_dir / run.env / run.name
    logs = folder / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    database_url = f"sqlite:///{(folder / 'rlhf.sqlite3').resolve()}"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    out = folder / "train"
    children: list[Child] = []
    resumed = (out / "checkpoint" / "state.pt").exists()
    print(f"[bench-pace] start {run.name}{' (resume)' if resumed else ''}", flush=True)
    started = time.monotonic()
    try:
        tokens_path = folder / "tokens.json"
        if not tokens_path.exists():  # made once: a resumed trainer keeps its service run
            admin = admin_token(database_url, "bench-admin")
            tokens_path.write_text(json.dumps({"admin": admin}))
        tokens = json.loads(tokens_path.read_text())
        service = spawn(
            "service",
            [
                "serve",
                "--port",
                str(port),
                "--database-url",
                database_url,
                "--media-dir",
                str((folder / "media").resolve()),
                "--log-level",
                "warning",
            ],
            logs,
        )
        children.append(service)
        wait_healthy(url, service)
        for role in ("trainer", "teacher"):
            if role not in tokens:
                tokens[role] = make_token(url, tokens["admin"], role, f"bench-{role}")
        tokens_path.write_text(json.dumps(tokens))
        train = [
            "train",
            "--preset",
            run.preset,
            "--env",
            run.env,
            "--scheme",
            "duo",
            "--seed",
            str(run.seed),
            "--threads",
            "1",
            "--no-progress",
            "--server",
            url,
            "--token",
            tokens["trainer"],
            "--out",
            str(out),
            "--no-wait",
            "--max-skips",
            "1",
            *ARMS[run.arm],
            *(["--steps", str(run.steps)] if run.steps else []),
            *(["--resume"] if resumed else []),
        ]
        marker = out / "service-run.json"  # the service run the trainer posts to, written once it has one
        if not resumed:  # a start afresh makes a new service run: an earlier attempt's marker names another
            marker.unlink(missing_ok=True)
        trainer = spawn("trainer", train, logs)
        children.append(trainer)
        while not marker.exists() and trainer.running and not STOPPING.is_set():
            time.sleep(0.5)
        if STOPPING.is_set():
            return False
        if not marker.exists():
            print(
                f"[bench-pace] FAILED {run.name}: the trainer exited ({trainer.proc.returncode}); see {trainer.log_path}"
            )
            return False
        run_id = json.loads(marker.read_text())["run_id"]
        children.append(
            spawn(
                "teacher",
                [
                    "teacher",
                    "--preset",
                    "oracle",
                    "--server",
                    url,
                    "--token",
                    tokens["teacher"],
                    "--run",
                    str(run_id),
                    "--pace",
                    run.pace,
                    "--seed",
                    str(run.seed),
                ],
                logs,
            )
        )
        report_at = time.monotonic() + PROGRESS_EVERY_S
        while trainer.running and not STOPPING.is_set():
            time.sleep(1.0)
            if time.monotonic() > report_at:
                print(f"[bench-pace] {run.name}: {progress(out / 'train.csv')}", flush=True)
                report_at += PROGRESS_EVERY_S
        if STOPPING.is_set():
            return False
        if trainer.proc.returncode != 0 or not (out / "summary.json").exists():
            print(f"[bench-pace] FAILED ({trainer.proc.returncode}) {run.name}; see {trainer.log_path}", flush=True)
            return False
        pace = httpx.get(
            f"{url}/api/v1/runs/{run_id}/pace", headers={"Authorization": f"Bearer {tokens['admin']}"}, timeout=60
        ).json()
    finally:
        stop(children)
    return record(run, out, pace, (time.monotonic() - started) / 60)


def record(run: Run, out: Path, pace: dict, minutes: float) -> bool:
    """Keep the run's result, unless its labels never reached it (a teacher labelling another service
    run, say): then it is reported as failed and left to be run again."""
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "eval.csv") as handle:
        evals = list(csv.DictReader(handle))
    result = {
        "arm": run.arm,
        "seed": run.seed,
        "env": run.env,
        "preset": run.preset,
        "pace": run.pace,
        "final_step": int(evals[-1]["step"]),
        "final_return": float(evals[-1]["eval_return"]),
        "asked": summary["queries"],
        "answered": summary["labels"],
        "withdrawn": summary.get("withdrawn", 0),
        "sessions": summary["sessions"],
        "sessions_deferred": summary.get("sessions_deferred", 0),
        "labels_in_service": pace["labels"],
        "age_steps_mean": pace["age_steps"].get("mean"),
        "age_steps_median": pace["age_steps"].get("median"),
        "age_updates_mean": pace["age_updates"].get("mean"),
        "age_s_mean": pace["age_s"].get("mean"),
        "age_s_median": pace["age_s"].get("median"),
        "minutes": round(minutes, 1),
        "onpolicy_accuracy_mean": _accuracy(out / "eval.csv"),
    }
    if result["asked"] and not (result["answered"] and result["labels_in_service"] >= result["answered"]):
        print(
            f"[bench-pace] FAILED {run.name}: {result['asked']} asked, {result['answered']} answered, "
            f"{result['labels_in_service']} labels in the service's run; not kept",
            flush=True,
        )
        return False
    run.result.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / "eval.csv", _curve_of(run.result))  # the mechanism's curve, kept with the result
    run.result.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"[bench-pace] done {run.name} in {minutes:.1f} min: {result['asked']} asked, {result['answered']} answered, "
        f"mean age {result['age_steps_mean'] or math.nan:.0f} steps, return {result['final_return']:.0f}",
        flush=True,
    )
    return True


def _curve_of(result: Path) -> Path:
    return result.with_suffix(".eval.csv")


def _accuracy(eval_csv: Path) -> float | None:
    """The run's mean on-policy accuracy after its first label (as bench-queries reports it); None
    where the run's eval.csv was not kept (results from before it was)."""
    if not eval_csv.exists():
        return None
    value = curves.run_accuracy(curves.read_curve(eval_csv))
    return None if math.isnan(value) else round(value, 4)


def progress(train_csv: Path) -> str:
    return runner.progress(train_csv, total=None)


def aggregate(results: Path, env: str) -> list[dict]:
    """A row per pace and arm over every finished run of the task under `results` (so that runs at
    several paces are reported side by side), slower paces last."""
    finished = []
    for path in sorted((results / "runs" / env).glob("*.json")):
        result = json.loads(path.read_text())
        if result.get("onpolicy_accuracy_mean") is None:  # an older result: from its kept curve, if any
            result["onpolicy_accuracy_mean"] = _accuracy(_curve_of(path))
        finished.append(result)
    paces = sorted({d["pace"] for d in finished}, key=lambda pace: (_pace_seconds(pace), pace))
    rows = []
    for pace in paces:
        for arm in ARMS:
            done = [d for d in finished if d["arm"] == arm and d["pace"] == pace]
            if not done:
                continue

            def mean(key: str) -> float:
                values = [d[key] for d in done if d[key] is not None]
                return float(np.mean(values)) if values else math.nan

            returns = np.array([d["final_return"] for d in done])
            rows.append(
                {
                    "arm": arm,
                    "seeds": len(done),
                    "pace": pace,
                    "final_step": done[0]["final_step"],
                    "asked": mean("asked"),
                    "answered": mean("answered"),
                    "withdrawn": mean("withdrawn"),
                    "sessions_deferred": mean("sessions_deferred"),
                    "age_steps_mean": mean("age_steps_mean"),
                    "age_updates_mean": mean("age_updates_mean"),
                    "age_s_mean": mean("age_s_mean"),
                    # the mechanism: is the reward right where the policy goes (runs with a kept curve)
                    "onpolicy_accuracy_mean": mean("onpolicy_accuracy_mean"),
                    "onpolicy_accuracy_seeds": sum(d["onpolicy_accuracy_mean"] is not None for d in done),
                    # the trainer's speed: at a fixed pace, a faster trainer gets fewer answers per env step
                    "steps_per_s": float(np.mean([d["final_step"] / (60 * d["minutes"]) for d in done])),
                    "return_mean": float(returns.mean()),
                    "return_std": float(returns.std()),
                }
            )
    results.mkdir(parents=True, exist_ok=True)
    with open(results / "summary.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else ["arm"])
        writer.writeheader()
        writer.writerows(rows)
    return rows


def _pace_seconds(pace: str) -> float:
    """The median seconds of a `--pace` value: "3", or "lognormal:3:0.5"."""
    try:
        return float(pace.split(":")[1] if ":" in pace else pace)
    except (IndexError, ValueError):
        return math.inf


def markdown(rows: list[dict]) -> str:
    lines = [
        "| pace (s an answer) | arm | seeds | queries asked | answered | withdrawn | sessions deferred | mean age at answer: env steps "
        "| policy updates | seconds | trainer's env steps/s | on-policy accuracy (mean over the run) "
        "| final return (mean ± std) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        accuracy = (
            "-"
            if not r["onpolicy_accuracy_seeds"]
            else (
                f"{r['onpolicy_accuracy_mean']:.3f}"
                + ("" if r["onpolicy_accuracy_seeds"] == r["seeds"] else f" ({r['onpolicy_accuracy_seeds']} seeds)")
            )
        )
        lines.append(
            f"| {r['pace']} | {r['arm']} | {r['seeds']} | {r['asked']:.0f} | {r['answered']:.0f} | {r['withdrawn']:.0f} | "
            f"{r['sessions_deferred']:.1f} | {r['age_steps_mean']:.0f} | {r['age_updates_mean']:.0f} | "
            f"{r['age_s_mean']:.1f} | {r['steps_per_s']:.0f} | {accuracy} | "
            f"{r['return_mean']:.0f} ± {r['return_std']:.0f} |"
        )
    return "\n".join(lines)


README_START = "<!-- bench-pace table: written by `benchmarks/bench_pace.py --readme` -->"
README_END = "<!-- end of bench-pace table -->"


PACE_PAGE = ROOT / "docs" / "benchmarks" / "pace.md"


def write_readme(table: str) -> None:
    report.write_readme(table, README_START, README_END, PACE_PAGE)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arms", default=",".join(ARMS), help="comma-separated, from: " + ", ".join(ARMS))
    parser.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    parser.add_argument("--env", default="walker_walk")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=None, help="env steps (default: the preset's)")
    parser.add_argument("--pace", default="3", help="the teacher's seconds an answer, as `rlhf teacher --pace`")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "bench-pace")
    parser.add_argument(
        "--results",
        type=Path,
        default=None,
        help="where results go (default: benchmarks/results/pace with the cpu preset, else runs-dir/results)",
    )
    parser.add_argument("--list", action="store_true", help="print the plan with what is finished, and stop")
    parser.add_argument("--readme", action="store_true", help="also write the table into docs/benchmarks/pace.md")
    args = parser.parse_args()
    arms = args.arms.split(",")
    unknown = [a for a in arms if a not in ARMS]
    if unknown:
        raise SystemExit(f"unknown arm(s) {', '.join(unknown)}; choose from {', '.join(ARMS)}")
    results = args.results or (RESULTS if args.preset == "cpu" and args.steps is None else args.runs_dir / "results")
    runs = [
        Run(arm, int(seed), args.env, args.preset, args.pace, args.steps, results)
        for seed in args.seeds.split(",")
        for arm in arms
    ]
    if args.list:
        for r in runs:
            print(f"{'done' if r.result.exists() else 'todo'}  {r.name}")
        return
    todo = [r for r in runs if not r.result.exists()]
    print(f"[bench-pace] {len(todo)} of {len(runs)} runs to go, {args.jobs} at a time", flush=True)
    # the pool's threads start the runs' processes and outlive them (a child of launcher/processes.py
    # is signalled when the thread that started it ends)
    with stop_on_signals(), ThreadPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(execute, run, args.runs_dir) for run in todo]
        try:
            finished = [future.result() for future in futures]
        except Stopped as stopped:  # every run stops its processes; the checkpoints resume them
            STOPPING.set()
            for future in futures:
                future.cancel()
            raise SystemExit(f"[bench-pace] stopped by {stopped.name}; run it again to resume") from None
    rows = aggregate(results, args.env)
    table = markdown(rows)
    print(table)
    if args.readme:
        write_readme(table)
    print(f"results: {results}")
    if not all(finished):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
