"""Core statements compiled once and run on the database driver's own cursor: the hot path's executor.

SQLAlchemy's `Connection.execute` spends about 0.1 ms of Python on each statement besides the
database's own work (cache lookup, parameter processing, result objects, events). `next` and
`label` run nine statements between them, so that alone was a third of the service's budget for
a label (issue 18). A `Prepared` compiles its statement once per dialect, keeps the dialect's own
bind and result processors, and runs the SQL on the DBAPI cursor of the SQLAlchemy connection
it is given: values go in and come out exactly as SQLAlchemy would pass them, in a fraction of
the time. It runs inside the transaction that connection began (`Database.connection` begins
one at once), so on SQLite its statements hold the write lock that `BEGIN IMMEDIATE` took.

A driver error comes out as SQLAlchemy's own wrapper of it (`OperationalError`, `IntegrityError`,
...), as from `Connection.execute`, and a connection the error shows broken is invalidated.

Statements with expanding parameters (`IN` over a list given at call time) are not compiled
here; they go through `Connection.execute`, with rows of the same shape.
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection
from sqlalchemy.engine import Dialect
from sqlalchemy.exc import DBAPIError
from sqlalchemy.sql import ClauseElement


@dataclass
class _Plan:
    sql: str
    names: tuple[str, ...] | None  # positional parameter order (qmark, format), None for named styles
    literals: dict[str, Any]  # values the statement carries itself, already processed
    processors: dict[str, Callable[[Any], Any]]  # of the caller's parameters
    row: type | None  # a named tuple of the result columns; None for a statement that returns none
    types: tuple  # the result columns' types, for the dialect
    # their processors, made at the first execution: some depend on the type codes the driver
    # reports for the columns (cursor.description), as in SQLAlchemy's own result handling
    results: tuple[Callable[[Any], Any] | None, ...] | None = None


class Prepared:
    """A statement to run as `prepared.rows(connection, params)` or `.first(...)`."""

    def __init__(self, statement: ClauseElement) -> None:
        self.statement = statement
        self._plans: dict[str, _Plan | None] = {}  # None: it has expanding parameters

    def _plan(self, dialect: Dialect) -> _Plan | None:
        try:
            return self._plans[dialect.name]
        except KeyError:
            plan = self._plans[dialect.name] = self._compile(dialect)
            return plan

    def _compile(self, dialect: Dialect) -> _Plan | None:
        compiled = self.statement.compile(dialect=dialect)
        if any(bind.expanding for bind in compiled.binds.values()):
            return None
        literals, processors = {}, {}
        for name, bind in compiled.binds.items():
            process = bind.type.dialect_impl(dialect).bind_processor(dialect)
            if bind.required:
                if process is not None:
                    processors[name] = process
            else:
                literals[name] = bind.value if process is None else process(bind.value)
        columns = list(getattr(self.statement, "exported_columns", ()))
        row = namedtuple("Row", [c.key for c in columns], rename=True) if columns else None
        types = tuple(c.type.dialect_impl(dialect) for c in columns)
        names = tuple(compiled.positiontup) if compiled.positional else None
        return _Plan(compiled.string, names, literals, processors, row, types)

    def rows(self, connection: Connection, params: Mapping[str, Any] | None = None) -> list[tuple]:
        params = params or {}
        plan = self._plan(connection.dialect)
        if plan is None:
            result = connection.execute(self.statement, params)
            return list(result) if result.returns_rows else []
        values = dict(plan.literals)
        for name, value in params.items():
            process = plan.processors.get(name)
            values[name] = value if process is None else process(value)
        arguments = values if plan.names is None else [values[name] for name in plan.names]
        cursor = connection.connection.cursor()
        try:
            cursor.execute(plan.sql, arguments)
            if plan.row is None:
                return []
            raw = cursor.fetchall()
            results = plan.results
            if results is None:
                results = plan.results = tuple(
                    t.result_processor(connection.dialect, d[1])
                    for t, d in zip(plan.types, cursor.description, strict=True)
                )
        except connection.dialect.loaded_dbapi.Error as exc:
            raise _wrapped(connection, plan.sql, arguments, exc, cursor) from exc
        finally:
            cursor.close()
        return [plan.row(*[v if p is None else p(v) for p, v in zip(results, r, strict=True)]) for r in raw]

    def first(self, connection: Connection, params: Mapping[str, Any] | None = None):
        rows = self.rows(connection, params)
        return rows[0] if rows else None

    def run(self, connection: Connection, params: Mapping[str, Any] | None = None) -> None:
        self.rows(connection, params)


def _wrapped(connection: Connection, sql: str, arguments, exc: Exception, cursor) -> DBAPIError:
    """The driver's error as SQLAlchemy raises it from its own `execute` (an `OperationalError`
    is the app's 503), the connection invalidated if the error means it is gone."""
    dialect = connection.dialect
    gone = dialect.is_disconnect(exc, connection.connection.dbapi_connection, cursor)
    if gone:
        connection.invalidate(exc)
    return DBAPIError.instance(
        sql, arguments, exc, dialect.loaded_dbapi.Error, connection_invalidated=gone, dialect=dialect
    )
