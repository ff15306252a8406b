"""Service settings, read from arguments or `RLHF_*` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_DATABASE_URL = "sqlite:///./data/rlhf.sqlite3"


class Settings(BaseSettings):
    """Everything the service reads at start-up. Build one per app (`create_app(settings)`)."""

    model_config = SettingsConfigDict(env_prefix="RLHF_", extra="ignore")

    database_url: str = Field(DEFAULT_DATABASE_URL, description="SQLAlchemy URL: sqlite:///path or postgresql://...")
    media_dir: Path = Field(Path("./data/media"), description="Where uploaded videos are stored by content hash.")
    max_video_bytes: int = Field(20 * 1024 * 1024, gt=0, description="Largest accepted video upload.")
    max_body_bytes: int = Field(8 * 1024 * 1024, gt=0, description="Largest accepted request body other than a video.")
    lease_s: float = Field(300.0, gt=0, description="How long a query handed out by `next` stays with its annotator.")
    max_skips_per_query: int = Field(3, ge=1, description="Skips after which a query is final (default per run).")
    media_url_ttl_s: int = Field(6 * 3600, gt=0, description="Lifetime of a signed video URL.")
    session_s: int = Field(7 * 24 * 3600, gt=0, description="Lifetime of a browser session after logging in.")
    secret_key: str | None = Field(
        None, description="Signs video URLs and sessions; generated into the media folder if unset."
    )
    sqlite_synchronous: Literal["OFF", "NORMAL", "FULL"] = Field(
        "FULL",
        description="SQLite's synchronous pragma. FULL: a 201 survives power loss; NORMAL: survives a process crash.",
    )
    db_pool_size: int = Field(20, ge=1, description="Connections per worker process (PostgreSQL).")
    db_writers: int = Field(
        4,
        ge=1,
        description="Threads per worker process for `next` and `label`, each with its own connection at "
        "most (PostgreSQL; at most the pool's size; SQLite has one). More only make more transactions wait on the "
        "same run's lock, at a cost in PostgreSQL's CPU.",
    )
    telemetry: bool = Field(
        False,
        description="FastAPI's OpenTelemetry spans, metrics and logs, for a configured provider. Off: no "
        "per-request check for one (it cost a few percent of the service's CPU per request).",
    )
    auth_cache_s: float = Field(
        2.0,
        ge=0,
        description="How long a worker trusts a token lookup; a revoked token stops working within this time.",
    )

    @field_validator("sqlite_synchronous", mode="before")
    @classmethod
    def _upper(cls, value):
        return value.upper() if isinstance(value, str) else value
