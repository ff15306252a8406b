"""Faults around the service as a real process: the database going away, a full or read-only
media disk. Each must give a clear error, change nothing, and the service must recover."""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select
from sqlalchemy.engine import make_url

from server.models import Label, Query, Video
from tests.conftest import ServiceProcess, free_port
from tests.server.conftest import auth, fake_mp4, make_token, segments

pytestmark = pytest.mark.slow


class TcpProxy:
    """A TCP proxy to PostgreSQL that can be cut (every connection dropped, new ones refused)."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.port = free_port()
        self._sockets: list[socket.socket] = []
        self._listener: socket.socket | None = None
        self._lock = threading.Lock()

    def start(self) -> TcpProxy:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()
        return self

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            with self._lock:
                self._sockets += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for s in (source, sink):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def cut(self) -> None:
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept(): the port closes now
            except OSError:
                pass
            self._listener.close()
            self._listener = None
        with self._lock:
            for s in self._sockets:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                    s.close()
                except OSError:
                    pass
            self._sockets.clear()


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_database_outage_is_503_changes_nothing_and_recovers(database_url, database, tmp_path):
    url = make_url(database_url)
    proxy = TcpProxy((url.host, url.port or 5432)).start()
    through_proxy = url.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
    service = ServiceProcess(through_proxy, tmp_path / "media", free_port(), tmp_path / "service.log").start()
    trainer, labeler = make_token(database, "trainer", "trainer"), make_token(database, "labeler", "alice")
    try:
        with httpx.Client(base_url=service.url, timeout=30) as http:
            run = http.post("/api/v1/runs", json={"env": "walker_walk", "method": "duo"}, headers=auth(trainer)).json()
            batch = http.post(
                f"/api/v1/runs/{run['id']}/batches",
                headers=auth(trainer),
                json={"queries": [{"segments": [segments(0), segments(10)]}]},
            ).json()
            query_id = batch["queries"][0]["id"]
            for side in ("left", "right"):
                http.put(
                    f"/api/v1/queries/{query_id}/videos/{side}",
                    content=fake_mp4(side),
                    headers={**auth(trainer), "Content-Type": "video/mp4"},
                )
            assert http.get("/api/v1/queries/next", headers=auth(labeler)).status_code == 200
            cookie = http.post("/api/v1/session", json={"token": labeler}).cookies["rlhf_session"]
            http.cookies.clear()
            as_browser = {"cookie": f"rlhf_session={cookie}"}

            proxy.cut()  # the database is gone
            time.sleep(0.5)
            down = http.get("/healthz")
            assert down.status_code == 503
            label = http.post(f"/api/v1/queries/{query_id}/labels", json={"choice": "left"}, headers=auth(labeler))
            assert label.status_code == 503 and "try again" in label.json()["detail"]
            assert label.headers.get("retry-after") == "1"
            assert http.get(f"/api/v1/runs/{run['id']}", headers=auth(trainer)).status_code == 503
            logout = http.delete("/api/v1/session", headers=as_browser)  # the browser still forgets its cookie
            assert logout.status_code == 503 and "logged out in this browser" in logout.json()["detail"]
            assert (
                'rlhf_session=""' in logout.headers["set-cookie"]
                and "max-age=0" in logout.headers["set-cookie"].lower()
            )
            http.cookies.clear()

            proxy.start()  # it comes back: the service recovers by itself
            deadline = time.monotonic() + 30
            while http.get("/healthz").status_code != 200:
                assert time.monotonic() < deadline, "the service did not recover"
                time.sleep(0.2)
            with database.session(write=False) as session:
                assert session.scalar(select(func.count()).select_from(Label)) == 0  # the 503 stored nothing
            retried = http.post(f"/api/v1/queries/{query_id}/labels", json={"choice": "left"}, headers=auth(labeler))
            assert retried.status_code == 201
            assert http.get("/api/v1/me", headers=as_browser).status_code == 200  # the copy: it was not ended
            assert http.delete("/api/v1/session", headers=as_browser).status_code == 204  # now it is
            http.cookies.clear()
            assert http.get("/api/v1/me", headers=as_browser).status_code == 401
        with database.session(write=False) as session:
            assert session.scalar(select(func.count()).select_from(Label)) == 1
    finally:
        service.stop()
        proxy.cut()


@pytest.fixture
def small_disk(tmp_path) -> Path:
    """A 256 KiB tmpfs as the media folder: a real full disk (needs root, as on CI)."""
    mount = tmp_path / "small-disk"
    mount.mkdir()
    if (
        os.geteuid() != 0
        or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True
        ).returncode
        != 0
    ):
        pytest.skip("mounting a tmpfs needs root")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_full_or_read_only_media_disk_is_a_clear_error_and_stores_no_half_query(database_url, database, small_disk):
    service = ServiceProcess(database_url, small_disk, free_port(), small_disk.parent / "service.log").start()
    trainer = make_token(database, "trainer", "trainer")
    try:
        with httpx.Client(base_url=service.url, timeout=30, headers=auth(trainer)) as http:
            run = http.post("/api/v1/runs", json={"env": "walker_walk", "method": "duo"}).json()
            batch = http.post(
                f"/api/v1/runs/{run['id']}/batches", json={"queries": [{"segments": [segments(0), segments(10)]}]}
            ).json()
            query_id = batch["queries"][0]["id"]
            video = {"Content-Type": "video/mp4"}
            assert (
                http.put(
                    f"/api/v1/queries/{query_id}/videos/left", content=fake_mp4("small"), headers=video
                ).status_code
                == 200
            )
            full = http.put(f"/api/v1/queries/{query_id}/videos/right", content=fake_mp4("big", 400_000), headers=video)
            assert full.status_code == 507 and "No space left on device" in full.json()["detail"]
            assert not list(small_disk.rglob(".upload-*"))  # no partial file left behind
            with database.session(write=False) as session:
                query = session.get(Query, query_id)
                assert query.status == "pending" and query.video_second is None
                assert session.scalar(select(func.count()).select_from(Video)) == 1
            subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
            read_only = http.put(f"/api/v1/queries/{query_id}/videos/right", content=fake_mp4("other"), headers=video)
            assert read_only.status_code == 507 and "Read-only file system" in read_only.json()["detail"]
            subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], check=True)
            fine = http.put(f"/api/v1/queries/{query_id}/videos/right", content=fake_mp4("other"), headers=video)
            assert fine.status_code == 200 and fine.json()["status"] == "ready"  # and it works again
    finally:
        service.stop()
