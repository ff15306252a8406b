"""`make bench-queries`: does DUO's query selection buy a better policy per label (issue 16)?

The fair profile (the `cpu` preset with the budget, spacing and length below; docs/benchmarks/queries.md
says why): every preference run spends its whole budget B = 100 before it ends, DUO included. DUO's
elbow keeps 4-8 of the 20 pairs a session offers (measured on the earlier budget-400 profile:
4.7-7.3 a session after the first), so with a session every 2000 steps from step 5000 the
slowest DUO seed measured there would spend 100 by about 37k of the 60k steps.

Parts, run in this order (each a list of `rlhf train --preset cpu` runs, seeds 0-4):

  walker      duo, entropy, disagreement, uniform, qpa and sac (true reward) on walker_walk
  cheetah     the same six on cheetah_run
  spread      the baselines asked at DUO's spread over time (the paper's section 5.2, Fig. 2d):
              queries per session = B / the sessions DUO needed to spend B (the mean over the
              five duo runs of the task), so that "DUO queries for longer" is not the only
              difference; for each task once its duo runs are finished. Before the variants:
              it is the run that tells DUO's selection from DUO's timing
  variants    duo's open numerics on walker_walk: duo-sign, duo-pretanh, duo-kq, duo-ev90
  control     duo again on a later host, where the runs it is set beside ran (a seed's runs are
              the same only on one host: this tells a scheme's gap from the host's): walker_walk
              seeds 1-2 beside the variants, seeds 3-4 beside the spread runs; cheetah_run seeds
              0-4 beside the spread runs and the best variant. The spread part runs a seed's
              rerun just before that seed's spread runs, so the two share a host
  best        the variant with the highest mean final return on walker_walk, on cheetah_run, so
              that each task has a row for DUO's best variant; once all the variants' runs are in
  methods     the paper's other baselines and their compositions with DUO (issue 37), with SAC's
              numerics pinned to float32 (--no-bf16) so that a seed is the same run on every host:
              per task (walker_walk, cheetah_run) and seed, duo and qpa at DUO's pace again in
              float32 (the comparators), then surf, rune, mrn (each with disagreement selection,
              as their code runs them), duo+surf and duo+rune; duo+mrn once MRN's five seeds beat
              PEBBLE's three schemes' means on the task; qpa+X at DUO's pace for each X whose
              composition lifted DUO's mean (so that QPA gets what helped DUO)
  headline    seeds 5-9 on walker_walk of the best composition, duo and qpa at DUO's pace (float32),
              once the compositions' five seeds are in: they join the methods part's cells
  quadruped   the six of `walker` on quadruped_walk (the paper's strongest DUO result)
  drawer      the six on Meta-World's drawer-open, scored by success rate

A finished run's evaluation curve is kept in the repository
(benchmarks/results/queries/runs/<env>/<run>.csv) and never run again; an interrupted run
continues from its checkpoint under --runs-dir. `--max-runs` stops after that many new runs.
Every call aggregates whatever is finished: summary.csv (mean and IQM of the final return with
95% stratified-bootstrap confidence intervals, and DUO's probability of improvement over each
baseline with its interval, computed as rliable does for one task), plots with intervals, the mechanism's
curves (the reward's accuracy on fresh on-policy pairs, and its rank correlation with the true
reward, against queries asked), whether a run's on-policy accuracy predicts its final return
(mechanism.csv and mechanism-<env>.png: Spearman's rho over every preference run of a task),
the spread runs against the same schemes at 20 a session (spread.csv), each DUO variant's
decision by the rule in `variant_decisions` (variants.csv), the schemes over all tasks
at once as fractions of SAC's return (across.csv), DUO against each baseline seed by seed
(paired.csv: the seeds share their first 5000 steps), and the Markdown
tables for docs/benchmarks/queries.md and methods.md (`--readme`).

Runs go `--jobs` at a time with one torch thread each. The final return is the last evaluation
(5 deterministic episodes at 60k steps). Results of the earlier budget-400 profile (three seeds,
75 runs) are kept in benchmarks/results/queries-b400/.
"""

from __future__ import annotations

import argparse
import csv
import filecmp
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from typing import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from launcher.processes import ends_with_parent  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "queries"
BUDGET = 100
QUERIES_PER_SESSION = 20
SESSION_EVERY = 2000
TOTAL_STEPS = 60_000  # the cpu preset's
SEEDS = (0, 1, 2, 3, 4)
PROGRESS_EVERY_S = 300  # a line per running run this often
_SAY = threading.Lock()
MAIN_SCHEMES = ("duo", "entropy", "disagreement", "uniform", "qpa", "sac")
BASELINES = ("entropy", "disagreement", "uniform", "qpa")
VARIANTS = ("duo-sign", "duo-pretanh", "duo-kq", "duo-ev90")
TASKS = {"walker": "walker_walk", "cheetah": "cheetah_run", "quadruped": "quadruped_walk", "drawer": "drawer-open"}
PARTS = ("walker", "cheetah", "spread", "variants", "control", "best", "methods", "headline", "quadruped", "drawer")
METHODS = ("surf", "rune", "mrn")  # the paper's other baselines, each with its own code's selection
COMPOSITIONS = ("duo+surf", "duo+rune")  # duo+mrn joins them once MRN beats PEBBLE's schemes (mrn_beats_pebble)
METHOD_TASKS = ("walker_walk", "cheetah_run")
HEADLINE_SEEDS = (5, 6, 7, 8, 9)
# duo again, per task, on the host that runs what it is set beside (see plan): walker_walk's
# seeds 1-2 for the variants, 3-4 for the spread runs; cheetah_run's five for its spread runs and
# for the best variant, whose seeds 1-4 ran on another host than duo's
CONTROL = {"walker_walk": (1, 2, 3, 4), "cheetah_run": (0, 1, 2, 3, 4)}
BOOTSTRAP_REPS = 10_000  # fewer make the endpoints of a five-seed interval move with the draw


def say(line: str) -> None:
    """One whole line on stdout: the runs' threads print at once, and print() writes the text and
    its newline apart, so two lines could run together."""
    with _SAY:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


@dataclass(frozen=True)
class Run:
    part: str
    env: str
    scheme: str
    teacher: str
    budget: int
    seed: int
    per_session: int = 0  # queries per session; 0: QUERIES_PER_SESSION
    rerun: bool = False  # the same run again (the control part), kept under a name of its own
    pinned: bool = False  # SAC and DUO's log pi in float32 (--no-bf16): the same run on every host

    @property
    def queries_per_session(self) -> int:
        return self.per_session or QUERIES_PER_SESSION

    @property
    def name(self) -> str:
        if self.scheme == "sac":
            return f"sac-s{self.seed}"
        batch = f"-q{self.per_session}" if self.per_session else ""
        return (f"{self.scheme}-{self.teacher}-b{self.budget}{batch}-s{self.seed}" + ("-rerun" if self.rerun else "")
                + ("-f32" if self.pinned else ""))

    @property
    def label(self) -> str:
        if self.scheme == "sac":
            return "SAC, true reward"
        teacher = "" if self.teacher == "oracle" else f", {self.teacher}"
        batch = f", {self.per_session} per session" if self.per_session else ""
        return f"{self.scheme}{teacher}{batch}" + (", rerun" if self.rerun else "") + (", float32" if self.pinned else "")

    @property
    def result(self) -> Path:
        return RESULTS / "runs" / self.env / f"{self.name}.csv"

    def command(self) -> list[str]:
        scheme, *composed = self.scheme.split("+")  # duo+surf: --scheme duo --surf
        cmd = ["--preset", "cpu", "--env", self.env, "--scheme", scheme, "--seed", str(self.seed),
               "--threads", "1", "--no-progress", "--steps", str(TOTAL_STEPS)]
        cmd += [f"--{name}" for name in composed] + (["--no-bf16"] if self.pinned else [])
        if self.scheme != "sac":
            cmd += ["--teacher", self.teacher, "--budget", str(self.budget),
                    "--queries-per-session", str(self.queries_per_session),
                    "--session-every-steps", str(SESSION_EVERY)]
        return cmd


def duo_spread(env: str) -> int | None:
    """Queries per session at DUO's spread: B over the sessions DUO needed to spend B (the mean
    over the task's five duo runs); None until all five are finished, so that the figure (and
    the spread runs' names, which carry it) is the same whenever it is first computed. A duo seed
    that did not spend B has no such count and is left out (the summary names its cell as not a
    same-budget comparison)."""
    sessions = []
    for seed in SEEDS:
        path = Run("walker", env, "duo", "oracle", BUDGET, seed).result
        if not path.exists():
            return None
        rows = read_curve(path)
        if rows[-1]["queries"] >= BUDGET:
            sessions.append(rows[-1]["sessions"])
    return max(1, round(BUDGET / float(np.mean(sessions)))) if sessions else None


def best_variant(env: str = "walker_walk") -> str | None:
    """The DUO variant with the highest mean final return over its five seeds on `env` (the first
    in VARIANTS on a tie); None until every variant has all five."""
    means = []
    for scheme in VARIANTS:
        members = [Run("variants", env, scheme, "oracle", BUDGET, seed) for seed in SEEDS]
        if not all(r.result.exists() for r in members):
            return None
        means.append(float(np.mean(final_scores(members))))
    return VARIANTS[int(np.argmax(means))]


def method_run(env: str, scheme: str, seed: int) -> Run:
    """A methods-part run: float32, QPA (alone or composed) at DUO's pace on the task."""
    pace = duo_spread(env) if scheme.split("+")[0] == "qpa" else 0
    return Run("methods", env, scheme, "oracle", BUDGET, seed, per_session=pace or 0, pinned=True)


def cell_mean(env: str, scheme: str, seeds: tuple[int, ...] = SEEDS) -> float | None:
    """The mean final score of a methods-part cell over `seeds`; None until all are in."""
    members = [method_run(env, scheme, seed) for seed in seeds]
    if not all(r.result.exists() for r in members):
        return None
    return float(np.mean(final_scores(members)))


def mrn_beats_pebble(env: str) -> bool | None:
    """Whether MRN's five seeds beat each of PEBBLE's three schemes' means on the task (the main
    part's entropy, disagreement and uniform): the issue's condition for running duo+mrn; None
    until all of them are in."""
    mrn = cell_mean(env, "mrn")
    part = next((p for p, e in TASKS.items() if e == env), None)
    pebble = [Run(part, env, s, "oracle", BUDGET, seed) for s in ("entropy", "disagreement", "uniform") for seed in SEEDS]
    if mrn is None or not all(r.result.exists() for r in pebble):
        return None
    return all(mrn > float(np.mean(final_scores(pebble[i:i + len(SEEDS)]))) for i in range(0, len(pebble), len(SEEDS)))


def compositions(env: str) -> tuple[str, ...]:
    """The DUO compositions the task runs: duo+surf and duo+rune, and duo+mrn where MRN earned it."""
    return COMPOSITIONS + (("duo+mrn",) if mrn_beats_pebble(env) else ())


def helped_duo(env: str) -> list[str]:
    """The mechanisms whose composition lifted DUO's five-seed mean on the task: QPA at DUO's pace
    gets them too, so that the comparison stays fair."""
    duo = cell_mean(env, "duo")
    helped = []
    for composition in compositions(env):
        mean = cell_mean(env, composition)
        if duo is not None and mean is not None and mean > duo:
            helped.append(composition.split("+", 1)[1])
    return helped


def best_composition(env: str = "walker_walk") -> str | None:
    """The composition with the highest five-seed mean on the task (the headline cell's); None until
    every composition the task runs has its five seeds and MRN's condition is decided."""
    if mrn_beats_pebble(env) is None:
        return None
    means = {c: cell_mean(env, c) for c in compositions(env)}
    if any(m is None for m in means.values()):
        return None
    return max(means, key=lambda c: means[c])


def plan(parts: list[str], seeds: list[int]) -> list[Run]:
    runs: list[Run] = []
    for part in parts:
        if part in TASKS:
            runs += [Run(part, TASKS[part], s, "oracle", BUDGET, seed) for seed in seeds for s in MAIN_SCHEMES]
        elif part == "variants":
            runs += [Run(part, "walker_walk", s, "oracle", BUDGET, seed) for seed in seeds for s in VARIANTS]
        elif part == "control":
            # the variants and the spread runs ran on later hosts than duo's seeds did, and a
            # seed's runs are the same only on one host and numerics: duo again on the host that
            # runs them, so a scheme's gap to duo can be told from the host's
            runs += [control_run(env, seed) for env, control in CONTROL.items() for seed in seeds if seed in control]
        elif part == "best":
            best = best_variant()
            if best is not None:  # waits for the variants
                runs += [Run(part, "cheetah_run", best, "oracle", BUDGET, seed) for seed in seeds]
        elif part == "methods":
            for env in METHOD_TASKS:
                if duo_spread(env) is None:  # QPA's pace is DUO's: waits for the task's duo runs
                    continue
                extra = [f"qpa+{x}" for x in helped_duo(env)]
                runs += [method_run(env, s, seed) for seed in seeds
                         for s in ("duo", "qpa", *METHODS, *compositions(env), *extra)]
        elif part == "headline":
            best = best_composition()
            if best is not None:  # waits for the compositions' five seeds
                runs += [method_run("walker_walk", s, seed) for seed in HEADLINE_SEEDS for s in (best, "duo", "qpa")]
        elif part == "spread":
            for env in TASKS.values():
                per_session = duo_spread(env)
                if per_session is None:  # waits for the task's duo runs
                    continue
                for seed in seeds:  # a seed's duo rerun first, so that it runs on the spread runs' host
                    runs += [control_run(env, seed)] if seed in CONTROL.get(env, ()) else []
                    runs += [Run(part, env, s, "oracle", BUDGET, seed, per_session=per_session) for s in BASELINES]
        else:
            raise SystemExit(f"unknown part {part!r}; choose from {', '.join(PARTS)}")
    return list(dict.fromkeys(runs))  # a rerun that two parts name runs once


def control_run(env: str, seed: int) -> Run:
    return Run("control", env, "duo", "oracle", BUDGET, seed, rerun=True)


def execute(run: Run, runs_dir: Path, tag: str = "bench-queries") -> bool:
    """Train one run (resuming its checkpoint); on success keep its curve under its result path."""
    out = runs_dir / run.env / run.name
    cmd = [sys.executable, "-m", "server", "train", *run.command(), "--out", str(out)]
    resumed = (out / "checkpoint" / "state.pt").exists()
    if resumed:
        cmd.append("--resume")
    out.mkdir(parents=True, exist_ok=True)
    say(f"[{tag}] start {run.env} {run.name}{' (resume)' if resumed else ''}")
    started = time.monotonic()
    with open(out / "log.txt", "a") as log:
        # The trainer gets SIGTERM (it checkpoints and stops) when this script ends, however it ends:
        # a stopped benchmark leaves no run going on alone.
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                preexec_fn=ends_with_parent(os.getpid()) if sys.platform == "linux" else None)
        while True:
            try:
                code = proc.wait(timeout=PROGRESS_EVERY_S)
                break
            except subprocess.TimeoutExpired:
                say(f"[{tag}] {run.env} {run.name}: {progress(out / 'train.csv')}")
    minutes = (time.monotonic() - started) / 60
    if code != 0 or not (out / "summary.json").exists():
        say(f"[{tag}] FAILED ({code}) {run.env} {run.name} after {minutes:.1f} min; see {out / 'log.txt'}")
        return False
    run.result.parent.mkdir(parents=True, exist_ok=True)
    if run.scheme != "sac":
        record_answers(out, run)
    record_machine(out, run)
    # whole or not at all: the pool's thread reads every result while this one may be writing
    part = run.result.with_name(run.result.name + ".part")
    shutil.copyfile(out / "eval.csv", part)
    os.replace(part, run.result)
    asked = read_curve(run.result)[-1]["queries"]
    spent = "" if run.scheme == "sac" else (
        f", {asked} of {run.budget} queries asked" + ("" if asked == run.budget else " (BUDGET NOT SPENT)"))
    say(f"[{tag}] done {run.env} {run.name} in {minutes:.1f} min{spent}")
    return True


def run_all(parts: list[str], seeds: list[int], jobs: int, max_runs: int | None, runs_dir: Path,
            execute_run: Callable[[Run, Path], bool] = execute) -> int:
    """Keep `jobs` runs going until the plan is done, interrupted runs (those with a checkpoint
    under `runs_dir`) first and then in the plan's order: each time one ends the plan is read again
    (the spread and best parts' runs appear once the runs they follow are in), so a core never
    waits for another run to end before its next starts. A failed run starts no further ones;
    those already going finish. Returns the number of runs started."""
    running: dict[Future, Run] = {}
    started, failed = 0, False
    with ThreadPoolExecutor(jobs) as pool:
        while True:
            going = {r.result for r in running.values()}
            todo = [r for r in plan(parts, seeds) if not r.result.exists() and r.result not in going]
            # an interrupted run goes on before a new one starts: a restart leaves no run half done
            todo.sort(key=lambda r: not (runs_dir / r.env / r.name / "checkpoint" / "state.pt").exists())
            room = jobs - len(running) if max_runs is None else min(jobs - len(running), max_runs - started)
            if todo and room > 0 and not failed:
                say(f"[bench-queries] {time_left(plan(parts, seeds), jobs)}")
                for run in todo[:room]:
                    running[pool.submit(execute_run, run, runs_dir)] = run
                    started += 1
            if not running:
                return started
            ended, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in ended:
                del running[future]
                failed = failed or not future.result()


def record_machine(out: Path, run: Run) -> None:
    """Where the run ran, kept with its curve (the run folder does not outlive the session): the
    CPU and whether SAC had bf16 autocast (the trainer's summary.json), the trainer's seconds to
    the end (train.csv's wall_s, summed over its starts) and its median env steps/s over
    episodes (a pause or a resume lowers one episode's rate, not the median; a shared core
    lowers them all: a rough figure, not a timing). A run whose train.csv predates wall_s keeps
    the old figure, the rate since the trainer last started."""
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "train.csv") as handle:
        rows = list(csv.DictReader(handle))
    machine = dict(summary.get("machine", {}))
    # what the run's mechanisms cost it (issue 37): seconds in reward fits and in MRN's bi-level steps
    machine.update({key: summary[key] for key in ("method", "reward_fit_s", "mrn_updates", "mrn_s") if key in summary})
    timed = [(int(r["step"]), float(r["wall_s"])) for r in rows if r.get("wall_s")]
    if len(timed) >= 2:
        rates = [(b[0] - a[0]) / (b[1] - a[1]) for a, b in zip(timed, timed[1:]) if b[1] > a[1]]
        machine.update(wall_s=timed[-1][1], steps_per_s_median=round(float(np.median(rates)), 1) if rates else None)
    else:
        rates = [float(r["steps_per_s"]) for r in rows if r.get("steps_per_s")]
        machine["steps_per_s_since_last_start"] = rates[-1] if rates else None
    run.result.with_suffix(".machine.json").write_text(json.dumps(machine) + "\n")


def run_seconds(run: Run) -> float | None:
    """A finished run's trainer seconds from its machine.json: wall_s where it has one, else its
    steps over its env steps/s (the older record); None where neither was kept."""
    path = run.result.with_suffix(".machine.json")
    if not path.exists():
        return None
    machine = json.loads(path.read_text())
    if machine.get("wall_s"):
        return float(machine["wall_s"])
    rate = machine.get("steps_per_s_median") or machine.get("steps_per_s_since_last_start")
    return TOTAL_STEPS / float(rate) if rate else None


def time_left(runs: list[Run], jobs: int) -> str:
    """What is left of `runs`, in hours at `jobs` runs at a time, from each task's median seconds
    over its finished runs that kept one (on whatever hosts they ran: a rough figure, not a timing)."""
    todo = [r for r in runs if not r.result.exists()]
    if not todo:
        return "nothing left to run"
    per_env: dict[str, list[float]] = {}
    for r in plan(list(PARTS), list(SEEDS)):  # every finished run times its task, whatever parts were asked
        if r.result.exists() and (seconds := run_seconds(r)) is not None:
            per_env.setdefault(r.env, []).append(seconds)
    known = [r for r in todo if r.env in per_env]
    hours = sum(float(np.median(per_env[r.env])) for r in known) / max(jobs, 1) / 3600
    basis = ", ".join(f"{env} {np.median(v) / 60:.0f} min a run (median of {len(v)})" for env, v in per_env.items()
                      if any(r.env == env for r in todo))
    untimed = sorted({r.env for r in todo} - set(per_env))
    text = f"{len(todo)} runs to go: about {hours:.1f} h at --jobs {jobs}" + (f" ({basis})" if basis else "")
    if untimed:
        text += f"; {len(todo) - len(known)} more on {', '.join(untimed)}, not yet timed"
    return text


def answers_path(run: Run) -> Path:
    return run.result.with_suffix(".answers.json")


def record_answers(out: Path, run: Run) -> None:
    """How the teacher answered over the run (from the final checkpoint)."""
    import torch

    try:
        state = torch.load(out / "checkpoint" / "state.pt", map_location="cpu", weights_only=False)
        answers = np.asarray(state["labels"]["answers"], dtype=np.float64)
    except (OSError, KeyError, RuntimeError) as error:  # the curve is kept all the same
        say(f"[bench-queries] {run.env} {run.name}: answers not recorded ({error})")
        return
    counts = {"answers": int(answers.size), "skip": int(np.isnan(answers).sum()), "equal": int((answers == 0.5).sum()),
              "first": int((answers == 0.0).sum()), "second": int((answers == 1.0).sum())}
    answers_path(run).write_text(json.dumps(counts) + "\n")


def progress(train_csv: Path, total: int | None = TOTAL_STEPS) -> str:
    """Where a running run stands, from the last row of its train.csv."""
    try:
        with open(train_csv) as handle:
            rows = list(csv.DictReader(handle))
    except FileNotFoundError:
        rows = []
    if not rows:
        return "starting"
    last = rows[-1]
    of = f" of {total:,}" if total else ""
    return (f"step {int(last['step']):,}{of}, {float(last['steps_per_s']):.0f} steps/s, {last['queries']} asked, "
            f"{last['labels']} answered")


def checkpoint_note(run: Run, runs_dir: Path) -> str:
    """For a run not yet finished: the step its checkpoint under `runs_dir` would resume from."""
    state = runs_dir / run.env / run.name / "checkpoint" / "state.pt"
    if not state.exists():
        return ""
    import pickle

    import torch

    try:
        step = torch.load(state, map_location="cpu", weights_only=False)["counters"]["step"]
    except (OSError, RuntimeError, KeyError, EOFError, pickle.UnpicklingError):
        return f"  (its checkpoint does not read, so resuming it fails: remove {state.parent.parent})"
    return f"  (resumes from step {step:,})"


def saturated_steps(buffer_npz: Path, gap: float = 0.5) -> tuple[int, int, float]:
    """How often the policy's stored actions sit so near the tanh's bounds that atanh of the
    clamped action (what `duo` computes log pi from) misses the pre-tanh sample the buffer kept
    (what `duo-pretanh` uses) by more than `gap` in some coordinate: (such steps, steps stored,
    the largest |u|). A segment holding one such step has its log pi off by several nats."""
    from trainer.buffer import _atanh

    data = np.load(buffer_npz)
    if "pre_tanh" not in data.files:
        raise ValueError(f"{buffer_npz} keeps no pre-tanh samples (a checkpoint from before they were kept)")
    size = min(int(data["counters"][0]), len(data["actions"]))
    u = data["pre_tanh"][:size].astype(np.float32)
    misses = np.abs(u - _atanh(data["actions"][:size])) > gap
    return int(misses.any(axis=1).sum()), size, float(np.abs(u).max(initial=0.0))


def saturation_lines(runs_dir: Path) -> str:
    lines = ["| env | run | steps where atanh(clamped action) misses u by > 0.5 | steps stored | largest abs(u) |",
             "| --- | --- | --- | --- | --- |"]
    for path in sorted(runs_dir.glob("*/*/checkpoint/buffer.npz")):
        try:
            missed, size, largest = saturated_steps(path)
        except (OSError, ValueError, KeyError) as error:
            lines.append(f"| {path.parts[-4]} | {path.parts[-3]} | {error} | | |")
            continue
        lines.append(f"| {path.parts[-4]} | {path.parts[-3]} | {missed} | {size} | {largest:.1f} |")
    if len(lines) == 2:
        lines.append(f"| no run checkpoint under {runs_dir} | | | | |")
    return "\n".join(lines)


def heldout_rows(curve: list[dict]) -> bool:
    """Whether a curve carries the held-out mechanism columns (runs from before issue 37 do not)."""
    return any(np.isfinite(p["heldout_accuracy"]) for p in curve)


def _float(value: str | None) -> float:
    return float(value) if value not in (None, "") else math.nan


def read_curve(path: Path) -> list[dict]:
    with open(path) as handle:
        return [{"step": int(r["step"]), "eval_return": float(r["eval_return"]), "queries": int(r["queries"]),
                 "sessions": int(r.get("sessions") or 0), "success": _float(r.get("eval_success")),
                 "onpolicy_accuracy": _float(r.get("onpolicy_accuracy")),
                 "onpolicy_rank_corr": _float(r.get("onpolicy_rank_corr")),
                 "heldout_accuracy": _float(r.get("heldout_accuracy")),
                 "heldout_rank_corr": _float(r.get("heldout_rank_corr"))}
                for r in csv.DictReader(handle)]


def groups(runs: list[Run]) -> dict[tuple[str, str, str], list[Run]]:
    """Finished runs grouped by (part, env, label), in plan order."""
    grouped: dict[tuple[str, str, str], list[Run]] = {}
    for run in runs:
        if run.result.exists():
            grouped.setdefault((run.part, run.env, run.label), []).append(run)
    return grouped


def interval(scores: np.ndarray, statistic: str, seed: int = 0) -> tuple[float, float, float]:
    """The statistic over seeds (mean, or IQM: the mean of the middle half) and its 95% percentile
    bootstrap interval (scipy; with one task this is rliable's stratified bootstrap)."""
    from scipy import stats

    fn = np.mean if statistic == "mean" else (lambda x, axis=-1: stats.trim_mean(x, 0.25, axis=axis))
    value = float(fn(scores))
    if len(scores) < 2:
        return value, math.nan, math.nan
    if np.ptp(scores) == 0:  # every seed alike (a success rate of 0 on each): every resample is too
        return value, value, value
    ci = stats.bootstrap((scores,), fn, n_resamples=BOOTSTRAP_REPS, method="percentile",
                         random_state=np.random.default_rng(seed)).confidence_interval
    return value, float(ci.low), float(ci.high)


def poi(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """P(A > B) over all pairs of a run of each along the last axis, ties a half."""
    diff = a[..., :, None] - b[..., None, :]
    return ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(-1, -2))


def probability_of_improvement(x: np.ndarray, y: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """P(X > Y) for a run of each (ties count a half: the Mann-Whitney U over n m, as rliable
    computes it), with a 95% percentile bootstrap interval resampling each side's seeds."""
    if len(x) < 2 or len(y) < 2:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    draws = poi(x[rng.integers(0, len(x), (BOOTSTRAP_REPS, len(x)))], y[rng.integers(0, len(y), (BOOTSTRAP_REPS, len(y)))])
    return float(poi(x, y)), float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def write_csv(name: str, rows: list[dict], empty_header: str | None = None) -> None:
    """One of the results' tables, `RESULTS/name`; with no rows, just the header `empty_header`
    (a table that may be empty before its runs are in)."""
    with open(RESULTS / name, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else [empty_header])
        writer.writeheader()
        writer.writerows(rows)


def final_scores(members: list[Run]) -> np.ndarray:
    """Final return per seed (success rate on Meta-World tasks)."""
    curves = [read_curve(r.result) for r in members]
    metaworld = "-" in members[0].env
    return np.array([c[-1]["success"] if metaworld else c[-1]["eval_return"] for c in curves])


def sac_numerics(members: list[Run]) -> dict[str, int]:
    """How many of a cell's seeds ran SAC under bf16 autocast, in float32, or left no record."""
    kept = [json.loads(path.read_text()).get("sac_bf16") if (path := r.result.with_suffix(".machine.json")).exists()
            else None for r in members]
    return {"sac_bf16_runs": kept.count(True), "sac_float32_runs": kept.count(False),
            "sac_numerics_unrecorded": sum(k is None for k in kept)}


def aggregate(runs: list[Run]) -> list[dict]:
    RESULTS.mkdir(parents=True, exist_ok=True)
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
            "part": part, "env": env, "label": label, "scheme": scheme, "teacher": members[0].teacher,
            "budget": 0 if scheme == "sac" else members[0].budget,
            "queries_per_session": 0 if scheme == "sac" else members[0].queries_per_session,
            "seeds": len(members), "final_step": min(c[-1]["step"] for c in curves),
            # SAC's numerics per seed, from machine.json (bf16 autocast where the CPU is fast at it);
            # runs from before machine.json was kept are counted as unrecorded
            **sac_numerics(members),
            "metric": "success rate" if "-" in env else "return",
            "final_mean": round(mean, 3), "final_ci_low": round(mean_low, 3), "final_ci_high": round(mean_high, 3),
            "final_iqm": round(iqm, 3), "iqm_ci_low": round(iqm_low, 3), "iqm_ci_high": round(iqm_high, 3),
            "final_std": round(float(np.std(finals, ddof=1)), 3) if len(finals) > 1 else "",
            "queries_asked_min": min(asked), "queries_asked_max": max(asked),
            "budget_spent": "" if scheme == "sac" else all(a == members[0].budget for a in asked),
            "sessions_to_spend": round(float(np.mean([c[-1]["sessions"] for c in curves])), 1),
            "onpolicy_accuracy_mean": round(float(np.nanmean(accuracy)), 4) if np.isfinite(accuracy).any() else "",
            "onpolicy_accuracy_final": round(float(np.nanmean([c[-1]["onpolicy_accuracy"] for c in curves])), 4)
            if scheme != "sac" else "",
            "duo_p_improvement": "", "duo_p_low": "", "duo_p_high": "",
            # the mechanism on pairs no label or candidate touched (issue 37; runs since then)
            **{f"{key}_mean": mean_or_blank([run_accuracy(c, key=key) for c in curves]) if scheme != "sac" else ""
               for key in ("onpolicy_rank_corr", "heldout_accuracy", "heldout_rank_corr")},
            "p_over_duo": "", "p_over_duo_low": "", "p_over_duo_high": "",
            "p_over_qpa": "", "p_over_qpa_low": "", "p_over_qpa_high": "",
        }
        duo = [m for (p, e, lab), m in grouped.items() if e == env and lab == "duo"]
        if scheme not in ("duo", "sac") and duo:  # DUO's probability of improvement over this row
            p, low, high = probability_of_improvement(final_scores(duo[0]), finals)
            row |= {"duo_p_improvement": round(p, 3), "duo_p_low": round(low, 3), "duo_p_high": round(high, 3)}
        if part == "methods":  # against the float32 comparators of the same part and task
            for name, comparator in (("p_over_duo", "duo"), ("p_over_qpa", "qpa")):
                other = grouped.get((part, env, method_run(env, comparator, 0).label), [])
                if other and members[0].scheme != comparator:
                    p, low, high = probability_of_improvement(finals, final_scores(other))
                    row |= {name: round(p, 3), f"{name}_low": round(low, 3), f"{name}_high": round(high, 3)}
        summary.append(row)
    write_csv("summary.csv", summary, empty_header="part")
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=2))
    plot(grouped)
    return summary


def mean_or_blank(values: list[float]) -> float | str:
    """The mean of the finite values, rounded; blank where there is none (runs from before a column)."""
    finite = [v for v in values if np.isfinite(v)]
    return round(float(np.mean(finite)), 4) if finite else ""


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (one method set against several):
    the k-th smallest times (m - k + 1), made monotone, capped at 1; in the input's order."""
    p = np.asarray(p_values, dtype=np.float64)
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate(p[order] * (len(p) - np.arange(len(p)))))
    out = np.empty_like(adjusted)
    out[order] = adjusted
    return [float(x) for x in out]


def verdict(mean_difference: float, p_ahead: float, p_behind: float, alpha: float = 0.05) -> str:
    """The word a comparison earns: resolved only where the corrected one-sided test says so."""
    if p_ahead < alpha:
        return "ahead (resolved)"
    if p_behind < alpha:
        return "behind (resolved)"
    if mean_difference == 0:
        return "no difference"
    return "leans ahead" if mean_difference > 0 else "leans behind"


def methods_comparison(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """Each new method and composition of the methods part against its two comparators, DUO and
    QPA at DUO's pace (float32 both, same part): seed by seed (the seeds share their first 5000
    steps on one host), the mean difference, the seeds ahead, the one-sided sign-flip p of being
    ahead and of being behind, both Holm-corrected over the two comparators, and the verdict
    (`verdict`). A row decides the default only where it is ahead, resolved, of both."""
    rows = []
    for env in METHOD_TASKS:
        comparators = {name: grouped.get(("methods", env, method_run(env, name, 0).label), []) for name in ("duo", "qpa")}
        for (part, e, label), members in grouped.items():
            if part != "methods" or e != env or members[0].scheme in comparators:
                continue
            row = {"env": env, "method": members[0].scheme, "seeds": len(members),
                   "mean": round(float(np.mean(final_scores(members))), 1)}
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
                row |= {f"{name}_seeds": stats["seeds"], f"{name}_differences": stats["differences"],
                        f"{name}_mean_difference": stats["mean_difference"], f"{name}_wins": stats["wins"],
                        f"{name}_first_5000_steps_shared": stats["first_5000_steps_shared"],
                        f"{name}_holm_p_ahead": round(p_ahead, 4), f"{name}_holm_p_behind": round(p_behind, 4),
                        f"{name}_verdict": verdict(float(d.mean()), p_ahead, p_behind)}
            row["decides_default"] = all(row.get(f"{name}_verdict") == "ahead (resolved)" for name in comparators)
            rows.append(row)
    write_csv("methods.csv", rows, empty_header="env")
    return rows


def methods_lines(rows: list[dict]) -> str:
    lines = ["| env | method | seeds | final return, mean | - DUO per seed | vs DUO (Holm) | - QPA at DUO's pace per seed "
             "| vs QPA (Holm) | changes the default |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        cells = []
        for name in ("duo", "qpa"):
            if f"{name}_verdict" not in r:
                cells += ["-", "-"]
                continue
            cells += [r[f"{name}_differences"], f"{r[f'{name}_verdict']}: mean {r[f'{name}_mean_difference']:+.0f}, "
                      f"p ahead {r[f'{name}_holm_p_ahead']:.3f}, p behind {r[f'{name}_holm_p_behind']:.3f}"]
        lines.append(f"| {r['env']} | {r['method']} | {r['seeds']} | {r['mean']:.0f} | {' | '.join(cells)} | "
                     f"{'yes' if r['decides_default'] else 'no'} |")
    if not rows:
        lines.append("| no method run has finished yet | | | | | | | | |")
    return "\n".join(lines)


def _seeds_text(seeds: tuple[int, ...]) -> str:
    contiguous = seeds == tuple(range(seeds[0], seeds[-1] + 1))
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    return f"seeds {seeds[0]}-{seeds[-1]}" if contiguous else "seeds " + ", ".join(map(str, seeds))


def status_lines(seeds: tuple[int, ...] = SEEDS) -> str:
    """What is finished, part by part (and task by task for the spread), and what a part waits for:
    the README's status, counted rather than written by hand."""
    rows = []
    for part in PARTS:
        if part == "spread":
            for env in TASKS.values():
                per_session = duo_spread(env)
                if per_session is None and env not in ("walker_walk", "cheetah_run"):
                    continue  # the further tasks' spread runs are counted once their duo runs are in
                runs = [r for r in plan(["spread"], list(seeds)) if r.env == env and r.part == "spread"]
                note = f"{per_session} a session" if per_session else "waits for the task's five duo runs"
                rows.append((f"spread, {env}", runs, len(BASELINES) * len(seeds), note))
        elif part == "best":
            best = best_variant()
            rows.append((part, plan([part], list(seeds)), len(seeds),
                         f"{best} on cheetah_run" if best else "waits for all the variants' runs"))
        elif part == "headline":
            best = best_composition()
            rows.append((part, plan([part], list(seeds)), 3 * len(HEADLINE_SEEDS),
                         f"seeds 5-9 of {best}, duo and qpa on walker_walk" if best
                         else "waits for the compositions' five seeds on walker_walk"))
        else:
            runs = plan([part], list(seeds))
            rows.append((part, runs, len(runs), ""))
    lines = ["| part | runs finished | which, or what it waits for |", "| --- | --- | --- |"]
    for name, runs, total, note in rows:
        done = [r for r in runs if r.result.exists()]
        if done and len(done) < total:  # which seeds of which scheme
            by_seeds: dict[tuple[int, ...], list[str]] = {}
            several_tasks = len({r.env for r in runs}) > 1  # the control part reruns duo on two
            for env, scheme in dict.fromkeys((r.env, r.scheme) for r in runs):
                finished = tuple(r.seed for r in done if (r.env, r.scheme) == (env, scheme))
                if finished:
                    label = "SAC" if scheme == "sac" else scheme
                    by_seeds.setdefault(finished, []).append(f"{label} on {env}" if several_tasks else label)
            which = "; ".join(f"{_seeds_text(k)} of {', '.join(v)}" for k, v in by_seeds.items())
            note = f"{note}; {which}" if note else which
        lines.append(f"| {name} | {len(done)} of {total} | {note} |")
    return "\n".join(lines)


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
        row = {"env": env, "scheme": spread[0].scheme, "per_session": spread[0].per_session,
               "seeds": len(spread), "burst_seeds": len(burst),
               "metric": "success rate" if "-" in env else "return",
               "burst_mean": round(float(np.mean(final_scores(burst))), 3),
               "spread_mean": round(float(np.mean(final_scores(spread))), 3),
               "duo_mean": round(float(np.mean(final_scores(duo))), 3),
               "burst_accuracy": accuracy(burst), "spread_accuracy": accuracy(spread), "duo_accuracy": accuracy(duo)}
        for name, (x, y) in (("spread_p", (spread, burst)), ("duo_p", (duo, spread))):
            p, low, high = probability_of_improvement(final_scores(x), final_scores(y))
            row |= {name: round(p, 3), f"{name}_low": round(low, 3), f"{name}_high": round(high, 3)}
        # seed by seed, as in paired.csv: the spread run against the same seed at 20 a session,
        # and duo's seed against the spread run: duo's own run, or its rerun on a later host (the
        # control part) where that one, not duo's own, shared the spread run's first 5000 steps
        reruns = {r.seed: r for r in grouped.get(("control", env, "duo, rerun"), [])}
        spread_start = {r.seed: return_at(r, 5000) for r in spread}
        duo_beside = [reruns[r.seed] if r.seed in reruns and r.seed in spread_start
                      and return_at(r, 5000) != spread_start[r.seed]
                      and return_at(reruns[r.seed], 5000) == spread_start[r.seed] else r for r in duo]
        for name, (x, y) in (("spread_minus_burst", (spread, burst)), ("duo_minus_spread", (duo_beside, spread))):
            _, stats = paired_stats(x, y, env, min_seeds=1) or (None, {})
            row |= {f"{name}_{key}": stats.get(key, "") for key in
                    ("differences", "mean_difference", "wins", "sign_flip_p", "first_5000_steps_shared",
                     "seeds_compared", "other_host_seeds", "one_host_pairs", "one_host_wins")}
        rows.append(row)
    write_csv("spread.csv", rows, empty_header="env")
    return rows


def spread_lines(rows: list[dict]) -> str:
    def p(row: dict, name: str) -> str:
        if math.isnan(row[name]):
            return "-"
        return f"{row[name]:.2f} [{row[f'{name}_low']:.2f}, {row[f'{name}_high']:.2f}]"

    lines = ["| env | baseline | per session at DUO's spread | seeds | final return (success on Meta-World): 20 a session | at DUO's spread "
             "| P(spread > 20 a session) | on-policy accuracy: 20 a session, spread (DUO's) | DUO's final return "
             "| P(DUO > spread) | spread - 20 a session, per seed (sign-flip p; * did not share its start) "
             "| DUO - spread, per seed (sign-flip p; * did not share its start) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]

    def seeds(row: dict, name: str) -> str:
        if not row[f"{name}_differences"]:
            return "-"
        # a pair that did not share its first 5000 steps (it crossed hosts) is starred
        other = set(str(row[f"{name}_other_host_seeds"]).split())
        marked = " ".join(d + ("*" if seed in other else "") for d, seed in
                          zip(row[f"{name}_differences"].split(), str(row[f"{name}_seeds_compared"]).split()))
        # one pair's p (0.5 or 1) says nothing
        p = f"p {row[f'{name}_sign_flip_p']:.3f}" if " " in row[f"{name}_differences"] else ""
        pairs = row[f"{name}_one_host_pairs"]
        one_host = f"one host: {row[f'{name}_one_host_wins']} of {pairs} ahead" if other and pairs else ""
        note = "; ".join(x for x in (p, one_host) if x)
        return marked + (f" ({note})" if note else "")

    for r in rows:
        d = 2 if r["metric"] == "success rate" else 0
        lines.append(f"| {r['env']} | {r['scheme']} | {r['per_session']} | {r['seeds']} | {r['burst_mean']:.{d}f} | "
                     f"{r['spread_mean']:.{d}f} | {p(r, 'spread_p')} | {r['burst_accuracy']:.3f}, "
                     f"{r['spread_accuracy']:.3f} ({r['duo_accuracy']:.3f}) | {r['duo_mean']:.{d}f} | {p(r, 'duo_p')} | "
                     f"{seeds(r, 'spread_minus_burst')} | {seeds(r, 'duo_minus_spread')} |")
    if not rows:
        lines.append("| no spread run has finished yet | | | | | | | | | | | |")
    return "\n".join(lines)


SPREAD_PAIRS = (("duo_minus_spread", "DUO - baseline at DUO's pace"),
                ("spread_minus_burst", "at DUO's pace - at 20 a session"))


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
                points.append({"env": row["env"], "scheme": row["scheme"], "comparison": name, "seed": int(seed),
                               "difference": float(d), "same_start": seed not in other})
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
                    ax.scatter([x], [p["difference"]], s=36, color=f"C{k}",
                               facecolors=f"C{k}" if p["same_start"] else "none")
                    ax.annotate(str(p["seed"]), (x, p["difference"]), fontsize=7, xytext=(3, 3),
                                textcoords="offset points")
                if mine:
                    ax.hlines(np.mean([p["difference"] for p in mine]), k - 0.3, k + 0.3, color=f"C{k}", lw=2)
            ax.set_xticks(range(len(schemes)), schemes)
            ax.set(title=f"{env}: {title}", ylabel=f"difference in final {metric}")
            ax.grid(alpha=0.3, axis="y")
    fig.suptitle("spread pairs seed by seed (label: seed; filled: the pair shared its start; "
                 "hollow: it did not; bar: mean)", fontsize=10)
    fig.tight_layout()
    fig.savefig(RESULTS / "spread-pairs.png", dpi=110)
    plt.close(fig)


def across_tasks(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """The schemes over all tasks at once, as rliable aggregates: each run's final return as a
    fraction of SAC's mean on the true reward on its task (a Meta-World success rate as it is),
    the IQM and mean of those scores pooled over tasks, and DUO's probability of improvement
    averaged over tasks, with 95% stratified-bootstrap intervals (each task's seeds resampled
    within the task). A task counts once every main scheme has all its seeds there; DUO's best
    variant counts on the tasks where it ran (walker_walk among the variants, cheetah_run as
    `best`)."""
    from scipy import stats

    tasks = [(part, env) for part, env in TASKS.items()
             if all(len(grouped.get((part, env, "SAC, true reward" if s == "sac" else s), [])) >= len(SEEDS)
                    for s in MAIN_SCHEMES)]
    if not tasks:
        return []

    def normalised(members: list[Run], part: str, env: str) -> np.ndarray:
        return final_scores(members) / sac_scale(grouped, part, env)

    cells = {scheme: {env: normalised(grouped[(part, env, scheme)], part, env) for part, env in tasks}
             for scheme in MAIN_SCHEMES if scheme != "sac"}
    best = best_variant()
    if best:
        cells[f"{best} (DUO's best variant)"] = {
            env: normalised(members, main, env) for (part, env, label), members in grouped.items()
            for main, e in tasks if e == env and label == best and part in ("variants", "best")
            and len(members) >= len(SEEDS)}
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
        row = {"scheme": scheme, "tasks": ",".join(per_task), "runs": len(pooled),
               "iqm": round(float(stats.trim_mean(pooled, 0.25)), 3),
               "iqm_low": round(float(np.percentile(iqm_draws, 2.5)), 3),
               "iqm_high": round(float(np.percentile(iqm_draws, 97.5)), 3),
               "mean": round(float(pooled.mean()), 3), "mean_low": round(float(np.percentile(mean_draws, 2.5)), 3),
               "mean_high": round(float(np.percentile(mean_draws, 97.5)), 3),
               "duo_p": "", "duo_p_low": "", "duo_p_high": ""}
        if scheme != "duo":
            duo, duo_draws = cells["duo"], resample(cells["duo"])
            p = np.mean([poi(duo[env], per_task[env]) for env in per_task])
            p_draws = np.mean([poi(duo_draws[env], draws[env]) for env in per_task], axis=0)
            row |= {"duo_p": round(float(p), 3), "duo_p_low": round(float(np.percentile(p_draws, 2.5)), 3),
                    "duo_p_high": round(float(np.percentile(p_draws, 97.5)), 3)}
        rows.append(row)
    write_csv("across.csv", rows)
    return rows


def across_lines(rows: list[dict]) -> str:
    lines = ["| scheme | tasks | runs | final return as a fraction of SAC's: IQM [95% CI] | mean [95% CI] | "
             "P(DUO > this), averaged over tasks [95% CI] |", "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        p = "" if r["duo_p"] == "" else f"{r['duo_p']:.2f} [{r['duo_p_low']:.2f}, {r['duo_p_high']:.2f}]"
        lines.append(f"| {r['scheme']} | {r['tasks'].replace(',', ', ')} | {r['runs']} | {r['iqm']:.2f} "
                     f"[{r['iqm_low']:.2f}, {r['iqm_high']:.2f}] | {r['mean']:.2f} [{r['mean_low']:.2f}, "
                     f"{r['mean_high']:.2f}] | {p} |")
    if not rows:
        lines.append("| no task has all its main runs yet | | | | | |")
    return "\n".join(lines)


def sign_flip_p(differences: np.ndarray) -> float:
    """One-sided p-value of a paired comparison: the share of the 2^n ways of flipping the
    differences' signs (each pair's two runs exchangeable if the schemes do not differ) whose mean
    is at least the observed one; exact up to 16 pairs, from 100,000 random patterns beyond."""
    d = np.asarray(differences, dtype=np.float64)
    if len(d) <= 16:
        signs = 1 - 2 * ((np.arange(2 ** len(d))[:, None] >> np.arange(len(d))) & 1)  # every +-1 pattern
    else:
        signs = np.random.default_rng(0).choice([-1.0, 1.0], size=(100_000, len(d)))
    return float(np.mean((signs * d).mean(axis=1) >= d.mean() - 1e-12))


def sac_scale(grouped: dict[tuple[str, str, str], list[Run]], part: str, env: str) -> float | None:
    """What a task's scores are divided by to pool tasks: SAC's mean final return on the true
    reward (None until all its seeds are in); 1 for a Meta-World success rate."""
    if "-" in env:
        return 1.0
    sac = grouped.get((part, env, "SAC, true reward"), [])
    return float(np.mean(final_scores(sac))) if len(sac) >= len(SEEDS) else None


def return_at(run: Run, step: int) -> float:
    return next((p["eval_return"] for p in read_curve(run.result) if p["step"] == step), math.nan)


def paired_stats(a: list[Run], b: list[Run], env: str, min_seeds: int = 2) -> tuple[np.ndarray, dict] | None:
    """a's final scores minus b's, seed by seed over the seeds both have: the differences (as an
    array and as text), their mean with a 95% bootstrap interval over seeds, the seeds a wins,
    the exact one-sided sign-flip p-value, and whether each pair's evaluations at 5000 steps
    are equal (the two runs shared their start, so the pairing was exact). None below
    `min_seeds` common seeds."""
    x, y = {r.seed: r for r in a}, {r.seed: r for r in b}
    seeds = sorted(set(x) & set(y))
    if len(seeds) < min_seeds:
        return None
    d = final_scores([x[s] for s in seeds]) - final_scores([y[s] for s in seeds])
    digits = 3 if "-" in env else 1
    low = high = math.nan
    if len(d) >= 2:
        draws = d[np.random.default_rng(0).integers(0, len(d), (BOOTSTRAP_REPS, len(d)))].mean(axis=1)
        low, high = round(float(np.percentile(draws, 2.5)), digits), round(float(np.percentile(draws, 97.5)), digits)
    shared = [return_at(x[s], 5000) == return_at(y[s], 5000) for s in seeds]
    return d, {"seeds": len(seeds), "differences": " ".join(f"{v:.{2 if '-' in env else 0}f}" for v in d),
               "mean_difference": round(float(d.mean()), digits), "ci_low": low, "ci_high": high,
               "wins": int((d > 0).sum()), "sign_flip_p": round(sign_flip_p(d), 4),
               "first_5000_steps_shared": all(shared),
               # seed by seed: which pairs crossed hosts, and the wins among those that did not
               "seeds_compared": " ".join(map(str, seeds)),
               "other_host_seeds": " ".join(str(s) for s, same in zip(seeds, shared) if not same),
               "one_host_pairs": sum(shared), "one_host_wins": int(sum(v > 0 for v, same in zip(d, shared) if same))}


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
            rows.append({"env": env, "baseline": scheme} | {
                {"wins": "duo_wins"}.get(key, key): value for key, value in stats.items()
                if key in ("seeds", "differences", "mean_difference", "ci_low", "ci_high", "wins", "sign_flip_p",
                           "first_5000_steps_shared")})
            if (scale := sac_scale(grouped, part, env)) is not None:
                pooled.setdefault(scheme, []).append((env, d / scale))
    for scheme, parts in pooled.items():
        if len(parts) < 2:
            continue
        d = np.concatenate([x for _, x in parts])
        rng = np.random.default_rng(0)  # stratified: each task's seeds resampled within the task
        draws = np.concatenate([x[rng.integers(0, len(x), (BOOTSTRAP_REPS, len(x)))] for _, x in parts], axis=1).mean(1)
        rows.append({"env": "all: " + ", ".join(env for env, _ in parts), "baseline": scheme, "seeds": len(d),
                     "differences": "", "mean_difference": round(float(d.mean()), 3),
                     "ci_low": round(float(np.percentile(draws, 2.5)), 3),
                     "ci_high": round(float(np.percentile(draws, 97.5)), 3),
                     "duo_wins": int((d > 0).sum()), "sign_flip_p": round(sign_flip_p(d), 4),
                     "first_5000_steps_shared": ""})
    for env in dict.fromkeys(r["env"] for r in rows):  # DUO is set against several baselines: Holm per task
        family = [r for r in rows if r["env"] == env]
        for r, adjusted in zip(family, holm([r["sign_flip_p"] for r in family])):
            r["holm_p"] = round(adjusted, 4)
    write_csv("paired.csv", rows, empty_header="env")
    return rows


def paired_lines(rows: list[dict]) -> str:
    lines = ["| env | baseline | seeds | first 5000 steps shared | DUO - baseline per seed | mean [95% CI] | "
             "DUO better on | sign-flip p (one-sided) | Holm-corrected over the task's baselines |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        shared = {True: "yes", False: "no", "": ""}[r["first_5000_steps_shared"]]
        pooled = r["env"].startswith("all")
        lines.append(f"| {r['env']} | {r['baseline']} | {r['seeds']} | {shared} | {r['differences'] or '-'} | "
                     f"{r['mean_difference']:.{2 if pooled else 0}f} [{r['ci_low']:.{2 if pooled else 0}f}, "
                     f"{r['ci_high']:.{2 if pooled else 0}f}]{' of SAC' if pooled else ''} | "
                     f"{r['duo_wins']} of {r['seeds']} | {r['sign_flip_p']:.3f} | {r['holm_p']:.3f} "
                     f"({'resolved' if r['holm_p'] < 0.05 else 'leans'}) |")
    if not rows:
        lines.append("| no pair of runs yet | | | | | | | | |")
    return "\n".join(lines)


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
        variants = {scheme: {r.seed: r for (part, e, label), members in grouped.items()
                             if e == env and label == scheme and part in ("variants", "best") for r in members}
                    for scheme in VARIANTS}
        for seed in SEEDS:
            if seed not in rerun and not (seed in duo and any(seed in runs for runs in variants.values())):
                continue
            row = {"env": env, "seed": seed,
                   "duo": float(final_scores([duo[seed]])[0]) if seed in duo else math.nan,
                   "duo_rerun": float(final_scores([rerun[seed]])[0]) if seed in rerun else math.nan,
                   "rerun_shares_duos_start": seed in rerun and seed in duo
                                              and return_at(duo[seed], 5000) == return_at(rerun[seed], 5000)}
            for scheme in VARIANTS:
                run = variants[scheme].get(seed)
                # set beside the duo run of its host: the rerun, or duo's own run, whichever shared its start
                beside = next((r for r in (rerun.get(seed), duo.get(seed)) if run and r
                               and return_at(r, 5000) == return_at(run, 5000)), None)
                row[scheme] = float(final_scores([run])[0]) if run else math.nan
                row[f"{scheme}_shares_duos_start"] = beside is not None
                row[f"{scheme}_is_duos_curve"] = beside is not None and filecmp.cmp(run.result, beside.result,
                                                                                   shallow=False)
            rows.append(row)
    write_csv("control.csv", rows, empty_header="env")
    return rows


def control_lines(rows: list[dict]) -> str:
    def cell(row: dict, scheme: str) -> str:
        if math.isnan(row[scheme]):
            return "-"
        return f"{row[scheme]:.0f}" + (" (= duo)" if row[f"{scheme}_is_duos_curve"] else
                                       "" if row[f"{scheme}_shares_duos_start"] else " (other host)")

    lines = ["| env | seed | duo | duo again, a later host | " + " | ".join(VARIANTS) + " |",
             "| --- | --- | --- | --- | " + " | ".join("---" for _ in VARIANTS) + " |"]
    for r in rows:
        duo, again = ("-" if math.isnan(r[k]) else f"{r[k]:.0f}" for k in ("duo", "duo_rerun"))
        lines.append(f"| {r['env']} | {r['seed']} | {duo} | {again} | " + " | ".join(cell(r, v) for v in VARIANTS) + " |")
    if not rows:
        lines.append("| no control run has finished yet | | | | " + " | ".join("" for _ in VARIANTS) + " |")
    return "\n".join(lines)


ADOPT_P = 0.75  # the bar a variant must clear against duo to become the default (see variant_decisions)


def variant_decisions(grouped: dict[tuple[str, str, str], list[Run]]) -> list[dict]:
    """Item 4's decisions, by a rule fixed before any variant had run: a variant replaces the
    paper-faithful `duo` as the default only if it is the best variant on walker_walk (highest mean
    final return), its probability of improvement over duo there is at least ADOPT_P with the
    interval's low end above 0.5, and on cheetah_run (where it was not chosen) that probability is
    at least 0.5. Anything less keeps duo the default and the variant a named option. Also written:
    each variant's mean on-policy accuracy beside duo's, the mechanism the variant is meant to help."""
    best = best_variant()
    duo, cheetah_duo = grouped.get(("walker", "walker_walk", "duo"), []), grouped.get(("cheetah", "cheetah_run", "duo"), [])
    duo_accuracy = round(float(np.nanmean([run_accuracy(read_curve(r.result)) for r in duo])), 4) if duo else ""
    rows = []
    for scheme in VARIANTS:
        members = grouped.get(("variants", "walker_walk", scheme), [])
        row: dict = {"variant": scheme, "walker_seeds": len(members), "walker_mean": "", "walker_p": "",
                     "walker_p_low": "", "walker_p_high": "", "onpolicy_accuracy_mean": "",
                     "duo_onpolicy_accuracy_mean": "", "cheetah_seeds": 0, "cheetah_mean": "", "cheetah_p": "",
                     "cheetah_p_low": "", "cheetah_p_high": "", "decision": ""}
        walker_low = math.nan
        if members and duo:
            p, walker_low, high = probability_of_improvement(final_scores(members), final_scores(duo))
            row |= {"walker_mean": round(float(np.mean(final_scores(members))), 1), "walker_p": round(p, 3),
                    "walker_p_low": round(walker_low, 3), "walker_p_high": round(high, 3),
                    "onpolicy_accuracy_mean": round(float(np.nanmean([run_accuracy(read_curve(r.result))
                                                                      for r in members])), 4),
                    "duo_onpolicy_accuracy_mean": duo_accuracy}
        cheetah = grouped.get(("best", "cheetah_run", scheme), [])
        if cheetah and cheetah_duo:
            p, low, high = probability_of_improvement(final_scores(cheetah), final_scores(cheetah_duo))
            row |= {"cheetah_seeds": len(cheetah), "cheetah_mean": round(float(np.mean(final_scores(cheetah))), 1),
                    "cheetah_p": round(p, 3), "cheetah_p_low": round(low, 3), "cheetah_p_high": round(high, 3)}
        if len(duo) < len(SEEDS):
            row["decision"] = f"waits: duo has {len(duo)} of {len(SEEDS)} seeds on walker_walk"
        elif len(members) < len(SEEDS):
            row["decision"] = f"waits: {len(members)} of {len(SEEDS)} seeds on walker_walk"
        elif best is None:
            row["decision"] = "waits for the other variants' seeds"
        elif scheme != best:
            row["decision"] = f"stays a named variant: {best} has the higher mean on walker_walk"
        elif not (row["walker_p"] >= ADOPT_P and walker_low > 0.5):  # the interval's end unrounded
            row["decision"] = (f"stays a named variant: P(> duo) {row['walker_p']:.2f} [{row['walker_p_low']:.2f}, "
                               f"{row['walker_p_high']:.2f}] on walker_walk does not clear {ADOPT_P} with a low end above 0.5")
        elif row["cheetah_seeds"] < len(SEEDS) or len(cheetah_duo) < len(SEEDS):
            row["decision"] = "clears the bar on walker_walk; waits for its cheetah_run seeds"
        elif row["cheetah_p"] < 0.5:
            row["decision"] = f"stays a named variant: better on walker_walk, not on cheetah_run (P {row['cheetah_p']:.2f})"
        else:
            row["decision"] = "becomes the default: clears the bar on walker_walk and holds on cheetah_run"
        rows.append(row)
    write_csv("variants.csv", rows)
    return rows


def variant_lines(rows: list[dict]) -> str:
    def p(row: dict, task: str) -> str:
        if row[f"{task}_p"] == "" or math.isnan(row[f"{task}_p"]):  # none yet, or one seed: no interval
            return "-"
        return f"{row[f'{task}_p']:.2f} [{row[f'{task}_p_low']:.2f}, {row[f'{task}_p_high']:.2f}]"

    def mean(value: float | str) -> str:
        return "-" if value == "" else f"{value:.0f}"

    lines = ["| variant | walker_walk seeds | final return | P(variant > duo) | on-policy accuracy (duo's) | "
             "cheetah_run seeds | final return | P(variant > duo) | decision |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        accuracy = ("-" if r["onpolicy_accuracy_mean"] == ""
                    else f"{r['onpolicy_accuracy_mean']:.3f} ({r['duo_onpolicy_accuracy_mean']:.3f})")
        lines.append(f"| {r['variant']} | {r['walker_seeds']} | {mean(r['walker_mean'])} | {p(r, 'walker')} | "
                     f"{accuracy} | {r['cheetah_seeds']} | {mean(r['cheetah_mean'])} | {p(r, 'cheetah')} | "
                     f"{r['decision']} |")
    return "\n".join(lines)


def run_accuracy(curve: list[dict], until_step: int | None = None, key: str = "onpolicy_accuracy") -> float:
    """A run's mean on-policy accuracy (or another mechanism column, `key`) over its evaluations
    after its first label (up to `until_step`), as the summary's `onpolicy_accuracy_mean`; nan
    where it has none."""
    values = [p[key] for p in curve if p["queries"] > 0 and np.isfinite(p[key])
              and (until_step is None or p["step"] <= until_step)]
    return float(np.mean(values)) if values else math.nan


def rank_correlation(x: np.ndarray, y: np.ndarray, seed: int = 0) -> tuple[float, float, float, float]:
    """Spearman's rho between paired values, its 95% percentile bootstrap interval (resampling
    the pairs) and its p-value; nans with fewer than four pairs."""
    from scipy import stats

    if len(x) < 4 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan, math.nan, math.nan, math.nan
    result = stats.spearmanr(x, y)
    rng = np.random.default_rng(seed)
    draws = [stats.spearmanr(x[i], y[i]).statistic if np.ptp(x[i]) and np.ptp(y[i]) else math.nan
             for i in rng.integers(0, len(x), (BOOTSTRAP_REPS, len(x)))]  # a draw of one repeated run has no rho
    low, high = np.nanpercentile(draws, [2.5, 97.5])
    return float(result.statistic), float(low), float(high), float(result.pvalue)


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
        metaworld = "-" in env
        half = TOTAL_STEPS // 2
        score = lambda p: p["success"] if metaworld else p["eval_return"]  # noqa: E731
        mean_acc = np.array([run_accuracy(c) for _, c in runs])
        early_acc = np.array([run_accuracy(c, half) for _, c in runs])
        final = np.array([score(c[-1]) for _, c in runs])
        at_half = np.array([next((score(p) for p in c if p["step"] >= half), math.nan) for _, c in runs])
        row = {"env": env, "runs": len(runs), "metric": "success rate" if metaworld else "return"}
        heldout_acc = np.array([run_accuracy(c, key="heldout_accuracy") for _, c in runs])
        row["heldout_runs"] = int(np.isfinite(heldout_acc).sum())
        for name, x, y in (("mean_accuracy_vs_final", mean_acc, final),
                           ("heldout_accuracy_vs_final", heldout_acc, final),
                           ("early_accuracy_vs_final", early_acc, final),
                           ("early_accuracy_vs_half_time", early_acc, at_half)):
            keep = np.isfinite(x) & np.isfinite(y)
            rho, low, high, p = rank_correlation(x[keep], y[keep])
            row |= {f"{name}_rho": round(rho, 3), f"{name}_low": round(low, 3), f"{name}_high": round(high, 3),
                    f"{name}_p": float(f"{p:.2g}") if np.isfinite(p) else math.nan}
        within = []
        for label in dict.fromkeys(labels[env]):
            picked = np.array([x == label for x in labels[env]]) & np.isfinite(mean_acc) & np.isfinite(final)
            if picked.sum() >= len(SEEDS):
                within.append(f"{label} {rank_correlation(mean_acc[picked], final[picked])[0]:.2f}")
        row["within_schemes"] = "; ".join(within)
        rows.append(row)
        plot_mechanism(env, runs, mean_acc, final, row)
    write_csv("mechanism.csv", rows, empty_header="env")
    return rows


def plot_mechanism(env: str, runs: list[tuple[str, list[dict]]], accuracy: np.ndarray, final: np.ndarray,
                   row: dict) -> None:
    """One point per preference run: its mean on-policy accuracy against its final score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    schemes = list(dict.fromkeys(scheme for scheme, _ in runs))
    for scheme in schemes:
        picked = np.array([s == scheme for s, _ in runs])
        ax.scatter(accuracy[picked], final[picked], label=f"{scheme} ({picked.sum()})", s=28)
    ax.set(xlabel="reward's accuracy on fresh on-policy pairs (mean over the run, after the first label)",
           ylabel=f"final {row['metric']}",
           title=f"{env}: Spearman rho {row['mean_accuracy_vs_final_rho']:.2f} "
                 f"[{row['mean_accuracy_vs_final_low']:.2f}, {row['mean_accuracy_vs_final_high']:.2f}], "
                 f"{row['runs']} runs")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / f"mechanism-{env}.png", dpi=110)
    plt.close(fig)


def mechanism_lines(rows: list[dict]) -> str:
    def cell(row: dict, name: str) -> str:
        rho = row[f"{name}_rho"]
        return "-" if not np.isfinite(rho) else (
            f"{rho:.2f} [{row[f'{name}_low']:.2f}, {row[f'{name}_high']:.2f}], p {row[f'{name}_p']:.2g}")

    lines = ["| env | preference runs | mean on-policy accuracy vs final | first-half accuracy vs final | "
             "first-half accuracy vs half-time | mean accuracy vs final within each scheme's seeds | "
             "held-out accuracy vs final (runs with it) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        lines.append(f"| {row['env']} | {row['runs']} | {cell(row, 'mean_accuracy_vs_final')} | "
                     f"{cell(row, 'early_accuracy_vs_final')} | {cell(row, 'early_accuracy_vs_half_time')} | "
                     f"{row['within_schemes'] or '-'} | {cell(row, 'heldout_accuracy_vs_final')} "
                     f"({row['heldout_runs']}) |")
    return "\n".join(lines)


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
        metric, metric_name = ("success", "success rate") if "-" in env else ("eval_return", "true return")
        if part in ("variants", "control", "best", "spread"):  # beside DUO and the baselines of the main part
            series = series + [(label, m) for (p, e, label), m in grouped.items()
                               if e == env and p in TASKS and (label == "duo" or part == "spread")]
        fig, axes = plt.subplots(4, 2, figsize=(13, 17))
        (by_steps, by_queries), (accuracy, rank_corr), (accuracy_by_steps, spending), (heldout, heldout_rank) = axes
        for label, members in series:
            curves = [read_curve(r.result) for r in members]
            steps = np.array([p["step"] for p in curves[0]])
            n = min(len(c) for c in curves)
            returns = np.array([[p[metric] for p in c][:n] for c in curves])
            queries = np.array([[p["queries"] for p in c][:n] for c in curves]).mean(0)
            line, = by_steps.plot(steps[:n], returns.mean(0), label=f"{label} (n={len(members)})")
            low, high = _band(returns)
            by_steps.fill_between(steps[:n], low, high, alpha=0.12, color=line.get_color())
            if members[0].scheme == "sac":
                continue  # SAC asks nothing and has no learned reward
            style = dict(color=line.get_color(), marker=".")
            by_queries.plot(queries, returns.mean(0), **style)
            spending.plot(steps[:n], queries, **style)
            for ax, x, key in ((accuracy, queries, "onpolicy_accuracy"), (rank_corr, queries, "onpolicy_rank_corr"),
                               (accuracy_by_steps, steps[:n], "onpolicy_accuracy"),
                               (heldout, queries, "heldout_accuracy"), (heldout_rank, queries, "heldout_rank_corr")):
                values = np.array([[p[key] for p in c][:n] for c in curves])
                if np.isfinite(values).any():
                    ax.plot(x, np.nanmean(values, 0), **style)
                    low, high = _band(values)
                    ax.fill_between(x, low, high, alpha=0.12, color=line.get_color())
        by_steps.set(xlabel="environment steps", ylabel=f"{metric_name} (deterministic evaluation)",
                     title=f"{env}: {part}, budget {BUDGET} (band: 95% bootstrap CI of the mean)")
        by_queries.set(xlabel="queries asked so far", ylabel=metric_name, title="the same runs against queries asked")
        accuracy.set(xlabel="queries asked so far", ylabel="accuracy on fresh on-policy pairs",
                     title="the reward where the policy goes: preference accuracy")
        rank_corr.set(xlabel="queries asked so far", ylabel="Spearman rank correlation",
                      title="predicted against true per-step reward, on-policy")
        accuracy_by_steps.set(xlabel="environment steps", ylabel="accuracy on fresh on-policy pairs",
                              title="the same accuracy against steps: how the reward ages")
        spending.set(xlabel="environment steps", ylabel="queries asked so far (mean over seeds)",
                     title="when the budget is spent")
        heldout.set(xlabel="queries asked so far", ylabel="accuracy on held-out pairs",
                    title="held out: pairs from rollouts no label or candidate touched (runs since issue 37)")
        heldout_rank.set(xlabel="queries asked so far", ylabel="Spearman rank correlation",
                         title="held out: predicted against true per-step reward")
        for ax in axes.flat:
            ax.grid(alpha=0.3)
        by_steps.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(RESULTS / f"{part}-{env}.png", dpi=110)
        plt.close(fig)


def _band(values: np.ndarray, reps: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """A 95% bootstrap interval of the mean over seeds (rows), point by point."""
    rng = np.random.default_rng(0)
    if len(values) < 2:
        return values[0], values[0]
    draws = rng.integers(0, len(values), size=(reps, len(values)))
    means = np.nanmean(values[draws], axis=1)
    return np.nanpercentile(means, 2.5, axis=0), np.nanpercentile(means, 97.5, axis=0)


def markdown(summary: list[dict]) -> str:
    lines = ["| part | env | run | seeds | final return, mean [95% CI] | IQM [95% CI] | queries asked | "
             "on-policy accuracy (mean over the run) | P(DUO > this) [95% CI] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in summary:
        digits = 2 if s["metric"] == "success rate" else 0
        fmt = lambda v: "-" if v in ("", None) or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"  # noqa: E731
        asked = "-" if s["scheme"] == "sac" else (
            f"{s['queries_asked_min']}" if s["queries_asked_min"] == s["queries_asked_max"]
            else f"{s['queries_asked_min']}-{s['queries_asked_max']}")
        p = "" if s["duo_p_improvement"] == "" else (
            "-" if math.isnan(s["duo_p_improvement"]) else
            f"{s['duo_p_improvement']:.2f} [{s['duo_p_low']:.2f}, {s['duo_p_high']:.2f}]")
        accuracy = "" if s["onpolicy_accuracy_mean"] == "" else f"{s['onpolicy_accuracy_mean']:.3f}"
        lines.append(f"| {s['part']} | {s['env']} | {s['label']} | {s['seeds']} | {fmt(s['final_mean'])} "
                     f"[{fmt(s['final_ci_low'])}, {fmt(s['final_ci_high'])}] | {fmt(s['final_iqm'])} "
                     f"[{fmt(s['iqm_ci_low'])}, {fmt(s['iqm_ci_high'])}] | {asked} | {accuracy} | {p} |")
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


# the pages the tables are written into (between their marker lines), by `--readme`
QUERIES_PAGE = ROOT / "docs" / "benchmarks" / "queries.md"
METHODS_PAGE = ROOT / "docs" / "benchmarks" / "methods.md"


def write_readme(table: str, start: str = README_START, end: str = README_END, path: Path = QUERIES_PAGE) -> None:
    """Put `table` between a docs page's two marker lines (bench-pace writes its own this way)."""
    text = path.read_text()
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{start}\n{table}\n{end}{tail}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default=",".join(PARTS), help="comma-separated, from: " + ", ".join(PARTS))
    parser.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs")
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "bench-queries")
    parser.add_argument("--aggregate-only", action="store_true")
    parser.add_argument("--list", action="store_true", help="print the plan with what is finished, and stop")
    parser.add_argument("--readme", action="store_true",
                        help="also write the tables into docs/benchmarks/queries.md and methods.md")
    parser.add_argument("--saturation", action="store_true",
                        help="count, in each run checkpoint under --runs-dir, the steps whose stored action is "
                             "too near the tanh's bounds for atanh to recover its sample (duo against "
                             "duo-pretanh), and stop")
    args = parser.parse_args()
    if args.saturation:
        print(saturation_lines(args.runs_dir))
        return
    parts, seeds = args.parts.split(","), [int(s) for s in args.seeds.split(",")]
    runs = plan(parts, seeds)
    if args.list:
        for r in runs:
            print(f"{'done' if r.result.exists() else 'todo'}  {r.part:<9} {r.env:<12} {r.name}"
                  + ("" if r.result.exists() else checkpoint_note(r, args.runs_dir)))
        unset = [e for e in TASKS.values() if duo_spread(e) is None]
        waiting = [f"spread: {', '.join(unset)} wait for their duo runs"] if "spread" in parts and unset else []
        waiting += [] if "best" not in parts or best_variant() else ["best: waits for the variants' runs"]
        print(f"{sum(r.result.exists() for r in runs)} of {len(runs)} finished"
              + (f" ({'; '.join(waiting)})" if waiting else ""))
        print(time_left(runs, args.jobs))
        return
    if not args.aggregate_only:
        run_all(parts, seeds, args.jobs, args.max_runs, args.runs_dir)
    # by part, as PARTS orders them (the spread part plans the control reruns among its own runs)
    everything = sorted(plan(list(PARTS), list(SEEDS)), key=lambda r: PARTS.index(r.part))
    summary = aggregate(everything)
    print(markdown(summary))
    unspent = [s for s in summary if s["budget_spent"] is False]
    for s in unspent:
        print(f"[bench-queries] NOT a same-budget comparison: {s['env']} {s['label']} asked "
              f"{s['queries_asked_min']}-{s['queries_asked_max']} of {s['budget']}")
    for s in summary:
        if s["final_step"] < TOTAL_STEPS:
            print(f"[bench-queries] {s['env']} {s['label']}: a run ended at step {s['final_step']}, "
                  f"short of {TOTAL_STEPS}; its final score is not the others'")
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
    print(status_lines())
    if args.readme:
        write_readme(status_lines(), STATUS_START, STATUS_END)
        write_readme(markdown(summary))
        write_readme(mechanism_lines(mechanism), MECHANISM_START, MECHANISM_END)
        write_readme(spread_lines(spread), SPREAD_START, SPREAD_END)
        write_readme(variant_lines(decisions), VARIANTS_START, VARIANTS_END)
        write_readme(across_lines(across), ACROSS_START, ACROSS_END)
        write_readme(paired_lines(paired), PAIRED_START, PAIRED_END)
        write_readme(control_lines(control), CONTROL_START, CONTROL_END)
        write_readme(methods_lines(methods), METHODS_START, METHODS_END, METHODS_PAGE)
    print(f"results: {RESULTS}")


if __name__ == "__main__":
    main()
