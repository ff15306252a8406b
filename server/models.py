"""ORM rows. Times are stored as naive UTC on both databases (`UTCDateTime`)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    text,
    true,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, validates

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

ROLES = ("admin", "trainer", "labeler", "teacher")
QUERY_STATUSES = ("pending", "ready", "assigned", "labeled", "expired", "withdrawn")
_LEASABLE = "status IN ('ready', 'assigned')"  # (repository.LEASABLE, as SQL)
CHOICES = ("left", "right", "equal", "skip")
OUTCOMES = ("first", "second", "equal", "skip")


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator):
    """Aware datetimes in Python, naive UTC in the database (SQLite has no time zones)."""

    impl = DateTime(timezone=False)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use aware UTC datetimes")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {dict[str, Any]: JSON, datetime: UTCDateTime}


class Annotator(Base):
    """Whoever calls the API: a person, a scripted teacher, a trainer or an admin. One token each."""

    __tablename__ = "annotators"
    __table_args__ = (CheckConstraint(_in("role", ROLES), name="role"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64))
    role: Mapped[str] = mapped_column(String(16))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None]
    # Session cookies carry this number; logging out increments it, which ends every cookie
    # issued before, including copies.
    session_epoch: Mapped[int] = mapped_column(Integer, default=0, server_default="0")


class Run(Base):
    __tablename__ = "runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    env: Mapped[str] = mapped_column(String(128))
    method: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="running")
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    labels_per_query: Mapped[int] = mapped_column(Integer, default=1)
    max_skips: Mapped[int] = mapped_column(Integer, default=3)
    owner_id: Mapped[int] = mapped_column(ForeignKey("annotators.id"), index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    # where the trainer last said it was (PUT .../progress): each label's age is counted from it
    progress_step: Mapped[int | None] = mapped_column(Integer)
    progress_updates: Mapped[int | None] = mapped_column(Integer)
    progress_at: Mapped[datetime | None]
    # False: a behaviour taught with no reward (issue 19). Only people label it; no true rewards
    # are stored for it, and scripted teachers (which judge by them) are refused.
    task_reward: Mapped[bool] = mapped_column(Boolean, default=True, server_default=true())
    # what the people who label it are asked to teach (Markdown without HTML; issue 40), and its
    # version: 0 while it has none, 1 when made with them, one more at each edit
    instructions: Mapped[str | None] = mapped_column(Text)
    instructions_version: Mapped[int] = mapped_column(Integer, default=0, server_default="0")

    owner: Mapped[Annotator] = relationship()


class Metric(Base):
    __tablename__ = "metrics"
    __table_args__ = (Index("ix_metrics_run_name_step", "run_id", "name", "step"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    step: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(64))
    value: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Batch(Base):
    """One feedback session of a run. `client_key` makes a retried POST return the same batch."""

    __tablename__ = "batches"
    __table_args__ = (
        UniqueConstraint("run_id", "index", name="uq_batches_run_index"),
        UniqueConstraint("run_id", "client_key", name="uq_batches_run_client_key"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="open")
    client_key: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[datetime | None]
    step: Mapped[int | None] = mapped_column(Integer)  # env step and SAC update at which its pairs were selected
    updates: Mapped[int | None] = mapped_column(Integer)

    queries: Mapped[list[Query]] = relationship(
        back_populates="batch", order_by="Query.id", foreign_keys="Query.batch_id"
    )


class Video(Base):
    """A stored file, named by the SHA-256 of its bytes."""

    __tablename__ = "videos"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    content_type: Mapped[str] = mapped_column(String(32))
    size_bytes: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    pruned_at: Mapped[datetime | None]  # the file was deleted by `rlhf media prune`; the row stays for the export


class Query(Base):
    """A pair of segments. `status` is `ready` while it can take another lease and `assigned`
    while its leases fill it; `lease_expires_at` is then when the earliest lease runs out.
    `withdrawn`: a later batch of the run superseded it before anyone was handed it."""

    __tablename__ = "queries"
    __table_args__ = (
        CheckConstraint(_in("status", QUERY_STATUSES), name="status"),
        Index("ix_queries_status_id", "status", "id"),
        Index("ix_queries_run_status_id", "run_id", "status", "id"),
        # the leasable queries in id order, for `next` (leases._lease_update): without them
        # its candidate scan walked the primary key past every query already labelled
        Index(
            "ix_queries_leasable_run_id", "run_id", "id", postgresql_where=text(_LEASABLE), sqlite_where=text(_LEASABLE)
        ),
        Index("ix_queries_leasable_id", "id", postgresql_where=text(_LEASABLE), sqlite_where=text(_LEASABLE)),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    batch_id: Mapped[int] = mapped_column(ForeignKey("batches.id", ondelete="CASCADE"), index=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    status: Mapped[str] = mapped_column(String(16), default="pending")
    selection: Mapped[dict[str, Any]] = mapped_column(default=dict)
    video: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # width, height, fps, frames of both videos
    reference_step_reward: Mapped[float | None] = mapped_column(Float)  # scripted teachers' threshold scale
    video_first: Mapped[str | None] = mapped_column(ForeignKey("videos.sha256"))
    video_second: Mapped[str | None] = mapped_column(ForeignKey("videos.sha256"))
    labels_wanted: Mapped[int] = mapped_column(Integer, default=1)
    max_skips: Mapped[int] = mapped_column(Integer, default=3)
    n_labels: Mapped[int] = mapped_column(Integer, default=0)
    n_skips: Mapped[int] = mapped_column(Integer, default=0)
    lease_expires_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None]
    withdrawn_by: Mapped[int | None] = mapped_column(ForeignKey("batches.id", ondelete="SET NULL"), index=True)

    batch: Mapped[Batch] = relationship(back_populates="queries", foreign_keys=[batch_id])
    segments: Mapped[list[Segment]] = relationship(order_by="Segment.position", cascade="all, delete-orphan")


class Segment(Base):
    __tablename__ = "segments"
    __table_args__ = (
        UniqueConstraint("query_id", "position", name="uq_segments_query_position"),
        CheckConstraint("position IN (0, 1)", name="position"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)
    start_step: Mapped[int] = mapped_column(Integer)
    length: Mapped[int] = mapped_column(Integer)
    episode: Mapped[int | None] = mapped_column(Integer)
    true_rewards: Mapped[list[float] | None] = mapped_column(JSON)
    true_return: Mapped[float | None] = mapped_column(Float)  # sum(true_rewards), for the run's statistics in SQL

    @validates("true_rewards")
    def _keep_true_return(self, _key: str, rewards: list[float] | None) -> list[float] | None:
        self.true_return = None if rewards is None else float(sum(rewards))
        return rewards


class Assignment(Base):
    """A lease of a query to one annotator, with the side order that annotator was shown."""

    __tablename__ = "assignments"
    __table_args__ = (
        UniqueConstraint("query_id", "annotator_id", name="uq_assignments_query_annotator"),
        Index("ix_assignments_annotator_open", "annotator_id", "finished_at", "expires_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id", ondelete="CASCADE"))
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id"))
    swapped: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]
    finished_at: Mapped[datetime | None]


class Label(Base):
    """An answer: `choice` as the annotator saw the pair, `outcome` relative to the posted segments."""

    __tablename__ = "labels"
    __table_args__ = (
        UniqueConstraint("query_id", "annotator_id", name="uq_labels_query_annotator"),
        CheckConstraint(_in("choice", CHOICES), name="choice"),
        CheckConstraint(_in("outcome", OUTCOMES), name="outcome"),
        Index("ix_labels_run_id_id", "run_id", "id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id", ondelete="CASCADE"))
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    batch_id: Mapped[int] = mapped_column(ForeignKey("batches.id", ondelete="CASCADE"))
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id"), index=True)
    assignment_id: Mapped[int] = mapped_column(ForeignKey("assignments.id"))
    choice: Mapped[str] = mapped_column(String(8))
    outcome: Mapped[str] = mapped_column(String(8))
    source: Mapped[str] = mapped_column(String(16))
    swapped: Mapped[bool] = mapped_column(Boolean)
    response_ms: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    # how old the query was when this answer came: since its pairs were selected, in env steps
    # and SAC updates (from the run's last progress report), and seconds (since its batch was posted)
    age_steps: Mapped[int | None] = mapped_column(Integer)
    age_updates: Mapped[int | None] = mapped_column(Integer)
    age_s: Mapped[float | None] = mapped_column(Float)
    # the run's instructions' version this answer was given under (0: the run had none)
    instructions_version: Mapped[int] = mapped_column(Integer, default=0, server_default="0")

    annotator: Mapped[Annotator] = relationship(lazy="joined")


class Evaluation(Base):
    """A video of the run's policy at one of its evaluations: one deterministic episode, rendered
    by the trainer's render worker and uploaded with the step and the queries asked by then."""

    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("run_id", "step", name="uq_evaluations_run_step"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    step: Mapped[int] = mapped_column(Integer)
    queries: Mapped[int] = mapped_column(Integer)
    labels: Mapped[int] = mapped_column(Integer)
    video: Mapped[str] = mapped_column(ForeignKey("videos.sha256"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class InstructionsVersion(Base):
    """Each version of a run's labelling instructions, as given: a label records the version it
    was given under (`Label.instructions_version`), and this is that version's text. Written with
    the run (version 1) and at each edit; `author_id` is the admin who edited (none for the text
    the run was made with, or for a version kept by migration 0010 from before this table)."""

    __tablename__ = "instructions_versions"
    __table_args__ = (UniqueConstraint("run_id", "version", name="uq_instructions_versions_run_version"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    text: Mapped[str] = mapped_column(Text)
    author_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id", ondelete="SET NULL"))
    # when it was given; None for a version migration 0010 found already edited (when is not known)
    created_at: Mapped[datetime | None] = mapped_column(default=utcnow)
