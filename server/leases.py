"""The hot path's statements: `next` (lease a query: `next_query`) and `label` (answer it, a skip
included: `submit_label`), the two requests a labeller makes per answer, as a few Core statements
each, built once (so SQLAlchemy compiles each once per dialect and its cache key is memoised) and
run through `Prepared` (prepared.py). A `next` with `exclude` leaves out the queries whose
answers are still within the web UI's undo window.

Their locks follow the lock order written in repository.py's docstring (the one place it is
written), which the service's other writes, the plain CRUD in repository.py, follow too.
"""

from __future__ import annotations

import functools
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import (
    JSON,
    Boolean,
    Connection,
    Integer,
    and_,
    bindparam,
    case,
    exists,
    false,
    func,
    insert,
    literal_column,
    or_,
    select,
    true,
    type_coerce,
    update,
)
from sqlalchemy.dialects.postgresql import aggregate_order_by
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from . import schemas
from .auth import Principal
from .errors import Conflict, Forbidden, NotFound, Unprocessable
from .models import Assignment, Batch, Label, Query, Run, Segment, UTCDateTime, utcnow
from .prepared import Prepared

FINAL_STATUSES = ("labeled", "expired", "withdrawn")
LEASABLE = ("ready", "assigned")

_queries, _assignments, _labels = Query.__table__, Assignment.__table__, Label.__table__
_segments, _batches, _runs = Segment.__table__, Batch.__table__, Run.__table__


def _connection(db: Session | Connection) -> Connection:
    return db.connection() if isinstance(db, Session) else db


def insert_for(dialect: str):
    return postgresql_insert if dialect == "postgresql" else sqlite_insert


def _one_of(column, values: tuple[str, ...]):
    """`column IN values` as plain comparisons: a literal IN list is an expanding parameter,
    which SQLAlchemy renders anew at every execution."""
    return or_(*(column == value for value in values))


@functools.cache
def _finish_batch_statement() -> Prepared:
    q, b = _queries.c, _batches.c
    still_open = exists().where(q.batch_id == b.id, ~_one_of(q.status, FINAL_STATUSES))
    return Prepared(
        update(_batches)
        .where(b.id == bindparam("batch_id"), b.status == "open", ~still_open)
        .values(status="complete", closed_at=bindparam("now", type_=UTCDateTime()))
    )


def finish_batch_if_done(db: Session | Connection, batch_id: int, now: datetime) -> None:
    _finish_batch_statement().run(_connection(db), {"batch_id": batch_id, "now": now})


@dataclass(frozen=True)
class SegmentRow:
    start_step: int
    length: int
    episode: int | None
    true_rewards: list[float] | None


@dataclass(frozen=True)
class Lease:
    """A query leased to one annotator, with what `next` shows of it."""

    query_id: int
    batch_id: int
    run_id: int
    status: str
    video_first: str | None
    video_second: str | None
    video: dict | None
    reference_step_reward: float | None
    segments: list[SegmentRow]  # as posted: [0] is the first segment
    assignment_id: int
    swapped: bool
    expires_at: datetime
    instructions: str | None = None  # the run's, as `next` shows them above the pair
    instructions_version: int = 0


_LEASE_COLUMNS = (
    _queries.c.id,
    _queries.c.batch_id,
    _queries.c.run_id,
    _queries.c.status,
    _queries.c.video_first,
    _queries.c.video_second,
    _queries.c.video,
    _queries.c.reference_step_reward,
)


def _held_select(by_run: bool, excluding: bool):
    """The caller's live lease, if any (the oldest)."""
    q, a = _queries.c, _assignments.c
    stmt = (
        select(*_LEASE_COLUMNS, q.lease_expires_at, a.id.label("assignment_id"), a.swapped, a.expires_at)
        .select_from(_assignments.join(_queries, q.id == a.query_id))
        .where(
            a.annotator_id == bindparam("caller"),
            a.finished_at.is_(None),
            a.expires_at > bindparam("now"),
            _one_of(q.status, LEASABLE),
        )
        .order_by(a.id)
        .limit(1)
    )
    if by_run:
        stmt = stmt.where(q.run_id == bindparam("of_run"))
    if excluding:
        stmt = stmt.where(q.id.not_in(bindparam("exclude", expanding=True)))
    return stmt


@functools.cache
def _held_statement(by_run: bool, excluding: bool) -> Prepared:
    return Prepared(_held_select(by_run, excluding))


@functools.cache
def _lease_statement(by_run: bool, excluding: bool, scripted: bool = False) -> Prepared:
    return Prepared(_lease_update(by_run, excluding, scripted))


def _lease_update(by_run: bool, excluding: bool, scripted: bool, unless_held=None):
    """Take the oldest query the caller may label and set its capacity, counting the new lease
    (none while `unless_held`, the caller's held lease as a CTE, has a row).

    One statement: the candidate is picked by a subquery (`FOR UPDATE SKIP LOCKED` on
    PostgreSQL; SQLite's writer already holds the database lock) and updated in place. The
    query is `assigned` once its labels plus live leases fill `labels_wanted`, and its
    `lease_expires_at` is then the earliest live lease's end."""
    q, a, lab = _queries.c, _assignments.c, _labels.c
    now, caller, expires = (
        bindparam("now", type_=UTCDateTime()),
        bindparam("caller"),
        bindparam("expires", type_=UTCDateTime()),
    )
    pick = _queries.alias("candidate")  # its own FROM: not correlated with the row being updated
    c = pick.c
    # the statuses as constants in the SQL, so that the planner may use the partial indexes over
    # the leasable queries (models.Query) in a prepared statement's generic plan too
    ready, assigned = literal_column("'ready'"), literal_column("'assigned'")
    available = and_(
        or_(c.status == ready, and_(c.status == assigned, c.lease_expires_at <= now)),
        ~exists().where(lab.query_id == c.id, lab.annotator_id == caller),
    )
    if by_run:
        available = and_(available, c.run_id == bindparam("of_run"))
    if excluding:
        available = and_(available, c.id.not_in(bindparam("exclude", expanding=True)))
    if scripted:  # a scripted teacher judges by true rewards: never a run taught with no reward
        available = and_(available, exists().where(_runs.c.id == c.run_id, _runs.c.task_reward.is_(True)))
    if unless_held is not None:  # (inside the candidate's query: no row is locked while a lease is held)
        available = and_(available, ~exists(select(unless_held.c.id)))
    candidate = (
        select(c.id).where(available).order_by(c.id).limit(1).with_for_update(skip_locked=True).scalar_subquery()
    )
    others = and_(a.query_id == q.id, a.finished_at.is_(None), a.expires_at > now, a.annotator_id != caller)
    full = q.n_labels + 1 + select(func.count()).where(others).scalar_subquery() >= q.labels_wanted
    earliest_other = select(func.min(a.expires_at)).where(others).scalar_subquery()
    return (
        update(_queries)
        .where(q.id == candidate)
        .values(
            status=case((full, "assigned"), else_="ready"),
            lease_expires_at=case((full, case((earliest_other < expires, earliest_other), else_=expires)), else_=None),
        )
        .returning(*_LEASE_COLUMNS)
    )


@functools.cache
def _assignment_statement(dialect: str) -> Prepared:
    """The caller's lease of a query: new, or renewed (an earlier one ran out) and then shown
    the same way round, so that a page still open on the old lease answers in the order it shows."""
    a = _assignments.c
    # (a bindparam may not take a column's name in VALUES)
    stmt = insert_for(dialect)(_assignments).values(
        query_id=bindparam("leased"),
        annotator_id=bindparam("caller"),
        swapped=bindparam("swap"),
        created_at=bindparam("now"),
        expires_at=bindparam("expires"),
    )
    return Prepared(
        stmt.on_conflict_do_update(
            index_elements=["query_id", "annotator_id"],
            set_={"created_at": stmt.excluded.created_at, "expires_at": stmt.excluded.expires_at},
        ).returning(a.id, a.swapped, a.expires_at)
    )


@functools.cache
def _segments_statement(with_truth: bool) -> Prepared:
    return Prepared(
        select(*_segment_columns(with_truth))
        .where(_segments.c.query_id == bindparam("query_id"))
        .order_by(_segments.c.position)
    )


def _segment_columns(with_truth: bool) -> tuple:
    s = _segments.c
    return (s.start_step, s.length, s.episode) + ((s.true_rewards,) if with_truth else ())


@functools.cache
def _next_statement(by_run: bool, excluding: bool, scripted: bool, with_truth: bool) -> Prepared:
    """PostgreSQL: all of `next` in one statement, so that it runs in one round trip and needs
    no transaction of its own (it runs in autocommit, `Database.connection(single=True)`).

    `WITH held AS (the caller's live lease), leased AS (UPDATE queries ... unless held has a
    row ... RETURNING ...), assigned AS (INSERT INTO assignments SELECT ... FROM leased ON
    CONFLICT ... RETURNING ...) SELECT held ... UNION ALL SELECT leased, assigned ...`, each
    with the query's segments as one JSON array: where SQLite's writer runs up to four
    statements. The data-modifying parts run once, to completion, under the statement's own
    locks; the held lease and the candidate are read in the statement's one snapshot."""
    q, a = _queries.c, _assignments.c
    held = _held_select(by_run, excluding).cte("held")
    leased = _lease_update(by_run, excluding, scripted, unless_held=held).returning(q.lease_expires_at).cte("leased")
    when = UTCDateTime()
    stmt = postgresql_insert(_assignments).from_select(
        ["query_id", "annotator_id", "swapped", "created_at", "expires_at"],
        select(
            leased.c.id,
            bindparam("caller", type_=Integer()),
            bindparam("swap", type_=Boolean()),
            bindparam("now", type_=when),
            bindparam("expires", type_=when),
        ),
    )
    assigned = (
        stmt.on_conflict_do_update(
            index_elements=["query_id", "annotator_id"],
            set_={"created_at": stmt.excluded.created_at, "expires_at": stmt.excluded.expires_at},
        )
        .returning(a.id, a.swapped, a.expires_at)
        .cte("assigned")
    )
    s = _segments.c

    def segments(query_id):
        rows = func.json_agg(aggregate_order_by(func.json_build_array(*_segment_columns(with_truth)), s.position))
        return type_coerce(select(rows).where(s.query_id == query_id).scalar_subquery(), JSON).label("segments")

    def instructions(run_id):  # the run's instructions and their version, read in the statement's snapshot
        r = _runs.c
        return (
            select(r.instructions).where(r.id == run_id).scalar_subquery().label("instructions"),
            select(r.instructions_version).where(r.id == run_id).scalar_subquery().label("instructions_version"),
        )

    lease_columns = [c.key for c in _LEASE_COLUMNS] + ["lease_expires_at"]
    old = select(
        *(held.c[k] for k in lease_columns),
        held.c.assignment_id,
        held.c.swapped,
        held.c.expires_at,
        true().label("held"),
        segments(held.c.id),
        *instructions(held.c.run_id),
    )
    new = (
        select(
            *(leased.c[k] for k in lease_columns),
            assigned.c.id.label("assignment_id"),
            assigned.c.swapped,
            assigned.c.expires_at,
            false().label("held"),
            segments(leased.c.id),
            *instructions(leased.c.run_id),
        )
        .select_from(leased)
        .join(assigned, true())
    )
    return Prepared(old.union_all(new))


_run_exists = Prepared(select(_runs.c.id, _runs.c.task_reward).where(_runs.c.id == bindparam("run_id")))
_run_instructions = Prepared(
    select(_runs.c.instructions, _runs.c.instructions_version).where(_runs.c.id == bindparam("run_id"))
)


def _refuse_scripted(caller: Principal, run_id: int, task_reward: bool) -> None:
    if caller.role == "teacher" and not task_reward:
        raise Forbidden(f"run {run_id} has no task reward: only people label it, scripted teachers are refused")


def next_query(
    db: Session | Connection,
    caller: Principal,
    run_id: int | None,
    lease_s: float,
    exclude: Sequence[int] = (),
    *,
    with_truth: bool = True,
) -> Lease | None:
    """Lease the oldest query this annotator may label; the same one again while its lease holds.

    What `GET /api/v1/queries/next` answers (docs/api.md, "Leases"). One statement on
    PostgreSQL, which needs no transaction around it; on SQLite four for a new lease and two for
    a held one, in the writer's transaction.

    Args:
        db: A session or connection; on SQLite inside the writer's transaction, which the caller
            commits.
        caller: The annotator asking (a `labeler`, `teacher` or `admin`). A `teacher` is never
            handed a query of a run with no task reward.
        run_id: Only this run's queries; None for any run's.
        lease_s: How long a new lease holds (the service's `RLHF_LEASE_S`).
        exclude: Queries the caller holds but does not want back yet (the web UI's answer that
            is still within its undo window).
        with_truth: False leaves the segments' true rewards out (callers who may not see them).

    Returns:
        The lease (the query in the order the caller is shown it, with its assignment, whether
        the sides are swapped and when the lease expires), or None when nothing is ready for
        this caller.

    Raises:
        NotFound: `run_id` names no run.
        Forbidden: A scripted teacher asked for a run with no task reward.
    """
    conn = _connection(db)
    now = utcnow()
    by_run, excluding = run_id is not None, bool(exclude)
    scripted = caller.role == "teacher"
    expires = now + timedelta(seconds=lease_s)
    # (parameter names differ from the columns': an UPDATE would take a column's name as a value to SET)
    params = {"caller": caller.id, "now": now, "of_run": run_id, "exclude": list(exclude), "expires": expires}
    postgresql = conn.dialect.name == "postgresql"
    if postgresql:
        row = _next_statement(by_run, excluding, scripted, with_truth).first(
            conn, {**params, "swap": secrets.randbelow(2) == 1}
        )
        held = row is not None and row.held
    else:
        row = _held_statement(by_run, excluding).first(conn, params)
        held = row is not None
        if row is None:
            row = _lease_statement(by_run, excluding, scripted).first(conn, params)
    if row is None:
        if run_id is not None:
            run = _run_exists.first(conn, {"run_id": run_id})
            if run is None:
                raise NotFound(f"run {run_id} does not exist")
            _refuse_scripted(caller, run_id, run.task_reward)
        return None
    if postgresql or held:
        assignment_id, swapped, expires_at = row.assignment_id, row.swapped, row.expires_at
    else:
        assignment_id, swapped, expires_at = _assignment_statement(conn.dialect.name).first(
            conn,
            {"leased": row.id, "caller": caller.id, "swap": secrets.randbelow(2) == 1, "now": now, "expires": expires},
        )
    segment_rows = row.segments if postgresql else _segments_statement(with_truth).rows(conn, {"query_id": row.id})
    segments = [SegmentRow(*s, *(() if with_truth else (None,))) for s in segment_rows]
    status = row.status
    if status == "assigned" and held and row.lease_expires_at is not None and row.lease_expires_at <= now:
        status = "ready"  # effective_status of a held lease's query whose earliest lease ran out
    if postgresql:
        instructions, instructions_version = row.instructions, row.instructions_version
    else:  # (in the writer's transaction: the same snapshot as the lease)
        instructions, instructions_version = _run_instructions.first(conn, {"run_id": row.run_id})
    return Lease(
        row.id,
        row.batch_id,
        row.run_id,
        status,
        row.video_first,
        row.video_second,
        row.video,
        row.reference_step_reward,
        segments,
        assignment_id,
        swapped,
        expires_at,
        instructions,
        instructions_version,
    )


OUTCOME_OF = {
    (False, "left"): "first",
    (False, "right"): "second",
    (True, "left"): "second",
    (True, "right"): "first",
}


def canonical_outcome(choice: str, swapped: bool) -> str:
    """The answer relative to the posted segments, given what was shown on which side."""
    if choice in ("equal", "skip"):
        return choice
    return OUTCOME_OF[(swapped, choice)]


@dataclass(frozen=True)
class LabelRow:
    """A stored label, as `label` answers it."""

    id: int
    query_id: int
    batch_id: int
    run_id: int
    annotator_id: int
    source: str
    choice: str
    outcome: str
    swapped: bool
    response_ms: int | None
    created_at: datetime
    age_steps: int | None
    age_updates: int | None
    age_s: float
    instructions_version: int = 0


@functools.cache
def _label_read_statement() -> Prepared:
    """The query, the caller's open lease of it, whether the caller labelled it already, its
    batch's selection point, and (for SQLite, whose writer holds the database) the run's last
    reported position.

    PostgreSQL: row-locked, the run's row first and then the query's (the module's lock order;
    the locking clauses lock each row of the join in the order they are written). A statement
    that waited for a lock re-reads only the rows it locked: what it read of the caller's lease
    and labels is from before the wait, and is checked again after it (`submit_label`)."""
    q, a, lab, b, r = _queries.c, _assignments.c, _labels.c, _batches.c, _runs.c
    caller = bindparam("caller")
    return Prepared(
        select(
            q.status,
            q.run_id,
            q.batch_id,
            q.n_labels,
            q.n_skips,
            q.labels_wanted,
            q.max_skips,
            a.id.label("assignment_id"),
            a.swapped,
            a.expires_at,
            exists().where(lab.query_id == q.id, lab.annotator_id == caller).label("labeled"),
            b.step,
            b.updates,
            b.created_at.label("batch_created_at"),
            r.progress_step,
            r.progress_updates,
            r.task_reward,
            r.instructions_version,
        )
        .select_from(
            _queries.join(_batches, b.id == q.batch_id)
            .join(_runs, r.id == q.run_id)
            .outerjoin(_assignments, and_(a.query_id == q.id, a.annotator_id == caller, a.finished_at.is_(None)))
        )
        .where(q.id == bindparam("query_id"))
        .suffix_with("FOR NO KEY UPDATE OF runs FOR UPDATE OF queries", dialect="postgresql")
    )


def _live(now):
    a, q = _assignments.c, _queries.c
    return and_(a.query_id == q.id, a.finished_at.is_(None), a.expires_at > now)


def _query_after_label(live):
    """The query's UPDATE after a label: final (`labeled`), or open, its capacity from the leases
    that `live` counts."""
    q, a = _queries.c, _assignments.c
    now = bindparam("now", type_=UTCDateTime())
    labels_now, skips_now = bindparam("labels_now", type_=Integer()), bindparam("skips_now", type_=Integer())
    final = (
        update(_queries)
        .where(q.id == bindparam("query_id"))
        .values(n_labels=labels_now, n_skips=skips_now, status="labeled", finished_at=now, lease_expires_at=None)
    )
    full = labels_now + select(func.count()).where(live).scalar_subquery() >= q.labels_wanted
    earliest = select(func.min(a.expires_at)).where(live).scalar_subquery()
    open_ = (
        update(_queries)
        .where(q.id == bindparam("query_id"))
        .values(
            n_labels=labels_now,
            n_skips=skips_now,
            status=case((full, "assigned"), else_="ready"),
            lease_expires_at=case((full, earliest), else_=None),
        )
    )
    return final, open_


@functools.cache
def _label_update_statements():
    """The query after a label (the caller's lease already finished: the live leases left)."""
    a = _assignments.c
    now = bindparam("now", type_=UTCDateTime())
    final, open_ = _query_after_label(_live(now))
    finish_assignment = update(_assignments).where(a.id == bindparam("assignment_id")).values(finished_at=now)
    others_live = (
        select(func.count())
        .select_from(_assignments)
        .where(
            a.query_id == bindparam("query_id"),
            a.finished_at.is_(None),
            a.expires_at > now,
            a.annotator_id != bindparam("caller"),
        )
    )
    insert_label = (
        insert(_labels).values(**{name: bindparam(f"new_{name}") for name in _LABEL_FIELDS}).returning(_labels.c.id)
    )
    return tuple(map(Prepared, (final, open_, finish_assignment, others_live, insert_label)))


@functools.cache
def _label_postgresql_statements():
    """PostgreSQL: the same writes as `_label_update_statements`, in two statements.

    The first finishes the caller's assignment and updates the query (data-modifying CTEs) and
    takes the run's row lock again (its main SELECT: the read took it first). One statement sees
    one snapshot, so the query's live-lease count leaves out the caller's assignment by id rather
    than by its `finished_at`. It says whether it finished the assignment: not when the lease was
    answered by a label that committed while the read waited for its locks (the same label
    posted twice at once), which the read, from before the wait, could not see.
    The second completes the batch if this label was its last open query and inserts the label;
    it starts after the run's lock is held, so its snapshot sees every label of the run committed
    before (the reason the completion check follows the lock, see `submit_label`)."""
    q, a, r = _queries.c, _assignments.c, _runs.c
    now = bindparam("now", type_=UTCDateTime())
    assignment_id = bindparam("assignment_id", type_=Integer())
    finish_assignment = (
        update(_assignments)
        .where(a.id == assignment_id, a.finished_at.is_(None))
        .values(finished_at=now)
        .returning(a.id)
    )
    final, open_ = _query_after_label(and_(_live(now), a.id != assignment_id))

    def write(update_query):
        # the run's row lock (FOR NO KEY UPDATE; SQLite's writer holds the whole database) serialises
        # label inserts within a run, and gives the trainer's last reported position
        finished = finish_assignment.cte("finished")
        answering = select(func.count()).select_from(finished).scalar_subquery().label("answering")
        return (
            select(r.progress_step, r.progress_updates, answering)
            .where(r.id == bindparam("run_id"))
            .with_for_update(key_share=True)
            .add_cte(finished, update_query.returning(q.id).cte("updated"))
        )

    writes = [write(update_query) for update_query in (final, open_)]
    insert_label = (
        insert(_labels).values(**{name: bindparam(f"new_{name}") for name in _LABEL_FIELDS}).returning(_labels.c.id)
    )
    b = _batches.c
    still_open = exists().where(q.batch_id == b.id, ~_one_of(q.status, FINAL_STATUSES))
    complete_batch = (
        update(_batches)
        .where(b.id == bindparam("batch_id", type_=Integer()), b.status == "open", ~still_open)
        .values(status="complete", closed_at=now)
        .returning(b.id)
    )
    inserts = [insert_label.add_cte(complete_batch.cte("completed")), insert_label]
    return tuple(map(Prepared, (*writes, *inserts)))


_LABEL_FIELDS = (
    "query_id",
    "run_id",
    "batch_id",
    "annotator_id",
    "assignment_id",
    "choice",
    "outcome",
    "source",
    "swapped",
    "response_ms",
    "created_at",
    "age_steps",
    "age_updates",
    "age_s",
    "instructions_version",
)


def submit_label(db: Session | Connection, caller: Principal, query_id: int, data: schemas.LabelIn) -> LabelRow:
    """Store an annotator's answer to a query it holds, and make the query final when it has enough.

    What `POST /api/v1/queries/{query_id}/labels` does (docs/api.md). The answer's `choice` is as
    the caller saw the pair; the stored `outcome` is relative to the segments as posted. A skip
    returns the query to the pool until the run's `max_skips`; the batch is completed with its
    last query. On PostgreSQL the run's row is locked before the label's insert, so label ids
    commit in id order within a run (the label feed's cursor relies on it).

    Args:
        db: A session or connection inside a write transaction, which the caller commits (or
            rolls back on an exception).
        caller: The annotator answering (a `labeler`, `teacher` or `admin`).
        query_id: The query, as `next` handed it out.
        data: The answer: `choice` (`left`, `right`, `equal` or `skip`), `response_ms`, and
            `instructions_version` (the version of the run's instructions the pair was shown
            with; None: the run's current one), which the label records.

    Returns:
        The stored label, with its canonical outcome, whether the sides were swapped, and the
        query's age at the answer (env steps, policy updates, seconds).

    Raises:
        NotFound: No such query.
        Forbidden: A scripted teacher answered a run with no task reward.
        Unprocessable: `instructions_version` names a version the run's instructions have not reached.
        Conflict: The caller already labelled the query, the query takes no labels (final,
            withdrawn, or its videos not all there), it was never leased to the caller, or the lease ran out and someone else holds it now.
    """
    conn = _connection(db)
    now = utcnow()
    final_update, open_update, finish_assignment, others_live, insert_label = _label_update_statements()
    row = _label_read_statement().first(conn, {"query_id": query_id, "caller": caller.id})
    if row is None:
        raise NotFound(f"query {query_id} does not exist")
    _refuse_scripted(caller, row.run_id, row.task_reward)
    if row.labeled:
        raise Conflict(f"you have already labeled query {query_id}")
    if row.status not in LEASABLE:
        raise Conflict(f"query {query_id} is {row.status}: it takes no labels")
    version = row.instructions_version if data.instructions_version is None else data.instructions_version
    if version > row.instructions_version:  # (read under the run's lock: an edit waits, or went first)
        raise Unprocessable(
            f"instructions_version {version}: run {row.run_id}'s instructions are at version "
            f"{row.instructions_version}; send the version `next` gave with the pair"
        )
    if row.assignment_id is None:
        raise Conflict(f"query {query_id} is not assigned to you: get it from /api/v1/queries/next first")
    if row.expires_at <= now:
        (others,) = others_live.first(conn, {"query_id": query_id, "now": now, "caller": caller.id})
        if row.n_labels + others >= row.labels_wanted:
            raise Conflict(f"your lease on query {query_id} expired and someone else holds it now")
    n_labels, n_skips = row.n_labels + (data.choice != "skip"), row.n_skips + (data.choice == "skip")
    final = n_labels >= row.labels_wanted or n_skips >= row.max_skips
    written = {
        "assignment_id": row.assignment_id,
        "query_id": query_id,
        "labels_now": n_labels,
        "skips_now": n_skips,
        "now": now,
    }
    # Last, under the run's lock: the batch's completion and the insert that takes the label id,
    # then the caller commits. The completion check must come after the lock: two labels that
    # finish a batch's last two queries at once would each see the other's query still open
    # (PostgreSQL reads what was committed when each statement starts) and leave the batch open.
    if conn.dialect.name == "postgresql":
        write_final, write_open, insert_completing, insert_label = _label_postgresql_statements()
        progress_step, progress_updates, answering = (write_final if final else write_open).first(
            conn, {**written, "run_id": row.run_id}
        )
        if not answering:  # the lease was answered meanwhile; the caller rolls back what this wrote
            raise Conflict(f"you have already labeled query {query_id}")
        if final:
            insert_label = insert_completing
    else:
        finish_assignment.run(conn, written)
        (final_update if final else open_update).run(conn, written)
        progress_step, progress_updates = row.progress_step, row.progress_updates
        if final:
            finish_batch_if_done(conn, row.batch_id, now)

    def since(selected: int | None, latest: int | None) -> int | None:
        return None if selected is None or latest is None else max(0, latest - selected)

    label = dict(
        query_id=query_id,
        run_id=row.run_id,
        batch_id=row.batch_id,
        annotator_id=caller.id,
        assignment_id=row.assignment_id,
        choice=data.choice,
        outcome=canonical_outcome(data.choice, row.swapped),
        source=caller.label_source,
        swapped=row.swapped,
        response_ms=data.response_ms,
        created_at=now,
        # how old the query is now: env steps and SAC updates since its pairs were selected, by
        # the run's last progress report (read under the run's lock), and seconds since its post
        age_steps=since(row.step, progress_step),
        age_updates=since(row.updates, progress_updates),
        age_s=max(0.0, (now - row.batch_created_at).total_seconds()),
        # the version of the instructions the pair was shown with (as the page says), else the current one
        instructions_version=version,
    )
    (label_id,) = insert_label.first(
        conn, {"batch_id": row.batch_id, "now": now, **{f"new_{name}": value for name, value in label.items()}}
    )
    del label["assignment_id"]
    return LabelRow(id=label_id, **label)
