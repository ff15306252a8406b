"""SQLite's settings and single-writer discipline; PostgreSQL's row locks."""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import text

from server.db import Database, make_engine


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
            session.execute(text("INSERT INTO metrics (run_id, step, name, value, created_at) VALUES (999, 0, 'x', 1.0, '2026-01-01')"))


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
