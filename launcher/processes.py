"""The launcher's child processes: `rlhf` commands that end with the process that started them.

Each child is told by the kernel to receive SIGTERM when its parent dies, however it dies
(PR_SET_PDEATHSIG; SIGKILL included), and `stop` ends a set of them in order: the clients of the
service first (each ends its own children on SIGTERM), then the service; what still runs after
the grace is killed. Tokens are made as a person would make them: an admin token with
`rlhf token create`, the others through the service's API.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

STOP_GRACE_S = 10.0
PR_SET_PDEATHSIG = 1  # linux/prctl.h


class LaunchError(RuntimeError):
    """A child that could not be started or set up, with the reason."""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def running(self) -> bool:
        return self.proc.poll() is None


def ends_with_parent(parent_pid: int, sig: int = signal.SIGTERM):
    """A preexec_fn: the child gets `sig` (SIGTERM) when its parent dies, and does not start if it
    has. prctl is looked up here, before the fork: the child between fork and exec should do no
    more than call it (another thread of the parent may hold a loader lock at the fork). The
    kernel signals the child when the parent's thread that forked it ends."""
    prctl = ctypes.CDLL(None, use_errno=True).prctl

    def arrange() -> None:
        prctl(PR_SET_PDEATHSIG, sig)
        if os.getppid() != parent_pid:
            os._exit(1)

    return arrange


def spawn(name: str, args: list[str], logs: Path) -> Child:
    """`rlhf ARGS` as a child named `name`, its output appended to logs/NAME.log. The kernel
    signals it when the thread that called this ends, so that thread must outlive it."""
    path = logs / f"{name}.log"
    with open(path, "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "server", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            preexec_fn=ends_with_parent(os.getpid()) if sys.platform == "linux" else None,
        )
    return Child(name, proc, path)


def _wait_for(children: list[Child], until: float) -> None:
    while any(c.running for c in children) and time.monotonic() < until:
        time.sleep(0.05)


def stop(children: list[Child], grace_s: float = STOP_GRACE_S) -> list[str]:
    """SIGTERM to every child but the service, then to the service once they have ended (or half
    the grace has passed); SIGKILL to whatever still runs after the grace. Returns what was killed."""
    deadline = time.monotonic() + grace_s
    clients = [c for c in children if c.name != "service"]
    for child in clients:
        if child.running:
            child.proc.terminate()
    _wait_for(clients, time.monotonic() + grace_s / 2)
    for child in children:
        if child.running:
            child.proc.terminate()
    _wait_for(children, deadline)
    killed = []
    for child in children:
        if child.running:
            child.proc.kill()
            child.proc.wait()
            killed.append(child.name)
    return killed


def admin_token(database_url: str, name: str) -> str:
    """An admin token from `rlhf token create`, which also brings the database to the current schema."""
    made = subprocess.run(
        [
            sys.executable,
            "-m",
            "server",
            "token",
            "create",
            "--role",
            "admin",
            "--name",
            name,
            "--database-url",
            database_url,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if made.returncode != 0:
        raise LaunchError(f"could not make an admin token: {made.stderr.strip()[-1500:]}")
    return made.stdout.strip().splitlines()[-1]


def make_token(url: str, admin: str, role: str, name: str) -> str:
    """A token made through the service's API with an admin token."""
    response = httpx.post(
        f"{url}/api/v1/annotators",
        json={"name": name, "role": role},
        timeout=30,
        headers={"Authorization": f"Bearer {admin}"},
    )
    if response.status_code != 201:
        raise LaunchError(f"the service did not make a {role} token: {response.status_code} {response.text[:300]}")
    return response.json()["token"]


def wait_healthy(url: str, service: Child, timeout_s: float = 60.0) -> None:
    """Until the service at `url` answers /healthz (a LaunchError if it exits or does not come up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not service.running:
            raise LaunchError(f"the service exited ({service.proc.returncode}): {service.log_path.read_text()[-1500:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise LaunchError(f"the service did not come up within {timeout_s:.0f} s; see {service.log_path}")
