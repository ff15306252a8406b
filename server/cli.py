"""`rlhf`: the project's one command."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from .settings import Settings

app = typer.Typer(
    help="Reward learning from human preferences: labeling service and trainer.",
    no_args_is_help=True,
    rich_markup_mode=None,
)
token_app = typer.Typer(help="Make API tokens.", no_args_is_help=True, rich_markup_mode=None)
app.add_typer(token_app, name="token")

DatabaseOpt = Annotated[
    str | None,
    typer.Option("--database-url", help="SQLAlchemy URL (default: RLHF_DATABASE_URL or ./data/rlhf.sqlite3)."),
]
ROLES = ("admin", "trainer", "labeler", "teacher")


def _settings(database_url: str | None, media_dir: Path | None = None) -> Settings:
    """The settings from the environment and the options; a bad value is a CLI error naming it."""
    from pydantic import ValidationError

    overrides = {}
    if database_url:
        overrides["database_url"] = database_url
    if media_dir:
        overrides["media_dir"] = media_dir
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        problems = "; ".join(f"RLHF_{str(e['loc'][0]).upper()}={e.get('input')!r}: {e['msg']}" for e in exc.errors())
        raise typer.BadParameter(problems, param_hint="the environment") from exc


def _migrate(settings: Settings) -> None:
    """Bring the database to the current schema; a bad URL or an unreachable server is a CLI error."""
    from . import migrate

    try:
        migrate.upgrade(settings.database_url)
    except Exception as exc:  # say which database, and why, in one line
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise typer.BadParameter(
            f"cannot open {settings.database_url!r}: {reason}", param_hint="--database-url"
        ) from exc


def _make_token(settings: Settings, role: str, name: str) -> str:
    from . import repository
    from .db import Database

    _migrate(settings)
    database = Database.from_settings(settings)
    try:
        with database.session(write=True) as session:
            _, token = repository.create_annotator(session, name, role)
            session.commit()
    finally:
        database.dispose()
    return token


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to listen on.")] = 8000,
    database_url: DatabaseOpt = None,
    media_dir: Annotated[
        Path | None, typer.Option(help="Video folder (default: RLHF_MEDIA_DIR or ./data/media).")
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (use several with PostgreSQL).")] = 1,
    admin_token: Annotated[bool, typer.Option("--admin-token", help="Make an admin token and print it first.")] = False,
    log_level: Annotated[str, typer.Option(help="uvicorn's log level.")] = "info",
    forwarded_allow_ips: Annotated[
        str | None,
        typer.Option(
            help="Proxies (comma-separated addresses, or '*') whose X-Forwarded-Proto/-For are believed, so that "
            "behind a TLS proxy the session cookie is marked Secure (default: FORWARDED_ALLOW_IPS or 127.0.0.1,::1)."
        ),
    ] = None,
) -> None:
    """Run the labeling service. Applies the database migrations first."""
    import uvicorn

    settings = _settings(database_url, media_dir)
    _migrate(settings)
    if admin_token:
        token = _make_token(settings, "admin", "admin")
        typer.echo(f"admin token (shown once): {token}")
    typer.echo(f"labeling service on http://{host}:{port}  (API docs: http://{host}:{port}/docs)")
    # Workers read the same settings from the environment.
    os.environ["RLHF_DATABASE_URL"] = settings.database_url
    os.environ["RLHF_MEDIA_DIR"] = str(settings.media_dir)
    uvicorn.run(
        "server.app:create_app_from_env",
        factory=True,
        host=host,
        port=port,
        workers=workers,
        log_level=log_level,
        access_log=False,
        proxy_headers=True,
        forwarded_allow_ips=forwarded_allow_ips,  # None: uvicorn reads FORWARDED_ALLOW_IPS, else 127.0.0.1,::1
    )


@token_app.command("create")
def token_create(
    role: Annotated[str, typer.Option(help=f"One of: {', '.join(ROLES)}.")],
    name: Annotated[str, typer.Option(help="Who the token is for.")],
    database_url: DatabaseOpt = None,
) -> None:
    """Make an annotator with a token; the token is printed alone on the last line."""
    from pydantic import ValidationError

    from .schemas import AnnotatorCreate

    try:
        AnnotatorCreate(name=name, role=role)
    except ValidationError as exc:
        problems = "; ".join(f"{e['loc'][0]}: {e['msg']}" for e in exc.errors())
        raise typer.BadParameter(problems) from exc
    settings = _settings(database_url)
    typer.echo(f"made {role} token for {name!r} (shown once):", err=True)
    typer.echo(_make_token(settings, role, name))


media_app = typer.Typer(help="Stored videos.", no_args_is_help=True, rich_markup_mode=None)
app.add_typer(media_app, name="media")


@media_app.command("prune")
def media_prune(
    older_than_days: Annotated[float, typer.Option(min=0, help="Keep videos of queries finished more recently.")] = 7.0,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only say what would be deleted.")] = False,
    database_url: DatabaseOpt = None,
    media_dir: Annotated[
        Path | None, typer.Option(help="Video folder (default: RLHF_MEDIA_DIR or ./data/media).")
    ] = None,
) -> None:
    """Delete the video files of labelled or expired queries (and of none), keeping every database row.

    The export needs only the database (queries, segments, labels, selection records and the
    videos' hashes), so it is unchanged; a pruned video's URL answers 410."""
    from datetime import timedelta

    from . import repository
    from .db import Database
    from .media import MediaStore
    from .models import utcnow

    settings = _settings(database_url, media_dir)
    _migrate(settings)
    database = Database.from_settings(settings)
    store = MediaStore(settings.media_dir, settings.secret_key)
    try:
        with database.session(write=True) as session:
            before = utcnow() - timedelta(days=older_than_days)
            removed, freed = repository.prune_videos(session, store, before, dry_run=dry_run)
            if not dry_run:
                session.commit()
    finally:
        database.dispose()

    verb = "would delete" if dry_run else "deleted"
    typer.echo(f"{verb} {removed} video file(s), {freed / 1e6:.1f} MB")


def _register_trainer_commands() -> None:
    from launcher.demo import demo
    from trainer.cli import render_policy, teacher, train

    app.command("train")(train)
    app.command("teacher")(teacher)
    app.command("render-policy")(render_policy)
    app.command("demo")(demo)


_register_trainer_commands()


def main() -> None:
    app()
