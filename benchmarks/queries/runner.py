"""What bench-queries runs and how: the parts' constants, a run (Run), the plan (plan and the
rules that add runs once the runs they follow are in), training one run (execute) and keeping
`--jobs` going (run_all), what a finished run keeps beside its curve (record_machine,
record_answers), where running runs stand (progress, checkpoint_note, time_left), the status
table and the `--saturation` count."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from launcher.processes import ends_with_parent

from . import paths
from .curves import final_scores, read_curve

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
PARTS = (
    "walker",
    "cheetah",
    "spread",
    "variants",
    "control",
    "best",
    "methods",
    "headline",
    "gym",
    "quadruped",
    "drawer",
)
GYM_TASK = "Hopper-v5"  # the gym part's Gymnasium task (issue 41): does the answer for dm_control carry over?
METHODS = ("surf", "rune", "mrn")  # the paper's other baselines, each with its own code's selection
COMPOSITIONS = ("duo+surf", "duo+rune")  # duo+mrn joins them once MRN beats PEBBLE's schemes (mrn_beats_pebble)
METHOD_TASKS = ("walker_walk", "cheetah_run")
HEADLINE_SEEDS = (5, 6, 7, 8, 9)
# duo again, per task, on the host that runs what it is set beside (see plan): walker_walk's
# seeds 1-2 for the variants, 3-4 for the spread runs; cheetah_run's five for its spread runs and
# for the best variant, whose seeds 1-4 ran on another host than duo's
CONTROL = {"walker_walk": (1, 2, 3, 4), "cheetah_run": (0, 1, 2, 3, 4)}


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
    pinned: bool = False  # float32 (--no-bf16) and torch's AVX2 kernels (environment()): the same run on every host

    @property
    def queries_per_session(self) -> int:
        return self.per_session or QUERIES_PER_SESSION

    @property
    def name(self) -> str:
        if self.scheme == "sac":
            return f"sac-s{self.seed}"
        batch = f"-q{self.per_session}" if self.per_session else ""
        return (
            f"{self.scheme}-{self.teacher}-b{self.budget}{batch}-s{self.seed}"
            + ("-rerun" if self.rerun else "")
            + ("-f32" if self.pinned else "")
        )

    @property
    def label(self) -> str:
        if self.scheme == "sac":
            return "SAC, true reward"
        teacher = "" if self.teacher == "oracle" else f", {self.teacher}"
        batch = f", {self.per_session} per session" if self.per_session else ""
        return (
            f"{self.scheme}{teacher}{batch}" + (", rerun" if self.rerun else "") + (", float32" if self.pinned else "")
        )

    @property
    def result(self) -> Path:
        return paths.RESULTS / "runs" / self.env / f"{self.name}.csv"

    def environment(self) -> dict[str, str]:
        """What the trainer's process gets beside this process's environment. A pinned run's
        float32 alone is not the same run on every host: torch's own kernels (its reductions,
        Adam's step) take AVX-512 paths where the CPU has them and sum in another order, and a
        seed's runs part within its first 5000 steps (Hopper's duo seed 0: 53.514855 on an
        AVX2-only host, 53.514876 on an AVX-512 one). ATEN_CPU_CAPABILITY=avx2 gives every
        x86 host with AVX2 torch's AVX2 kernels: that run, on an AVX-512 host, evaluates to the
        AVX2-only host's 53.51485529370147 exactly."""
        return {"ATEN_CPU_CAPABILITY": "avx2"} if self.pinned else {}

    def command(self) -> list[str]:
        scheme, *composed = self.scheme.split("+")  # duo+surf: --scheme duo --surf
        cmd = [
            "--preset",
            "cpu",
            "--env",
            self.env,
            "--scheme",
            scheme,
            "--seed",
            str(self.seed),
            "--threads",
            "1",
            "--no-progress",
            "--steps",
            str(TOTAL_STEPS),
        ]
        cmd += [f"--{name}" for name in composed] + (["--no-bf16"] if self.pinned else [])
        if self.scheme != "sac":
            cmd += [
                "--teacher",
                self.teacher,
                "--budget",
                str(self.budget),
                "--queries-per-session",
                str(self.queries_per_session),
                "--session-every-steps",
                str(SESSION_EVERY),
            ]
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
    pebble = [
        Run(part, env, s, "oracle", BUDGET, seed) for s in ("entropy", "disagreement", "uniform") for seed in SEEDS
    ]
    if mrn is None or not all(r.result.exists() for r in pebble):
        return None
    return all(
        mrn > float(np.mean(final_scores(pebble[i : i + len(SEEDS)]))) for i in range(0, len(pebble), len(SEEDS))
    )


def started(env: str, scheme: str) -> bool:
    """Whether any seed of a methods-part cell has finished. A cell that a rule brought in stays
    once it has: a seed run again can move the rule's means back across its line (MRN's passed
    PEBBLE's by a tenth of a point), and finished runs are data, not to drop from the tables, nor
    a cell to leave half done."""
    return any(method_run(env, scheme, seed).result.exists() for seed in SEEDS)


def compositions(env: str) -> tuple[str, ...]:
    """The DUO compositions the task runs: duo+surf and duo+rune, and duo+mrn where MRN earned it
    (or once it has a finished seed)."""
    return COMPOSITIONS + (("duo+mrn",) if mrn_beats_pebble(env) or started(env, "duo+mrn") else ())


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
    if mrn_beats_pebble(env) is None and not started(env, "duo+mrn"):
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
                helped = helped_duo(env)  # and a qpa+X that has a finished seed stays (started)
                extra = [f"qpa+{x}" for x in METHODS if x in helped or started(env, f"qpa+{x}")]
                runs += [
                    method_run(env, s, seed)
                    for seed in seeds
                    for s in ("duo", "qpa", *METHODS, *compositions(env), *extra)
                ]
        elif part == "headline":
            best = best_composition()
            if best is not None:  # waits for the compositions' five seeds
                runs += [method_run("walker_walk", s, seed) for seed in HEADLINE_SEEDS for s in (best, "duo", "qpa")]
        elif part == "gym":  # duo and qpa against SAC on a Gymnasium task, float32 like the methods part
            runs += [
                Run(part, GYM_TASK, s, "oracle", BUDGET, seed, pinned=True)
                for seed in seeds
                for s in ("duo", "qpa", "sac")
            ]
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
        proc = subprocess.Popen(
            cmd,
            env=os.environ | run.environment(),
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=paths.ROOT,
            preexec_fn=ends_with_parent(os.getpid()) if sys.platform == "linux" else None,
        )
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
    spent = (
        ""
        if run.scheme == "sac"
        else (f", {asked} of {run.budget} queries asked" + ("" if asked == run.budget else " (BUDGET NOT SPENT)"))
    )
    say(f"[{tag}] done {run.env} {run.name} in {minutes:.1f} min{spent}")
    return True


def run_all(
    parts: list[str],
    seeds: list[int],
    jobs: int,
    max_runs: int | None,
    runs_dir: Path,
    execute_run: Callable[[Run, Path], bool] = execute,
) -> int:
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
    """What is left of `runs`, in hours at `jobs` runs at a time: each run at the median seconds of
    its own kind's finished runs (the same task, scheme, pace and numerics: SURF's fits make its
    runs take up to twice DUO's), else at its task's median over every finished run that kept one
    (on whatever hosts they ran: a rough figure, not a timing)."""
    todo = [r for r in runs if not r.result.exists()]
    if not todo:
        return "nothing left to run"
    per_env: dict[str, list[float]] = {}
    per_kind: dict[tuple, list[float]] = {}
    for r in plan(list(PARTS), list(SEEDS)):  # every finished run times its task, whatever parts were asked
        if r.result.exists() and (seconds := run_seconds(r)) is not None:
            per_env.setdefault(r.env, []).append(seconds)
            per_kind.setdefault(_kind(r), []).append(seconds)
    known = [r for r in todo if r.env in per_env]
    own = [r for r in known if _kind(r) in per_kind]
    seconds = [float(np.median(per_kind.get(_kind(r)) or per_env[r.env])) for r in known]
    hours = sum(seconds) / max(jobs, 1) / 3600
    basis = ", ".join(
        f"{env} {np.median(v) / 60:.0f} min a run (median of {len(v)})"
        for env, v in per_env.items()
        if any(r.env == env for r in todo)
    )
    text = f"{len(todo)} runs to go: about {hours:.1f} h at --jobs {jobs}" + (f" ({basis})" if basis else "")
    if own:
        text += f"; {len(own)} of them at their own kind's median"
    untimed = sorted({r.env for r in todo} - set(per_env))
    if untimed:
        text += f"; {len(todo) - len(known)} more on {', '.join(untimed)}, not yet timed"
    return text


def _kind(run: Run) -> tuple:
    """Runs that take alike: one task, scheme (method and composition included), pace and numerics."""
    return (run.env, run.scheme, run.per_session, run.pinned)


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
    counts = {
        "answers": int(answers.size),
        "skip": int(np.isnan(answers).sum()),
        "equal": int((answers == 0.5).sum()),
        "first": int((answers == 0.0).sum()),
        "second": int((answers == 1.0).sum()),
    }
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
    return (
        f"step {int(last['step']):,}{of}, {float(last['steps_per_s']):.0f} steps/s, {last['queries']} asked, "
        f"{last['labels']} answered"
    )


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
    lines = [
        "| env | run | steps where atanh(clamped action) misses u by > 0.5 | steps stored | largest abs(u) |",
        "| --- | --- | --- | --- | --- |",
    ]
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
            rows.append(
                (
                    part,
                    plan([part], list(seeds)),
                    len(seeds),
                    f"{best} on cheetah_run" if best else "waits for all the variants' runs",
                )
            )
        elif part == "headline":
            best = best_composition()
            rows.append(
                (
                    part,
                    plan([part], list(seeds)),
                    3 * len(HEADLINE_SEEDS),
                    f"seeds 5-9 of {best}, duo and qpa on walker_walk"
                    if best
                    else "waits for the compositions' five seeds on walker_walk",
                )
            )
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


def list_plan(parts: list[str], seeds: list[int], runs_dir: Path, jobs: int) -> None:
    """`--list`: the plan with what is finished (and where an unfinished run would resume), what a
    part waits for, and how long the rest takes."""
    runs = plan(parts, seeds)
    for r in runs:
        print(
            f"{'done' if r.result.exists() else 'todo'}  {r.part:<9} {r.env:<12} {r.name}"
            + ("" if r.result.exists() else checkpoint_note(r, runs_dir))
        )
    unset = [e for e in TASKS.values() if duo_spread(e) is None]
    waiting = [f"spread: {', '.join(unset)} wait for their duo runs"] if "spread" in parts and unset else []
    waiting += [] if "best" not in parts or best_variant() else ["best: waits for the variants' runs"]
    print(
        f"{sum(r.result.exists() for r in runs)} of {len(runs)} finished"
        + (f" ({'; '.join(waiting)})" if waiting else "")
    )
    print(time_left(runs, jobs))
