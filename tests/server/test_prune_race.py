"""`rlhf media prune` beside an upload of the same bytes for a new query: the new query's video
is never left deleted (repository.prune_videos)."""

from __future__ import annotations

import hashlib
import threading
import time
from datetime import timedelta

import pytest

from server import repository as repo
from server.auth import Principal
from server.media import MediaStore
from server.models import Video, utcnow
from tests.server.conftest import auth, fake_mp4


def labelled_and_fresh(api) -> tuple[dict, dict]:
    """A labelled query (its videos prunable) and a new pending query of the same run."""
    run = api.create_run()
    (old,) = api.ready_batch(run["id"], 1)["queries"]
    assert api.label(api.labeler, api.next(api.labeler).json()["id"], "left").status_code == 201
    (fresh,) = api.post_batch(run["id"], 1)["queries"]
    return old, fresh


def prune(database, store) -> int:
    with database.session(write=True) as session:
        removed, _ = repo.prune_videos(session, store, utcnow() + timedelta(seconds=5))
        session.commit()
    return removed


def test_a_prune_between_an_uploads_file_write_and_its_commit_does_not_lose_the_file(api, database, monkeypatch):
    old, fresh = labelled_and_fresh(api)
    store = api.client.app.state.media
    original, pruned = MediaStore.save, []

    def save_then_prune(self, data, content_type):  # the first write finds the file there, then a prune commits
        sha256 = original(self, data, content_type)
        if not pruned:
            pruned.append(prune(database, store))
        return sha256

    monkeypatch.setattr(MediaStore, "save", save_then_prune)
    reused = fake_mp4(f"{old['id']}-left")
    assert api.upload(fresh["id"], "left", reused).status_code == 200
    assert pruned == [2]  # both of the labelled query's files went
    monkeypatch.undo()
    assert api.upload(fresh["id"], "right", fake_mp4("new")).status_code == 200
    (ready,) = api.client.get(f"/api/v1/batches/{fresh['batch_id']}", headers=auth(api.trainer)).json()["queries"]
    served = api.client.get(ready["videos"]["left"])
    assert served.status_code == 200 and served.content == reused


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_a_prune_waits_for_an_upload_that_holds_the_videos_row(api, database):
    """PostgreSQL: the upload has upserted the row (and set the new query's reference) but not
    committed when the prune selects; the prune must see the reference once it gets the row."""
    old, fresh = labelled_and_fresh(api)
    store = api.client.app.state.media
    reused = fake_mp4(f"{old['id']}-left")
    sha256 = hashlib.sha256(reused).hexdigest()
    holding, prune_started, removed = threading.Event(), threading.Event(), []
    admin = Principal(1, "root", "admin")

    def upload() -> None:
        with database.session(write=True) as session:
            query = repo.get_query(session, admin, fresh["id"], lock=True)
            repo.attach_video(session, query, "left", sha256, "video/mp4", len(reused))
            holding.set()
            prune_started.wait(10)
            time.sleep(0.5)  # the prune is now waiting for the row
            session.commit()

    uploader = threading.Thread(target=upload)
    uploader.start()
    assert holding.wait(10)
    pruner = threading.Thread(target=lambda: removed.append(prune(database, store)))
    pruner.start()
    prune_started.set()
    uploader.join(20)
    pruner.join(20)
    assert removed == [1]  # only the labelled query's other file
    with database.session(write=False) as session:
        assert session.get(Video, sha256).pruned_at is None
    assert store.path_for(sha256, "video/mp4").exists()
