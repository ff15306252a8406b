"""Stopping, as `kill`, `timeout`, systemd, `docker stop` and the OOM killer do it: every
process the project starts ends with the one that started it, and none is left behind.

Each test first waits until the whole tree runs (the trainer's render worker is the deepest
process), then signals one process, and checks that every process of the tree it saw has ended.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import ROOT, command_line, descendants, free_port, wait_until_gone
from tests.e2e.test_system import System

RENDER_WORKER = "spawn_main"  # the command line of a multiprocessing spawn child


def wait_for_tree(pid: int, wanted: int, timeout_s: float, why) -> set[int]:
    """The live processes under `pid` once there are `wanted` of them, a render worker among them."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        tree = descendants(pid)
        if len(tree) >= wanted and any(RENDER_WORKER in command_line(p) for p in tree):
            return tree
        time.sleep(0.2)
    pytest.fail(f"the process tree never grew to {wanted}: {[command_line(p) for p in descendants(pid)]}\n{why()}")


@pytest.mark.parametrize(
    ("signum", "teacher"),
    [
        pytest.param(signal.SIGTERM, False, id="SIGTERM"),
        pytest.param(signal.SIGINT, True, id="SIGINT-with-a-paced-teacher"),
        pytest.param(signal.SIGKILL, True, id="SIGKILL-with-a-paced-teacher"),
    ],
)
def test_a_signal_to_the_demo_alone_ends_everything_it_started(tmp_path, signum, teacher):
    args = [
        sys.executable,
        "-m",
        "server",
        "demo",
        "--preset",
        "tiny",
        "--steps",
        "200000",
        "--port",
        str(free_port()),
        "--data-dir",
        str(tmp_path),
        *(["--teacher", "oracle", "--pace", "2"] if teacher else []),
    ]
    demo = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)

    def logs() -> str:
        return "\n".join(p.read_text()[-1500:] for p in sorted((tmp_path / "logs").glob("*.log")))

    try:
        # service, trainer, its render worker and resource tracker (and the teacher)
        tree = wait_for_tree(demo.pid, 5 if teacher else 4, 240, logs)
        started = time.monotonic()
        demo.send_signal(signum)
        output, _ = demo.communicate(timeout=60)
        stopped_in = time.monotonic() - started
    finally:
        if demo.poll() is None:
            demo.kill()
    left = wait_until_gone(tree, timeout_s=15)
    assert not left, f"left running: {[command_line(p) for p in left]}\n{logs()}"
    if signum == signal.SIGKILL:  # no chance to stop anything: each child was told by the kernel
        assert demo.returncode == -signal.SIGKILL
        return
    name = signal.Signals(signum).name
    assert demo.returncode == 128 + signum and stopped_in < 10, (demo.returncode, stopped_in, output)
    stopping = "the service, trainer and teacher" if teacher else "the service and trainer"
    assert f"{name}: stopping {stopping}" in output and "stopped everything the demo started" in output, output
    assert "killed" not in output  # each stopped on its own, none needed a SIGKILL
    assert "stopped by SIGTERM" in (tmp_path / "logs" / "trainer.log").read_text()  # the demo's stop


@pytest.fixture
def system(request, tmp_path):
    s = System(request, tmp_path)
    s.service.start()
    yield s
    s.close()


def test_a_trainer_told_to_stop_stops_while_its_service_is_unreachable(system, tmp_path):
    out = tmp_path / "run"
    trainer = system.trainer(out)  # no teacher: the first session waits for its labels
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        marker = out / "service-run.json"
        if marker.exists() and system.get(f"/api/v1/runs/{json.loads(marker.read_text())['run_id']}")["n_queries"]:
            break
        assert trainer.poll() is None, system.log("trainer.log")
        time.sleep(0.5)
    else:
        pytest.fail(f"no batch posted:\n{system.log('trainer.log')}")
    tree = wait_for_tree(trainer.pid, 2, 30, lambda: system.log("trainer.log"))
    system.service.kill()
    deadline = time.monotonic() + 60
    while "retrying" not in system.log("trainer.log"):  # it is waiting on the dead service
        assert time.monotonic() < deadline, system.log("trainer.log")
        time.sleep(0.2)
    started = time.monotonic()
    trainer.send_signal(signal.SIGTERM)
    assert trainer.wait(30) == 128 + signal.SIGTERM and time.monotonic() - started < 10
    assert "stopped by SIGTERM" in system.log("trainer.log")
    assert not wait_until_gone(tree, timeout_s=10)  # its render worker and resource tracker too


def test_a_trainer_killed_outright_leaves_no_process(system, tmp_path):
    """SIGKILL (the OOM killer's): the trainer can do nothing, its render worker ends by itself."""
    trainer = system.trainer(tmp_path / "run")
    tree = wait_for_tree(trainer.pid, 2, 240, lambda: system.log("trainer.log"))
    trainer.kill()
    trainer.wait(10)
    left = wait_until_gone(tree, timeout_s=10)
    assert not left, [command_line(p) for p in left]
