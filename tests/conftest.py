"""Shared fixtures: every service test runs against a SQLite file and against PostgreSQL.

PostgreSQL: a throwaway cluster of the session's own (tests/pgcluster.py: initdb into a
temporary directory, a free port on 127.0.0.1, trust auth; stopped and deleted at the end),
or the server RLHF_TEST_POSTGRES_URL names. Each test session makes a database of its own
there and drops it after.

Under pytest-xdist (addopts: `-n auto`) the cluster is the run's: the controller starts it, each
worker gets its address and makes a database of its own in it; session fixtures (that database,
the SQLite template, `no_process_left_behind`) run once per worker, each over its own processes.

The suite leaves no process behind (`no_process_left_behind`).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from launcher.processes import ends_with_parent
from server import migrate
from server.db import Database, make_engine
from server.models import Base
from tests.pgcluster import free_port  # noqa: F401  (the tests take it from here)

POSTGRES_URL = os.environ.get("RLHF_TEST_POSTGRES_URL")  # None: the session's own cluster, set at configure
ROOT = Path(__file__).resolve().parent.parent
PR_SET_CHILD_SUBREAPER = 36  # linux/prctl.h


# --- PostgreSQL --------------------------------------------------------------------------------


def pytest_configure(config) -> None:
    """Start the session's own PostgreSQL cluster unless RLHF_TEST_POSTGRES_URL names a server.
    It runs before any test module is imported, so `from tests.conftest import POSTGRES_URL`
    sees its address. An xdist worker uses the cluster of the run that started it, whose
    address comes in its `workerinput` (`pytest_configure_node`)."""
    global POSTGRES_URL
    if POSTGRES_URL is not None:
        return
    if hasattr(config, "workerinput"):
        POSTGRES_URL = config.workerinput.get(_WORKER_URL)
        return
    from tests.pgcluster import Cluster

    try:
        cluster = Cluster.start()
    except RuntimeError as exc:
        raise pytest.UsageError(f"the test PostgreSQL cluster did not start: {exc}") from exc
    config.stash[_CLUSTER] = cluster
    POSTGRES_URL = cluster.url


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node) -> None:
    """pytest-xdist, in the run that starts the workers: each gets the cluster's address."""
    node.workerinput[_WORKER_URL] = POSTGRES_URL


def pytest_unconfigure(config) -> None:
    cluster = config.stash.get(_CLUSTER, None)
    if cluster is not None:
        cluster.stop()


_CLUSTER = pytest.StashKey()
_WORKER_URL = "rlhf_postgres_url"


# --- processes ----------------------------------------------------------------------------------


def process_table() -> dict[int, tuple[int, str]]:
    """Every process on the machine: pid -> (parent pid, state letter), from /proc."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # it ended meanwhile
            continue
        fields = stat.rsplit(")", 1)[1].split()  # after "pid (command)", which may hold spaces
        table[int(entry.name)] = (int(fields[1]), fields[0])
    return table


def descendants(pid: int) -> set[int]:
    """The processes under `pid` that are alive (zombies, which have ended, left out)."""
    table = process_table()
    children: dict[int, list[int]] = {}
    for child, (parent, _) in table.items():
        children.setdefault(parent, []).append(child)
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return {p for p in found if table[p][1] not in "ZX"}


def alive(pids: set[int]) -> set[int]:
    """Those of `pids` still running (not ended, not a zombie)."""
    table = process_table()
    return {p for p in pids if p in table and table[p][1] not in "ZX"}


def command_line(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return "?"


def wait_until_gone(pids: set[int], timeout_s: float) -> set[int]:
    """Wait up to `timeout_s` for `pids` to end; those still running."""
    deadline = time.monotonic() + timeout_s
    while (left := alive(pids)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind(pytestconfig) -> Iterator[None]:
    """The suite leaves no process running. Pytest becomes a child subreaper, so that a process
    orphaned during a test (a render worker whose trainer was killed, say) is re-parented to it
    rather than to init; at the end every process under it must have ended (after a grace for
    the last ones): those left are named, killed, and fail the run. The PostgreSQL cluster's
    keeper and server are the session's (they end at `pytest_unconfigure`, after this)."""
    if sys.platform != "linux":
        yield
        return
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1)
    yield
    from multiprocessing import resource_tracker

    own_tracker = getattr(resource_tracker._resource_tracker, "_pid", None)  # ends with pytest itself
    cluster = pytestconfig.stash.get(_CLUSTER, None)
    sessions = set() if cluster is None else {cluster.keeper.pid} | descendants(cluster.keeper.pid)
    left = wait_until_gone(descendants(os.getpid()) - {own_tracker} - sessions, timeout_s=15)
    described = [f"{pid}: {command_line(pid)[:200]}" for pid in sorted(left)]
    for pid in left:
        try:
            os.kill(pid, 9)
        except ProcessLookupError:
            pass
    if left:
        pytest.fail("processes left running by the tests:\n" + "\n".join(described), pytrace=False)


def _postgres_admin_engine():
    return create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT", pool_size=1)


@pytest.fixture(scope="session")
def postgres_database() -> Iterator[str]:
    """A fresh, migrated PostgreSQL database for this test session (for this xdist worker)."""
    admin = _postgres_admin_engine()
    try:
        with admin.connect() as conn:
            conn.execute(text("SELECT 1"))
    except Exception as exc:  # say plainly what is missing
        pytest.fail(
            f"PostgreSQL is not reachable at {POSTGRES_URL} ({exc.__class__.__name__}). The service suite runs "
            "against PostgreSQL too: check the server RLHF_TEST_POSTGRES_URL names, or unset it to use a "
            "throwaway cluster of the suite's own.",
            pytrace=False,
        )
    name = f"rlhf_test_{uuid.uuid4().hex[:10]}"
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(POSTGRES_URL).set(database=name).render_as_string(hide_password=False)
    migrate.upgrade(url)
    yield url
    with admin.connect() as conn:
        conn.execute(
            text(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = :n AND pid <> pg_backend_pid()"
            ),
            {"n": name},
        )
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
    admin.dispose()


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory) -> Path:
    """A migrated SQLite file that each test copies, so migrations run once per session."""
    path = tmp_path_factory.mktemp("template") / "template.sqlite3"
    migrate.upgrade(f"sqlite:///{path}")
    return path


def fresh_database_url(request, kind: str, folder: Path) -> str:
    """An empty, migrated database: a copy of the SQLite template, or the session's PostgreSQL
    database with every table truncated."""
    if kind == "sqlite":
        path = folder / "rlhf.sqlite3"
        shutil.copy(request.getfixturevalue("sqlite_template"), path)
        return f"sqlite:///{path}"
    url = request.getfixturevalue("postgres_database")
    engine = create_engine(url, pool_size=1)
    with engine.begin() as conn:
        tables = ", ".join(f'"{t.name}"' for t in Base.metadata.sorted_tables)
        conn.execute(text(f"TRUNCATE {tables} RESTART IDENTITY CASCADE"))
    engine.dispose()
    return url


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    return fresh_database_url(request, request.param, tmp_path)


@pytest.fixture
def database(database_url) -> Iterator[Database]:
    db = Database(make_engine(database_url, pool_size=4))
    yield db
    db.dispose()


@dataclass
class ServiceProcess:
    """The service as a real `rlhf serve` subprocess."""

    database_url: str
    media_dir: Path
    port: int
    log_path: Path
    proc: subprocess.Popen | None = None
    workers: int = 1
    extra_args: tuple[str, ...] = ()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 30.0) -> ServiceProcess:
        env = {**os.environ, "RLHF_DB_POOL_SIZE": "10"}
        cmd = [
            sys.executable,
            "-m",
            "server",
            "serve",
            "--port",
            str(self.port),
            "--database-url",
            self.database_url,
            "--media-dir",
            str(self.media_dir),
            "--workers",
            str(self.workers),
            "--log-level",
            "warning",
            *self.extra_args,
        ]
        self.log = open(self.log_path, "ab")
        # it ends with the test run, however that ends (a SIGKILLed pytest runs no teardown)
        self.proc = subprocess.Popen(
            cmd,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=ROOT,
            preexec_fn=ends_with_parent(os.getpid()) if sys.platform == "linux" else None,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}: {self.log_path.read_text()[-2000:]}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"service did not come up: {self.log_path.read_text()[-2000:]}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.log.close()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()


@pytest.fixture
def service_process(database_url, tmp_path) -> Iterator[ServiceProcess]:
    service = ServiceProcess(database_url, tmp_path / "media", free_port(), tmp_path / "service.log")
    yield service
    if service.proc is not None:
        service.stop()
