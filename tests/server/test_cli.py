"""`rlhf token create` and `rlhf serve`, run as real commands."""

from __future__ import annotations

import os
import subprocess
import sys

import httpx
import pytest

from server.auth import lookup
from tests.conftest import ROOT, ServiceProcess, free_port
from tests.server.conftest import fake_mp4


def rlhf(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "server", *args], capture_output=True, text=True, cwd=ROOT, timeout=60, env=env
    )


def test_token_create_prints_the_token_last(database_url, database):
    result = rlhf("token", "create", "--role", "labeler", "--name", "alice", "--database-url", database_url)
    assert result.returncode == 0, result.stderr
    token = result.stdout.strip().splitlines()[-1]
    assert token.startswith("rlhf_") and " " not in token
    with database.session(write=False) as session:
        principal = lookup(session, token)
    assert principal is not None and (principal.name, principal.role) == ("alice", "labeler")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--role", "boss", "--name", "x"], "role"),
        (["--role", "labeler", "--name", "../x"], "name"),
        (["--role", "labeler"], "--name"),
    ],
)
def test_token_create_rejects_bad_arguments(tmp_path, args, message):
    url = f"sqlite:///{tmp_path / 'db.sqlite3'}"
    result = rlhf("token", "create", *args, "--database-url", url)
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "db.sqlite3").exists()


def test_serve_rejects_an_unusable_database(tmp_path):
    result = rlhf("serve", "--port", str(free_port()), "--database-url", "mysql://nobody@127.0.0.1:1/none")
    assert result.returncode != 0 and "--database-url" in result.stderr


@pytest.mark.parametrize("command", [["token", "create", "--role", "labeler", "--name", "a"], ["media", "prune"]])
@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("notaurl", "Could not parse"),
        ("bogus://x", "unsupported database"),
        ("postgresql://nobody@127.0.0.1:1/x", "Connection refused"),
    ],
)
def test_a_bad_database_is_a_one_line_cli_error(command, url, reason):
    result = rlhf(*command, "--database-url", url, env={**os.environ, "COLUMNS": "300"})
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert f"cannot open {url!r}" in result.stderr and reason in result.stderr


def test_a_bad_setting_in_the_environment_names_it():
    result = rlhf(
        "token",
        "create",
        "--role",
        "labeler",
        "--name",
        "a",
        env={**os.environ, "RLHF_LEASE_S": "-1", "COLUMNS": "300"},
    )
    assert result.returncode == 2 and "RLHF_LEASE_S='-1'" in result.stderr and "greater than 0" in result.stderr


def test_serve_migrates_an_empty_sqlite_file(tmp_path):
    db_path = tmp_path / "fresh" / "rlhf.sqlite3"
    service = ServiceProcess(f"sqlite:///{db_path}", tmp_path / "media", free_port(), tmp_path / "log.txt")
    service.start()
    try:
        assert httpx.get(f"{service.url}/healthz").json() == {"status": "ok"}
        assert db_path.exists() and (tmp_path / "media").is_dir()
        journal = subprocess.run(
            [
                sys.executable,
                "-c",
                f"import sqlite3; print(sqlite3.connect('{db_path}').execute('PRAGMA journal_mode').fetchone()[0])",
            ],
            capture_output=True,
            text=True,
        )
        assert journal.stdout.strip() == "wal"
        unauthorized = httpx.get(f"{service.url}/api/v1/runs")
        assert unauthorized.status_code == 401
    finally:
        service.stop()


def test_token_create_reads_the_database_from_the_environment(tmp_path):
    import os

    db_path = tmp_path / "from-env.sqlite3"
    env = {**os.environ, "RLHF_DATABASE_URL": f"sqlite:///{db_path}"}
    result = rlhf("token", "create", "--role", "trainer", "--name", "t1", env=env)
    assert result.returncode == 0, result.stderr
    assert db_path.exists()


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_media_prune_deletes_only_videos_no_open_query_needs(database_url, api, settings):
    from tests.server.conftest import auth

    run = api.create_run()
    labelled, waiting = api.ready_batch(run["id"], 2)["queries"]
    query = api.next(api.labeler).json()
    assert query["id"] == labelled["id"] and api.label(api.labeler, query["id"], "left").status_code == 201
    files = sorted(p.name for p in settings.media_dir.rglob("*.mp4"))
    assert len(files) == 4
    export_before = api.client.get(f"/api/v1/runs/{run['id']}/export", headers=auth(api.admin)).text
    env = {"RLHF_DATABASE_URL": database_url, "RLHF_MEDIA_DIR": str(settings.media_dir)}
    dry = rlhf("media", "prune", "--older-than-days", "0", "--dry-run", env=env)
    assert dry.returncode == 0 and "would delete 2 video file(s)" in dry.stdout
    assert len(list(settings.media_dir.rglob("*.mp4"))) == 4
    done = rlhf("media", "prune", "--older-than-days", "0", env=env)
    assert done.returncode == 0 and "deleted 2 video file(s)" in done.stdout, done.stderr
    left = sorted(p.name for p in settings.media_dir.rglob("*.mp4"))
    assert left == sorted(
        f"{u.split('/')[-1].split('?')[0]}.mp4" for u in waiting["videos"].values()
    )  # the open query's
    assert api.client.get(f"/api/v1/runs/{run['id']}/export", headers=auth(api.admin)).text == export_before
    gone = api.client.get(labelled["videos"]["left"])
    assert gone.status_code == 410 and "pruned" in gone.json()["detail"]
    assert api.client.get(waiting["videos"]["left"]).status_code == 200
    again = rlhf("media", "prune", "--older-than-days", "0", env=env)
    assert "deleted 0 video file(s)" in again.stdout
    recent = rlhf("media", "prune", env=env)  # the default keeps a week
    assert "deleted 0" in recent.stdout
    # the same video uploaded again for a new query is stored and served again, not "pruned"
    (fresh,) = api.post_batch(run["id"], 1)["queries"]
    assert api.upload(fresh["id"], "left", fake_mp4(f"{labelled['id']}-left")).status_code == 200
    assert api.upload(fresh["id"], "right", fake_mp4("something new")).status_code == 200
    batch = api.client.get(f"/api/v1/batches/{fresh['batch_id']}", headers=auth(api.admin)).json()
    (ready,) = batch["queries"]
    assert ready["status"] == "ready"
    served = [api.client.get(url) for url in ready["videos"].values()]
    assert [r.status_code for r in served] == [200, 200]
    assert fake_mp4(f"{labelled['id']}-left") in [r.content for r in served]
    for _ in range(2):  # once the new query is final too, its videos are prunable again, the reused one included
        query = api.next(api.teacher).json()
        assert api.label(api.teacher, query["id"], "equal").status_code == 201
    last = rlhf("media", "prune", "--older-than-days", "0", env=env)
    assert "deleted 4 video file(s)" in last.stdout, last.stdout
    assert not list(settings.media_dir.rglob("*.mp4"))


@pytest.mark.parametrize(("trusted", "secure"), [(None, True), ("10.9.8.7", False)])
def test_serve_marks_the_cookie_secure_behind_a_trusted_tls_proxy(tmp_path, trusted, secure):
    """A TLS proxy on 127.0.0.1 (trusted by default) says https: the cookie gets `Secure`; a
    proxy the service was not told to trust cannot."""
    url = f"sqlite:///{tmp_path / 'db.sqlite3'}"
    extra = () if trusted is None else ("--forwarded-allow-ips", trusted)
    service = ServiceProcess(url, tmp_path / "media", free_port(), tmp_path / "service.log", extra_args=extra).start()
    try:
        token = rlhf("token", "create", "--role", "labeler", "--name", "alice", "--database-url", url)
        token = token.stdout.strip().splitlines()[-1]
        for proto in ("http", "https"):
            response = httpx.post(
                f"{service.url}/api/v1/session", json={"token": token}, headers={"X-Forwarded-Proto": proto}
            )
            assert response.status_code == 200, response.text
            flags = [f.strip().lower() for f in response.headers["set-cookie"].split(";")]
            assert ("secure" in flags) == (secure and proto == "https"), flags
    finally:
        service.stop()
