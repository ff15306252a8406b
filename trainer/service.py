"""The trainer's side of the labeling service: an HTTP client, a render worker, a label source.

`ServiceClient` speaks the REST contract (docs/api.md) with httpx and retries with back-off while
the service is unreachable or answers 502/503/504; every call it retries is safe to repeat
(the batch POST carries an Idempotency-Key, video PUTs store by content hash, the label feed
is read by cursor). A 4xx is a `ServiceError` naming the call and the service's detail.

`RenderWorker` is a separate process (spawned, so it shares no torch or GL state with the
trainer): it re-renders each chosen pair from its simulator states, encodes both videos and
uploads them, so that rendering never runs inside the env-step loop. It keeps one renderer
alive (the GL context costs most of a second) and uses one llvmpipe thread. It ends when the
trainer does, however the trainer ends (a thread waits on the parent's sentinel, a pipe that
closes when the trainer dies, SIGKILL or the OOM killer included).

`ServiceLabelSource` is the loop's label source when a service is used. `submit` posts the
session's batch (segments, true rewards, selection records, video metadata, the reference
step reward the scripted teachers scale by) and hands the pair to the worker; `collect` reads
the label feed from its cursor and turns canonical outcomes into training targets: `first`
0.0, `second` 1.0, `equal` 0.5; `skip` is not trained on. A query is answered when the service
holds it final: once it has `labels_per_query` answers that are not skips (the run's setting),
or `max_skips` skips. Its target is the mean of those answers (two annotators of three saying
`first`: 1/3), so several annotators' noise averages out instead of the first one deciding; a
query skipped for good with no answer is NaN (final, never trained on). A query that expires
in the service because its batch was closed is answered with what it got by then.

Two waiting modes: `wait` (PEBBLE's behaviour) blocks in the session until the batch is
answered or `timeout_s` passes, then trains on; otherwise the loop keeps training and folds
labels in at every episode's end. The source's state (run id, cursor, query ids, skips) goes
into the trainer's checkpoint, so a resumed trainer reads on from where its checkpoint was,
and no label is lost or used twice.

Pacing, for people (the loop applies it, `max_unanswered`): the source says how far training
has come (`progress`, at most once a second, never retried: it only dates answers), and each
batch says at which env step and SAC update its pairs were selected, so that the service can
record every answer's age. With `withdraw_superseded` each batch also withdraws the run's
earlier queries that nobody has been handed yet; the loop gives their budget back.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field

import httpx
import numpy as np

from .labels import PendingQuery, SessionContext

log = logging.getLogger("rlhf.trainer.service")
OUTCOME_TARGETS = {"first": 0.0, "second": 1.0, "equal": 0.5}
RETRY_STATUSES = {502, 503, 504}


class ServiceError(RuntimeError):
    pass


class ServiceClient:
    def __init__(
        self,
        url: str,
        token: str,
        *,
        timeout_s: float = 30.0,
        retry_for_s: float = 600.0,
        http: httpx.Client | None = None,
    ) -> None:
        self.url = url.rstrip("/")
        self.retry_for_s = retry_for_s
        self._http = http or httpx.Client(base_url=self.url, timeout=timeout_s)
        self._http.headers["Authorization"] = f"Bearer {token}"

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, *, retry_for_s: float | None = None, **kwargs) -> httpx.Response:
        """The call, retried while the service is unreachable for `retry_for_s` (default: the client's)."""
        retry_for_s = self.retry_for_s if retry_for_s is None else retry_for_s
        deadline, delay = time.monotonic() + retry_for_s, 0.25
        while True:
            problem: str
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                problem = f"{type(exc).__name__}: {exc}"
            else:
                if response.status_code not in RETRY_STATUSES:
                    if response.status_code >= 400:
                        try:
                            detail = response.json().get("detail")
                        except ValueError:
                            detail = response.text[:200]
                        raise ServiceError(f"{method} {path}: {response.status_code} {detail}")
                    return response
                problem = f"HTTP {response.status_code}"
            if time.monotonic() + delay > deadline:
                raise ServiceError(
                    f"{method} {path}: the service at {self.url} did not answer for {retry_for_s:.0f} s ({problem})"
                )
            log.warning("%s %s: %s; retrying in %.1f s", method, path, problem, delay)
            time.sleep(delay)
            delay = min(delay * 2, 10.0)

    def me(self) -> dict:
        return self.request("GET", "/api/v1/me").json()

    def create_run(
        self,
        env: str,
        method: str,
        name: str | None,
        config: dict,
        *,
        labels_per_query: int = 1,
        max_skips: int | None = None,
        task_reward: bool = True,
        instructions: str | None = None,
    ) -> dict:
        """A new service run; `max_skips` None takes the service's default. `instructions` (Markdown
        without HTML): what the people labelling it are shown above each pair."""
        body = {
            "env": env,
            "method": method,
            "config": config,
            "labels_per_query": labels_per_query,
            "task_reward": task_reward,
        }
        body |= {"name": name} if name else {}
        body |= {"max_skips": max_skips} if max_skips is not None else {}
        body |= {"instructions": instructions} if instructions is not None else {}
        return self.request("POST", "/api/v1/runs", json=body).json()

    def get_run(self, run_id: int) -> dict:
        return self.request("GET", f"/api/v1/runs/{run_id}").json()

    def post_batch(
        self,
        run_id: int,
        queries: list[dict],
        key: str,
        *,
        step: int | None = None,
        updates: int | None = None,
        withdraw_superseded: bool = False,
    ) -> dict:
        body: dict = {"queries": queries}
        body |= {"step": step, "updates": updates} if step is not None else {}
        body |= {"withdraw_superseded": True} if withdraw_superseded else {}
        return self.request(
            "POST", f"/api/v1/runs/{run_id}/batches", json=body, headers={"Idempotency-Key": key}
        ).json()

    def put_progress(self, run_id: int, step: int, updates: int) -> None:
        """One try, briefly: progress only dates answers, and the next one is a second away."""
        self.request(
            "PUT",
            f"/api/v1/runs/{run_id}/progress",
            json={"step": step, "updates": updates},
            retry_for_s=0,
            timeout=2.0,
        )

    def put_video(self, query_id: int, side: str, data: bytes) -> bool:
        """Upload one video; False when the query's videos were already fixed (a re-upload)."""
        try:
            self.request(
                "PUT", f"/api/v1/queries/{query_id}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"}
            )
        except ServiceError as exc:
            if ": 409 " in str(exc):
                return False
            raise
        return True

    def put_evaluation_video(self, run_id: int, step: int, queries: int, labels: int, data: bytes) -> None:
        """The policy's video at an evaluation (again at the same step replaces it)."""
        self.request(
            "PUT",
            f"/api/v1/runs/{run_id}/evaluations/{step}/video",
            content=data,
            params={"queries": queries, "labels": labels},
            headers={"Content-Type": "video/mp4"},
        )

    def batches(self, run_id: int) -> list[dict]:
        return self.request("GET", f"/api/v1/runs/{run_id}/batches").json()

    def batch(self, batch_id: int) -> dict:
        return self.request("GET", f"/api/v1/batches/{batch_id}").json()

    def labels(self, run_id: int, after: int) -> tuple[list[dict], int]:
        feed = self.request("GET", f"/api/v1/runs/{run_id}/labels", params={"after": after}).json()
        return feed["labels"], feed["next_after"]

    def post_metrics(self, run_id: int, step: int, values: dict[str, float]) -> None:
        values = {k: float(v) for k, v in values.items() if v is not None and math.isfinite(float(v))}
        if values:
            self.request("POST", f"/api/v1/runs/{run_id}/metrics", json={"step": step, "values": values})


# the render worker


@dataclass(frozen=True)
class RenderJob:
    query_id: int
    first_states: np.ndarray  # [H, sim_state_dim]
    second_states: np.ndarray


@dataclass(frozen=True)
class PolicyJob:
    """One deterministic evaluation episode of the policy, to render and upload as the run's
    evaluation video at `step`."""

    run_id: int
    step: int
    queries: int
    labels: int
    states: np.ndarray  # [T + 1, sim_state_dim]: before each step and after the last


@dataclass(frozen=True)
class PolicyDone:
    step: int
    ok: bool
    error: str = ""


@dataclass(frozen=True)
class RenderDone:
    query_id: int
    ok: bool
    error: str = ""
    render_s: float = 0.0
    encode_s: float = 0.0
    upload_s: float = 0.0


def _end_with_parent() -> None:
    """End this process when its parent ends, however it ends: the parent's sentinel is a pipe
    that closes with it."""
    parent = mp.parent_process()

    def watch() -> None:
        parent.join()
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _render_worker(env_name: str, width: int, height: int, url: str, token: str, jobs, results, cancelled) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches it too: the trainer ends it
    _end_with_parent()
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one llvmpipe thread: training holds the other core
    from .render import SegmentRenderer, VideoSpec, encode_mp4

    client = ServiceClient(url, token)
    withdrawn: set[int] = set()
    with SegmentRenderer(env_name, VideoSpec(width, height)) as renderer:
        while (job := jobs.get()) is not None:
            while True:
                try:
                    withdrawn.update(cancelled.get_nowait())
                except queue.Empty:
                    break
            if isinstance(job, PolicyJob):
                results.put(_render_policy(job, renderer, client, encode_mp4))
                continue
            if job.query_id in withdrawn:
                continue
            try:
                started = time.perf_counter()
                frames = [renderer.frames(job.first_states), renderer.frames(job.second_states)]
                rendered = time.perf_counter()
                videos = [encode_mp4(f, renderer.fps) for f in frames]
                encoded = time.perf_counter()
                for side, data in zip(("left", "right"), videos):
                    client.put_video(job.query_id, side, data)
                results.put(
                    RenderDone(
                        job.query_id,
                        True,
                        render_s=rendered - started,
                        encode_s=encoded - rendered,
                        upload_s=time.perf_counter() - encoded,
                    )
                )
            except Exception as exc:  # reported to the trainer, which logs it; the worker goes on
                results.put(RenderDone(job.query_id, False, error=f"{type(exc).__name__}: {exc}"))
    client.close()


def _render_policy(job: PolicyJob, renderer, client: ServiceClient, encode_mp4) -> PolicyDone:
    """The episode in real time at the renderer's frame rate (at most 30 fps): every k-th state."""
    try:
        stride = max(1, math.ceil(renderer.step_rate / renderer.fps))
        frames = renderer.frames(job.states[::stride])
        client.put_evaluation_video(
            job.run_id,
            job.step,
            job.queries,
            job.labels,
            encode_mp4(frames, max(1, round(renderer.step_rate / stride))),
        )
        return PolicyDone(job.step, True)
    except Exception as exc:  # reported to the trainer, which logs it; the worker goes on
        return PolicyDone(job.step, False, f"{type(exc).__name__}: {exc}")


class RenderWorker:
    def __init__(self, env_name: str, url: str, token: str, width: int = 224, height: int = 224) -> None:
        context = mp.get_context("spawn")
        self._jobs = context.Queue()
        self._results = context.Queue()
        self._cancelled = context.Queue()
        self._process = context.Process(
            target=_render_worker,
            args=(env_name, width, height, url, token, self._jobs, self._results, self._cancelled),
            name="rlhf-render",
            daemon=True,
        )
        self._process.start()
        self.outstanding: set[int] = set()
        self.policy_outstanding: set[int] = set()  # steps of evaluation videos not uploaded yet
        self.done: list[RenderDone] = []

    def submit(self, job: RenderJob) -> None:
        self.outstanding.add(job.query_id)
        self._jobs.put(job)

    def submit_policy(self, job: PolicyJob) -> None:
        """An evaluation episode to render and upload, after the pairs submitted before it."""
        self.policy_outstanding.add(job.step)
        self._jobs.put(job)

    def cancel(self, query_ids: list[int]) -> None:
        """Pairs not to render after all (withdrawn): skipped if the worker has not begun them."""
        self.outstanding.difference_update(query_ids)
        self._cancelled.put(list(query_ids))

    def poll(self, timeout_s: float = 0.0) -> list[RenderDone]:
        finished = []
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                remaining = max(0.0, deadline - time.monotonic())
                result = self._results.get(timeout=remaining) if remaining > 0 else self._results.get_nowait()
            except queue.Empty:
                break
            if isinstance(result, PolicyDone):
                self.policy_outstanding.discard(result.step)
                if not result.ok:
                    log.error("the policy video at step %d was not uploaded: %s", result.step, result.error)
                continue
            self.outstanding.discard(result.query_id)
            if not result.ok:
                log.error("rendering query %d failed: %s", result.query_id, result.error)
            finished.append(result)
        self.done += finished
        if not self._process.is_alive() and self.outstanding:
            raise ServiceError(
                f"the render worker exited (code {self._process.exitcode}) with "
                f"{len(self.outstanding)} pair(s) not uploaded"
            )
        return finished

    def wait(self, timeout_s: float, *, policy: bool = False) -> bool:
        """Block until every submitted pair (with `policy`, and evaluation video) is uploaded
        (True) or `timeout_s` passes."""
        deadline = time.monotonic() + timeout_s
        # (a worker that died with pairs outstanding is an error poll() raises; with only videos
        # of the policy outstanding it is not worth waiting for)
        left = lambda: self.outstanding or (policy and self.policy_outstanding and self._process.is_alive())  # noqa: E731
        while left() and time.monotonic() < deadline:
            self.poll(timeout_s=min(0.5, max(0.0, deadline - time.monotonic())))
        return not left()

    def close(self, wait: bool = True) -> None:
        """Let the worker finish what it was given (`wait`, up to 30 s), or end it now."""
        if wait and self._process.is_alive():
            self._jobs.put(None)
            self._process.join(timeout=30)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=5)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5)
        for channel in (self._jobs, self._results, self._cancelled):
            channel.cancel_join_thread()  # jobs the worker never read must not hold this process at exit
            channel.close()


# the label source


@dataclass
class SourceState:
    run_id: int
    after: int = 0  # the label feed's cursor
    batches_posted: int = 0
    keys: dict[int, int] = field(default_factory=dict)  # service query id -> trainer key, while unanswered
    skips: dict[int, int] = field(default_factory=dict)
    answered: list[tuple[int, float]] = field(default_factory=list)  # read but not yet collected
    targets: dict[int, list[float]] = field(default_factory=dict)  # answers so far of unfinished queries
    query_batch: dict[int, int] = field(default_factory=dict)  # service query id -> its batch, while unanswered


class ServiceLabelSource:
    def __init__(
        self,
        client: ServiceClient,
        run_id: int,
        *,
        max_skips: int,
        labels_per_query: int = 1,
        renderer: RenderWorker | None = None,
        wait: bool = True,
        timeout_s: float = 3600.0,
        poll_s: float = 1.0,
        send_true_rewards: bool = True,
        video: dict | None = None,
        status_every_s: float = 15.0,
        max_unanswered: int | None = None,
        withdraw_superseded: bool = False,
        progress_every_s: float = 1.0,
    ) -> None:
        self.client = client
        self.state = SourceState(run_id)
        self.max_skips = max_skips
        self.labels_per_query = labels_per_query
        self.renderer = renderer
        self.wait = wait
        self.timeout_s = timeout_s
        self.poll_s = poll_s
        self.send_true_rewards = send_true_rewards
        self.video = video  # width, height, fps of the rendered videos
        self.status_every_s = status_every_s  # how often to look for batches closed in the service
        self._status_checked = -math.inf
        self.progress_from = 10  # batches of this many pairs or more show a rendering progress bar
        self.pending_queries: dict[int, PendingQuery] = {}  # by service id, for re-rendering on resume
        self.max_unanswered = max_unanswered  # the loop's cap (None: none)
        self.withdraw_superseded = withdraw_superseded
        self.progress_every_s = progress_every_s
        self._next_progress = -math.inf
        self._withdrawn: list[int] = []  # trainer keys the service withdrew, until the loop takes them

    @property
    def asynchronous(self) -> bool:
        return not self.wait

    @property
    def run_id(self) -> int:
        return self.state.run_id

    def submit(self, queries: list[PendingQuery], context: SessionContext) -> list[int]:
        if not queries:
            return []
        body = [self._query_body(q, context) for q in queries]
        key = f"session-{self.state.batches_posted}"
        batch = self.client.post_batch(
            self.run_id,
            body,
            key=key,
            step=context.step,
            updates=context.updates,
            withdraw_superseded=self.withdraw_superseded,
        )
        stored = [[s["start_step"] for s in q["segments"]] for q in batch["queries"]]
        if stored != [[s["start_step"] for s in q["segments"]] for q in body]:
            # a repeated session (after a resume) must be the same session, or labels would be misplaced
            raise ServiceError(f"run {self.run_id} already has a different batch under Idempotency-Key {key!r}")
        self.state.batches_posted += 1
        ids = [q["id"] for q in batch["queries"]]
        for query_id, query in zip(ids, queries):
            self.state.keys[query_id] = query.key
            self.state.query_batch[query_id] = batch["id"]
            self.pending_queries[query_id] = query
            self._render(query_id, query)
        self._forget_withdrawn(batch.get("withdrew", []))
        return ids

    def _forget_withdrawn(self, query_ids: list[int]) -> None:
        """Earlier queries this batch withdrew (nobody had been handed them: they have no answer)."""
        gone = [q for q in query_ids if q in self.state.keys]
        for query_id in gone:
            self._withdrawn.append(self.state.keys.pop(query_id))
            for table in (self.state.skips, self.state.targets, self.state.query_batch, self.pending_queries):
                table.pop(query_id, None)
        if gone and self.renderer is not None:
            self.renderer.cancel(gone)

    def withdrawn(self) -> list[int]:
        """Trainer keys of the queries withdrawn since the last call."""
        taken, self._withdrawn = self._withdrawn, []
        return taken

    def progress(self, step: int, updates: int) -> None:
        """Where training is, for the age of each answer; sent at most every `progress_every_s`,
        and after a failure not again for 30 s (called every step: it must never hold training up)."""
        now = time.monotonic()
        if now < self._next_progress:
            return
        self._next_progress = now + self.progress_every_s
        try:
            self.client.put_progress(self.run_id, step, updates)
        except ServiceError as exc:
            self._next_progress = now + 30.0
            log.warning("progress at step %d not sent: %s", step, exc)

    def _query_body(self, query: PendingQuery, context: SessionContext) -> dict:
        segments = []
        for start, rewards in (
            (query.first_start, query.first_true_rewards),
            (query.second_start, query.second_true_rewards),
        ):
            segment = {"start_step": int(start), "length": int(len(rewards))}
            if self.send_true_rewards:
                segment["true_rewards"] = [float(r) for r in rewards]
            segments.append(segment)
        body = {"segments": segments, "selection": _jsonable(query.selection)}
        if self.send_true_rewards:  # the scripted teachers' threshold scale, from the true reward
            body["reference_step_reward"] = float(context.mean_step_reward)
        if self.video is not None:
            body["video"] = {**self.video, "frames": int(len(query.first_true_rewards))}
        return body

    def evaluation_video(self, step: int, queries: int, labels: int, states: np.ndarray) -> None:
        """Have the render worker draw an evaluation episode and upload it as the run's policy video."""
        if self.renderer is not None:
            self.renderer.submit_policy(PolicyJob(self.run_id, step, queries, labels, states))

    def _render(self, query_id: int, query: PendingQuery) -> None:
        if self.renderer is not None and query.first_sim_states is not None:
            self.renderer.submit(RenderJob(query_id, query.first_sim_states, query.second_sim_states))

    def collect(self, wait: bool = False) -> list[tuple[int, float]]:
        """Answers read so far; with `wait` (and the source in waiting mode), first block until
        every submitted query is answered or the timeout passes."""
        self._read_feed()
        self._settle_closed_batches()
        if wait and self.wait:
            deadline = time.monotonic() + self.timeout_s
            bar = None
            if self.renderer is not None and len(self.renderer.outstanding) >= self.progress_from:
                from tqdm import tqdm

                bar = tqdm(total=len(self.renderer.outstanding), desc="rendering pairs", unit="pair", leave=False)
            while self.state.keys and time.monotonic() < deadline:
                if self.renderer is not None:
                    done = self.renderer.poll(timeout_s=self.poll_s)
                    if bar is not None:
                        bar.update(len(done))
                else:
                    time.sleep(self.poll_s)
                self._read_feed()
                self._settle_closed_batches()
            if bar is not None:
                bar.close()
            if self.state.keys:
                log.warning(
                    "%d queries still unanswered after %.0f s; training on, they are folded in later",
                    len(self.state.keys),
                    self.timeout_s,
                )
        elif self.renderer is not None:
            self.renderer.poll()
        answered, self.state.answered = self.state.answered, []
        return answered

    def _read_feed(self) -> None:
        while True:
            labels, next_after = self.client.labels(self.run_id, self.state.after)
            for label in labels:
                query_id = label["query_id"]
                if query_id not in self.state.keys:
                    continue  # answered already, or not this trainer's query
                targets = self.state.targets.setdefault(query_id, [])
                if label["outcome"] == "skip":
                    self.state.skips[query_id] = self.state.skips.get(query_id, 0) + 1
                else:
                    targets.append(OUTCOME_TARGETS[label["outcome"]])
                if len(targets) < self.labels_per_query and self.state.skips.get(query_id, 0) < self.max_skips:
                    continue  # the service still takes labels for it
                self._answer(query_id)
            self.state.after = next_after
            if not labels:
                return

    def _answer(self, query_id: int) -> None:
        """The query is final: its target is the mean of its answers (NaN with none)."""
        targets = self.state.targets.pop(query_id, [])
        self.state.answered.append((self.state.keys.pop(query_id), float(np.mean(targets)) if targets else math.nan))
        self.state.skips.pop(query_id, None)
        self.state.query_batch.pop(query_id, None)
        self.pending_queries.pop(query_id, None)

    def _settle_closed_batches(self) -> None:
        """A batch closed in the service (`POST /batches/{id}/close`, say from the dashboard)
        expires its unfinished queries: they take no more labels, so they are answered with what
        they got instead of being waited for. Looked at every `status_every_s` while some query
        is unanswered: the run's batch list, then the queries of its closed batches."""
        if not self.state.keys or time.monotonic() - self._status_checked < self.status_every_s:
            return
        self._status_checked = time.monotonic()
        waiting_in = {self.state.query_batch.get(q) for q in self.state.keys} - {None}
        closed = [
            b["id"] for b in self.client.batches(self.run_id) if b["id"] in waiting_in and b["status"] == "closed"
        ]
        expired = [q["id"] for b in closed for q in self.client.batch(b)["queries"] if q["status"] == "expired"]
        if not expired:
            return
        self._read_feed()  # every label given before the close is in the feed by now
        for query_id in expired:
            if query_id in self.state.keys:
                self._answer(query_id)

    def finish(self, status: str = "finished") -> None:
        """Mark the service run finished (it stays `running` if the trainer stops early, to resume),
        once the last evaluation's video is uploaded: a finished run takes no more."""
        if self.renderer is not None and not self.renderer.wait(120, policy=True):
            log.warning("the render worker had not uploaded everything after 120 s; marking the run %s anyway", status)
        try:
            self.client.request("PATCH", f"/api/v1/runs/{self.run_id}", json={"status": status})
        except ServiceError as exc:
            log.warning("run %d not marked %s: %s", self.run_id, status, exc)

    def report(self, step: int, values: dict[str, float]) -> None:
        try:
            self.client.post_metrics(self.run_id, step, values)
        except ServiceError as exc:  # curves are for people to look at; training goes on
            log.warning("metrics at step %d not stored: %s", step, exc)

    def state_dict(self) -> dict:
        s = self.state
        return {
            "run_id": s.run_id,
            "after": s.after,
            "batches_posted": s.batches_posted,
            "keys": dict(s.keys),
            "skips": dict(s.skips),
            "answered": list(s.answered),
            "pending_queries": dict(self.pending_queries),
            "targets": {k: list(v) for k, v in s.targets.items()},
            "query_batch": dict(s.query_batch),
        }

    def load_state_dict(self, state: dict) -> None:
        if state["run_id"] != self.run_id:
            raise ValueError(f"the checkpoint belongs to service run {state['run_id']}, not {self.run_id}")
        self.state = SourceState(
            state["run_id"],
            state["after"],
            state["batches_posted"],
            dict(state["keys"]),
            dict(state["skips"]),
            list(state["answered"]),
            {k: list(v) for k, v in state.get("targets", {}).items()},
            dict(state.get("query_batch", {})),
        )
        self.pending_queries = dict(state["pending_queries"])
        for query_id, query in self.pending_queries.items():  # uploads lost in the crash; a repeat is harmless
            self._render(query_id, query)

    def close(self, wait: bool = True) -> None:
        """`wait`: let the render worker finish its uploads (up to 30 s); else end it now."""
        if self.renderer is not None:
            self.renderer.close(wait)
        self.client.close()


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
