"""Engines and sessions.

SQLite: WAL, foreign keys on, and a single-writer discipline: every write transaction starts
with `BEGIN IMMEDIATE`, so it holds the database's write lock from its first statement and
two writers never interleave read-then-write. Reads use a deferred `BEGIN` and run beside the
writer (WAL). PostgreSQL: read committed, with explicit row locks in the repository
(`FOR UPDATE SKIP LOCKED` for leasing, a per-run lock for label inserts).
"""

from __future__ import annotations

import asyncio
import select
import sqlite3
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import DBAPIError, DisconnectionError
from sqlalchemy.orm import Session, sessionmaker

from .settings import Settings

WRITE_OPTION = "rlhf_write"
T = TypeVar("T")


def normalize_url(url: str | URL) -> URL:
    """Accept plain `postgresql://` URLs and use the psycopg 3 driver for them."""
    parsed = make_url(url)
    if parsed.drivername in ("postgresql", "postgres"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed


def is_sqlite(engine_or_url: Engine | URL | str) -> bool:
    url = engine_or_url.url if isinstance(engine_or_url, Engine) else make_url(engine_or_url)
    return url.get_backend_name() == "sqlite"


def make_engine(database_url: str | URL, *, sqlite_synchronous: str = "FULL", pool_size: int = 20) -> Engine:
    url = normalize_url(database_url)
    if url.get_backend_name() == "sqlite":
        if url.database and url.database != ":memory:":
            Path(url.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"timeout": 30, "check_same_thread": False},
            pool_size=pool_size,
            max_overflow=pool_size,
        )
        _configure_sqlite(engine, sqlite_synchronous)
        return engine
    if url.get_backend_name() == "postgresql":
        engine = create_engine(url, pool_size=pool_size, max_overflow=pool_size)
        _check_postgresql_at_checkout(engine)
        return engine
    raise ValueError(f"unsupported database {url.get_backend_name()!r}: use sqlite:/// or postgresql://")


def _configure_sqlite(engine: Engine, synchronous: str) -> None:
    @event.listens_for(engine, "connect")
    def on_connect(dbapi_connection, _record) -> None:
        # Take transaction control away from the driver so that the "begin" hook decides.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA synchronous={synchronous}")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.close()

    @event.listens_for(engine, "begin")
    def on_begin(connection) -> None:
        sql = "BEGIN IMMEDIATE" if connection.get_execution_options().get(WRITE_OPTION, False) else "BEGIN"
        try:  # on the driver's connection: `exec_driver_sql` costs ~0.1 ms of Python more, twice a label
            connection.connection.driver_connection.execute(sql)
        except sqlite3.Error as exc:  # "database is locked" past the busy timeout: the app's 503
            raise DBAPIError.instance(sql, (), exc, sqlite3.Error, dialect=connection.dialect) from exc


def _check_postgresql_at_checkout(engine: Engine) -> None:
    """Hand out no connection the server has ended, without a round trip per checkout.

    `pool_pre_ping` sends a query at every checkout: two of the round trips of a label's
    `next` + `label`, which are otherwise four and five (issue 18). Nothing is sent to an idle
    pooled connection, so its socket has nothing to read; when it has (the server ended the
    backend: a restart, `pg_terminate_backend`, a proxy that dropped it; or, rarely, a notice),
    the connection is pinged as `pool_pre_ping` would, and one that fails is replaced by a fresh
    one (SQLAlchemy's "pessimistic" disconnect handling). A connection that breaks during a
    request is a 503 (prepared.py and the app's handler)."""
    dialect = engine.dialect

    @event.listens_for(engine, "checkout")
    def on_checkout(dbapi_connection, _record, _proxy) -> None:
        if dbapi_connection.closed or dbapi_connection.broken:
            raise DisconnectionError("the connection is closed")
        try:
            readable, _, _ = select.select([dbapi_connection.pgconn.socket], [], [], 0)
            if readable:
                dialect.do_ping(dbapi_connection)
        except (OSError, dialect.loaded_dbapi.Error) as exc:
            raise DisconnectionError(str(exc)) from exc


def engine_from_settings(settings: Settings) -> Engine:
    return make_engine(
        settings.database_url, sqlite_synchronous=settings.sqlite_synchronous, pool_size=settings.db_pool_size
    )


class Database:
    """Session factories for reads and for writes that take the write lock first.

    On SQLite, writes go through an engine of their own with exactly one connection: threads
    of this process queue for it in the pool (a plain wait) instead of meeting at
    `BEGIN IMMEDIATE` and backing off in SQLite's busy handler, which sleeps up to 100 ms
    between tries and left the lock idle while requests waited seconds. Other processes on
    the same file still meet at the busy handler.
    """

    def __init__(self, engine: Engine, *, sqlite_synchronous: str = "FULL", writers: int = 4) -> None:
        self.engine = engine
        self.is_sqlite = is_sqlite(engine)
        write_engine = engine
        # The hot path's writes run on threads of their own. SQLite's writes are one at a time
        # anyway: they queue in order on one thread instead of as 30 pool threads woken in turn for
        # the single write connection (a lock hand-off and a GIL switch each). On PostgreSQL a few
        # threads (`writers`, at most the pool's connections): a run's labels take its row lock one
        # at a time, and each transaction more that waits for it costs PostgreSQL CPU (waking,
        # re-checking the row) and the server a thread switch, and adds no throughput: with 32
        # clients, 4 writers instead of 20 cut PostgreSQL's CPU per label by 15-20% and the label
        # p99 by 40% (docs/benchmarks/service.md, "Writers on PostgreSQL"). Requests beyond them wait in the executor's
        # queue, which costs nothing. A plain executor also costs less per call than the
        # thread pool FastAPI uses for sync endpoints.
        size = getattr(engine.pool, "size", None)  # a QueuePool's connections (others: a few threads)
        self._writers = 1 if self.is_sqlite else min(writers, size()) if callable(size) else writers
        self._writer: ThreadPoolExecutor | None = None  # made at the first write, ended by dispose()
        if self.is_sqlite:
            write_engine = create_engine(
                engine.url,
                connect_args={"timeout": 30, "check_same_thread": False},
                pool_size=1,
                max_overflow=0,
                pool_timeout=60,
            )
            _configure_sqlite(write_engine, sqlite_synchronous)
        self.write_engine = write_engine
        self._write_options = write_engine.execution_options(**{WRITE_OPTION: True})
        # PostgreSQL: a connection for work that is one statement, atomic by itself. psycopg sends
        # `BEGIN` as a round trip of its own, and `COMMIT` is another: autocommit saves both.
        self._single = None if self.is_sqlite else engine.execution_options(isolation_level="AUTOCOMMIT")
        self._read = sessionmaker(engine, expire_on_commit=False)
        self._write = sessionmaker(self._write_options, expire_on_commit=False)

    @contextmanager
    def session(self, *, write: bool) -> Iterator[Session]:
        session = (self._write if write else self._read)()
        try:
            yield session
        finally:
            session.close()

    @contextmanager
    def connection(self, *, write: bool, single: bool = False) -> Iterator[Connection]:
        """A Core connection (no ORM session) for the hot path: commit it, or it rolls back on close.

        `single`: the work is one statement (or reads after one), so on PostgreSQL it runs in
        autocommit, each statement its own transaction; on SQLite the writer's lock is taken all the same."""
        if single and self._single is not None:
            engine = self._single
        else:
            engine = self._write_options if write else self.engine
        with engine.connect() as connection:
            connection.begin()  # now, so that statements run on its driver cursor (prepared.py) are inside it
            yield connection

    async def run_write(self, work: Callable[..., T], *args) -> T:
        """`work(*args)`, which writes, off the event loop, on the writer threads."""
        if self._writer is None:  # (on the event loop's thread: no race)
            self._writer = ThreadPoolExecutor(self._writers, thread_name_prefix="db-writer")
        return await asyncio.get_running_loop().run_in_executor(self._writer, work, *args)

    @classmethod
    def from_settings(cls, settings: Settings) -> Database:
        return cls(
            engine_from_settings(settings), sqlite_synchronous=settings.sqlite_synchronous, writers=settings.db_writers
        )

    def dispose(self) -> None:
        if self._writer is not None:
            self._writer.shutdown(wait=True)
            self._writer = None
        self.engine.dispose()
        if self.write_engine is not self.engine:
            self.write_engine.dispose()
