"""`rlhf train`: one PEBBLE (or SAC) run. Registered on the `rlhf` command by server/cli.py.

Imports of torch and MuJoCo happen inside the command, so the service's CLI stays light.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer


def train(
    env: Annotated[str, typer.Option(help="dm_control task (walker_walk, cheetah_run, ...) or Meta-World v3 task (drawer-open, ...).")] = "walker_walk",
    scheme: Annotated[str, typer.Option(help="sac (true reward), uniform, disagreement, entropy, duo, or a DUO ablation: duo-no-o, duo-no-u, duo-no-d.")] = "entropy",
    teacher: Annotated[str, typer.Option(help="Scripted teacher: oracle, noisy, mistake, skip, myopic, equal.")] = "oracle",
    budget: Annotated[Optional[int], typer.Option(help="Queries over the whole run (default: the preset's).")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Environment steps (default: the preset's).")] = None,
    seed: Annotated[int, typer.Option(help="Seeds the environment, networks and every random choice.")] = 0,
    out: Annotated[Path, typer.Option(help="Run folder: train.csv, eval.csv, checkpoint/.")] = Path("runs/latest"),
    preset: Annotated[str, typer.Option(help="cpu (sized for 2 cores), gpu (BPref's sizes) or tiny (tests).")] = "cpu",
    queries_per_session: Annotated[Optional[int], typer.Option(help="Queries per feedback session.")] = None,
    session_every_steps: Annotated[Optional[int], typer.Option(help="Env steps between feedback sessions.")] = None,
    pretrain_steps: Annotated[Optional[int], typer.Option(help="Unsupervised pre-training steps.")] = None,
    eval_every_steps: Annotated[Optional[int], typer.Option(help="Env steps between evaluations.")] = None,
    checkpoint_every_steps: Annotated[Optional[int], typer.Option(help="Env steps between checkpoints.")] = None,
    device: Annotated[Optional[str], typer.Option(help="auto, cpu or cuda.")] = None,
    threads: Annotated[Optional[int], typer.Option(help="torch threads (1 when running seeds side by side).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the run folder's last checkpoint.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Train PEBBLE with a query scheme and an in-process scripted teacher (or SAC on the true reward)."""
    from . import config as config_module
    from .loop import train as run_training
    from .teachers import TEACHERS

    if teacher not in TEACHERS:
        raise typer.BadParameter(f"unknown teacher {teacher!r}; choose from {', '.join(TEACHERS)}", param_hint="--teacher")
    try:
        base = config_module.preset(preset, env)
        config = config_module.with_overrides(
            base, scheme=scheme, teacher=teacher, budget=budget, steps=steps, seed=seed,
            queries_per_session=queries_per_session, session_every_steps=session_every_steps,
            pretrain_steps=pretrain_steps, eval_every_steps=eval_every_steps,
            checkpoint_every_steps=checkpoint_every_steps, device=device, threads=threads,
        )
        from .envs import make_env

        make_env(env, seed)  # an unknown task fails here, before anything is written
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    counters = run_training(config, out, resume=resume, progress=progress)
    typer.echo(f"done: {counters.step} steps, {counters.episode} episodes, {counters.queries} queries, "
               f"{counters.labels} labels; results in {out}")
