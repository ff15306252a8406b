"""server/prepared.py: a statement run on the driver's cursor gives what SQLAlchemy's own execute gives."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import bindparam, exists, func, select, update

from server.models import Assignment, Query, Segment
from server.prepared import Prepared

from .conftest import make_token

pytestmark = pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)

queries, assignments, segments = (m.__table__ for m in (Query, Assignment, Segment))


def test_rows_match_sqlalchemy_execute(api, database):
    """Integers, strings, floats, JSON, nullable columns, a labelled EXISTS (a boolean) and aware
    timestamps come back the same, by position and by name."""
    run = api.create_run()
    batch = api.ready_batch(run["id"], 3)
    labeler = make_token(database, "labeler")
    leased = api.next(labeler).json()["id"]
    statement = (
        select(
            queries.c.id,
            queries.c.status,
            queries.c.video,
            queries.c.reference_step_reward,
            queries.c.lease_expires_at,
            queries.c.finished_at,
            exists().where(assignments.c.query_id == queries.c.id).label("leased"),
            select(func.count()).where(segments.c.query_id == queries.c.id).scalar_subquery().label("n_segments"),
        )
        .where(queries.c.batch_id == bindparam("batch_id"))
        .order_by(queries.c.id)
    )
    with database.connection(write=False) as connection:
        expected = [tuple(row) for row in connection.execute(statement, {"batch_id": batch["id"]})]
        got = Prepared(statement).rows(connection, {"batch_id": batch["id"]})
    assert [tuple(row) for row in got] == expected
    assert len(got) == 3 and [row.leased for row in got] == [row.id == leased for row in got]
    assert [row.n_segments for row in got] == [2, 2, 2]
    held = next(row for row in got if row.id == leased)
    assert held.status == "assigned" and held.lease_expires_at.tzinfo is not None and held.finished_at is None
    truth = Prepared(
        select(segments.c.true_rewards).where(segments.c.query_id == bindparam("q")).order_by(segments.c.position)
    )
    with database.connection(write=False) as connection:
        assert [row.true_rewards for row in truth.rows(connection, {"q": leased})] == [[1.0] * 5, [0.0] * 5]


def test_writes_join_the_connections_transaction(api, database):
    """A prepared UPDATE runs inside the transaction its connection began: rolled back with it,
    kept when it commits; timestamps are bound as the column's type would bind them."""
    run = api.create_run()
    batch = api.ready_batch(run["id"], 1)
    query_id = batch["queries"][0]["id"]
    when = datetime(2030, 1, 2, 3, 4, 5, 678901, tzinfo=UTC)
    finish = Prepared(
        update(queries)
        .where(queries.c.id == bindparam("q"))
        .values(finished_at=bindparam("when"))
        .returning(queries.c.finished_at)
    )
    read = select(queries.c.finished_at).where(queries.c.id == query_id)
    with database.connection(write=True) as connection:
        assert finish.first(connection, {"q": query_id, "when": when}).finished_at == when
    with database.connection(write=False) as connection:  # not committed: gone
        assert connection.execute(read).scalar_one() is None
    with database.connection(write=True) as connection:
        finish.run(connection, {"q": query_id, "when": when})
        connection.commit()
    with database.connection(write=False) as connection:
        assert connection.execute(read).scalar_one() == when
        later = Prepared(
            select(queries.c.id).where(queries.c.finished_at > bindparam("t", type_=Query.finished_at.type))
        )
        assert [r.id for r in later.rows(connection, {"t": when - timedelta(microseconds=1)})] == [query_id]
        assert later.rows(connection, {"t": when}) == []


def test_expanding_parameters_fall_back_to_sqlalchemy(api, database):
    run = api.create_run()
    ids = [q["id"] for q in api.ready_batch(run["id"], 4)["queries"]]
    statement = (
        select(queries.c.id).where(queries.c.id.not_in(bindparam("skip", expanding=True))).order_by(queries.c.id)
    )
    with database.connection(write=False) as connection:
        assert [r.id for r in Prepared(statement).rows(connection, {"skip": ids[:2]})] == ids[2:]
        assert [r.id for r in Prepared(statement).rows(connection, {"skip": [ids[3]]})] == ids[:3]
