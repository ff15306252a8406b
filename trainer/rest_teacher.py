"""`rlhf teacher`: a B-Pref scripted teacher as its own process, labelling over REST.

It takes the path a person's labels take: `GET /api/v1/queries/next` (with the `teacher` role,
which also returns the segments' true rewards and the reference step reward), then
`POST /api/v1/queries/{id}/labels` with a choice in the order it was shown (left = segments[0]).
The answer comes from the same label function as the in-process teacher (trainer/teachers.py),
with the thresholds of that module computed from the query's reference step reward.

A 409 on the label (the lease ran out and someone else answered) is counted and passed over;
an unreachable service is retried with back-off by the client.

`pace` makes it answer as slowly as a person, so that tests and benchmarks can stand in for
people: the label is posted that many seconds after the pair was handed out, a fixed delay or a
draw from a log-normal distribution (the usual model of human response times: skewed, with a
long right tail). The delays come from a generator of their own, so a paced teacher gives the
same answers as an unpaced one with the same seed.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from . import teachers
from .service import ServiceClient, ServiceError
from .stopping import Stopped

log = logging.getLogger("rlhf.teacher")
CHOICES = {teachers.FIRST: "left", teachers.SECOND: "right", teachers.EQUAL: "equal"}


def choice_for(answer: float) -> str:
    """The shown-order choice for an answer P[right better] (NaN: skip)."""
    return "skip" if math.isnan(answer) else CHOICES[float(answer)]


@dataclass(frozen=True)
class Pace:
    """Seconds from a pair's hand-out to its answer: `median_s` exactly (sigma 0), or log-normal
    with that median and `sigma` the standard deviation of the log."""

    median_s: float
    sigma: float = 0.0

    def draw(self, rng: np.random.Generator) -> float:
        return self.median_s if self.sigma == 0 else float(self.median_s * np.exp(self.sigma * rng.standard_normal()))


def parse_pace(text: str) -> Pace:
    """`3` (seconds, fixed) or `lognormal:MEDIAN:SIGMA` (`lognormal:3:0.5`)."""
    parts = text.strip().split(":")
    try:
        if len(parts) == 1:
            pace = Pace(float(parts[0]))
        elif len(parts) == 3 and parts[0] == "lognormal":
            pace = Pace(float(parts[1]), float(parts[2]))
        else:
            raise ValueError
    except ValueError:
        raise ValueError(f"pace {text!r}: give seconds (3) or lognormal:MEDIAN:SIGMA (lognormal:3:0.5)") from None
    if not (math.isfinite(pace.median_s) and math.isfinite(pace.sigma)) or pace.median_s < 0 or pace.sigma < 0:
        raise ValueError(f"pace {text!r}: the seconds and the sigma must be finite and at least 0")
    return pace


@dataclass
class TeacherStats:
    labels: int = 0
    conflicts: int = 0
    by_choice: dict[str, int] | None = None


class RestTeacher:
    def __init__(
        self,
        client: ServiceClient,
        preset: str,
        *,
        run_id: int | None = None,
        seed: int = 0,
        poll_s: float = 0.5,
        pace: Pace | None = None,
    ) -> None:
        if preset not in teachers.TEACHERS:
            raise ValueError(f"unknown teacher {preset!r}; choose from {', '.join(teachers.TEACHERS)}")
        self.client = client
        self.config = teachers.TEACHERS[preset]
        self.run_id = run_id
        self.rng = np.random.default_rng(seed)
        self.poll_s = poll_s
        self.pace = pace
        self.pace_rng = np.random.default_rng([seed, 1])
        self.stats = TeacherStats(by_choice={c: 0 for c in ("left", "right", "equal", "skip")})

    def check_role(self) -> None:
        role = self.client.me()["role"]
        # not an admin's either: the service takes an admin for a person, hands it the pairs of runs
        # taught with no reward (which have no true rewards to answer by) and stores its labels as
        # a person's
        if role != "teacher":
            raise ServiceError(
                f"the token's role is {role!r}; a scripted teacher needs a 'teacher' token "
                f"(it reads the segments' true rewards, and its labels are stored as scripted)"
            )

    def answer(self, query: dict) -> str:
        left, right = query["segments"]
        if left.get("true_rewards") is None or right.get("true_rewards") is None:
            raise ServiceError(f"query {query['id']} has no true rewards: the trainer did not send them")
        limits = teachers.thresholds(self.config, query.get("reference_step_reward") or 0.0, left["length"])
        answer = teachers.label_pairs(
            np.array([left["true_rewards"]]), np.array([right["true_rewards"]]), self.config, limits, self.rng
        )[0]
        return choice_for(answer)

    def label_one(self) -> bool:
        """Label the next ready query; False when none is waiting."""
        params = {"run_id": self.run_id} if self.run_id is not None else {}
        started = time.monotonic()
        response = self.client.request("GET", "/api/v1/queries/next", params=params)
        if response.status_code == 204:
            return False
        query = response.json()
        choice = self.answer(query)
        if self.pace is not None:
            time.sleep(max(0.0, started + self.pace.draw(self.pace_rng) - time.monotonic()))
        body = {"choice": choice, "response_ms": int((time.monotonic() - started) * 1000)}
        try:
            self.client.request("POST", f"/api/v1/queries/{query['id']}/labels", json=body)
        except ServiceError as exc:
            if ": 409 " not in str(exc):
                raise
            self.stats.conflicts += 1  # the lease ran out and the query went to someone else
            log.warning("query %d: %s", query["id"], exc)
            return True
        self.stats.labels += 1
        self.stats.by_choice[choice] += 1
        return True

    def run(self, *, max_labels: int | None = None, idle_exit_s: float | None = None) -> TeacherStats:
        """Label until stopped (`Stopped`, or a KeyboardInterrupt), `max_labels` are given or
        nothing came for `idle_exit_s`. A stop can come mid-request, even while the service is
        unreachable: a label it cut short is either stored or not, never twice."""
        idle_since = time.monotonic()
        try:
            while max_labels is None or self.stats.labels < max_labels:
                if self.label_one():
                    idle_since = time.monotonic()
                    continue
                if idle_exit_s is not None and time.monotonic() - idle_since > idle_exit_s:
                    break
                time.sleep(self.poll_s)
        except (KeyboardInterrupt, Stopped):
            pass
        return self.stats
