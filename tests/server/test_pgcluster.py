"""The suite's own PostgreSQL: a throwaway cluster, and the system's left alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from tests import conftest, pgcluster
from tests.pgcluster import Cluster

# One after another, on one xdist worker: a cluster start removes every stale cluster folder, and
# the keeper test makes one stale on purpose and must find it still there.
pytestmark = pytest.mark.xdist_group("pgcluster")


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


CHILD_RUN = """
import json, os, time
from pathlib import Path

import pytest

from tests import conftest


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_waits_to_be_killed(service_process, request):
    service = service_process.start()
    cluster = request.config.stash[conftest._CLUSTER]
    report = {"service": service.proc.pid, "directory": str(cluster.directory), "postmaster": cluster.postmaster,
              "keeper": cluster.keeper.pid}
    Path(os.environ["RLHF_TEST_CHILD_REPORT"] + ".part").write_text(json.dumps(report))
    os.replace(os.environ["RLHF_TEST_CHILD_REPORT"] + ".part", os.environ["RLHF_TEST_CHILD_REPORT"])
    time.sleep(300)
"""


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG and /proc are Linux's")
def test_a_sigkilled_test_run_leaves_no_cluster_and_no_service(tmp_path):
    """A pytest run with its own cluster and a service process is SIGKILLed (no teardown runs):
    its postmaster, the cluster's keeper, the service and the cluster's folder all go."""
    (tmp_path / "test_child.py").write_text(CHILD_RUN)
    report = tmp_path / "report.json"
    env = {k: v for k, v in os.environ.items() if k != "RLHF_TEST_POSTGRES_URL"} | {
        "RLHF_TEST_CHILD_REPORT": str(report)
    }
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pytest",
            str(tmp_path / "test_child.py"),
            "-q",
            "-p",
            "no:cacheprovider",
            "-p",
            "tests.conftest",
            "--rootdir",
            str(conftest.ROOT),
        ],
        cwd=conftest.ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 120
    while not report.exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    if not report.exists():
        child.kill()
        pytest.fail(f"the child run did not get going: {child.communicate()[0].decode()[-2000:]}")
    seen = json.loads(report.read_text())
    processes = {seen[name] for name in ("postmaster", "keeper", "service")}
    assert conftest.alive(processes) == processes and Path(seen["directory"]).is_dir()
    child.kill()  # SIGKILL: no pytest_unconfigure, no fixture teardown
    child.wait(10)
    left = conftest.wait_until_gone(processes, timeout_s=30)
    assert not left, {pid: conftest.command_line(pid) for pid in left}
    assert not postmasters_of(Path(seen["directory"]) / "data")
    deadline = time.monotonic() + 10
    while Path(seen["directory"]).exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not Path(seen["directory"]).exists()


@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG and /proc are Linux's")
def test_a_cluster_whose_keeper_died_is_stopped_and_removed_at_the_next_start():
    """The keeper SIGKILLed (it cleans nothing up): its server ends with it, and the folder left is
    stale, removed by the next start. The session's own live cluster is left alone."""
    cluster = Cluster.start()
    try:
        assert not pgcluster.is_stale(cluster.directory)
        cluster.keeper.kill()
        cluster.keeper.wait(10)
        assert not conftest.wait_until_gone({cluster.postmaster}, timeout_s=30), "the server outlived its keeper"
        assert cluster.directory.is_dir() and pgcluster.is_stale(cluster.directory)
        removed = pgcluster.remove_stale()
        assert cluster.directory in removed and not cluster.directory.exists()
        if "RLHF_TEST_POSTGRES_URL" not in os.environ:
            engine = create_engine(conftest.POSTGRES_URL)  # the session's own cluster still serves
            with engine.connect() as conn:
                assert conn.execute(text("SELECT 1")).scalar_one() == 1
            engine.dispose()
    finally:
        cluster.stop()


def test_xdist_workers_see_the_clusters_address(tmp_path):
    pytest.importorskip("xdist")
    (tmp_path / "test_worker.py").write_text(
        "from tests import conftest\n\n"
        "def test_one():\n    assert conftest.POSTGRES_URL\n\n"
        "def test_two():\n    assert conftest.POSTGRES_URL\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "RLHF_TEST_POSTGRES_URL"}
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            str(tmp_path / "test_worker.py"),
            "-q",
            "-n",
            "2",
            "-p",
            "no:cacheprovider",
            "-p",
            "tests.conftest",
            "--rootdir",
            str(conftest.ROOT),
        ],
        cwd=conftest.ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout[-3000:]
