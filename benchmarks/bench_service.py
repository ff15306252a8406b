#!/usr/bin/env python
"""Load benchmark of the labeling service, run as a real `python -m server serve` subprocess.

For each backend (a fresh SQLite file, a fresh PostgreSQL database made for the run and dropped
after it) this

1. makes an admin token with the command line, then a trainer and C teacher tokens over the API;
2. as the trainer, makes a run, posts N queries in batches of up to 1000 and uploads two small
   fake MP4 videos per query (timed: queries posted/s, uploads/s);
3. load phase: C threads, each with its own teacher token and its own keep-alive httpx
   connection, loop `GET /queries/next?run_id=R` -> `POST /queries/{id}/labels` until `next`
   answers 204, choosing left/right/equal from the true rewards they are shown;
4. checks: the run's label feed and counts against the 201s, every query labelled exactly once,
   no query handed to two clients, and every stored outcome consistent with the posted rewards.

It prints labels/s, latency percentiles (label POST, next GET, whole cycle), errors by status,
the CPU used by this load generator, the server and PostgreSQL over the load phase (to see
whether the client is the bottleneck), writes benchmarks/results/service-<backend>-w<W>-c<clients>.json,
and exits non-zero when a check fails.

    .venv/bin/python benchmarks/bench_service.py [--backends sqlite,postgresql] [--workers 1]
        [--queries 3000] [--clients 32]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import uuid
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
RESULTS_DIR = ROOT / "benchmarks" / "results"
DEFAULT_PYTHON = ROOT / ".venv" / "bin" / "python"
DEFAULT_POSTGRES_URL = os.environ.get("RLHF_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test")
BACKENDS = ("sqlite", "postgresql")
MP4_HEAD = b"\x00\x00\x00\x20ftypisom"
CLK_TCK = os.sysconf("SC_CLK_TCK")


class BenchError(Exception):
    """A step of the benchmark could not be done (not a failed check)."""


def log(message: str) -> None:
    print(message, flush=True)


# ---------------------------------------------------------------------------------------------
# statistics and CPU accounting


def percentiles(values: list[float]) -> dict[str, float | int | None]:
    """p50/p90/p99/max/mean of seconds, in milliseconds (linear interpolation between ranks)."""
    if not values:
        return {"n": 0, "p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    ordered = sorted(values)

    def q(p: float) -> float:
        pos = (len(ordered) - 1) * p
        lo = int(pos)
        hi = min(lo + 1, len(ordered) - 1)
        return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)

    ms = lambda s: round(s * 1000.0, 2)  # noqa: E731
    return {
        "n": len(ordered),
        "p50": ms(q(0.50)),
        "p90": ms(q(0.90)),
        "p99": ms(q(0.99)),
        "max": ms(ordered[-1]),
        "mean": ms(sum(ordered) / len(ordered)),
    }


def _proc_cpu_s(pid: int, *, reaped_children: bool = False) -> float:
    """utime + stime of one process, in seconds (0 when it is gone); with `reaped_children`,
    plus the CPU of its children that have exited (cutime + cstime)."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        ticks = int(fields[11]) + int(fields[12])
        if reaped_children:
            ticks += int(fields[13]) + int(fields[14])
        return ticks / CLK_TCK
    except (OSError, IndexError, ValueError):
        return 0.0


def _all_procs() -> dict[int, tuple[int, str]]:
    """pid -> (ppid, cmdline) for every process we can read."""
    procs = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as handle:
                ppid = int(handle.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as handle:
                cmdline = handle.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except (OSError, IndexError, ValueError):
            continue
        procs[int(entry)] = (ppid, cmdline)
    return procs


def _descendants(root: int, procs: dict[int, tuple[int, str]]) -> list[int]:
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    found, stack = [], [root]
    while stack:
        pid = stack.pop()
        found.append(pid)
        stack.extend(children.get(pid, ()))
    return found


def _system_jiffies() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine."""
    with open("/proc/stat") as handle:
        values = [int(v) for v in handle.readline().split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    total = sum(values[:8])  # guest time is already counted in user
    return total - idle, total


@dataclass
class CpuSnapshot:
    wall: float
    client: float
    server: dict[int, float]
    postgres_db: dict[int, float]
    postgres_all: dict[int, float]
    postgres_reaped: float  # the CPU of every PostgreSQL backend that has ended so far (the postmaster's children)
    system_busy: int
    system_total: int
    everyone: dict[int, tuple[float, str]]  # every process: pid -> (cpu s, cmdline)


def cpu_snapshot(server_pid: int | None, pg_dbname: str | None) -> CpuSnapshot:
    procs = _all_procs()
    server = {pid: _proc_cpu_s(pid) for pid in _descendants(server_pid, procs)} if server_pid else {}
    pg_all, pg_db, reaped = {}, {}, 0.0
    for pid, (_, cmdline) in procs.items():
        if cmdline.startswith("postgres"):  # a backend or helper: "postgres: 15/main: user db host state"
            pg_all[pid] = _proc_cpu_s(pid)
            if pg_dbname and f" {pg_dbname} " in f" {cmdline} ":
                pg_db[pid] = pg_all[pid]
        elif cmdline.split(" ", 1)[0].endswith("/postgres"):  # the postmaster, and the backends it reaped
            pg_all[pid] = _proc_cpu_s(pid)
            reaped += _proc_cpu_s(pid, reaped_children=True) - pg_all[pid]
    everyone = {pid: (_proc_cpu_s(pid), cmdline) for pid, (_, cmdline) in procs.items()}
    busy, total = _system_jiffies()
    return CpuSnapshot(time.perf_counter(), time.process_time(), server, pg_db, pg_all, reaped, busy, total, everyone)


def cpu_delta(before: CpuSnapshot, after: CpuSnapshot) -> dict[str, float]:
    """CPU seconds used between two snapshots; processes that appeared count from zero."""

    def diff(a: dict[int, float], b: dict[int, float]) -> float:
        return sum(max(0.0, b[pid] - a.get(pid, 0.0)) for pid in b)

    wall = after.wall - before.wall
    ncpu = os.cpu_count() or 1
    client = after.client - before.client
    server = diff(before.server, after.server)
    # Backends that ended during the phase (a pool's overflow connections closed on return, an
    # autovacuum worker) are gone from the second snapshot: their CPU is in the postmaster's
    # reaped-children time, less what those alive at the start had used before it. They are
    # counted in the database's share too: during the load only its backends come and go.
    ended = (
        after.postgres_reaped
        - before.postgres_reaped
        - sum(cpu for pid, cpu in before.postgres_all.items() if pid not in after.postgres_all)
    )
    ended = max(0.0, ended)
    pg_db = diff(before.postgres_db, after.postgres_db) + ended
    pg_all = diff(before.postgres_all, after.postgres_all) + ended
    total_j = max(1, after.system_total - before.system_total)
    busy_frac = (after.system_busy - before.system_busy) / total_j
    machine_busy_s = busy_frac * ncpu * wall
    ours = set(after.server) | set(after.postgres_all) | {os.getpid()}
    others = sorted(
        (
            (cpu - before.everyone.get(pid, (0.0, ""))[0], cmdline[:100])
            for pid, (cpu, cmdline) in after.everyone.items()
            if pid not in ours
        ),
        reverse=True,
    )
    return {
        "wall_s": round(wall, 3),
        "cpus": ncpu,
        "client_cpu_s": round(client, 3),
        "client_core_pct": round(100 * client / wall, 1) if wall else 0.0,
        "server_cpu_s": round(server, 3),
        "server_core_pct": round(100 * server / wall, 1) if wall else 0.0,
        "postgres_bench_db_cpu_s": round(pg_db, 3),
        "postgres_all_cpu_s": round(pg_all, 3),
        "postgres_ended_cpu_s": round(ended, 3),
        "machine_busy_pct": round(100 * busy_frac, 1),
        # what else ran on the machine meanwhile (other people's tests, the kernel's share, ...)
        "other_cpu_s": round(max(0.0, machine_busy_s - client - server - pg_all), 3),
        # the biggest of those others that were alive at both ends of the phase
        "other_top": [{"cpu_s": round(cpu, 2), "cmd": cmd} for cpu, cmd in others[:3] if cpu >= 0.5],
    }


# ---------------------------------------------------------------------------------------------
# databases and the service process


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _pg_conninfo(url: str) -> str:
    """A libpq URL from a SQLAlchemy one (drop the `+driver`)."""
    scheme, rest = url.split("://", 1)
    return "postgresql://" + rest if scheme.startswith("postgres") else url


def _with_database(url: str, dbname: str) -> str:
    base, _, query = url.partition("?")
    base = base.rsplit("/", 1)[0] + "/" + dbname
    return base + ("?" + query if query else "")


class PostgresDatabase:
    """A database of its own on the PostgreSQL server, dropped at the end."""

    def __init__(self, admin_url: str) -> None:
        self.admin_url = _pg_conninfo(admin_url)
        self.name = f"rlhf_bench_{uuid.uuid4().hex[:10]}"
        self.url = _with_database(self.admin_url, self.name)

    def _execute(self, *statements: tuple[str, tuple]) -> None:
        import psycopg

        with psycopg.connect(self.admin_url, autocommit=True, connect_timeout=10) as conn:
            for sql, params in statements:
                conn.execute(sql, params)

    def create(self) -> str:
        try:
            self._execute((f'CREATE DATABASE "{self.name}"', ()))
        except Exception as exc:
            raise BenchError(f"cannot create a PostgreSQL database via {self.admin_url}: {exc}") from exc
        return self.url

    def drop(self) -> None:
        try:
            self._execute(
                (
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s AND pid <> pg_backend_pid()",
                    (self.name,),
                ),
                (f'DROP DATABASE IF EXISTS "{self.name}"', ()),
            )
        except Exception as exc:
            log(f"  warning: could not drop database {self.name}: {exc}")


class Service:
    """`python -m server serve` as a subprocess, its output in a log file."""

    def __init__(
        self, python: str, database_url: str, media_dir: Path, workers: int, log_path: Path, env: dict[str, str]
    ) -> None:
        self.python, self.database_url, self.media_dir = python, database_url, media_dir
        self.workers, self.log_path, self.env = workers, log_path, env
        self.port = free_port()
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def start(self, timeout_s: float = 60.0) -> float:
        cmd = [
            self.python,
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
        ]
        started = time.perf_counter()
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, cwd=ROOT, env=self.env)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise BenchError(f"the service exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        else:
            raise BenchError(f"the service did not answer /healthz within {timeout_s:.0f}s:\n{self.log_tail()}")
        if self.workers > 1:  # /healthz may come from the first worker up: wait for them all
            wait_until = time.monotonic() + timeout_s
            while time.monotonic() < wait_until and len(self.worker_pids()) < self.workers:
                time.sleep(0.1)
        return time.perf_counter() - started

    def worker_pids(self) -> list[int]:
        if self.proc is None:
            return []
        procs = _all_procs()
        return [
            pid
            for pid in _descendants(self.proc.pid, procs)
            if pid != self.proc.pid and "multiprocessing" in procs[pid][1]
        ]

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode


def code_version() -> dict:
    """Which service code was measured: the commit, and the server files changed since it."""

    def git(*cmd: str) -> str:
        try:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.rstrip(
                "\n"
            )
        except (OSError, subprocess.SubprocessError):
            return ""

    changed = [line[3:] for line in git("status", "--porcelain", "--", "server", "migrations").splitlines()]
    return {"commit": git("rev-parse", "--short", "HEAD") or None, "server_files_changed": changed}


def make_admin_token(python: str, database_url: str, env: dict[str, str]) -> str:
    cmd = [
        python,
        "-m",
        "server",
        "token",
        "create",
        "--role",
        "admin",
        "--name",
        "bench",
        "--database-url",
        database_url,
    ]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        raise BenchError(f"`{' '.join(cmd)}` failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return lines[-1].strip()


# ---------------------------------------------------------------------------------------------
# HTTP helpers


def client_for(url: str, token: str, timeout_s: float) -> httpx.Client:
    """One keep-alive connection, one bearer token."""
    return httpx.Client(
        base_url=url,
        headers={"Authorization": f"Bearer {token}"},
        timeout=timeout_s,
        limits=httpx.Limits(max_connections=1, max_keepalive_connections=1),
    )


def expect(response: httpx.Response, *codes: int) -> httpx.Response:
    if response.status_code not in codes:
        raise BenchError(
            f"{response.request.method} {response.request.url.path} -> {response.status_code} "
            f"(wanted {', '.join(map(str, codes))}): {response.text[:500]}"
        )
    return response


def fake_video(tag: str, size: int) -> bytes:
    """An ISO-BMFF `ftyp` header, then filler that makes the file unique to `tag`."""
    body = f" rlhf-bench {tag} ".encode()
    filler_len = max(0, size - len(MP4_HEAD))
    return MP4_HEAD + (body * (filler_len // len(body) + 1))[:filler_len]


def choice_from(segments: list[dict]) -> str:
    """What a teacher answers: the side whose true rewards sum higher."""
    left, right = (sum(s["true_rewards"]) for s in segments)
    return "left" if left > right else "right" if right > left else "equal"


def expected_outcome(rewards: tuple[list[float], list[float]]) -> str:
    first, second = sum(rewards[0]), sum(rewards[1])
    return "first" if first > second else "second" if second > first else "equal"


# ---------------------------------------------------------------------------------------------
# phases


@dataclass
class Fixture:
    url: str
    admin: str
    trainer: str
    teachers: list[str]
    run_id: int
    batch_ids: list[int]
    rewards: dict[int, tuple[list[float], list[float]]]  # query id -> posted true rewards


def setup_phase(service: Service, admin_token: str, args: argparse.Namespace) -> tuple[Fixture, dict]:
    rng = random.Random(args.seed)
    timings: dict = {}
    with client_for(service.url, admin_token, args.timeout_s) as admin:
        started = time.perf_counter()
        trainer = expect(admin.post("/api/v1/annotators", json={"name": "bench-trainer", "role": "trainer"}), 201)
        teachers = [
            expect(
                admin.post("/api/v1/annotators", json={"name": f"bench-teacher-{i:03d}", "role": "teacher"}), 201
            ).json()["token"]
            for i in range(args.clients)
        ]
        timings["tokens_s"] = round(time.perf_counter() - started, 3)
    trainer_token = trainer.json()["token"]

    rewards: dict[int, tuple[list[float], list[float]]] = {}
    batch_ids: list[int] = []
    with client_for(service.url, trainer_token, args.timeout_s) as tc:
        run = expect(
            tc.post(
                "/api/v1/runs", json={"env": "bench-env", "method": "bench", "name": f"bench-{args.current_backend}"}
            ),
            201,
        ).json()
        run_id = run["id"]

        # batches, posted one after another (the service numbers them under the run's lock)
        started = time.perf_counter()
        last_print = started
        left = args.queries
        posted = 0
        while left > 0:
            size = min(args.batch_size, left)
            queries, posted_rewards = [], []
            for _ in range(size):
                r0 = [round(rng.gauss(0.0, 1.0), 4) for _ in range(args.segment_length)]
                # about one query in twenty has equal returns, to exercise the `equal` answer
                r1 = (
                    list(r0)
                    if rng.random() < 0.05
                    else [round(rng.gauss(0.0, 1.0), 4) for _ in range(args.segment_length)]
                )
                start = rng.randrange(0, 100_000)
                queries.append(
                    {
                        "segments": [
                            {"start_step": start, "length": args.segment_length, "true_rewards": r0},
                            {"start_step": start + 7, "length": args.segment_length, "true_rewards": r1},
                        ],
                        "selection": {"bench": True},
                    }
                )
                posted_rewards.append((r0, r1))
            batch = expect(tc.post(f"/api/v1/runs/{run_id}/batches", json={"queries": queries}), 201).json()
            if len(batch["queries"]) != size:
                raise BenchError(f"batch {batch['id']} came back with {len(batch['queries'])} of {size} queries")
            batch_ids.append(batch["id"])
            for q, rw in zip(batch["queries"], posted_rewards):
                rewards[q["id"]] = rw
            left -= size
            posted += size
            if time.perf_counter() - last_print > args.progress_s:
                last_print = time.perf_counter()
                log(f"  posted {posted}/{args.queries} queries ({posted / (last_print - started):.0f}/s)")
        batch_s = time.perf_counter() - started
        timings["batches_s"] = round(batch_s, 3)
        timings["queries_posted_per_s"] = round(args.queries / batch_s, 1)
        log(
            f"  posted {args.queries} queries in {len(batch_ids)} batches: {batch_s:.2f}s, "
            f"{args.queries / batch_s:.0f} queries/s"
        )

    # videos, from a few trainer connections in parallel
    qids = sorted(rewards)
    shared = {side: fake_video(f"shared-{side}", args.video_bytes) for side in ("left", "right")}
    local = threading.local()
    clients: list[httpx.Client] = []
    clients_lock = threading.Lock()
    done_count = [0]

    def upload(qid: int) -> None:
        client = getattr(local, "client", None)
        if client is None:
            client = local.client = client_for(service.url, trainer_token, args.timeout_s)
            with clients_lock:
                clients.append(client)
        for side in ("left", "right"):
            data = shared[side] if args.video_mode == "shared" else fake_video(f"q{qid}-{side}", args.video_bytes)
            expect(
                client.put(f"/api/v1/queries/{qid}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"}),
                200,
            )
        done_count[0] += 1

    started = time.perf_counter()
    stop_progress = threading.Event()

    def progress() -> None:
        while not stop_progress.wait(args.progress_s):
            n = done_count[0]
            log(
                f"  uploaded videos of {n}/{len(qids)} queries ({2 * n / (time.perf_counter() - started):.0f} uploads/s)"
            )

    ticker = threading.Thread(target=progress, daemon=True)
    ticker.start()
    try:
        # The first query's pair goes alone: with shared files, later uploads of the same bytes then
        # find the stored video. (Two concurrent first uploads of one file race on PostgreSQL, where
        # the service's check-then-insert of the `videos` row is not serialised: one gets a 500.)
        upload(qids[0])
        with ThreadPoolExecutor(args.upload_clients) as pool:
            for future in [pool.submit(upload, qid) for qid in qids[1:]]:
                future.result()
    finally:
        stop_progress.set()
        for client in clients:
            client.close()
    upload_s = time.perf_counter() - started
    timings["uploads_s"] = round(upload_s, 3)
    timings["uploads_per_s"] = round(2 * len(qids) / upload_s, 1)
    log(
        f"  uploaded {2 * len(qids)} videos ({args.video_mode}, {args.video_bytes} bytes) with "
        f"{args.upload_clients} connections: {upload_s:.2f}s, {2 * len(qids) / upload_s:.0f} uploads/s"
    )

    # every query must be ready before the load phase starts
    with client_for(service.url, trainer_token, args.timeout_s) as tc:
        statuses: Counter = Counter()
        for batch_id in batch_ids:
            batch = expect(tc.get(f"/api/v1/batches/{batch_id}"), 200).json()
            statuses.update(q["status"] for q in batch["queries"])
    if statuses != Counter({"ready": args.queries}):
        raise BenchError(f"after the uploads the queries are {dict(statuses)}, not all {args.queries} ready")
    return Fixture(service.url, admin_token, trainer_token, teachers, run_id, batch_ids, rewards), timings


@dataclass
class ClientStats:
    index: int
    handed: list[int] = field(default_factory=list)  # query ids `next` gave this client, in order
    labeled: list[int] = field(default_factory=list)  # query ids labelled with a 201
    next_lat: list[float] = field(default_factory=list)  # seconds, `next` answers 200
    next_204_lat: list[float] = field(default_factory=list)
    label_lat: list[float] = field(default_factory=list)  # seconds, label answers 201
    cycle_lat: list[float] = field(default_factory=list)  # next (200) + label (201)
    errors: Counter = field(default_factory=Counter)  # "next 503", "label 409", "label ReadTimeout"...
    error_samples: list[str] = field(default_factory=list)
    gave_up: str | None = None
    done: bool = False

    def error(self, key: str, detail: str) -> None:
        self.errors[key] += 1
        if len(self.error_samples) < 5:
            self.error_samples.append(f"{key}: {detail[:300]}")


def teacher_loop(
    fx: Fixture, stats: ClientStats, token: str, args: argparse.Namespace, go: threading.Barrier, deadline: list[float]
) -> None:
    failures = 0  # consecutive failed requests
    with client_for(fx.url, token, args.timeout_s) as client:
        go.wait()
        try:
            while time.perf_counter() < deadline[0]:
                if failures >= args.max_failures:
                    stats.gave_up = f"{failures} failed requests in a row"
                    return
                t0 = time.perf_counter()
                try:
                    r = client.get("/api/v1/queries/next", params={"run_id": fx.run_id})
                except httpx.HTTPError as exc:
                    stats.error(f"next {type(exc).__name__}", str(exc))
                    failures += 1
                    time.sleep(0.05)
                    continue
                t1 = time.perf_counter()
                if r.status_code == 204:
                    stats.next_204_lat.append(t1 - t0)
                    return
                if r.status_code != 200:
                    stats.error(f"next {r.status_code}", r.text)
                    failures += 1
                    time.sleep(0.05)
                    continue
                stats.next_lat.append(t1 - t0)
                query = r.json()
                qid = query["id"]
                stats.handed.append(qid)
                body = {"choice": choice_from(query["segments"]), "response_ms": int((t1 - t0) * 1000)}
                try:
                    r = client.post(f"/api/v1/queries/{qid}/labels", json=body)
                except httpx.HTTPError as exc:
                    stats.error(f"label {type(exc).__name__}", str(exc))
                    failures += 1
                    continue
                t2 = time.perf_counter()
                if r.status_code != 201:
                    stats.error(f"label {r.status_code}", r.text)
                    failures += 1
                    continue
                failures = 0
                stats.label_lat.append(t2 - t1)
                stats.cycle_lat.append(t2 - t0)
                stats.labeled.append(qid)
            stats.gave_up = "the load phase's time limit ran out"
        except Exception as exc:  # a bug here must not look like a slow server
            stats.gave_up = f"{type(exc).__name__}: {exc}"
            stats.error(f"client {type(exc).__name__}", traceback.format_exc())
        finally:
            stats.done = True


def load_phase(
    fx: Fixture, service: Service, pg_dbname: str | None, args: argparse.Namespace
) -> tuple[list[ClientStats], dict]:
    stats = [ClientStats(i) for i in range(args.clients)]
    go = threading.Barrier(args.clients + 1)
    deadline = [float("inf")]
    threads = [
        threading.Thread(
            target=teacher_loop,
            args=(fx, s, fx.teachers[s.index], args, go, deadline),
            name=f"teacher-{s.index}",
            daemon=True,
        )
        for s in stats
    ]
    for t in threads:
        t.start()
    go.wait()  # every client has its connection object; start the clock together
    before = cpu_snapshot(service.proc.pid, pg_dbname)
    started = before.wall
    deadline[0] = started + args.max_load_s
    last_t, last_n = started, 0
    for t in threads:
        while t.is_alive():
            t.join(timeout=max(0.0, last_t + args.progress_s - time.perf_counter()))
            now = time.perf_counter()
            if now - last_t >= args.progress_s:
                n = sum(len(s.labeled) for s in stats)
                errors = sum(sum(s.errors.values()) for s in stats)
                active = sum(not s.done for s in stats)
                log(
                    f"  {now - started:5.1f}s  labels {n}/{args.queries}  {(n - last_n) / (now - last_t):6.1f}/s now, "
                    f"{n / (now - started):6.1f}/s overall  errors {errors}  clients active {active}"
                )
                last_t, last_n = now, n
    after = cpu_snapshot(service.proc.pid, pg_dbname)
    return stats, cpu_delta(before, after)


def read_feed(fx: Fixture, args: argparse.Namespace) -> tuple[list[dict], dict, int]:
    labels: list[dict] = []
    pages = 0
    with client_for(fx.url, fx.trainer, args.timeout_s) as tc:
        after = 0
        while True:
            page = expect(
                tc.get(f"/api/v1/runs/{fx.run_id}/labels", params={"after": after, "limit": 10_000}), 200
            ).json()
            pages += 1
            if not page["labels"]:
                break
            labels.extend(page["labels"])
            if page["next_after"] <= after:
                raise BenchError(f"the label feed's next_after did not advance past {after}")
            after = page["next_after"]
        run = expect(tc.get(f"/api/v1/runs/{fx.run_id}"), 200).json()
    return labels, run, pages


def check_phase(fx: Fixture, stats: list[ClientStats], args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """Returns (count problems, outcome problems); empty lists mean OK."""
    problems: list[str] = []
    n = args.queries
    n201 = sum(len(s.labeled) for s in stats)
    labels, run, _pages = read_feed(fx, args)
    feed_qids = Counter(label["query_id"] for label in labels)
    if not (len(labels) == n201 == n):
        problems.append(f"labels in feed {len(labels)}, 201s {n201}, queries {n}: they must all be equal")
    dup = {q: c for q, c in feed_qids.items() if c > 1}
    if dup:
        problems.append(f"{len(dup)} queries have more than one label in the feed, e.g. {sorted(dup.items())[:5]}")
    missing = set(fx.rewards) - set(feed_qids)
    if missing:
        problems.append(f"{len(missing)} queries have no label in the feed, e.g. {sorted(missing)[:5]}")
    stray = set(feed_qids) - set(fx.rewards)
    if stray:
        problems.append(f"{len(stray)} labels are for queries this benchmark did not post, e.g. {sorted(stray)[:5]}")
    ids = [label["id"] for label in labels]
    if ids != sorted(ids) or len(set(ids)) != len(ids):
        problems.append("the label feed is not in strictly increasing id order")
    for key, want in (("n_queries", n), ("n_labeled", n), ("n_labels", n)):
        if run.get(key) != want:
            problems.append(f"GET /runs/{fx.run_id}: {key} = {run.get(key)}, expected {want}")
    # no query handed to two clients, and each 201 for a query the client was handed
    owner: dict[int, int] = {}
    shared: set[int] = set()
    for s in stats:
        for qid in set(s.handed):
            if qid in owner:
                shared.add(qid)
            owner[qid] = s.index
    if shared:
        problems.append(f"{len(shared)} queries were handed to more than one client, e.g. {sorted(shared)[:5]}")
    labeled_by = Counter(q for s in stats for q in s.labeled)
    twice = [q for q, c in labeled_by.items() if c > 1]
    if twice:
        problems.append(f"{len(twice)} queries got two 201s, e.g. {sorted(twice)[:5]}")
    gave_up = [f"client {s.index}: {s.gave_up}" for s in stats if s.gave_up]
    if gave_up:
        problems.append(f"{len(gave_up)} clients stopped before `next` answered 204: {gave_up[:3]}")

    # the service un-swaps what each teacher saw: the stored outcome must match the posted rewards
    outcome_problems: list[str] = []
    wrong = [
        (label["query_id"], label["outcome"], expected_outcome(fx.rewards[label["query_id"]]))
        for label in labels
        if label["query_id"] in fx.rewards and label["outcome"] != expected_outcome(fx.rewards[label["query_id"]])
    ]
    if wrong:
        outcome_problems.append(
            f"{len(wrong)} labels have an outcome that contradicts the posted rewards, "
            f"e.g. (query, stored, expected) {wrong[:5]}"
        )
    bad_source = sum(label["source"] != "scripted" for label in labels)
    if bad_source:
        outcome_problems.append(f"{bad_source} labels from teacher tokens are not source=scripted")
    return problems, outcome_problems


# ---------------------------------------------------------------------------------------------
# one backend


def run_backend(backend: str, args: argparse.Namespace) -> dict:
    args.current_backend = backend
    log(f"\n=== {backend}, {args.workers} worker(s), {args.queries} queries, {args.clients} clients ===")
    tmp = Path(tempfile.mkdtemp(prefix=f"rlhf-bench-{backend}-"))
    pg = PostgresDatabase(args.postgres_url) if backend == "postgresql" else None
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    for var in ("RLHF_DATABASE_URL", "RLHF_MEDIA_DIR"):
        env.pop(var, None)  # the command line says which
    if args.pool_size:
        env["RLHF_DB_POOL_SIZE"] = str(args.pool_size)
    if args.writers:
        env["RLHF_DB_WRITERS"] = str(args.writers)
    service: Service | None = None
    result: dict = {
        "backend": backend,
        "workers": args.workers,
        "queries": args.queries,
        "clients": args.clients,
        "config": {k: v for k, v in vars(args).items() if k not in ("backends", "current_backend")},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "code": code_version(),
    }
    try:
        if pg is not None:
            database_url = pg.create()
            log(f"  database {pg.name}")
        else:
            database_url = f"sqlite:///{tmp / 'rlhf.sqlite3'}"
        started = time.perf_counter()
        admin_token = make_admin_token(args.python, database_url, env)
        token_cli_s = time.perf_counter() - started
        service = Service(args.python, database_url, tmp / "media", args.workers, tmp / "service.log", env)
        startup_s = service.start()
        log(
            f"  admin token by CLI {token_cli_s:.1f}s; service up in {startup_s:.1f}s on {service.url}, "
            f"pid {service.proc.pid}" + (f", workers {service.worker_pids()}" if args.workers > 1 else "")
        )

        fx, setup = setup_phase(service, admin_token, args)
        setup.update(token_cli_s=round(token_cli_s, 3), service_start_s=round(startup_s, 3))
        result["setup"] = setup

        log(f"  load phase: {args.clients} clients labelling {args.queries} queries of run {fx.run_id}")
        stats, cpu = load_phase(fx, service, pg.name if pg else None, args)
        wall = cpu["wall_s"]
        n201 = sum(len(s.labeled) for s in stats)
        errors: Counter = Counter()
        for s in stats:
            errors.update(s.errors)
        samples = [x for s in stats for x in s.error_samples][:10]
        per_client = [len(s.labeled) for s in stats]
        result["load"] = {
            "wall_s": wall,
            "labels_201": n201,
            "labels_per_s": round(n201 / wall, 1) if wall else 0.0,
            "requests_per_s": round(
                (n201 + sum(len(s.next_lat) + len(s.next_204_lat) for s in stats) + sum(errors.values())) / wall, 1
            )
            if wall
            else 0.0,
            "latency_ms": {
                "label": percentiles([x for s in stats for x in s.label_lat]),
                "next": percentiles([x for s in stats for x in s.next_lat]),
                "cycle": percentiles([x for s in stats for x in s.cycle_lat]),
                "next_204": percentiles([x for s in stats for x in s.next_204_lat]),
            },
            "errors": dict(sorted(errors.items())),
            "error_samples": samples,
            "labels_per_client": {
                "min": min(per_client),
                "max": max(per_client),
                "mean": round(sum(per_client) / len(per_client), 1),
            },
            "cpu": cpu,
            # CPU per 201: other load on the machine disturbs this much less than labels/s
            "cpu_ms_per_label": {
                "client": round(1000 * cpu["client_cpu_s"] / n201, 2) if n201 else None,
                "server": round(1000 * cpu["server_cpu_s"] / n201, 2) if n201 else None,
                "postgres": round(1000 * cpu["postgres_bench_db_cpu_s"] / n201, 2) if n201 and pg else None,
            },
        }
        count_problems, outcome_problems = check_phase(fx, stats, args)
        result["check"] = {
            "count_ok": not count_problems,
            "count_problems": count_problems,
            "outcome_ok": not outcome_problems,
            "outcome_problems": outcome_problems,
        }
        result["ok"] = not count_problems and not outcome_problems
    except BenchError as exc:
        log(f"  ERROR: {exc}")
        result["ok"] = False
        result["error"] = str(exc)
    finally:
        if service is not None:
            rc = service.stop()
            text = service.log_tail(200_000)
            result["service"] = {
                "exit_code": rc,
                "log_tracebacks": text.count("Traceback (most recent call last)"),
                "log_errors": sum(1 for line in text.splitlines() if "ERROR" in line),
                "log_tail": text[-2000:],
            }
        if pg is not None:
            pg.drop()
        if args.keep_tmp:
            log(f"  kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    report_backend(result)
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    out = RESULTS_DIR / f"service-{backend}-w{args.workers}-c{args.clients}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    log(f"  wrote {out.relative_to(ROOT)}")
    return result


def _fmt_lat(p: dict) -> str:
    if not p or not p.get("n"):
        return "n=0"
    return f"p50 {p['p50']:.1f}  p90 {p['p90']:.1f}  p99 {p['p99']:.1f}  max {p['max']:.1f} ms  (n={p['n']})"


def report_backend(r: dict) -> None:
    name = f"{r['backend']} w{r['workers']}"
    if "setup" in r:
        s = r["setup"]
        log(
            f"  [{name}] set-up: {s['queries_posted_per_s']:.0f} queries posted/s, {s['uploads_per_s']:.0f} uploads/s "
            f"(batches {s['batches_s']:.1f}s, uploads {s['uploads_s']:.1f}s)"
        )
    if "load" in r:
        ld = r["load"]
        lat = ld["latency_ms"]
        log(
            f"  [{name}] load: {ld['labels_201']} labels in {ld['wall_s']:.2f}s = {ld['labels_per_s']:.1f} labels/s "
            f"({ld['requests_per_s']:.0f} requests/s)"
        )
        log(f"  [{name}] label POST  {_fmt_lat(lat['label'])}")
        log(f"  [{name}] next GET    {_fmt_lat(lat['next'])}")
        log(f"  [{name}] cycle       {_fmt_lat(lat['cycle'])}")
        errs = ", ".join(f"{k}: {v}" for k, v in ld["errors"].items()) or "none"
        log(f"  [{name}] errors: {errs}")
        for sample in ld["error_samples"][:3]:
            log(f"      e.g. {sample}")
        c = ld["cpu"]
        if c["client_core_pct"] > 70:
            verdict = "the client is near one core (its GIL): it may be limiting throughput"
        elif c["machine_busy_pct"] > 90 and c["other_cpu_s"] > 0.25 * c["wall_s"]:
            verdict = "the machine was saturated, partly by other processes: the figures are pessimistic"
        elif c["machine_busy_pct"] > 90:
            verdict = "the machine is saturated, but mostly by the server side, not the client"
        else:
            verdict = "the client is not the bottleneck"
        log(
            f"  [{name}] CPU over {c['wall_s']:.1f}s on {c['cpus']} cores: client {c['client_cpu_s']:.1f}s "
            f"({c['client_core_pct']:.0f}% of a core), server {c['server_cpu_s']:.1f}s ({c['server_core_pct']:.0f}%), "
            f"postgres {c['postgres_all_cpu_s']:.1f}s, other {c['other_cpu_s']:.1f}s; machine busy "
            f"{c['machine_busy_pct']:.0f}% -> {verdict}"
        )
        per = ld["cpu_ms_per_label"]
        log(
            f"  [{name}] CPU per label: server {per['server']} ms, postgres (this database's backends and those "
            f"that ended) "
            f"{per['postgres'] if per['postgres'] is not None else '-'} ms, client {per['client']} ms"
        )
        for other in c["other_top"]:
            log(f"      other process: {other['cpu_s']:.1f}s  {other['cmd']}")
    if "check" in r:
        ck = r["check"]
        log("  count check: OK" if ck["count_ok"] else "  count check: FAIL")
        for p in ck["count_problems"]:
            log(f"    FAIL: {p}")
        log("  outcome check: OK" if ck["outcome_ok"] else "  outcome check: FAIL")
        for p in ck["outcome_problems"]:
            log(f"    FAIL: {p}")
    elif "error" in r:
        log("  count check: FAIL (the benchmark did not get that far)")
    svc = r.get("service")
    if svc and (svc["log_tracebacks"] or svc["log_errors"]):
        log(
            f"  [{name}] the service log has {svc['log_tracebacks']} tracebacks, {svc['log_errors']} ERROR lines; tail:"
        )
        log("    " + svc["log_tail"][-1000:].replace("\n", "\n    "))


def print_table(results: list[dict]) -> None:
    def get(r: dict, *path, fmt="{:.1f}"):
        value = r
        for key in path:
            if not isinstance(value, dict) or key not in value:
                return "-"
            value = value[key]
        if value is None:
            return "-"
        return fmt.format(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)

    rows = [
        ("queries posted/s", ("setup", "queries_posted_per_s"), "{:.0f}"),
        ("uploads/s", ("setup", "uploads_per_s"), "{:.0f}"),
        ("labels/s", ("load", "labels_per_s"), "{:.1f}"),
        ("load wall s", ("load", "wall_s"), "{:.2f}"),
        ("label p50 ms", ("load", "latency_ms", "label", "p50"), "{:.1f}"),
        ("label p90 ms", ("load", "latency_ms", "label", "p90"), "{:.1f}"),
        ("label p99 ms", ("load", "latency_ms", "label", "p99"), "{:.1f}"),
        ("label max ms", ("load", "latency_ms", "label", "max"), "{:.1f}"),
        ("next p50 ms", ("load", "latency_ms", "next", "p50"), "{:.1f}"),
        ("next p90 ms", ("load", "latency_ms", "next", "p90"), "{:.1f}"),
        ("next p99 ms", ("load", "latency_ms", "next", "p99"), "{:.1f}"),
        ("next max ms", ("load", "latency_ms", "next", "max"), "{:.1f}"),
        ("cycle p50 ms", ("load", "latency_ms", "cycle", "p50"), "{:.1f}"),
        ("cycle p90 ms", ("load", "latency_ms", "cycle", "p90"), "{:.1f}"),
        ("cycle p99 ms", ("load", "latency_ms", "cycle", "p99"), "{:.1f}"),
        ("cycle max ms", ("load", "latency_ms", "cycle", "max"), "{:.1f}"),
        ("server CPU ms/label", ("load", "cpu_ms_per_label", "server"), "{:.1f}"),
        ("postgres CPU ms/label", ("load", "cpu_ms_per_label", "postgres"), "{:.1f}"),
        ("client CPU ms/label", ("load", "cpu_ms_per_label", "client"), "{:.1f}"),
        ("client CPU % core", ("load", "cpu", "client_core_pct"), "{:.0f}"),
        ("server CPU % core", ("load", "cpu", "server_core_pct"), "{:.0f}"),
        ("postgres CPU s", ("load", "cpu", "postgres_all_cpu_s"), "{:.1f}"),
        ("other CPU s", ("load", "cpu", "other_cpu_s"), "{:.1f}"),
        ("machine busy %", ("load", "cpu", "machine_busy_pct"), "{:.0f}"),
    ]
    headers = [f"{r['backend']} w{r['workers']}" for r in results]
    body = [[label] + [get(r, *path, fmt=fmt) for r in results] for label, path, fmt in rows]
    body.append(
        ["errors"] + [str(sum(r.get("load", {}).get("errors", {}).values())) if "load" in r else "-" for r in results]
    )
    body.append(["checks"] + ["OK" if r.get("ok") else "FAIL" for r in results])
    width0 = max(len(row[0]) for row in body)
    widths = [max(len(h), *(len(row[i + 1]) for row in body)) for i, h in enumerate(headers)]
    log("\n" + " " * width0 + "  " + "  ".join(h.rjust(w) for h, w in zip(headers, widths)))
    for row in body:
        log(row[0].ljust(width0) + "  " + "  ".join(v.rjust(w) for v, w in zip(row[1:], widths)))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--backends", default="sqlite,postgresql", help="comma-separated: sqlite, postgresql")
    p.add_argument("--workers", type=int, default=1, help="service worker processes (`serve --workers`)")
    p.add_argument("--queries", type=int, default=3000, help="ready queries to label")
    p.add_argument("--clients", type=int, default=32, help="concurrent teacher clients (threads, one connection each)")
    p.add_argument("--batch-size", type=int, default=1000, help="queries per POST /batches (at most 1000)")
    p.add_argument("--segment-length", type=int, default=50)
    p.add_argument(
        "--video-mode",
        choices=("shared", "distinct"),
        default="shared",
        help="shared: every query has the same left and the same right file (stored once by hash); "
        "distinct: two files of its own per query",
    )
    p.add_argument("--video-bytes", type=int, default=4096, help="size of each fake video")
    p.add_argument("--upload-clients", type=int, default=8, help="parallel trainer connections for the uploads")
    p.add_argument(
        "--postgres-url",
        default=DEFAULT_POSTGRES_URL,
        help="a PostgreSQL server's URL; the benchmark makes and drops a database of its own there",
    )
    p.add_argument(
        "--pool-size",
        type=int,
        default=None,
        help="RLHF_DB_POOL_SIZE for the service (default: the service's own default)",
    )
    p.add_argument(
        "--writers",
        type=int,
        default=None,
        help="RLHF_DB_WRITERS for the service: threads for next and label (default: the service's own)",
    )
    p.add_argument(
        "--python",
        default=str(DEFAULT_PYTHON if DEFAULT_PYTHON.exists() else Path(sys.executable)),
        help="the interpreter that runs the service",
    )
    p.add_argument("--timeout-s", type=float, default=60.0, help="per-request timeout")
    p.add_argument("--max-load-s", type=float, default=300.0, help="stop the load phase after this long")
    p.add_argument("--max-failures", type=int, default=20, help="a client gives up after this many failures in a row")
    p.add_argument("--progress-s", type=float, default=5.0, help="seconds between progress lines")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep-tmp", action="store_true", help="keep the temp folder (SQLite file, media, service log)")
    args = p.parse_args(argv)
    args.backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    bad = [b for b in args.backends if b not in BACKENDS]
    if bad or not args.backends:
        p.error(f"--backends: unknown {bad}; choose from {', '.join(BACKENDS)}")
    if not 1 <= args.batch_size <= 1000:
        p.error("--batch-size must be 1..1000 (the API's limit)")
    for name in ("workers", "queries", "clients", "upload_clients", "segment_length"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.video_bytes < len(MP4_HEAD):
        p.error(f"--video-bytes must be at least {len(MP4_HEAD)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    log(
        f"bench_service: backends {', '.join(args.backends)}; {args.workers} worker(s); {args.queries} queries; "
        f"{args.clients} clients; {os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f}"
    )
    results = [run_backend(backend, args) for backend in args.backends]
    print_table(results)
    failed = [f"{r['backend']} w{r['workers']}" for r in results if not r.get("ok")]
    if failed:
        log(f"\nFAIL: {', '.join(failed)}")
        return 1
    log("\nall checks OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
