"""The service's rules, as functions over a session. Routes call these and commit.

The plain CRUD is here. The hot path's statements, `next` and `label` (`next_query` and
`submit_label`, with what they answer: `Lease`, `LabelRow`), are in leases.py, and importable
from here as before; the refusals (`ServiceError` and its kinds) are in errors.py, likewise.
The lock order below is the whole service's, both modules' (this is the one place it is written).

Locking. On SQLite every write transaction already holds the database's write lock
(`BEGIN IMMEDIATE`, see db.py), so the row locks below are no-ops there. On PostgreSQL every
write path takes its row locks in one order, so that two writers wait for each other in a line
and never each for the other (a deadlock, which PostgreSQL breaks by aborting one: a 503):

  1. the run's row (`runs`);
  2. query rows (`queries`), several of them in id order;
  3. batch rows (`batches`), in id order;
  4. video rows (`videos`), then the evaluation's row (`evaluations`);
  5. annotator rows (`annotators`).

A path may skip a level, never go back up one. Row locks that a foreign key takes on the row it
refers to (FOR KEY SHARE: a label's insert on its query, run, batch and annotator) conflict with
none of the locks taken here but FOR UPDATE, which only a query's own writers take, in order.

- `label` locks the run's row, then the query's, in its first statement (`leases._label_read_statement`),
  and, after the query's update, completes the batch. The run's lock serialises the run's label
  inserts: label ids commit in id order within a run, and the feed's cursor (`id > after`) never
  passes over a label that commits later with a smaller id. What the read saw of the caller's
  lease and labels is from before its wait for the locks; the write after it finishes the lease
  only if it is still open, so the same label posted twice at once is a 409.
- `next` takes one leasable query row with `FOR UPDATE SKIP LOCKED` (it never waits); whether
  a row is leasable depends only on its own columns (`status`, `lease_expires_at`), so the
  recheck PostgreSQL makes after a concurrent commit cannot hand one query to two annotators.
- Marking a run finished locks the run (`get_run(lock="update")`), then its open queries in id
  order, then closes its open batches in id order; a batch's close locks its open queries, then
  the batch. A new batch locks the run, then withdraws superseded queries (locked in id order,
  then checked again by a second statement, which sees a lease that a `next` committed while it
  waited, as `prune_videos` does for videos) and completes their batches.
- A progress report locks the run before it checks the run's status; an evaluation's upload
  takes the run's row FOR SHARE before it checks the status (a run being finished waits for it,
  and it for a run being finished), then upserts the video's row and the evaluation's.
- A query's video upload locks the query's row, then upserts the video's.
- A revocation locks the annotator's row: of two at once, the second is a 409.
- An edit of a run's instructions locks the run's row (FOR NO KEY UPDATE), then updates it. A
  label reads the run's instructions version in its first statement, under the same row's lock,
  so a label that waits for an edit checks its version against the edit's.
"""

from __future__ import annotations

import statistics
from collections.abc import Iterator, Sequence
from datetime import datetime, timedelta

from sqlalchemy import Select, and_, case, exists, func, or_, select, update
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, aliased, selectinload

from . import schemas
from .auth import Principal, hash_token, new_token

# the refusals and the hot path's names, importable from here as routes and tests always have
from .errors import Conflict, Forbidden, NotFound, ServiceError, Unprocessable  # noqa: F401
from .leases import (  # noqa: F401
    FINAL_STATUSES,
    LEASABLE,
    OUTCOME_OF,
    LabelRow,
    Lease,
    SegmentRow,
    canonical_outcome,
    finish_batch_if_done,
    insert_for,
    next_query,
    submit_label,
)
from .models import (
    Annotator,
    Assignment,
    Batch,
    Evaluation,
    InstructionsVersion,
    Label,
    Metric,
    Query,
    Run,
    Segment,
    Video,
    utcnow,
)


def _for_update(session: Session, stmt: Select, **kwargs) -> Select:
    if session.get_bind().dialect.name == "postgresql":
        return stmt.with_for_update(**kwargs)
    return stmt


# annotators


def create_annotator(session: Session, name: str, role: str) -> tuple[Annotator, str]:
    token = new_token()
    annotator = Annotator(name=name, role=role, token_hash=hash_token(token))
    session.add(annotator)
    session.flush()
    return annotator, token


def list_annotators(session: Session) -> list[Annotator]:
    return list(session.scalars(select(Annotator).order_by(Annotator.id)))


def revoke_annotator(session: Session, annotator_id: int, caller: Principal) -> Annotator:
    # locked: of two revocations at once, the second sees the first's and is a 409
    annotator = session.scalars(
        _for_update(
            session,
            select(Annotator).where(Annotator.id == annotator_id).execution_options(populate_existing=True),
            key_share=True,
        )
    ).first()
    if annotator is None:
        raise NotFound(f"annotator {annotator_id} does not exist")
    if annotator.id == caller.id:
        raise Conflict("an admin cannot revoke their own token")
    if annotator.revoked_at is not None:
        raise Conflict(f"annotator {annotator_id} is already revoked")
    annotator.revoked_at = utcnow()
    return annotator


def end_sessions(session: Session, annotator_id: int, epoch: int) -> bool:
    """Log out: move the annotator past `epoch`, ending every cookie made at it. False when a
    later log-out already did (the cookie was stale), so that two log-outs move it once."""
    result = session.execute(
        update(Annotator)
        .where(Annotator.id == annotator_id, Annotator.session_epoch == epoch)
        .values(session_epoch=Annotator.session_epoch + 1)
    )
    return result.rowcount == 1


# runs and metrics


def create_run(session: Session, owner: Principal, data: schemas.RunCreate, default_max_skips: int) -> Run:
    run = Run(
        name=data.name or f"{data.env}-{data.method}",
        env=data.env,
        method=data.method,
        config=data.config,
        labels_per_query=data.labels_per_query,
        max_skips=data.max_skips or default_max_skips,
        task_reward=data.task_reward,
        instructions=data.instructions,
        instructions_version=0 if data.instructions is None else 1,
        owner_id=owner.id,
    )
    session.add(run)
    session.flush()
    if data.instructions is not None:
        session.add(InstructionsVersion(run_id=run.id, version=1, text=data.instructions))
        session.flush()
    return run


def get_run(session: Session, caller: Principal, run_id: int, *, lock: str | None = None) -> Run:
    """The caller's run. `lock` (PostgreSQL; see the module's lock order): "update" for a write
    that changes the run or must not overlap a change of it (FOR NO KEY UPDATE: labels wait, as
    for each other), "share" for one that needs it unchanged until it commits (FOR SHARE)."""
    if lock is None:
        run = session.get(Run, run_id)
    else:
        stmt = select(Run).where(Run.id == run_id).execution_options(populate_existing=True)
        run = session.scalars(_for_update(session, stmt, read=lock == "share", key_share=lock == "update")).first()
    if run is None:
        raise NotFound(f"run {run_id} does not exist")
    if caller.role == "trainer" and run.owner_id != caller.id:
        raise Forbidden(f"run {run_id} belongs to another trainer")
    return run


def _lock_run(session: Session, run_id: int) -> None:
    """Serialise label inserts and batch changes within one run (PostgreSQL: FOR NO KEY UPDATE).
    Taking it again in the same transaction costs one round trip and waits for nothing."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(select(Run.id).where(Run.id == run_id).with_for_update(key_share=True))


# a query made final by `max_skips` skips with no other answer: it counts as labelled (its
# batch can close) but taught the reward model nothing
SKIPPED_OUT = and_(Query.status == "labeled", Query.n_labels == 0)


def loaded_batch_counts(batch: Batch) -> tuple[int, int, int, int]:
    """batch_counts of one batch whose queries are loaded."""
    labeled = [q for q in batch.queries if q.status == "labeled"]
    return (
        len(batch.queries),
        len(labeled),
        sum(q.n_labels == 0 for q in labeled),
        sum(q.status == "withdrawn" for q in batch.queries),
    )


def run_public(session: Session, runs: list[Run]) -> list[schemas.RunPublic]:
    ids = [run.id for run in runs]
    counts: dict[int, dict[str, int]] = {run_id: {} for run_id in ids}
    if ids:
        for run_id, n in session.execute(
            select(Batch.run_id, func.count()).where(Batch.run_id.in_(ids)).group_by(Batch.run_id)
        ):
            counts[run_id]["n_batches"] = n
        for run_id, n, n_labeled, n_skipped_out, n_withdrawn in session.execute(
            select(
                Query.run_id,
                func.count(),
                func.count().filter(Query.status == "labeled"),
                func.count().filter(SKIPPED_OUT),
                func.count().filter(Query.status == "withdrawn"),
            )
            .where(Query.run_id.in_(ids))
            .group_by(Query.run_id)
        ):
            counts[run_id].update(
                n_queries=n, n_labeled=n_labeled, n_skipped_out=n_skipped_out, n_withdrawn=n_withdrawn
            )
        for run_id, n in session.execute(
            select(Label.run_id, func.count()).where(Label.run_id.in_(ids)).group_by(Label.run_id)
        ):
            counts[run_id]["n_labels"] = n
    return [schemas.RunPublic.model_validate(run).model_copy(update=counts[run.id]) for run in runs]


def list_runs(session: Session, caller: Principal) -> list[Run]:
    stmt = select(Run).order_by(Run.id)
    if caller.role == "trainer":
        stmt = stmt.where(Run.owner_id == caller.id)
    return list(session.scalars(stmt))


def set_instructions(
    session: Session, run: Run, text: str, replacing: int | None = None, author_id: int | None = None
) -> Run:
    """New labelling instructions for the run (already checked: Markdown without HTML), one
    version on. The route has the run's row locked (get_run(lock="update")): two edits at once
    number their versions in a line, and a label, which reads the version under the same row's
    lock, is given either before the edit or under its version. `replacing`: the version the
    editor saw; another by now is a 409, and nothing changes. The new version's text is kept
    beside the earlier ones' (`InstructionsVersion`), with its author."""
    if replacing is not None and replacing != run.instructions_version:
        raise Conflict(
            f"run {run.id}'s instructions are at version {run.instructions_version} now, not {replacing}: "
            "someone edited them meanwhile; reload them and edit again"
        )
    run.instructions = text
    run.instructions_version += 1
    session.add(InstructionsVersion(run_id=run.id, version=run.instructions_version, text=text, author_id=author_id))
    session.flush()
    return run


def instructions_history(session: Session, run_id: int) -> list[InstructionsVersion]:
    """The run's kept versions of its instructions, oldest first (a run made with none: [])."""
    stmt = select(InstructionsVersion).where(InstructionsVersion.run_id == run_id).order_by(InstructionsVersion.version)
    return list(session.scalars(stmt))


def set_progress(session: Session, run: Run, step: int, updates: int | None, now: datetime) -> None:
    """Where the trainer is: the labels given from now on count their age from it."""
    if run.status != "running":
        raise Conflict(f"run {run.id} is {run.status}: it takes no progress reports")
    run.progress_step, run.progress_updates, run.progress_at = step, updates, now


# figures computed from the task's reward: for a run taught with no reward they mean nothing (the
# trainer leaves them out of such a run's curves; the service refuses them all the same)
TASK_REWARD_METRICS = (
    "eval_return",
    "eval_success",
    "onpolicy_accuracy",
    "onpolicy_rank_corr",
    "heldout_accuracy",
    "heldout_rank_corr",
)


def add_metrics(session: Session, run: Run, data: schemas.MetricsIn) -> int:
    if not run.task_reward:
        refused = sorted(set(data.values) & set(TASK_REWARD_METRICS))
        if refused:
            raise Unprocessable(
                f"run {run.id} has no task reward: it takes no metrics computed from it ({', '.join(refused)})"
            )
    session.add_all(
        Metric(run_id=run.id, step=data.step, name=name, value=value) for name, value in data.values.items()
    )
    return len(data.values)


def list_metrics(session: Session, run: Run, names: list[str] | None) -> list[Metric]:
    stmt = select(Metric).where(Metric.run_id == run.id).order_by(Metric.name, Metric.step, Metric.id)
    if names:
        stmt = stmt.where(Metric.name.in_(names))
    return list(session.scalars(stmt))


# batches


def create_batch(session: Session, run: Run, data: schemas.BatchCreate, client_key: str | None) -> tuple[Batch, bool]:
    """Store a batch and its queries (status `pending` until both videos arrive).

    With a `client_key` a retried request returns the batch made the first time (created=False)."""
    _lock_run(session, run.id)
    if not run.task_reward and any(
        q.reference_step_reward is not None or any(seg.true_rewards is not None for seg in q.segments)
        for q in data.queries
    ):
        raise Unprocessable(
            f"run {run.id} has no task reward: its queries take no true_rewards and no reference_step_reward"
        )
    if client_key is not None:
        existing = session.scalars(select(Batch).where(Batch.run_id == run.id, Batch.client_key == client_key)).first()
        if existing is not None:
            if len(existing.queries) != len(data.queries):
                raise Conflict(f"Idempotency-Key {client_key!r} was used for a different batch")
            return existing, False
    index = session.scalar(select(func.coalesce(func.max(Batch.index), -1)).where(Batch.run_id == run.id)) + 1
    now = utcnow()
    batch = Batch(
        run_id=run.id, index=index, client_key=client_key, step=data.step, updates=data.updates, created_at=now
    )
    session.add(batch)
    session.flush()
    for query_in in data.queries:
        query = Query(
            batch_id=batch.id,
            run_id=run.id,
            selection=query_in.selection,
            video=query_in.video.model_dump() if query_in.video is not None else None,
            reference_step_reward=query_in.reference_step_reward,
            labels_wanted=run.labels_per_query,
            max_skips=run.max_skips,
            segments=[
                Segment(
                    position=position,
                    start_step=seg.start_step,
                    length=seg.length,
                    episode=seg.episode,
                    true_rewards=seg.true_rewards,  # and true_return with them (Segment._keep_true_return)
                )
                for position, seg in enumerate(query_in.segments)
            ],
        )
        batch.queries.append(query)
    session.flush()
    if data.step is not None:  # the trainer is where it selected these pairs
        set_progress(session, run, data.step, data.updates, now)
    if data.withdraw_superseded:
        _withdraw_superseded(session, run, batch, now)
    return batch, True


def _withdraw_superseded(session: Session, run: Run, batch: Batch, now: datetime) -> None:
    """The run's queries of earlier batches that nobody has been handed yet are withdrawn by
    `batch`: they are off-policy by now, and the trainer gives their budget back. The rows are
    locked, then checked again by a second statement, which on PostgreSQL sees a lease that a
    `next` committed while this waited for the rows."""
    never_leased = ~exists().where(Assignment.query_id == Query.id)
    superseded = select(Query.id).where(
        Query.run_id == run.id, Query.batch_id != batch.id, Query.status.in_(("pending", "ready")), never_leased
    )
    candidates = list(session.scalars(_for_update(session, superseded.order_by(Query.id), of=Query)))
    chunks = [candidates[i : i + 500] for i in range(0, len(candidates), 500)]
    still = [query_id for chunk in chunks for query_id in session.scalars(superseded.where(Query.id.in_(chunk)))]
    batches = set()
    for chunk in (still[i : i + 500] for i in range(0, len(still), 500)):
        batches.update(session.scalars(select(Query.batch_id).where(Query.id.in_(chunk)).distinct()))
        session.execute(
            update(Query)
            .where(Query.id.in_(chunk))
            .values(status="withdrawn", finished_at=now, lease_expires_at=None, withdrawn_by=batch.id)
            .execution_options(synchronize_session=False)
        )
    for batch_id in sorted(batches):  # a batch whose last open queries these were is complete
        finish_batch_if_done(session, batch_id, now)


def withdrew(session: Session, batch_ids: list[int]) -> dict[int, list[int]]:
    """The queries each batch's post withdrew."""
    by_batch: dict[int, list[int]] = {batch_id: [] for batch_id in batch_ids}
    if batch_ids:
        for query_id, batch_id in session.execute(
            select(Query.id, Query.withdrawn_by).where(Query.withdrawn_by.in_(batch_ids)).order_by(Query.id)
        ):
            by_batch[batch_id].append(query_id)
    return by_batch


def get_batch(session: Session, caller: Principal, batch_id: int) -> Batch:
    batch = session.scalars(
        select(Batch).where(Batch.id == batch_id).options(selectinload(Batch.queries).selectinload(Query.segments))
    ).first()
    if batch is None:
        raise NotFound(f"batch {batch_id} does not exist")
    get_run(session, caller, batch.run_id)
    return batch


def _lock_open_queries(session: Session, *where) -> None:
    """Lock the queries that are not final yet (PostgreSQL), in id order: two writers that take
    overlapping sets of query rows then wait for each other, never each for the other."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(
            select(Query.id)
            .where(*where, Query.status.not_in(FINAL_STATUSES))
            .order_by(Query.id)
            .with_for_update(key_share=True)
        )


def close_batch(session: Session, batch: Batch) -> int:
    """Expire the batch's queries that have no final label; return how many."""
    now = utcnow()
    _lock_open_queries(session, Query.batch_id == batch.id)
    expired = session.execute(
        update(Query)
        .where(Query.batch_id == batch.id, Query.status.not_in(FINAL_STATUSES))
        .values(status="expired", finished_at=now, lease_expires_at=None)
    ).rowcount
    # only an open batch becomes closed: one whose last label committed meanwhile stays complete
    session.execute(
        update(Batch)
        .where(Batch.id == batch.id, Batch.status == "open")
        .values(status="closed", closed_at=now)
        .execution_options(synchronize_session=False)
    )
    session.refresh(batch)
    return expired


def set_run_status(session: Session, run: Run, status: str) -> None:
    """A run that is no longer running takes no more labels: its open batches are closed (their
    unfinished queries expire) instead of being handed to annotators whose work nobody reads."""
    _lock_run(session, run.id)  # the run first (the route has it locked already)
    run.status = status
    if status != "running":
        session.flush()
        open_batch = exists().where(Batch.id == Query.batch_id, Batch.status == "open")
        _lock_open_queries(session, Query.run_id == run.id, open_batch)  # then its open queries, in id order
        for batch in session.scalars(
            select(Batch).where(Batch.run_id == run.id, Batch.status == "open").order_by(Batch.id)
        ).all():  # then its batches
            close_batch(session, batch)


def batch_counts(session: Session, batch_ids: list[int]) -> dict[int, tuple[int, int, int, int]]:
    """(queries, labelled, skipped out, withdrawn) of each batch."""
    counts = {batch_id: (0, 0, 0, 0) for batch_id in batch_ids}
    for batch_id, n, n_labeled, n_skipped_out, n_withdrawn in session.execute(
        select(
            Query.batch_id,
            func.count(),
            func.count().filter(Query.status == "labeled"),
            func.count().filter(SKIPPED_OUT),
            func.count().filter(Query.status == "withdrawn"),
        )
        .where(Query.batch_id.in_(batch_ids))
        .group_by(Query.batch_id)
    ):
        counts[batch_id] = (n, n_labeled, n_skipped_out, n_withdrawn)
    return counts


def list_batches(session: Session, run: Run) -> list[Batch]:
    return list(session.scalars(select(Batch).where(Batch.run_id == run.id).order_by(Batch.index)))


# queries and videos


def get_query(session: Session, caller: Principal, query_id: int, *, lock: bool = False) -> Query:
    stmt = select(Query).where(Query.id == query_id)
    if lock:
        stmt = _for_update(session, stmt)
    query = session.scalars(stmt).first()
    if query is None:
        raise NotFound(f"query {query_id} does not exist")
    if caller.role == "trainer":
        get_run(session, caller, query.run_id)
    return query


def _video_column(side: str) -> str:
    return "video_first" if side == "left" else "video_second"


def check_video_change(query: Query, side: str, sha256: str) -> bool:
    """Whether storing this video changes the query; Conflict once its videos are fixed."""
    if query.status == "pending":
        return getattr(query, _video_column(side)) != sha256
    if getattr(query, _video_column(side)) == sha256:
        return False  # a retried upload of the same file
    raise Conflict(f"query {query.id} is {query.status}: its videos can no longer change")


def attach_video(session: Session, query: Query, side: str, sha256: str, content_type: str, size: int) -> bool:
    """Record a query's video; return True when this made the query ready."""
    if not check_video_change(query, side, sha256):
        return False
    column = _video_column(side)
    store_video_row(session, sha256, content_type, size)
    setattr(query, column, sha256)
    if query.video_first and query.video_second:
        query.status = "ready"
        return True
    return False


def store_video_row(session: Session, sha256: str, content_type: str, size: int) -> None:
    """The row of a stored video file. Two uploads of the same new file may race: the second
    insert changes nothing; a file that was pruned and now uploaded again (MediaStore.save wrote
    it anew) is no longer pruned."""
    dialect = session.get_bind().dialect.name
    insert = postgresql_insert if dialect == "postgresql" else sqlite_insert
    session.execute(
        insert(Video)
        .values(sha256=sha256, content_type=content_type, size_bytes=size, created_at=utcnow())
        .on_conflict_do_update(index_elements=["sha256"], set_={"pruned_at": None})
    )


def put_evaluation(session: Session, run: Run, step: int, queries: int, labels: int, sha256: str) -> Evaluation:
    """The run's evaluation video at `step`: new, or replaced (a resumed run renders it again).

    One upsert: a `SELECT ... FOR UPDATE` locks nothing while the row does not exist yet, so two
    uploads of one step at once both inserted it and one hit `uq_evaluations_run_step`. The
    second now waits for the first on the unique index and then replaces its row."""
    dialect = session.get_bind().dialect.name
    values = {"queries": queries, "labels": labels, "video": sha256}
    stmt = insert_for(dialect)(Evaluation).values(run_id=run.id, step=step, created_at=utcnow(), **values)
    stmt = stmt.on_conflict_do_update(index_elements=["run_id", "step"], set_=values).returning(Evaluation)
    return session.scalars(stmt, execution_options={"populate_existing": True}).one()


def list_evaluations(session: Session, run: Run) -> list[Evaluation]:
    """Latest first."""
    return list(session.scalars(select(Evaluation).where(Evaluation.run_id == run.id).order_by(Evaluation.step.desc())))


def effective_status(query: Query, now: datetime) -> str:
    if query.status == "assigned" and query.lease_expires_at is not None and query.lease_expires_at <= now:
        return "ready"
    return query.status


def _available(caller: Principal, now: datetime, run_id: int | None, exclude: Sequence[int] = ()):
    """Queries this annotator could be leased now: free (or their leases ran out), not yet labelled by them."""
    condition = and_(
        or_(Query.status == "ready", and_(Query.status == "assigned", Query.lease_expires_at <= now)),
        ~exists().where(Label.query_id == Query.id, Label.annotator_id == caller.id),
    )
    if run_id is not None:
        condition = and_(condition, Query.run_id == run_id)
    if exclude:
        condition = and_(condition, Query.id.notin_(list(exclude)))
    if caller.role == "teacher":  # never a run taught with no reward (as `next`)
        condition = and_(condition, exists().where(Run.id == Query.run_id, Run.task_reward.is_(True)))
    return condition


def waiting_count(session: Session, caller: Principal, run_id: int | None) -> tuple[int, list[tuple[Run, int]]]:
    """What the caller could be given now: in all (or in `run_id`), and per running run."""
    now = utcnow()
    total = session.scalar(select(func.count()).select_from(Query).where(_available(caller, now, run_id)))
    per_run = dict(
        session.execute(
            select(Query.run_id, func.count()).where(_available(caller, now, None)).group_by(Query.run_id)
        ).all()
    )
    runs = session.scalars(select(Run).where(or_(Run.status == "running", Run.id.in_(list(per_run)))).order_by(Run.id))
    return total, [(run, per_run.get(run.id, 0)) for run in runs]


def label_feed(session: Session, run: Run, after: int, limit: int) -> list[Label]:
    return list(
        session.scalars(select(Label).where(Label.run_id == run.id, Label.id > after).order_by(Label.id).limit(limit))
    )


def run_stats(session: Session, run: Run) -> dict:
    """Label counts of a run and, per annotator: labels, median response time, how often they
    chose the left side of a strict answer, and agreement with the true returns where known.

    Counted in SQL (the dashboard asks every 5 s): a label is judged when it is strict and both
    segments have true returns that differ; it agrees when it picked the larger one."""
    first, second = aliased(Segment), aliased(Segment)
    strict = Label.choice.in_(("left", "right"))
    judged = and_(
        strict, first.true_return.is_not(None), second.true_return.is_not(None), first.true_return != second.true_return
    )
    agrees = and_(
        judged,
        or_(
            and_(second.true_return > first.true_return, Label.outcome == "second"),
            and_(first.true_return > second.true_return, Label.outcome == "first"),
        ),
    )

    def count(condition):
        return func.coalesce(func.sum(case((condition, 1), else_=0)), 0)

    rows = session.execute(
        select(
            Label.annotator_id,
            Annotator.name,
            func.min(Label.source).label("source"),
            func.count().label("labels"),
            count(strict).label("strict"),
            count(Label.choice == "left").label("left"),
            count(Label.choice == "right").label("right"),
            count(Label.choice == "equal").label("equal"),
            count(judged).label("judged"),
            count(agrees).label("agree"),
        )
        .join(Annotator, Annotator.id == Label.annotator_id)
        .outerjoin(first, and_(first.query_id == Label.query_id, first.position == 0))
        .outerjoin(second, and_(second.query_id == Label.query_id, second.position == 1))
        .where(Label.run_id == run.id)
        .group_by(Label.annotator_id, Annotator.name)
        .order_by(func.min(Label.id))  # in the order they first answered
    ).all()
    times: dict[int, list[int]] = {}  # read after the counts: on PostgreSQL a later snapshot, which has their labels
    for annotator_id, ms in session.execute(
        select(Label.annotator_id, Label.response_ms).where(Label.run_id == run.id, Label.response_ms.is_not(None))
    ):
        times.setdefault(annotator_id, []).append(ms)
    choices = {c: sum(getattr(r, c) for r in rows) for c in ("left", "right", "equal")}
    choices["skip"] = sum(r.labels for r in rows) - sum(choices.values())
    annotators = [
        {
            "annotator_id": r.annotator_id,
            "name": r.name,
            "source": r.source,
            "labels": r.labels,
            "median_response_ms": round(statistics.median(times[r.annotator_id])) if r.annotator_id in times else None,
            "left_share": r.left / r.strict if r.strict else None,
            "agreement": r.agree / r.judged if r.judged else None,
            "judged": r.judged,
        }
        for r in rows
    ]
    return {"run_id": run.id, "labels": sum(r.labels for r in rows), "choices": choices, "annotators": annotators}


def run_pace(session: Session, run: Run, window_s: int, now: datetime, points: int = 300) -> dict:
    """How fast the run asks and is answered, and how old its queries are when answered (the
    dashboard's pace view): counts, rates over the run and over the last `window_s` seconds,
    the age summaries, and the timeline and ages thinned to at most `points` each."""
    counts = session.execute(
        select(
            func.count(),
            func.count().filter(Query.status == "labeled"),
            func.count().filter(Query.status == "withdrawn"),
            func.count().filter(Query.status.not_in(FINAL_STATUSES)),
        ).where(Query.run_id == run.id)
    ).one()
    posted, answered, withdrawn, unanswered = counts
    withdrew_at = dict(
        session.execute(
            select(Query.withdrawn_by, func.count())
            .where(Query.run_id == run.id, Query.withdrawn_by.is_not(None))
            .group_by(Query.withdrawn_by)
        ).all()
    )
    asks = [
        (created, n - withdrew_at.get(batch_id, 0))
        for batch_id, created, n in session.execute(
            select(Batch.id, Batch.created_at, func.count(Query.id))
            .join(Query, Query.batch_id == Batch.id)
            .where(Batch.run_id == run.id)
            .group_by(Batch.id, Batch.created_at)
            .order_by(Batch.created_at)
        )
    ]
    labels = session.execute(
        select(Label.created_at, Label.age_steps, Label.age_updates, Label.age_s, Batch.step)
        .join(Batch, Batch.id == Label.batch_id)
        .where(Label.run_id == run.id)
        .order_by(Label.id)
    ).all()
    events = sorted([(at, n, 0) for at, n in asks] + [(label.created_at, 0, 1) for label in labels], key=lambda e: e[0])
    timeline, asked, given = [], 0, 0
    for at, n, label in events:
        asked, given = asked + n, given + label
        timeline.append({"at": at, "asked": asked, "labels": given})
    span_min = (events[-1][0] - events[0][0]).total_seconds() / 60 if events else 0.0
    since = now - timedelta(seconds=window_s)
    created = run.created_at if run.created_at.tzinfo else run.created_at.replace(tzinfo=now.tzinfo)
    recent_s = max(1.0, min(float(window_s), (now - created).total_seconds()))
    recent_asked = sum(n for at, n in asks if at > since)
    recent_labels = sum(label.created_at > since for label in labels)
    ages = [
        {
            "at": label.created_at,
            "age_steps": label.age_steps,
            "age_s": label.age_s,
            "step": None if label.age_steps is None or label.step is None else label.step + label.age_steps,
        }
        for label in labels
    ]
    return {
        "run_id": run.id,
        "asked": posted - withdrawn,
        "answered": answered,
        "unanswered": unanswered,
        "withdrawn": withdrawn,
        "labels": len(labels),
        "window_s": window_s,
        "ask_per_min": (posted - withdrawn) / span_min if span_min > 0 else None,
        "answer_per_min": len(labels) / span_min if span_min > 0 else None,
        # over the window, or over the run's life where it is younger: a run a minute old has not
        # had ten minutes to ask in, and dividing by ten would understate its rate tenfold
        "recent_window_s": recent_s,
        "recent_ask_per_min": recent_asked / (recent_s / 60),
        "recent_answer_per_min": recent_labels / (recent_s / 60),
        "age_steps": _summary([label.age_steps for label in labels]),
        "age_updates": _summary([label.age_updates for label in labels]),
        "age_s": _summary([label.age_s for label in labels]),
        "progress_step": run.progress_step,
        "progress_at": run.progress_at,
        "timeline": _thin(timeline, points),
        "ages": _thin(ages, points),
    }


def _summary(values: list[float | None]) -> dict:
    known = [float(v) for v in values if v is not None]
    if not known:
        return {"labels": 0}
    p90 = statistics.quantiles(known, n=10, method="inclusive")[-1] if len(known) > 1 else known[0]
    return {"labels": len(known), "mean": statistics.fmean(known), "median": statistics.median(known), "p90": p90}


def _thin(rows: list[dict], points: int) -> list[dict]:
    """At most `points` rows, evenly spaced, the first and the last always kept."""
    if len(rows) <= points:
        return rows
    keep = sorted({round(i * (len(rows) - 1) / (points - 1)) for i in range(points)})
    return [rows[i] for i in keep]


def labels_of_queries(session: Session, query_ids: list[int]) -> dict[int, list[Label]]:
    by_query: dict[int, list[Label]] = {query_id: [] for query_id in query_ids}
    if query_ids:
        for label in session.scalars(select(Label).where(Label.query_id.in_(query_ids)).order_by(Label.id)):
            by_query[label.query_id].append(label)
    return by_query


def iter_run_queries(session: Session, run: Run, chunk: int = 500) -> Iterator[list[Query]]:
    last = 0
    while True:
        queries = list(
            session.scalars(
                select(Query)
                .where(Query.run_id == run.id, Query.id > last)
                .order_by(Query.id)
                .limit(chunk)
                .options(selectinload(Query.segments))
            )
        )
        if not queries:
            return
        yield queries
        last = queries[-1].id


def video_types(session: Session, hashes: set[str]) -> dict[str, str]:
    if not hashes:
        return {}
    return dict(session.execute(select(Video.sha256, Video.content_type).where(Video.sha256.in_(hashes))).all())


def table_counts(session: Session) -> dict[str, int]:
    from .models import Base

    return {
        name: session.scalar(select(func.count()).select_from(table)) for name, table in Base.metadata.tables.items()
    }


def prunable_videos(
    session: Session, before: datetime, *, lock: bool = False, among: list[str] | None = None
) -> list[Video]:
    """Stored videos no open query needs: every query showing them is labelled or expired
    (finished before `before`), or none refers to them and they are older than `before`.
    `lock` takes their rows (PostgreSQL: FOR UPDATE); `among` looks only at these hashes."""
    open_use = exists().where(
        or_(Query.video_first == Video.sha256, Query.video_second == Video.sha256),
        or_(Query.status.notin_(FINAL_STATUSES), Query.finished_at.is_(None), Query.finished_at >= before),
    )
    policy_video = exists().where(Evaluation.video == Video.sha256)  # kept for as long as its run
    stmt = (
        select(Video)
        .where(Video.pruned_at.is_(None), Video.created_at < before, ~open_use, ~policy_video)
        .order_by(Video.created_at)
    )
    if among is not None:
        stmt = stmt.where(Video.sha256.in_(among))
    return list(session.scalars(stmt.with_for_update() if lock else stmt))


def prune_videos(session: Session, store, before: datetime, *, dry_run: bool = False) -> tuple[int, int]:
    """Delete the files of `prunable_videos` and mark their rows pruned; (files, bytes). The
    caller commits.

    An upload of the same bytes for a new query may run alongside. Its transaction upserts the
    video's row before it commits the query's reference, and writes the file again if it is
    missing by then. So the rows are locked first (an upload that got there first has then
    committed, and one that comes later waits for this commit, then writes the file anew), and
    checked again by a second statement, which on PostgreSQL sees what committed meanwhile. On
    SQLite the write transaction excludes the upload's from the start."""
    candidates = prunable_videos(session, before, lock=not dry_run)
    if not dry_run and candidates:
        hashes = [video.sha256 for video in candidates]
        still = {
            video.sha256
            for i in range(0, len(hashes), 500)
            for video in prunable_videos(session, before, among=hashes[i : i + 500])
        }
        candidates = [video for video in candidates if video.sha256 in still]
    now = utcnow()
    for video in candidates:
        if not dry_run:
            store.path_for(video.sha256, video.content_type).unlink(missing_ok=True)
            video.pruned_at = now
    return len(candidates), sum(video.size_bytes for video in candidates)
