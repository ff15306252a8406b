"""SQLite's settings and single-writer discipline; PostgreSQL's row locks."""

from __future__ import annotations

import tempfile
import threading
import time

import pytest
from psycopg import pq
from sqlalchemy import select, text

from server import repository
from server.auth import lookup
from server.db import Database, make_engine
from server.models import Query

from .conftest import make_token


@pytest.fixture
def sqlite_db(tmp_path):
    from server import migrate

    url = f"sqlite:///{tmp_path / 'db.sqlite3'}"
    migrate.upgrade(url)
    db = Database(make_engine(url, pool_size=2))
    yield db
    db.dispose()


def test_sqlite_pragmas(sqlite_db):
    with sqlite_db.session(write=False) as session:
        assert session.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert session.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert session.execute(text("PRAGMA synchronous")).scalar() == 2  # FULL


def test_sqlite_foreign_keys_are_enforced(sqlite_db):
    from sqlalchemy.exc import IntegrityError

    with sqlite_db.session(write=True) as session:
        with pytest.raises(IntegrityError):
            session.execute(
                text(
                    "INSERT INTO metrics (run_id, step, name, value, created_at) VALUES (999, 0, 'x', 1.0, '2026-01-01')"
                )
            )


def test_sqlite_write_sessions_take_the_lock_first(sqlite_db):
    """A second write transaction waits at BEGIN until the first one commits, even before any write."""
    order: list[str] = []
    first_began = threading.Event()

    def first() -> None:
        with sqlite_db.session(write=True) as session:
            session.execute(text("SELECT count(*) FROM runs"))  # a read, yet the write lock is held
            first_began.set()
            time.sleep(0.3)
            order.append("first commits")
            session.commit()

    def second() -> None:
        first_began.wait()
        with sqlite_db.session(write=True) as session:
            session.execute(text("SELECT count(*) FROM runs"))
            order.append("second began")
            session.commit()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(10)
    assert order == ["first commits", "second began"]


def test_sqlite_readers_do_not_wait_for_the_writer(sqlite_db):
    with sqlite_db.session(write=True) as writer:
        writer.execute(text("SELECT count(*) FROM runs"))
        started = time.monotonic()
        with sqlite_db.session(write=False) as reader:
            assert reader.execute(text("SELECT count(*) FROM runs")).scalar() == 0
        assert time.monotonic() - started < 1.0
        writer.commit()


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_postgresql_connections_the_server_ended_are_replaced_at_checkout(database_url):
    """No ping per checkout: a pooled connection whose backend is gone is seen at checkout (its
    socket at end of file) and replaced, so the next request does not fail on it."""
    from sqlalchemy import create_engine
    from sqlalchemy.exc import OperationalError
    from sqlalchemy.pool import NullPool

    from server.db import normalize_url
    from server.prepared import Prepared

    db = Database(make_engine(database_url, pool_size=3))
    outside = create_engine(normalize_url(database_url), poolclass=NullPool)  # not one of the pool's
    try:
        pids = set()
        held = [db.engine.connect() for _ in range(3)]  # three connections into the pool
        for connection in held:
            pids.add(connection.execute(text("SELECT pg_backend_pid()")).scalar())
            connection.close()
        with outside.connect() as admin:
            ended = admin.execute(
                text(
                    "SELECT count(*) FROM (SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE pid = ANY(:pids)) AS t"
                ),
                {"pids": list(pids)},
            ).scalar()
        assert ended == len(pids) == 3
        time.sleep(0.2)
        backend_pid = Prepared(text("SELECT pg_backend_pid()").columns())
        for _ in range(3):  # every pooled connection was ended: each checkout gets a fresh one
            with db.connection(write=True) as connection:
                pid = connection.execute(text("SELECT pg_backend_pid()")).scalar()
                assert pid not in pids
                pids.add(pid)
        # a connection that breaks during a request: SQLAlchemy's OperationalError, the connection invalidated
        with db.connection(write=True) as connection:
            pid = connection.execute(text("SELECT pg_backend_pid()")).scalar()
            with outside.connect() as admin:
                admin.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})
            time.sleep(0.2)
            with pytest.raises(OperationalError) as raised:
                backend_pid.first(connection)
            assert raised.value.connection_invalidated and connection.invalidated
        with db.connection(write=True) as connection:
            assert connection.execute(text("SELECT 1")).scalar() == 1
    finally:
        db.dispose()
        outside.dispose()


def _round_trips(connection, work):
    """The round trips `work()` makes on `connection` (PostgreSQL): libpq's trace of what the
    driver sent, each Sync (extended protocol) or simple Query ending one exchange."""
    pgconn = connection.connection.driver_connection.pgconn
    with tempfile.TemporaryFile("w+") as trace:
        pgconn.trace(trace.fileno())
        pgconn.set_trace_flags(pq.Trace.SUPPRESS_TIMESTAMPS)
        try:
            result = work()
        finally:
            pgconn.untrace()
        trace.seek(0)
        sent = [line.split("\t") for line in trace.read().splitlines()]
    return result, sum(1 for fields in sent if fields[0] == "F" and fields[2].split()[0] in ("Sync", "Query"))


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_next_on_postgresql_is_one_round_trip_with_no_transaction_around_it(api, database):
    """A new lease (with its assignment and segments) and a held one each come back from one
    statement, in autocommit: no BEGIN, no COMMIT. Committed at once: another connection sees it."""
    run = api.create_run()
    batch = api.ready_batch(run["id"], 2)
    token = make_token(database, "labeler")
    with database.connection(write=False) as connection:
        caller = lookup(connection, token)
    leased = []
    with database.connection(write=True, single=True) as connection:
        for _ in range(3):  # a new lease, then the same one held
            lease, trips = _round_trips(connection, lambda: repository.next_query(connection, caller, run["id"], 60.0))
            assert trips == 1
            leased.append(lease)
    assert len({lease.query_id for lease in leased}) == 1 and leased[0].query_id == batch["queries"][0]["id"]
    assert len({lease.assignment_id for lease in leased}) == 1
    assert [len(lease.segments) for lease in leased] == [2] * 3 and leased[0].segments[0].true_rewards == [1.0] * 5
    with database.connection(write=False) as connection:  # nobody committed: autocommit did
        status = connection.execute(select(Query.status).where(Query.id == leased[0].query_id)).scalar_one()
    assert status == "assigned"


@pytest.mark.parametrize(("pool", "writers", "at_once"), [(10, 3, 3), (2, 4, 2)])
def test_hot_path_work_runs_on_at_most_the_writers_at_once(database_url, pool, writers, at_once):
    """`RLHF_DB_WRITERS` threads take `next` and `label` (no more than the pool holds; SQLite: one),
    and the rest of the requests wait in line for them."""
    import asyncio

    from server.settings import Settings

    db = Database.from_settings(Settings(database_url=database_url, db_pool_size=pool, db_writers=writers))
    inside, most, backends, guard = 0, 0, set(), threading.Lock()

    def work() -> None:
        nonlocal inside, most
        with db.connection(write=True) as connection:
            with guard:
                inside += 1
                most = max(most, inside)
            if not db.is_sqlite:
                backends.add(connection.execute(text("SELECT pg_backend_pid()")).scalar())
            time.sleep(0.05)
            with guard:
                inside -= 1

    async def requests() -> None:
        await asyncio.gather(*(db.run_write(work) for _ in range(12)))

    try:
        asyncio.run(requests())
    finally:
        db.dispose()
    assert most == (1 if db.is_sqlite else at_once)
    if not db.is_sqlite:  # each thread kept its pooled connection: no overflow connection came and went
        assert len(backends) == at_once
