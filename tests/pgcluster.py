"""A throwaway PostgreSQL cluster for one test session, from the installed server binaries.

`initdb` into a temporary directory, trust authentication, a free port on 127.0.0.1 and the
Unix socket in that directory (nothing of the system's own cluster is touched); run as an
unprivileged user when the suite runs as root (PostgreSQL refuses root); stopped and deleted
afterwards, whatever the outcome. The suite uses it unless RLHF_TEST_POSTGRES_URL names a
server to use instead.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path


def server_binaries() -> Path:
    """The directory of `initdb`, `pg_ctl` and `createdb`: where the `initdb` on PATH lives, else Debian's newest
    /usr/lib/postgresql/N/bin."""
    on_path = shutil.which("initdb")
    if on_path:
        return Path(on_path).resolve().parent  # (a link to the real directory, on some machines)
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    if not found:
        raise RuntimeError("no PostgreSQL server binaries (initdb) found: `bash scripts/setup.sh` installs "
                           "Debian's postgresql package, or set RLHF_TEST_POSTGRES_URL to a server to use")
    return Path(found[-1]).parent


def free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Cluster:
    directory: Path
    port: int
    bin: Path
    user: str | None  # the unprivileged user the server runs as (None: the suite's own)

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/test"

    @property
    def data(self) -> Path:
        return self.directory / "data"

    def _run(self, *args: str) -> None:
        result = subprocess.run([str(self.bin / args[0]), *args[1:]], capture_output=True, text=True, user=self.user,
                                timeout=120, cwd=self.directory)
        if result.returncode != 0:
            raise RuntimeError(f"{args[0]} failed ({result.returncode}): {result.stdout[-800:]}{result.stderr[-800:]}")

    @classmethod
    def start(cls) -> Cluster:
        directory = Path(tempfile.mkdtemp(prefix="rlhf-test-postgres-"))
        user = None
        if os.geteuid() == 0:
            user = next((name for name in ("postgres", "nobody") if _user_exists(name)), None)
            if user is None:
                raise RuntimeError("running as root, and no unprivileged user (postgres, nobody) to run PostgreSQL as")
            entry = pwd.getpwnam(user)
            os.chown(directory, entry.pw_uid, entry.pw_gid)
        cluster = cls(directory, free_port(), server_binaries(), user)
        try:
            cluster._run("initdb", "-D", str(cluster.data), "-U", "postgres", "--auth=trust", "-E", "UTF8",
                         "--no-instructions")
            options = f"-p {cluster.port} -k {directory} -c listen_addresses=127.0.0.1 -c max_connections=200"
            cluster._run("pg_ctl", "-D", str(cluster.data), "-o", options, "-l", str(directory / "server.log"),
                         "-w", "-t", "60", "start")
            cluster._run("createdb", "-h", "127.0.0.1", "-p", str(cluster.port), "-U", "postgres", "test")
        except BaseException:
            cluster.stop()
            raise
        return cluster

    def stop(self) -> None:
        """Stop the server (if it runs) and delete its directory."""
        if (self.data / "postmaster.pid").exists():
            try:
                self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "-t", "60", "stop")
            except RuntimeError:
                pass
        shutil.rmtree(self.directory, ignore_errors=True)


def _user_exists(name: str) -> bool:
    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False
