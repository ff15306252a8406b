"""Alembic environment: the database comes from the caller (`config.attributes`) or RLHF_DATABASE_URL."""

from __future__ import annotations

import os
from logging.config import fileConfig

from alembic import context
from sqlalchemy import text

from server.db import WRITE_OPTION, make_engine
from server.models import Base
from server.settings import DEFAULT_DATABASE_URL

config = context.config
if config.config_file_name is not None and not config.attributes.get("skip_logging"):
    fileConfig(config.config_file_name, disable_existing_loggers=False)

# Several processes may migrate one database at once (a service starting while `rlhf token
# create` runs): one migrates, the rest wait and then find nothing to do. PostgreSQL: an
# advisory lock. SQLite: the migration's transaction takes the write lock at its start (`BEGIN
# IMMEDIATE`); with a deferred `BEGIN` two of them would both read, then both try to write,
# and SQLite refuses one at once ("database is locked") instead of letting it wait.
MIGRATION_LOCK_KEY = 7_410_001
SQLITE_MIGRATION_WAIT_MS = 600_000  # a long backfill in another process is waited for


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    url = config.attributes.get("database_url") or os.environ.get("RLHF_DATABASE_URL") or DEFAULT_DATABASE_URL
    engine = make_engine(url, pool_size=1)
    try:
        with engine.connect().execution_options(**{WRITE_OPTION: True}) as connection:
            _run(connection)
    finally:
        engine.dispose()


def _run(connection) -> None:
    sqlite = connection.dialect.name == "sqlite"
    driver = connection.connection.driver_connection if sqlite else None
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        render_as_batch=sqlite,
        compare_type=True,
        # SQLite's DDL is transactional; Alembic assumes not and commits after each migration,
        # which let a second process take the lock between two of them and run one again
        # ("index ... already exists"). One transaction: the version is read under the lock.
        transactional_ddl=True,
    )
    if sqlite:
        # SQLite alters a table by copying it and dropping the old one; with foreign keys on,
        # that drop counts as deleting every row that other tables point at (a downgrade of a
        # database with data fails, or cascades). They are off while migrating (this pragma
        # does nothing inside a transaction, so it goes to the driver's connection first), and
        # checked before the commit.
        driver.execute("PRAGMA foreign_keys=OFF")
        wait_ms = driver.execute("PRAGMA busy_timeout").fetchone()[0]
        driver.execute(f"PRAGMA busy_timeout={SQLITE_MIGRATION_WAIT_MS}")
    try:
        with context.begin_transaction():
            if connection.dialect.name == "postgresql":
                connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
            context.run_migrations()
            if sqlite:
                broken = connection.exec_driver_sql("PRAGMA foreign_key_check").all()
                if broken:
                    raise RuntimeError(f"the migration left rows whose foreign keys point nowhere: {broken[:5]}")
    finally:
        if sqlite:
            driver.execute("PRAGMA foreign_keys=ON")
            driver.execute(f"PRAGMA busy_timeout={wait_ms}")


if context.is_offline_mode():
    raise SystemExit("offline migrations are not supported; run against a database")
run_migrations_online()
