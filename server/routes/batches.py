"""A batch with its queries' statuses and labels; closing a batch."""

from __future__ import annotations

from fastapi import APIRouter

from .. import repository as repo
from .. import schemas, views
from ..deps import Id, MediaDep, ReadSession, SettingsDep, TrainerDep, WriteSession
from ..models import utcnow
from ..schemas import error_responses

router = APIRouter(prefix="/api/v1/batches", tags=["batches"])


def _batch_view(session, caller, batch_id: int, media, settings) -> schemas.BatchPublic:
    batch = repo.get_batch(session, caller, batch_id)
    labels = repo.labels_of_queries(session, [q.id for q in batch.queries])
    now = utcnow()
    queries = [views.query_public(q, caller, media, settings.media_url_ttl_s, now, labels[q.id]) for q in batch.queries]
    return views.batch_public(
        batch, repo.loaded_batch_counts(batch), queries, repo.withdrew(session, [batch.id])[batch.id]
    )


@router.get("/{batch_id}", response_model=schemas.BatchPublic, responses=error_responses(401, 403, 404, 422, 503))
def get_batch(batch_id: Id, caller: TrainerDep, session: ReadSession, media: MediaDep, settings: SettingsDep):
    return _batch_view(session, caller, batch_id, media, settings)


@router.post(
    "/{batch_id}/close", response_model=schemas.BatchPublic, responses=error_responses(401, 403, 404, 422, 503)
)
def close_batch(batch_id: Id, caller: TrainerDep, session: WriteSession, media: MediaDep, settings: SettingsDep):
    """Stop waiting: every query of the batch without a final label becomes `expired`."""
    batch = repo.get_batch(session, caller, batch_id)
    repo.close_batch(session, batch)
    session.commit()
    session.expire_all()
    return _batch_view(session, caller, batch_id, media, settings)
