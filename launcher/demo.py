"""`rlhf demo` (what `make run` starts): the whole system on one machine.

The labeling service on a SQLite file, a trainer (walker_walk, DUO) that sends its queries
there, and, with `--teacher PRESET`, a scripted teacher labelling over REST, so that the loop
runs with nobody at the keyboard. Each is an `rlhf` process of its own, and the launcher uses
none of their code for them: it makes an admin token with `rlhf token create` and the other
tokens through the service's API. With people labelling the trainer keeps training and folds
labels in as they come (`--no-wait`, at most a session's worth of queries unanswered), and so
it does with a teacher at a person's pace (`--pace`); with a teacher at full speed it waits for
each batch, as PEBBLE does. The teacher's skips are final (`--max-skips 1`: there is nobody
else to hand a skipped pair to).

Stopping. Ctrl-C, or SIGTERM or SIGINT to the demo's process alone, stops everything it
started within a few seconds, and says so: the trainer and the teacher first (each ends its own
children), then the service; whatever still runs after `STOP_GRACE_S` is killed. The kernel
also sends each child SIGTERM if the demo dies without that chance (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import httpx
import typer

STOP_GRACE_S = 10.0
PR_SET_PDEATHSIG = 1  # linux/prctl.h


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def running(self) -> bool:
        return self.proc.poll() is None


def _ends_with_parent(parent_pid: int):
    """A preexec_fn: the child gets SIGTERM when the demo dies, and does not start if it has.
    prctl is looked up here, before the fork: the child between fork and exec should do no more
    than call it (another thread of the demo may hold a loader lock at the fork)."""
    prctl = ctypes.CDLL(None, use_errno=True).prctl

    def arrange() -> None:
        prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent_pid:
            os._exit(1)
    return arrange


def _spawn(name: str, args: list[str], logs: Path) -> Child:
    path = logs / f"{name}.log"
    with open(path, "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "server", *args], stdout=log, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            preexec_fn=_ends_with_parent(os.getpid()) if sys.platform == "linux" else None,
        )
    return Child(name, proc, path)


def _admin_token(database_url: str) -> str:
    """An admin token from `rlhf token create`, which also brings the database to the current schema."""
    made = subprocess.run([sys.executable, "-m", "server", "token", "create", "--role", "admin", "--name", "demo-admin",
                           "--database-url", database_url], capture_output=True, text=True, timeout=300)
    if made.returncode != 0:
        raise typer.BadParameter(f"could not make an admin token: {made.stderr.strip()[-1500:]}")
    return made.stdout.strip().splitlines()[-1]


def _make_token(url: str, admin_token: str, role: str, name: str) -> str:
    response = httpx.post(f"{url}/api/v1/annotators", json={"name": name, "role": role}, timeout=30,
                          headers={"Authorization": f"Bearer {admin_token}"})
    if response.status_code != 201:
        raise typer.BadParameter(f"the service did not make a {role} token: {response.status_code} {response.text[:300]}")
    return response.json()["token"]


def _wait_healthy(url: str, service: Child, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not service.running:
            raise typer.BadParameter(f"the service exited ({service.proc.returncode}): {service.log_path.read_text()[-1500:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise typer.BadParameter(f"the service did not come up within {timeout_s:.0f} s; see {service.log_path}")


def _wait_for(children: list[Child], until: float) -> None:
    while any(c.running for c in children) and time.monotonic() < until:
        time.sleep(0.05)


def _stop(children: list[Child], grace_s: float = STOP_GRACE_S) -> list[str]:
    """SIGTERM to the trainer and the teacher, then to the service once they have ended (or half
    the grace has passed); SIGKILL to whatever still runs after the grace. Returns what was killed."""
    deadline = time.monotonic() + grace_s
    clients = [c for c in children if c.name != "service"]
    for child in clients:
        if child.running:
            child.proc.terminate()
    _wait_for(clients, time.monotonic() + grace_s / 2)
    for child in children:
        if child.running:
            child.proc.terminate()
    _wait_for(children, deadline)
    killed = []
    for child in children:
        if child.running:
            child.proc.kill()
            child.proc.wait()
            killed.append(child.name)
    return killed


def _and(names: list[str]) -> str:
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


def demo(
    env: str = typer.Option("walker_walk", help="The task to train on."),
    scheme: str = typer.Option("duo", help="The query scheme."),
    preset: str = typer.Option("cpu", help="cpu, gpu or tiny (a run of seconds, for trying the loop)."),
    steps: Optional[int] = typer.Option(None, help="Environment steps (default: the preset's)."),
    budget: Optional[int] = typer.Option(None, help="Queries over the run (default: the preset's)."),
    teacher: Optional[str] = typer.Option(None, help="Also start a scripted teacher (oracle, noisy, ...): nobody needs to label."),
    pace: Optional[str] = typer.Option(None, help="With --teacher: its seconds per answer, as `rlhf teacher --pace` (3, or lognormal:3:0.5); the trainer then goes on training as it does for people."),
    host: str = typer.Option("127.0.0.1", help="Address the service listens on."),
    port: int = typer.Option(8000, help="Port of the service."),
    data_dir: Path = typer.Option(Path("data/demo"), help="SQLite file, videos, run folders and logs go here."),
    exit_when_done: bool = typer.Option(False, "--exit-when-done", help="Stop the service too when the trainer ends."),
) -> None:
    """Start the service, a trainer and (optionally) a scripted teacher; print where to label."""
    from trainer import config as config_module
    from trainer.cli import check_task
    from trainer.rest_teacher import parse_pace
    from trainer.stopping import Stopped, signals_held, stop_on_signals
    from trainer.teachers import TEACHERS

    if teacher is not None and teacher not in TEACHERS:
        raise typer.BadParameter(f"unknown teacher {teacher!r}; choose from {', '.join(TEACHERS)}", param_hint="--teacher")
    if pace is not None:
        if teacher is None:
            raise typer.BadParameter("--pace is the scripted teacher's: give --teacher too", param_hint="--pace")
        try:
            parse_pace(pace)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--pace") from exc
    try:  # the trainer's settings are checked before anything starts
        config_module.with_overrides(config_module.preset(preset, env, scheme), scheme=scheme, steps=steps, budget=budget)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    check_task(env)
    data_dir.mkdir(parents=True, exist_ok=True)
    database_url = f"sqlite:///{(data_dir / 'rlhf.sqlite3').resolve()}"
    url = f"http://{host}:{port}"
    logs = data_dir / "logs"
    logs.mkdir(exist_ok=True)
    children: list[Child] = []

    def start(name: str, args: list[str]) -> Child:
        with signals_held():  # a stop that comes now still finds the child in the list
            child = _spawn(name, args, logs)
            children.append(child)
        return child

    with stop_on_signals():
        try:
            admin = _admin_token(database_url)
            service = start("service", ["serve", "--host", host, "--port", str(port), "--database-url", database_url,
                                        "--media-dir", str((data_dir / "media").resolve()), "--log-level", "warning"])
            _wait_healthy(url, service)
            tokens = {role: _make_token(url, admin, role, f"demo-{role}") for role in ("trainer", "labeler")}
            out = data_dir / "runs" / time.strftime("%Y%m%d-%H%M%S")
            waits = teacher is not None and pace is None  # a scripted teacher at full speed
            train_args = ["train", "--preset", preset, "--env", env, "--scheme", scheme, "--server", url,
                          "--token", tokens["trainer"], "--out", str(out), "--no-progress",
                          "--wait" if waits else "--no-wait"]
            if teacher:  # the only annotator: its skip is final, as the in-process teacher's is
                train_args += ["--max-skips", "1"]
            train_args += [x for opt, v in (("--steps", steps), ("--budget", budget)) if v is not None for x in (opt, str(v))]
            trainer = start("trainer", train_args)
            if teacher:
                teacher_token = _make_token(url, admin, "teacher", f"demo-{teacher}")
                start("teacher", ["teacher", "--preset", teacher, "--server", url, "--token", teacher_token,
                                  *(["--pace", pace] if pace else [])])
            typer.echo(f"labeling service   {url}   (API docs {url}/docs)")
            typer.echo(f"label pairs at     {url}/   with this labeler token:")
            typer.echo(f"labeler token      {tokens['labeler']}")
            typer.echo(f"admin token        {admin}   (dashboard {url}/admin)")
            typer.echo(f"trainer            {env}, {scheme}, preset {preset}; run folder {out}; logs in {logs}")
            if teacher:
                typer.echo(f"scripted teacher   {teacher}, labelling over REST" + (f" at a pace of {pace} s" if pace else ""))
            typer.echo("Ctrl-C (or SIGTERM) stops everything.")
            while trainer.running:
                if not service.running:
                    typer.echo(f"the service exited ({service.proc.returncode}); see {service.log_path}", err=True)
                    raise typer.Exit(1)
                time.sleep(0.2)
            if trainer.proc.returncode != 0:
                typer.echo(f"the trainer exited with {trainer.proc.returncode}; see {trainer.log_path}", err=True)
                raise typer.Exit(trainer.proc.returncode)
            typer.echo(f"training done; results in {out}")
            if not exit_when_done:
                typer.echo("the service keeps running for the dashboard; Ctrl-C stops it.")
                while service.running:
                    time.sleep(0.5)
        except Stopped as stop:
            running = [c.name for c in children if c.running]
            typer.echo(f"{stop.name}: stopping " + (f"the {_and(running)}" if running else "(nothing is running)"))
            killed = _stop(children)
            typer.echo("stopped everything the demo started" +
                       (f" (killed the {_and(killed)}: not stopped within {STOP_GRACE_S:.0f} s)" if killed else ""))
            raise typer.Exit(stop.exit_code) from None
        finally:
            _stop(children)
