"""`rlhf demo` (what `make run` starts): the whole system on one machine.

The labeling service on a SQLite file, a trainer (walker_walk, DUO) that sends its queries
there, and, with `--teacher PRESET`, a scripted teacher labelling over REST, so that the loop
runs with nobody at the keyboard. Each runs as its own process; the demo prints the addresses
and tokens, shows the run's progress, and stops them all on Ctrl-C. With people labelling, the
trainer keeps training and folds labels in as they come (`--no-wait`); with a scripted teacher
it waits for each batch, as PEBBLE does, and the teacher's skips are final (`--max-skips 1`:
there is nobody else to hand a skipped pair to).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

import httpx
import typer


def _spawn(args: list[str], log_path: Path) -> subprocess.Popen:
    log = open(log_path, "ab")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "server", *args], stdout=log, stderr=subprocess.STDOUT, env=env)


def _wait_healthy(url: str, proc: subprocess.Popen, log_path: Path, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise typer.BadParameter(f"the service exited ({proc.returncode}): {log_path.read_text()[-1500:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise typer.BadParameter(f"the service did not come up within {timeout_s:.0f} s; see {log_path}")


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in reversed(procs):
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT if proc is procs[0] else signal.SIGTERM)
    for proc in reversed(procs):
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()


def demo(
    env: str = typer.Option("walker_walk", help="The task to train on."),
    scheme: str = typer.Option("duo", help="The query scheme."),
    preset: str = typer.Option("cpu", help="cpu, gpu or tiny (a run of seconds, for trying the loop)."),
    steps: Optional[int] = typer.Option(None, help="Environment steps (default: the preset's)."),
    budget: Optional[int] = typer.Option(None, help="Queries over the run (default: the preset's)."),
    teacher: Optional[str] = typer.Option(None, help="Also start a scripted teacher (oracle, noisy, ...): nobody needs to label."),
    host: str = typer.Option("127.0.0.1", help="Address the service listens on."),
    port: int = typer.Option(8000, help="Port of the service."),
    data_dir: Path = typer.Option(Path("data/demo"), help="SQLite file, videos, run folders and logs go here."),
    exit_when_done: bool = typer.Option(False, "--exit-when-done", help="Stop the service too when the trainer ends."),
) -> None:
    """Start the service, a trainer and (optionally) a scripted teacher; print where to label."""
    from server import migrate
    from server.cli import _make_token, _settings

    from . import config as config_module
    from .cli import check_task
    from .teachers import TEACHERS

    if teacher is not None and teacher not in TEACHERS:
        raise typer.BadParameter(f"unknown teacher {teacher!r}; choose from {', '.join(TEACHERS)}", param_hint="--teacher")
    try:  # the trainer's settings are checked before anything starts
        config_module.with_overrides(config_module.preset(preset, env, scheme), scheme=scheme, steps=steps, budget=budget)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    check_task(env)
    data_dir.mkdir(parents=True, exist_ok=True)
    database_url = f"sqlite:///{(data_dir / 'rlhf.sqlite3').resolve()}"
    settings = _settings(database_url, (data_dir / "media").resolve())
    migrate.upgrade(database_url)
    tokens = {role: _make_token(settings, role, f"demo-{role}") for role in ("admin", "trainer", "labeler")}
    url = f"http://{host}:{port}"
    logs = data_dir / "logs"
    logs.mkdir(exist_ok=True)
    procs: list[subprocess.Popen] = []
    try:
        procs.append(_spawn(["serve", "--host", host, "--port", str(port), "--database-url", database_url,
                             "--media-dir", str(settings.media_dir), "--log-level", "warning"], logs / "service.log"))
        _wait_healthy(url, procs[0], logs / "service.log")
        out = data_dir / "runs" / time.strftime("%Y%m%d-%H%M%S")
        train_args = ["train", "--preset", preset, "--env", env, "--scheme", scheme, "--server", url,
                      "--token", tokens["trainer"], "--out", str(out), "--no-progress",
                      "--wait" if teacher else "--no-wait"]
        if teacher:  # the only annotator: its skip is final, as the in-process teacher's is
            train_args += ["--max-skips", "1"]
        train_args += [x for opt, v in (("--steps", steps), ("--budget", budget)) if v is not None for x in (opt, str(v))]
        trainer = _spawn(train_args, logs / "trainer.log")
        procs.append(trainer)
        if teacher:
            tokens["teacher"] = _make_token(settings, "teacher", f"demo-{teacher}")
            procs.append(_spawn(["teacher", "--preset", teacher, "--server", url, "--token", tokens["teacher"]],
                                logs / "teacher.log"))
        typer.echo(f"labeling service   {url}   (API docs {url}/docs)")
        typer.echo(f"label pairs at     {url}/   with this labeler token:")
        typer.echo(f"labeler token      {tokens['labeler']}")
        typer.echo(f"admin token        {tokens['admin']}   (dashboard {url}/admin)")
        typer.echo(f"trainer            {env}, {scheme}, preset {preset}; run folder {out}; logs in {logs}")
        if teacher:
            typer.echo(f"scripted teacher   {teacher}, labelling over REST")
        typer.echo("Ctrl-C stops everything.")
        code = trainer.wait()
        if code != 0:
            typer.echo(f"the trainer exited with {code}; see {logs / 'trainer.log'}", err=True)
            raise typer.Exit(code)
        typer.echo(f"training done; results in {out}")
        if not exit_when_done:
            typer.echo("the service keeps running for the dashboard; Ctrl-C stops it.")
            procs[0].wait()
    except KeyboardInterrupt:
        typer.echo("stopping")
    finally:
        _stop(procs)
