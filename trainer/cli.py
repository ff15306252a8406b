"""`rlhf train`: one PEBBLE (or SAC) run. Registered on the `rlhf` command by server/cli.py.

Imports of torch and MuJoCo happen inside the command, so the service's CLI stays light.
Both commands stop on SIGTERM or SIGINT wherever they are (trainer/stopping.py), a retry
against an unreachable service included; the trainer ends its render worker on the way out.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path
from typing import Annotated

import typer

from . import checkpoint

# what the people labelling a run are asked to teach, when --instructions is not given (issue 40)
DEFAULT_INSTRUCTIONS = {
    "walker_walk": "Prefer the walker that **moves forward** (to the right of the screen) while staying **upright**, "
    "torso high, at a **steady** pace. A walker that falls, kneels or hops in place does worse.",
    "cheetah_run": "Prefer the cheetah that **runs forward faster** (to the right of the screen). Posture does not "
    "matter, but a cheetah that flips over or stands still does worse.",
    "quadruped_walk": "Prefer the quadruped that **walks forward** at a steady pace, its torso **upright** and off "
    "the ground. One that rolls over or lies still does worse.",
}
METAWORLD_INSTRUCTIONS = (
    "Prefer the robot arm that comes closer to completing the task: **{task}**. Reaching the right object first, "
    "then moving it the right way, beats waving about; finishing it sooner is better still."
)
GENERIC_INSTRUCTIONS = (
    "Prefer the clip in which the agent does the task **{task}** better: more progress towards its goal, "
    "steadier, without falling or getting stuck."
)
MAX_INSTRUCTIONS_CHARS = 10_000  # as the service's limit (server/schemas.py), which checks them again


def _stops_on_signals(command):
    """`command` under trainer/stopping.py: on SIGTERM or SIGINT it unwinds (its render worker
    ends with it) and exits with 128 + the signal's number, saying so."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        from .stopping import Stopped, stop_on_signals

        with stop_on_signals():
            try:
                return command(*args, **kwargs)
            except Stopped as stop:
                typer.echo(f"stopped by {stop.name}; the run folder's last checkpoint resumes it (--resume)", err=True)
                raise typer.Exit(stop.exit_code) from None

    return run


@_stops_on_signals
def train(
    env: Annotated[
        str,
        typer.Option(
            help="dm_control task (walker_walk, cheetah_run, ...), Meta-World v3 task (drawer-open, ...), or a Gymnasium id (Hopper-v5, HalfCheetah-v5, ...; module:EnvId imports module first, which registers the id)."
        ),
    ] = "walker_walk",
    scheme: Annotated[
        str,
        typer.Option(
            help="sac (true reward), uniform, disagreement, entropy, qpa, duo, a DUO variant (duo-sign, duo-pretanh, duo-kq, duo-ev90), a DUO ablation (duo-no-o, duo-no-u, duo-no-d), or the paper's other baselines as their code runs them: surf, rune, mrn (each with disagreement selection). The default, duo, is the benchmarks' pick (docs/benchmarks/queries.md, \"The answer\")."
        ),
    ] = "duo",
    surf: Annotated[
        bool,
        typer.Option(
            "--surf",
            help="Compose SURF's reward learning with the scheme: pseudo-labels on unlabelled pairs and temporal crops.",
        ),
    ] = False,
    rune: Annotated[
        bool,
        typer.Option(
            "--rune",
            help="Compose RUNE's exploration with the scheme: the critic's target adds a decaying bonus of the reward ensemble's spread.",
        ),
    ] = False,
    mrn: Annotated[
        bool,
        typer.Option(
            "--mrn",
            help="Compose MRN's bi-level reward update with the scheme: the reward is tuned by how the critic it trains orders the latest labels.",
        ),
    ] = False,
    teacher: Annotated[
        str, typer.Option(help="Scripted teacher: oracle, noisy, mistake, skip, myopic, equal.")
    ] = "oracle",
    objective: Annotated[
        str | None,
        typer.Option(
            help="A hidden objective in the task reward's place, a stand-in for a person teaching a behaviour no task rewards: walker-backward, cheetah-backward, quadruped-raise-leg. The scripted teacher (with its noise model) judges by it, the evaluation scores it (return and success rate), and the learned reward sees it only through labels."
        ),
    ] = None,
    budget: Annotated[int | None, typer.Option(help="Queries over the whole run (default: the preset's).")] = None,
    steps: Annotated[int | None, typer.Option(help="Environment steps (default: the preset's).")] = None,
    seed: Annotated[int, typer.Option(help="Seeds the environment, networks and every random choice.")] = 0,
    out: Annotated[Path, typer.Option(help="Run folder: train.csv, eval.csv, checkpoint/.")] = Path("runs/latest"),
    preset: Annotated[str, typer.Option(help="cpu (sized for 2 cores), gpu (BPref's sizes) or tiny (tests).")] = "cpu",
    queries_per_session: Annotated[int | None, typer.Option(help="Queries per feedback session.")] = None,
    session_every_steps: Annotated[int | None, typer.Option(help="Env steps between feedback sessions.")] = None,
    pretrain_steps: Annotated[int | None, typer.Option(help="Unsupervised pre-training steps.")] = None,
    eval_every_steps: Annotated[int | None, typer.Option(help="Env steps between evaluations.")] = None,
    checkpoint_every_steps: Annotated[int | None, typer.Option(help="Env steps between checkpoints.")] = None,
    device: Annotated[str | None, typer.Option(help="auto, cpu or cuda.")] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads (1 when running seeds side by side).")] = None,
    bf16: Annotated[
        bool | None,
        typer.Option(
            "--bf16/--no-bf16",
            help="SAC's network passes, and DUO's log pi, under bfloat16 autocast (default: the preset's; cpu: where the hardware has fast bf16). --no-bf16 pins float32; with ATEN_CPU_CAPABILITY=avx2 in the environment as well (bench-queries sets it), a seed is the same run on hosts with and without AVX-512.",
        ),
    ] = None,
    fused_adam: Annotated[
        bool | None,
        typer.Option(
            "--fused-adam/--no-fused-adam", help="SAC's Adam as torch's fused kernel (default: the preset's; cpu: on)."
        ),
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the run folder's last checkpoint.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    server: Annotated[
        str | None,
        typer.Option(
            help="Labeling service URL: queries go there as videos and labels come from it (people or `rlhf teacher`); without it an in-process teacher answers."
        ),
    ] = None,
    token: Annotated[
        str | None, typer.Option(envvar="RLHF_TOKEN", help="A trainer token for --server (or RLHF_TOKEN).")
    ] = None,
    wait: Annotated[
        bool,
        typer.Option(
            help="With --server: wait in each session until its batch is labelled (PEBBLE's way); --no-wait keeps training and folds labels in as they come."
        ),
    ] = True,
    label_timeout: Annotated[
        float, typer.Option(min=0, help="Seconds a session waits for its labels before training on.")
    ] = 3600.0,
    video_size: Annotated[
        int, typer.Option(min=16, max=1024, help="Width and height of the videos, a multiple of 16.")
    ] = 224,
    run_name: Annotated[str | None, typer.Option(help="The run's name in the service.")] = None,
    labels_per_query: Annotated[
        int,
        typer.Option(
            min=1,
            max=20,
            help="With --server: how many annotators label each query; the trainer trains on the mean of their answers.",
        ),
    ] = 1,
    max_skips: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=100,
            help="With --server: skips after which a query is final (default: the service's, 3). A skipped query goes to someone else, so with one annotator use 1, or a waiting session waits for --label-timeout.",
        ),
    ] = None,
    max_unanswered: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="With --server --no-wait: the cap on unanswered queries. A session that falls due with this many unanswered is deferred (training goes on, no budget is spent) until answers come; one that falls due with fewer asks at most the difference (default: one session's worth, --queries-per-session; 0: no cap).",
        ),
    ] = None,
    task_reward: Annotated[
        bool,
        typer.Option(
            "--task-reward/--no-task-reward",
            help="--no-task-reward: teach a behaviour the task has no reward for (needs --server and people): no true rewards reach the service, scripted teachers are refused there, and evaluation is by the policy's videos and the learned reward's return.",
        ),
    ] = True,
    instructions: Annotated[
        str | None,
        typer.Option(
            help="With --server: what the people labelling are asked to teach, as Markdown without HTML (at most 10,000 characters), or @path/to/file.md to read them from a file. Shown above each pair on the labelling page; an admin can edit them on the dashboard. Default: the task's (walker_walk: forward, upright, steady; ...) or, with --objective, the objective's description. Required with --no-task-reward.",
        ),
    ] = None,
    withdraw_superseded: Annotated[
        bool,
        typer.Option(
            "--withdraw-superseded",
            help="With --server --no-wait: each session withdraws the run's earlier queries that nobody has been handed yet (they are off-policy by then); the budget gets them back.",
        ),
    ] = False,
) -> None:
    """Train PEBBLE with a query scheme and scripted or human labels (or SAC on the true reward)."""
    from . import config as config_module
    from .loop import train as run_training
    from .teachers import TEACHERS

    _log_progress_notes()

    if not task_reward and server is None:
        raise typer.BadParameter(
            "a behaviour taught with no task reward needs people to label it: give --server "
            "(an in-process teacher judges by the task's reward)",
            param_hint="--no-task-reward",
        )
    if not task_reward and instructions is None:
        raise typer.BadParameter(
            "a behaviour taught with no task reward is known only to you: say what the people labelling should "
            "prefer, as text or @file.md",
            param_hint="--instructions",
        )
    if not task_reward and scheme == "sac":
        raise typer.BadParameter(
            "scheme sac trains on the task's reward; --no-task-reward needs a query scheme", param_hint="--scheme"
        )
    if teacher not in TEACHERS:
        raise typer.BadParameter(
            f"unknown teacher {teacher!r}; choose from {', '.join(TEACHERS)}", param_hint="--teacher"
        )
    if resume and not checkpoint.state_path(out).exists():
        raise typer.BadParameter(
            f"nothing to resume: {out} has no checkpoint (leave out --resume to start)", param_hint="--resume"
        )
    if server is None and (labels_per_query != 1 or video_size != 224 or max_skips is not None):
        typer.echo("note: --labels-per-query, --max-skips and --video-size apply only with --server; ignored", err=True)
    if (server is None or wait) and (max_unanswered is not None or withdraw_superseded):
        typer.echo(
            "note: --max-unanswered and --withdraw-superseded apply only with --server --no-wait; ignored", err=True
        )
    check_task(env, seed, render=server is not None)
    try:
        base = config_module.preset(preset, env, scheme)
        config = config_module.with_overrides(
            base,
            scheme=scheme,
            teacher=teacher,
            budget=budget,
            steps=steps,
            seed=seed,
            queries_per_session=queries_per_session,
            session_every_steps=session_every_steps,
            pretrain_steps=pretrain_steps,
            eval_every_steps=eval_every_steps,
            checkpoint_every_steps=checkpoint_every_steps,
            device=device,
            threads=threads,
        )
        if objective is not None:
            config = dataclasses.replace(config, objective=objective).validate()
        if surf or rune or mrn:
            config = config_module.with_methods(config, surf=surf, rune=rune, mrn=mrn).validate()
        if not task_reward:
            config = dataclasses.replace(config, task_reward=False)
        if bf16 is not None:  # DUO's log pi follows SAC's numerics when they are pinned
            config = dataclasses.replace(config, onpolicy_bf16=bf16)
        sac_overrides = {k: v for k, v in {"bf16": bf16, "fused_adam": fused_adam}.items() if v is not None}
        if sac_overrides:
            config = dataclasses.replace(config, sac=dataclasses.replace(config.sac, **sac_overrides))
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if resume:
        from .loop import checkpoint_differences

        differences = checkpoint_differences(out, config)
        if differences:
            raise typer.BadParameter(
                f"{out} was started with other options ({'; '.join(differences)}); "
                "resume it with the options it was started with",
                param_hint="--resume",
            )
    source = None
    if server is not None:
        if not token:
            raise typer.BadParameter("--server needs a trainer token (--token or RLHF_TOKEN)", param_hint="--token")
        cap = None if wait else (config.queries_per_session if max_unanswered is None else max_unanswered or None)
        text = run_instructions(instructions, config.env, config.objective)
        source = _service_source(
            config,
            out,
            server,
            token,
            resume=resume,
            wait=wait,
            timeout_s=label_timeout,
            video_size=video_size,
            run_name=run_name,
            labels_per_query=labels_per_query,
            max_skips=max_skips,
            max_unanswered=cap,
            withdraw_superseded=withdraw_superseded and not wait,
            instructions=text,
        )
    counters = run_training(config, out, resume=resume, progress=progress, label_source=source)
    typer.echo(
        f"done: {counters.step} steps, {counters.episode} episodes, {counters.queries} queries, "
        f"{counters.labels} labels; results in {out}"
    )


def run_instructions(given: str | None, env: str, objective: str | None = None) -> str:
    """The run's labelling instructions: `given` (text, or @path for a file's), else the
    objective's description, else the task's default. A CLI error naming --instructions when
    they cannot be read or the service would refuse them (blank, too long, raw HTML)."""
    import re

    if given is None:
        if objective is not None:
            from .objectives import OBJECTIVES

            return OBJECTIVES[objective].description
        if env in DEFAULT_INSTRUCTIONS:
            return DEFAULT_INSTRUCTIONS[env]
        from .envs import METAWORLD_TASKS

        if env.removesuffix("-v3") in METAWORLD_TASKS:
            return METAWORLD_INSTRUCTIONS.format(task=env.removesuffix("-v3").replace("-", " "))
        return GENERIC_INSTRUCTIONS.format(task=env)
    text = given
    if given.startswith("@"):
        path = Path(given[1:]).expanduser()
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise typer.BadParameter(f"cannot read {path}: {exc}", param_hint="--instructions") from exc
    if not text.strip():
        raise typer.BadParameter(
            "the instructions are empty: say what the people labelling should prefer", param_hint="--instructions"
        )
    if len(text) > MAX_INSTRUCTIONS_CHARS:
        raise typer.BadParameter(
            f"the instructions are {len(text)} characters long, at most {MAX_INSTRUCTIONS_CHARS}",
            param_hint="--instructions",
        )
    tag = re.search(r"<[A-Za-z/!?]", text)  # as the service checks (server/schemas.py)
    if tag is not None:
        raise typer.BadParameter(
            f"instructions are Markdown without HTML: found {text[tag.start() : tag.start() + 20]!r}",
            param_hint="--instructions",
        )
    return text


def _log_progress_notes() -> None:
    """The trainer's own notes (a session deferred at the cap, ...) at INFO; libraries stay at WARNING."""
    logging.basicConfig(format="%(levelname)s:%(name)s:%(message)s")
    logging.getLogger("rlhf.trainer").setLevel(logging.INFO)


def check_task(env: str, seed: int = 0, render: bool = False) -> None:
    """An unknown task (or, with `render`, one whose pairs cannot be rendered for people) is a CLI
    error naming --env, before anything is written or started."""
    from .envs import make_env

    try:
        task = make_env(env, seed)
        if render:
            from .render import check_renderable

            check_renderable(task)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--env") from exc


def _service_source(
    config,
    out: Path,
    server: str,
    token: str,
    *,
    resume: bool,
    wait: bool,
    timeout_s: float,
    video_size: int,
    run_name: str | None,
    labels_per_query: int = 1,
    max_skips: int | None = None,
    max_unanswered: int | None = None,
    withdraw_superseded: bool = False,
    instructions: str | None = None,
):
    """The service-backed label source; the service run is made once and kept in out/service-run.json."""
    import json
    from dataclasses import asdict

    from .envs import make_env
    from .render import VideoSpec, video_fps
    from .service import RenderWorker, ServiceClient, ServiceError, ServiceLabelSource

    try:
        spec = VideoSpec(video_size, video_size)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--video-size") from exc
    client = ServiceClient(server, token, retry_for_s=60.0)
    try:
        role = client.me()["role"]
        if role not in ("trainer", "admin"):
            raise typer.BadParameter(
                f"the token's role is {role!r}; the trainer needs a 'trainer' token", param_hint="--token"
            )
        marker = Path(out) / "service-run.json"
        if resume and marker.exists():
            run = client.get_run(json.loads(marker.read_text())["run_id"])
            if max_skips is not None and max_skips != run["max_skips"]:
                typer.echo(
                    f"note: service run {run['id']} keeps its max_skips of {run['max_skips']}; "
                    f"--max-skips {max_skips} applies to new runs only",
                    err=True,
                )
        else:
            # the pacing settings go with the configuration, for the dashboard
            pacing = {"wait": wait, "max_unanswered": max_unanswered, "withdraw_superseded": withdraw_superseded}
            run = client.create_run(
                config.env,
                config.method,
                run_name,
                {**asdict(config), **pacing},
                labels_per_query=labels_per_query,
                max_skips=max_skips,
                task_reward=config.task_reward,
                instructions=instructions,
            )
            Path(out).mkdir(parents=True, exist_ok=True)
            marker.write_text(json.dumps({"run_id": run["id"], "server": server}))
    except ServiceError as exc:
        client.close()
        raise typer.BadParameter(str(exc), param_hint="--server") from exc
    client.retry_for_s = 600.0
    typer.echo(f"service run {run['id']} at {server}", err=True)
    fps = video_fps(make_env(config.env, config.seed))
    renderer = RenderWorker(config.env, server, token, spec.width, spec.height)
    return ServiceLabelSource(
        client,
        run["id"],
        max_skips=run["max_skips"],
        labels_per_query=run["labels_per_query"],
        renderer=renderer,
        wait=wait,
        timeout_s=timeout_s,
        max_unanswered=max_unanswered,
        withdraw_superseded=withdraw_superseded,
        video={"width": spec.width, "height": spec.height, "fps": fps},
        send_true_rewards=config.task_reward,
    )


def teacher(
    preset: Annotated[str, typer.Option(help="oracle, noisy, mistake, skip, myopic or equal.")] = "oracle",
    server: Annotated[str, typer.Option(help="Labeling service URL.")] = "http://127.0.0.1:8000",
    token: Annotated[str | None, typer.Option(envvar="RLHF_TOKEN", help="A teacher token (or RLHF_TOKEN).")] = None,
    run: Annotated[int | None, typer.Option("--run", min=1, help="Label only this run's queries.")] = None,
    seed: Annotated[int, typer.Option(help="Seeds the noisy and mistake teachers' draws.")] = 0,
    max_labels: Annotated[int | None, typer.Option(min=1, help="Stop after this many labels.")] = None,
    idle_exit: Annotated[
        float | None, typer.Option(min=0, help="Stop after this many seconds with nothing to label.")
    ] = None,
    poll: Annotated[float, typer.Option(min=0.01, help="Seconds between polls while nothing is ready.")] = 0.5,
    pace: Annotated[
        str | None,
        typer.Option(
            help="Answer at a person's pace: seconds from a pair's hand-out to its answer, fixed (3) or log-normal with a median and the log's standard deviation (lognormal:3:0.5). Default: at once."
        ),
    ] = None,
) -> None:
    """A scripted B-Pref teacher that labels over REST, as a person would (the `teacher` role)."""
    from . import teachers
    from .rest_teacher import RestTeacher, parse_pace
    from .service import ServiceClient, ServiceError
    from .stopping import Stopped, stop_on_signals

    if preset not in teachers.TEACHERS:
        raise typer.BadParameter(
            f"unknown teacher {preset!r}; choose from {', '.join(teachers.TEACHERS)}", param_hint="--preset"
        )
    try:
        response_time = parse_pace(pace) if pace is not None else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--pace") from exc
    if not token:
        raise typer.BadParameter("a teacher token is needed (--token or RLHF_TOKEN)", param_hint="--token")
    client = ServiceClient(server, token, retry_for_s=60.0)
    worker = RestTeacher(client, preset, run_id=run, seed=seed, poll_s=poll, pace=response_time)
    with stop_on_signals():
        try:
            worker.check_role()
            client.retry_for_s = 600.0
            typer.echo(
                f"{preset} teacher labelling at {server}"
                + (f", run {run}" if run else "")
                + (f", {pace} s an answer" if pace else ""),
                err=True,
            )
            stats = worker.run(max_labels=max_labels, idle_exit_s=idle_exit)
        except Stopped:  # before labelling began
            raise typer.Exit(0) from None
        except ServiceError as exc:
            raise typer.BadParameter(str(exc), param_hint="--server/--token") from exc
        finally:
            client.close()
    typer.echo(
        f"labelled {stats.labels} queries ({', '.join(f'{k} {v}' for k, v in stats.by_choice.items())}); "
        f"{stats.conflicts} lost to expired leases"
    )


def render_policy(
    run: Annotated[Path, typer.Argument(help="A run folder (its checkpoint/ holds the policy).")],
    out: Annotated[Path, typer.Argument(help="The MP4 file to write.")],
    episodes: Annotated[int, typer.Option(min=1, max=100, help="Deterministic episodes, one after the other.")] = 1,
    seed: Annotated[int, typer.Option(help="Seed of the first episode's environment (then +1 per episode).")] = 0,
    max_steps: Annotated[int | None, typer.Option(min=1, help="Cut each episode after this many steps.")] = None,
    size: Annotated[int, typer.Option(min=16, max=1024, help="Width and height of the video, a multiple of 16.")] = 224,
) -> None:
    """Render a run's policy (its last checkpoint) to a video file, with each episode's return."""
    from .result import load_run
    from .result import render_policy as render

    if size % 16:
        raise typer.BadParameter(f"{size} is not a multiple of 16", param_hint="--size")
    try:
        result = load_run(run)
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc), param_hint="RUN") from None
    for episode in render(result, out, episodes=episodes, seed=seed, max_steps=max_steps, size=size):
        typer.echo(
            f"episode {episode['episode']} (seed {episode['seed']}): {episode['steps']} steps, "
            f"return {episode['return']:.1f}, learned reward's return {episode['learned_return']:.1f}"
        )
    typer.echo(f"wrote {out} (step {result.step} of the run, {result.queries} queries asked)")
