"""The Docker deployment, built and run for real (`make test-deploy`; skipped by `make test`).

`scripts/deploy-env.sh up` has made sure there is an engine, a Compose v2 and a base image. This
builds the project's image from the Dockerfile (on a machine without a registry: from the
Debian bookworm base, with every wheel served from the host over loopback), and the database
image where postgres:16 cannot be pulled, then runs docker-compose.yml with
deploy/compose.test.yml (every service on the host network, on ports of its own) and drives it:

- `api` answers /healthz, and the migrations ran inside it (the database is at Alembic's head);
- `rlhf token create` through `docker compose run` makes the tokens;
- `trainer` (a `tiny` DUO run) posts batches whose videos it rendered in its container on
  Mesa's EGL, `teacher` labels them, and the run finishes with every query labelled once;
- `docker compose down` and `up` again keep the data: the export is byte for byte the same and
  the videos still play.

At the end the stack is taken down with its volumes, whatever happened. Figures (build and
run times, the image size) are printed and written to test-artifacts/deploy.json.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.pgcluster import free_port

ROOT = Path(__file__).resolve().parent.parent.parent
STATE = Path(os.environ.get("RLHF_DEPLOY_STATE", "/var/tmp/rlhf-deploy"))
PROJECT = "rlhf-deploy-test"
IMAGE = "rlhf-duo:test"
DB_IMAGE = "rlhf-postgres:test"
COMPOSE = [
    "docker",
    "compose",
    "-p",
    PROJECT,
    "-f",
    str(ROOT / "docker-compose.yml"),
    "-f",
    str(ROOT / "deploy" / "compose.test.yml"),
]
RUN_TIMEOUT_S = 900

pytestmark = pytest.mark.skipif(
    os.environ.get("RLHF_TEST_DEPLOY") != "1", reason="builds and runs the Docker stack: `make test-deploy`"
)


def sh(*args: str, env: dict | None = None, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(
            f"{' '.join(args)} exited {result.returncode}:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
        )
    return result


def base_image() -> str:
    """What scripts/deploy-env.sh found: python:3.11-slim where it can be pulled, else its Debian base."""
    bases = STATE / "bases"
    assert bases.exists(), "run `scripts/deploy-env.sh up` first (make test-deploy does)"
    return bases.read_text().strip().removeprefix("base=")


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # a line per wheel fetched is noise
        pass


class WheelServer:
    """The wheels the image needs, downloaded on the host (its pip reaches PyPI and this disk's torch
    file) and served on 127.0.0.1 while `docker build --network host` runs."""

    def __init__(self, directory: Path):
        directory.mkdir(parents=True, exist_ok=True)
        sh(
            sys.executable,
            "-m",
            "pip",
            "download",
            "-q",
            "-d",
            str(directory),
            "torch==2.13.0",
            ".[trainer]",
            "setuptools>=68",
            "wheel",
            timeout=900,
        )
        handler = functools.partial(QuietHandler, directory=str(directory))
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def images() -> dict:
    base = base_image()
    figures: dict = {"base_image": base}
    started = time.monotonic()
    build = ["docker", "build", "--network", "host", "-q", "-t", IMAGE]
    if base == "python:3.11-slim":  # a registry: the Dockerfile as a user with one builds it
        sh(*build, ".", timeout=1800)
        figures["db_image"] = "postgres:16"
    else:
        with WheelServer(STATE / "wheels") as wheels:
            sh(*build, "--build-arg", f"BASE_IMAGE={base}", "--build-arg", f"WHEELS={wheels.url}", ".", timeout=1800)
        sh(
            "docker",
            "build",
            "--network",
            "host",
            "-q",
            "-t",
            DB_IMAGE,
            "-f",
            "deploy/postgres.Dockerfile",
            "deploy",
            timeout=900,
        )
        figures["db_image"] = DB_IMAGE
    figures["build_s"] = round(time.monotonic() - started, 1)
    size = int(sh("docker", "image", "inspect", "-f", "{{.Size}}", IMAGE).stdout.strip())
    figures["image_mb"] = round(size / 1e6)
    return figures


@pytest.fixture(scope="module")
def stack(images):
    env = {
        **os.environ,
        "RLHF_IMAGE": IMAGE,
        "RLHF_DB_IMAGE": images["db_image"],
        "RLHF_DEPLOY_API_PORT": str(free_port()),
        "RLHF_DEPLOY_DB_PORT": str(free_port()),
        "POSTGRES_PASSWORD": "deploy-test-pw",
    }
    env.pop("RLHF_TOKEN", None)
    down = [*COMPOSE, "--profile", "teacher", "down", "-v", "--remove-orphans", "-t", "5"]
    sh(*down, env=env, check=False)  # anything a killed earlier run left
    try:
        yield env
    finally:
        logs = sh(*COMPOSE, "--profile", "teacher", "logs", "--no-color", "--tail", "60", env=env, check=False)
        artifacts = ROOT / "test-artifacts"
        artifacts.mkdir(exist_ok=True)
        (artifacts / "deploy-logs.txt").write_text(logs.stdout + logs.stderr)
        sh(*down, env=env, check=False)
        left = sh("docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={PROJECT}").stdout.split()
        assert not left, f"containers left after down: {left}"


def compose(env: dict, *args: str, timeout: float = 600) -> str:
    return sh(*COMPOSE, *args, env=env, timeout=timeout).stdout


def wait_healthy(base: str, timeout_s: float = 240) -> float:
    started = time.monotonic()
    while time.monotonic() - started < timeout_s:
        try:
            if httpx.get(f"{base}/healthz", timeout=2).status_code == 200:
                return time.monotonic() - started
        except httpx.HTTPError:
            pass
        time.sleep(1)
    raise AssertionError(f"{base}/healthz did not answer 200 within {timeout_s} s")


def make_token(env: dict, role: str, name: str, how: str) -> str:
    """`docker compose run --rm` (a container of its own) or `exec` (in the running `api`): both as docs/deploy.md says."""
    where = ["run", "--rm", "-T", "api"] if how == "run" else ["exec", "-T", "api"]
    out = compose(env, *where, "rlhf", "token", "create", "--role", role, "--name", name)
    token = out.strip().splitlines()[-1]
    assert token and " " not in token, f"no token on the last line of {out!r}"
    return token


def alembic_head() -> str:
    from alembic.script import ScriptDirectory

    from server.migrate import alembic_config

    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def container_state(env: dict, service: str) -> dict:
    ids = compose(env, "ps", "-aq", service).split()
    assert len(ids) == 1, f"{service}: containers {ids}"
    return json.loads(sh("docker", "inspect", "-f", "{{json .State}}", ids[0]).stdout)


def export(client: httpx.Client, run_id: int) -> str:
    response = client.get(f"/api/v1/runs/{run_id}/export")
    assert response.status_code == 200, response.text
    return response.text


def test_the_stack_builds_runs_and_keeps_its_data(images, stack):
    env = stack
    base = f"http://127.0.0.1:{env['RLHF_DEPLOY_API_PORT']}"
    figures = dict(images)
    started = time.monotonic()

    compose(env, "up", "-d", "db", "api")
    figures["first_up_s"] = round(wait_healthy(base), 1)
    version = compose(
        env, "exec", "-T", "db", "psql", "-U", "rlhf", "-d", "rlhf", "-tAc", "select version_num from alembic_version"
    ).strip()
    assert version == alembic_head(), f"the database is at {version!r}, not at the migrations' head"

    # One token through `run` (the first-start path); the other two through `exec`, since on a
    # storage driver that copies (vfs) every new container costs a copy of the image.
    admin = make_token(env, "admin", "admin", how="run")
    tokens = {
        "RLHF_TRAINER_TOKEN": make_token(env, "trainer", "trainer", how="exec"),
        "RLHF_TEACHER_TOKEN": make_token(env, "teacher", "oracle", how="exec"),
    }
    env.update(tokens)
    client = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {admin}"}, timeout=30)

    run_started = time.monotonic()
    compose(env, "up", "-d", "trainer")
    compose(env, "--profile", "teacher", "up", "-d", "teacher")
    while True:
        state = container_state(env, "trainer")
        if state["Status"] == "exited":
            break
        assert time.monotonic() - run_started < RUN_TIMEOUT_S, f"the trainer still runs after {RUN_TIMEOUT_S} s"
        time.sleep(3)
    figures["run_s"] = round(time.monotonic() - run_started, 1)
    assert state["ExitCode"] == 0, f"the trainer exited {state['ExitCode']} (logs: test-artifacts/deploy-logs.txt)"
    assert container_state(env, "teacher")["Status"] == "running"

    runs = client.get("/api/v1/runs").json()
    assert len(runs) == 1, runs
    run = runs[0]
    assert run["status"] == "finished" and run["env"] == "walker_walk"
    assert run["n_batches"] >= 2 and run["n_queries"] > 0
    assert run["n_labeled"] == run["n_queries"], f"{run['n_labeled']} of {run['n_queries']} labelled"

    before = export(client, run["id"])
    queries = [json.loads(line) for line in before.splitlines() if json.loads(line)["type"] == "query"]
    assert len(queries) == run["n_queries"]
    for query in queries:
        assert query["status"] == "labeled", query["status"]
        assert len(query["labels"]) == 1, f"query {query['id']} has {len(query['labels'])} labels"
        assert query["labels"][0]["source"] == "scripted"
        assert query["videos"]["first"] or query["video"], f"query {query['id']} has no video"

    # The videos were rendered in the trainer's container (Mesa's EGL; the image has no display) and
    # are served by `api` from its volume: a batch's pair and a policy video, each a real MP4.
    batch = client.get(f"/api/v1/batches/{queries[0]['batch_id']}").json()
    urls = [batch["queries"][0]["videos"]["left"], batch["queries"][0]["videos"]["right"]]
    evaluations = client.get(f"/api/v1/runs/{run['id']}/evaluations").json()
    assert evaluations, "no policy video"
    urls.append(evaluations[0]["video"])
    videos = {url: client.get(url) for url in urls}
    for url, response in videos.items():
        assert response.status_code == 200 and response.content[4:8] == b"ftyp", f"{url}: not an MP4"
        assert len(response.content) > 2000
    trainer_log = compose(env, "logs", "--no-color", "trainer")
    assert "Traceback" not in trainer_log

    # Down and up again: the volumes keep the database and the videos.
    compose(env, "--profile", "teacher", "down", "-t", "5")
    assert not compose(env, "ps", "-aq").split()
    compose(env, "up", "-d", "db", "api")
    wait_healthy(base)
    after = export(client, run["id"])
    assert after == before, "the export changed across down/up"
    for url, response in videos.items():
        again = client.get(url)
        assert again.status_code == 200 and again.content == response.content
    figures["stack_s"] = round(time.monotonic() - started, 1)
    figures["queries"] = run["n_queries"]

    print("\n[test-deploy] " + json.dumps(figures))
    artifacts = ROOT / "test-artifacts"
    artifacts.mkdir(exist_ok=True)
    (artifacts / "deploy.json").write_text(json.dumps(figures, indent=2) + "\n")
