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
also sends each child SIGTERM if the demo dies without that chance (launcher/processes.py).
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from .processes import STOP_GRACE_S, Child, LaunchError, admin_token, make_token, spawn, stop, wait_healthy


def _and(names: list[str]) -> str:
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


def demo(
    env: str = typer.Option("walker_walk", help="The task to train on."),
    scheme: str = typer.Option("duo", help="The query scheme."),
    preset: str = typer.Option("cpu", help="cpu, gpu or tiny (a run of seconds, for trying the loop)."),
    steps: int | None = typer.Option(None, help="Environment steps (default: the preset's)."),
    budget: int | None = typer.Option(None, help="Queries over the run (default: the preset's)."),
    teacher: str | None = typer.Option(
        None, help="Also start a scripted teacher (oracle, noisy, ...): nobody needs to label."
    ),
    pace: str | None = typer.Option(
        None,
        help="With --teacher: its seconds per answer, as `rlhf teacher --pace` (3, or lognormal:3:0.5); the trainer then goes on training as it does for people.",
    ),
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
        raise typer.BadParameter(
            f"unknown teacher {teacher!r}; choose from {', '.join(TEACHERS)}", param_hint="--teacher"
        )
    if pace is not None:
        if teacher is None:
            raise typer.BadParameter("--pace is the scripted teacher's: give --teacher too", param_hint="--pace")
        try:
            parse_pace(pace)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--pace") from exc
    try:  # the trainer's settings are checked before anything starts
        config_module.with_overrides(
            config_module.preset(preset, env, scheme), scheme=scheme, steps=steps, budget=budget
        )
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
            child = spawn(name, args, logs)
            children.append(child)
        return child

    with stop_on_signals():
        try:
            admin = admin_token(database_url, "demo-admin")
            service = start(
                "service",
                [
                    "serve",
                    "--host",
                    host,
                    "--port",
                    str(port),
                    "--database-url",
                    database_url,
                    "--media-dir",
                    str((data_dir / "media").resolve()),
                    "--log-level",
                    "warning",
                ],
            )
            wait_healthy(url, service)
            tokens = {role: make_token(url, admin, role, f"demo-{role}") for role in ("trainer", "labeler")}
            out = data_dir / "runs" / time.strftime("%Y%m%d-%H%M%S")
            waits = teacher is not None and pace is None  # a scripted teacher at full speed
            train_args = [
                "train",
                "--preset",
                preset,
                "--env",
                env,
                "--scheme",
                scheme,
                "--server",
                url,
                "--token",
                tokens["trainer"],
                "--out",
                str(out),
                "--no-progress",
                "--wait" if waits else "--no-wait",
            ]
            if teacher:  # the only annotator: its skip is final, as the in-process teacher's is
                train_args += ["--max-skips", "1"]
            train_args += [
                x for opt, v in (("--steps", steps), ("--budget", budget)) if v is not None for x in (opt, str(v))
            ]
            trainer = start("trainer", train_args)
            if teacher:
                teacher_token = make_token(url, admin, "teacher", f"demo-{teacher}")
                start(
                    "teacher",
                    [
                        "teacher",
                        "--preset",
                        teacher,
                        "--server",
                        url,
                        "--token",
                        teacher_token,
                        *(["--pace", pace] if pace else []),
                    ],
                )
            typer.echo(f"labeling service   {url}   (API docs {url}/docs)")
            typer.echo(f"label pairs at     {url}/   with this labeler token:")
            typer.echo(f"labeler token      {tokens['labeler']}")
            typer.echo(f"admin token        {admin}   (dashboard {url}/admin)")
            typer.echo(f"trainer            {env}, {scheme}, preset {preset}; run folder {out}; logs in {logs}")
            if teacher:
                typer.echo(
                    f"scripted teacher   {teacher}, labelling over REST" + (f" at a pace of {pace} s" if pace else "")
                )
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
        except LaunchError as exc:
            raise typer.BadParameter(str(exc)) from None
        except Stopped as stopped:
            running = [c.name for c in children if c.running]
            typer.echo(f"{stopped.name}: stopping " + (f"the {_and(running)}" if running else "(nothing is running)"))
            killed = stop(children)
            typer.echo(
                "stopped everything the demo started"
                + (f" (killed the {_and(killed)}: not stopped within {STOP_GRACE_S:.0f} s)" if killed else "")
            )
            raise typer.Exit(stopped.exit_code) from None
        finally:
            stop(children)
