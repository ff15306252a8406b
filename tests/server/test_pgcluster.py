"""The suite's own PostgreSQL: a throwaway cluster, and the system's left alone."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from tests import conftest
from tests.pgcluster import Cluster


def postmasters_of(directory: Path) -> list[int]:
    """Processes whose command line names the data directory (the postmaster runs with -D)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(directory) in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode():
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


@pytest.mark.skipif("RLHF_TEST_POSTGRES_URL" in os.environ, reason="the suite was pointed at a server of its own")
def test_the_session_runs_on_a_cluster_of_its_own():
    url = make_url(conftest.POSTGRES_URL)
    engine = create_engine(conftest.POSTGRES_URL)
    with engine.connect() as conn:
        data_directory = conn.execute(text("SHOW data_directory")).scalar_one()
        listen = conn.execute(text("SHOW listen_addresses")).scalar_one()
    engine.dispose()
    assert "rlhf-test-postgres-" in data_directory and url.port != 5432  # not the system's cluster
    assert listen == "127.0.0.1"


def test_a_cluster_starts_serves_and_leaves_nothing_behind():
    cluster = Cluster.start()
    try:
        assert postmasters_of(cluster.data)  # it runs
        if os.geteuid() == 0:
            assert cluster.user is not None  # PostgreSQL as root is refused: it runs as another user
        engine = create_engine(cluster.url)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT current_database()")).scalar_one() == "test"
        engine.dispose()
    finally:
        cluster.stop()
    assert not cluster.directory.exists() and not postmasters_of(cluster.data)
