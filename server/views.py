"""Turning rows into wire objects: who sees true rewards, display order, signed video URLs."""

from __future__ import annotations

from datetime import datetime

from . import schemas
from .auth import Principal
from .media import MediaStore
from .models import Batch, Evaluation, Label, Query, Segment
from .repository import LabelRow, Lease, effective_status

SEES_TRUE_REWARDS = ("admin", "teacher")


def segment_public(segment: Segment, caller: Principal) -> schemas.SegmentPublic:
    return schemas.SegmentPublic(
        start_step=segment.start_step,
        length=segment.length,
        episode=segment.episode,
        true_rewards=_truth(segment.true_rewards, caller),
    )


def label_public(label: Label | LabelRow, annotator_name: str | None = None) -> schemas.LabelPublic:
    return schemas.LabelPublic(
        id=label.id,
        query_id=label.query_id,
        batch_id=label.batch_id,
        run_id=label.run_id,
        annotator=annotator_name if annotator_name is not None else label.annotator.name,
        annotator_id=label.annotator_id,
        source=label.source,
        choice=label.choice,
        outcome=label.outcome,
        swapped=label.swapped,
        response_ms=label.response_ms,
        created_at=label.created_at,
        age_steps=label.age_steps,
        age_updates=label.age_updates,
        age_s=label.age_s,
        instructions_version=label.instructions_version,
    )


def _truth(value, caller: Principal):
    """Ground-truth-derived values are for teacher and admin callers only."""
    return value if caller.role in SEES_TRUE_REWARDS else None


def _url(media: MediaStore, sha256: str | None, ttl_s: int) -> str | None:
    return None if sha256 is None else media.signed_url(sha256, ttl_s)


def query_public(
    query: Query, caller: Principal, media: MediaStore, ttl_s: int, now: datetime, labels: list[Label] = ()
) -> schemas.QueryPublic:
    """A query as posted: segments[0] and videos.left are the first segment."""
    return schemas.QueryPublic(
        id=query.id,
        batch_id=query.batch_id,
        run_id=query.run_id,
        status=effective_status(query, now),
        segments=[segment_public(s, caller) for s in query.segments],
        videos=schemas.Videos(left=_url(media, query.video_first, ttl_s), right=_url(media, query.video_second, ttl_s)),
        video=query.video,
        selection=query.selection,
        reference_step_reward=_truth(query.reference_step_reward, caller),
        n_labels=query.n_labels,
        n_skips=query.n_skips,
        labels=[label_public(label) for label in labels],
    )


def assigned_public(lease: Lease, caller: Principal, media: MediaStore, ttl_s: int) -> schemas.AssignedQuery:
    """A leased query in the order this annotator is shown it (swapped or not)."""
    segments = [
        schemas.SegmentPublic(
            start_step=s.start_step, length=s.length, episode=s.episode, true_rewards=_truth(s.true_rewards, caller)
        )
        for s in lease.segments
    ]
    videos = [lease.video_first, lease.video_second]
    if lease.swapped:
        segments.reverse()
        videos.reverse()
    return schemas.AssignedQuery(
        id=lease.query_id,
        batch_id=lease.batch_id,
        run_id=lease.run_id,
        status=lease.status,
        segments=segments,
        videos=schemas.Videos(left=_url(media, videos[0], ttl_s), right=_url(media, videos[1], ttl_s)),
        video=lease.video,
        reference_step_reward=_truth(lease.reference_step_reward, caller),
        lease_expires_at=lease.expires_at,
        assignment_id=lease.assignment_id,
        instructions=lease.instructions,
        instructions_version=lease.instructions_version,
    )


def batch_public(
    batch: Batch,
    counts: tuple[int, int, int, int],
    queries: list[schemas.QueryPublic] | None = None,
    withdrew: list[int] = (),
) -> schemas.BatchPublic:
    return schemas.BatchPublic(
        id=batch.id,
        run_id=batch.run_id,
        index=batch.index,
        status=batch.status,
        created_at=batch.created_at,
        closed_at=batch.closed_at,
        n_queries=counts[0],
        n_labeled=counts[1],
        n_skipped_out=counts[2],
        n_withdrawn=counts[3],
        step=batch.step,
        updates=batch.updates,
        withdrew=list(withdrew),
        queries=queries or [],
    )


def evaluation_public(evaluation: Evaluation, media: MediaStore, ttl_s: int) -> schemas.EvaluationPublic:
    return schemas.EvaluationPublic(
        id=evaluation.id,
        run_id=evaluation.run_id,
        step=evaluation.step,
        queries=evaluation.queries,
        labels=evaluation.labels,
        video=media.signed_url(evaluation.video, ttl_s),
        created_at=evaluation.created_at,
    )
