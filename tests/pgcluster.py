"""A throwaway PostgreSQL cluster for one test session, from the installed server binaries.

`initdb` into a temporary directory, trust authentication, a free port on 127.0.0.1 and the
Unix socket in that directory (nothing of the system's own cluster is touched); run as an
unprivileged user when the suite runs as root (PostgreSQL refuses root); stopped and deleted
afterwards, whatever the outcome. The suite uses it unless RLHF_TEST_POSTGRES_URL names a
server to use instead.

The cluster dies with the test run however the run ends. `pg_ctl` would daemonise the server
(its parent then is init), and a SIGKILLed pytest, which runs no teardown, would leave it and its
folder behind. So the cluster has a keeper: a small process of its own (`python -m
tests.pgcluster`, in a session of its own, so that a Ctrl-C reaches only pytest) that makes the
cluster, runs the server as its child and, when pytest ends, stops the server and deletes the
folder. It learns that pytest ended from its stdin, a pipe from pytest, which reaches end of file
when pytest exits or is killed (SIGKILL included), and from SIGTERM, which the kernel sends it
when pytest dies (PR_SET_PDEATHSIG); the server gets SIGQUIT (an immediate shutdown) the same
way if the keeper itself is killed. A folder whose keeper is gone (a machine that lost power, a
keeper killed by hand) is stale: the next `Cluster.start` stops its server and deletes it.
"""

from __future__ import annotations

import glob
import json
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

PREFIX = "rlhf-test-postgres-"
KEEPER_FILE = "keeper.pid"  # "<pid> <start time>" of the folder's keeper
ROOT = Path(__file__).resolve().parent.parent


def server_binaries() -> Path:
    """The directory of `initdb` and `postgres`: where the `initdb` on PATH lives, else Debian's newest
    /usr/lib/postgresql/N/bin."""
    on_path = shutil.which("initdb")
    if on_path:
        return Path(on_path).resolve().parent  # (a link to the real directory, on some machines)
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    if not found:
        raise RuntimeError(
            "no PostgreSQL server binaries (initdb) found: `bash scripts/setup.sh` installs "
            "Debian's postgresql package, or set RLHF_TEST_POSTGRES_URL to a server to use"
        )
    return Path(found[-1]).parent


def free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_time(pid: int) -> str | None:
    """When process `pid` started (clock ticks since boot), None if there is none: with the pid,
    it names one process, not a later one that got the same pid."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _command_line(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def postmaster_of(directory: Path) -> int | None:
    """The running server of a cluster folder (its data/postmaster.pid, if that process is it)."""
    try:
        pid = int((directory / "data" / "postmaster.pid").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return pid if str(directory) in _command_line(pid) else None


def _end(pid: int, timeout_s: float = 10.0) -> None:
    """SIGQUIT (PostgreSQL's immediate shutdown), then SIGKILL if it has not ended in time."""
    for sig in (signal.SIGQUIT, signal.SIGKILL):
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if start_time(pid) is None or _state(pid) in "ZX":
                return
            time.sleep(0.05)


def _state(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "X"


def is_stale(directory: Path) -> bool:
    """A cluster folder no live keeper owns. One without a keeper file (made by an older suite, or
    whose keeper was cut off before writing it) counts as stale only with no server running in it
    and once a minute old: a live run of an older suite keeps its cluster."""
    try:
        pid, started = (directory / KEEPER_FILE).read_text().split()
    except FileNotFoundError:
        try:
            old = time.time() - directory.stat().st_mtime > 60
        except OSError:
            return False
        return old and postmaster_of(directory) is None
    except (OSError, ValueError):
        return False
    return start_time(int(pid)) != started


def remove_stale() -> list[Path]:
    """Stop the server of every stale cluster folder and delete the folder; returns those removed."""
    removed = []
    for name in glob.glob(os.path.join(tempfile.gettempdir(), PREFIX + "*")):
        directory = Path(name)
        if directory.is_dir() and is_stale(directory):
            pid = postmaster_of(directory)
            if pid is not None:
                _end(pid)
            shutil.rmtree(directory, ignore_errors=True)
            removed.append(directory)
    return removed


def _user_exists(name: str) -> bool:
    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False


def _server_user() -> str | None:
    """The unprivileged user to run the server as when this runs as root (None: our own)."""
    if os.geteuid() != 0:
        return None
    user = next((name for name in ("postgres", "nobody") if _user_exists(name)), None)
    if user is None:
        raise RuntimeError("running as root, and no unprivileged user (postgres, nobody) to run PostgreSQL as")
    return user


@dataclass
class Cluster:
    directory: Path
    port: int
    user: str | None  # the unprivileged user the server runs as (None: the suite's own)
    postmaster: int  # the server's pid
    keeper: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/test"

    @property
    def data(self) -> Path:
        return self.directory / "data"

    @classmethod
    def start(cls) -> Cluster:
        """Remove stale clusters, then start a keeper and wait for its cluster to serve."""
        remove_stale()
        from launcher.processes import ends_with_parent

        keeper = subprocess.Popen(
            [sys.executable, "-m", "tests.pgcluster"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=ROOT,
            start_new_session=True,
            preexec_fn=ends_with_parent(os.getpid()) if sys.platform == "linux" else None,
        )
        line = keeper.stdout.readline()  # the keeper's one line: the cluster, or nothing if it failed
        if not line:
            keeper.stdin.close()
            error = keeper.stderr.read().decode(errors="replace")
            keeper.wait(60)
            raise RuntimeError(f"the cluster's keeper exited ({keeper.returncode}): {error[-1600:]}")
        made = json.loads(line)
        return cls(Path(made["directory"]), made["port"], made["user"], made["postmaster"], keeper)

    def stop(self) -> None:
        """Stop the server and delete its directory (the keeper does, once its stdin closes)."""
        if self.keeper is not None:
            try:
                self.keeper.stdin.close()
                self.keeper.wait(60)
            except subprocess.TimeoutExpired:
                self.keeper.kill()
                self.keeper.wait(10)
            self.keeper.stdout.close()
            self.keeper.stderr.close()
        pid = postmaster_of(self.directory)
        if pid is not None:
            _end(pid)
        shutil.rmtree(self.directory, ignore_errors=True)


# --- the keeper --------------------------------------------------------------------------------


def _run(bin_dir: Path, user: str | None, directory: Path, *args: str) -> None:
    result = subprocess.run(
        [str(bin_dir / args[0]), *args[1:]], capture_output=True, text=True, user=user, timeout=120, cwd=directory
    )
    if result.returncode != 0:
        raise RuntimeError(f"{args[0]} failed ({result.returncode}): {result.stdout[-800:]}{result.stderr[-800:]}")


def _serve_when_ready(port: int, server: subprocess.Popen, log: Path, timeout_s: float = 60.0) -> None:
    import psycopg

    deadline = time.monotonic() + timeout_s
    while True:
        if server.poll() is not None:
            raise RuntimeError(f"postgres exited ({server.returncode}): {log.read_text()[-1600:]}")
        try:
            with psycopg.connect(
                host="127.0.0.1", port=port, user="postgres", dbname="postgres", autocommit=True, connect_timeout=2
            ) as connection:
                connection.execute("CREATE DATABASE test")
            return
        except psycopg.OperationalError:
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"postgres did not come up in {timeout_s:.0f} s: {log.read_text()[-1600:]}"
                ) from None
            time.sleep(0.1)


def keep() -> int:
    """The keeper's life: make the cluster, say where it is on stdout, wait for stdin's end of
    file or a signal, then stop the server and delete the folder."""
    from launcher.processes import ends_with_parent

    def leave(signum, _frame):
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, leave)
    directory = Path(tempfile.mkdtemp(prefix=PREFIX))
    server = None
    try:
        (directory / KEEPER_FILE).write_text(f"{os.getpid()} {start_time(os.getpid())}\n")
        user = _server_user()
        if user is not None:
            entry = pwd.getpwnam(user)
            os.chown(directory, entry.pw_uid, entry.pw_gid)
        bin_dir, port, log = server_binaries(), free_port(), directory / "server.log"
        _run(
            bin_dir,
            user,
            directory,
            "initdb",
            "-D",
            str(directory / "data"),
            "-U",
            "postgres",
            "--auth=trust",
            "-E",
            "UTF8",
            "--no-instructions",
        )
        with open(log, "ab") as out:
            server = subprocess.Popen(
                [
                    str(bin_dir / "postgres"),
                    "-D",
                    str(directory / "data"),
                    "-p",
                    str(port),
                    "-k",
                    str(directory),
                    "-c",
                    "listen_addresses=127.0.0.1",
                    "-c",
                    "max_connections=200",
                ],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                user=user,
                cwd=directory,
                preexec_fn=ends_with_parent(os.getpid(), signal.SIGQUIT) if sys.platform == "linux" else None,
            )
        _serve_when_ready(port, server, log)
        print(
            json.dumps({"directory": str(directory), "port": port, "user": user, "postmaster": server.pid}), flush=True
        )
        sys.stdin.buffer.read()  # until pytest closes the pipe, or exits, or is killed
        return 0
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the cleanup is not cut short
        if server is not None and server.poll() is None:
            _end(server.pid)
            server.wait(10)
        shutil.rmtree(directory, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(keep())
