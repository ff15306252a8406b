"""The whole system as real processes: `rlhf serve`, `rlhf train --server` and `rlhf teacher`.

The trainer runs the tiny preset with DUO; its render worker uploads real MuJoCo videos; the
REST teacher labels them as a person would. Then the trainer's counters are checked against
the service's, and every uploaded video is decoded.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from server import repository
from server.db import Database, make_engine
from server.models import Run
from tests.conftest import ROOT, ServiceProcess, free_port, fresh_database_url
from tests.server.conftest import make_token
from trainer.render import decode_frames

TINY = [
    "--preset",
    "tiny",
    "--env",
    "walker_walk",
    "--scheme",
    "duo",
    "--steps",
    "1600",
    "--no-progress",
    "--video-size",
    "96",
]


def token(database_url: str, role: str, name: str) -> str:
    database = Database(make_engine(database_url, pool_size=1))
    try:
        return make_token(database, role, name)
    finally:
        database.dispose()


class System:
    def __init__(self, request, tmp_path: Path) -> None:
        self.tmp = tmp_path
        self.database_url = fresh_database_url(request, "sqlite", tmp_path)
        self.service = ServiceProcess(self.database_url, tmp_path / "media", free_port(), tmp_path / "service.log")
        self.admin = token(self.database_url, "admin", "root")
        self.trainer_token = token(self.database_url, "trainer", "trainer")
        self.teacher_token = token(self.database_url, "teacher", "oracle")
        self.procs: list[subprocess.Popen] = []

    def spawn(self, args: list[str], log: str) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        handle = open(self.tmp / log, "ab")
        proc = subprocess.Popen(
            [sys.executable, "-m", "server", *args], stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=ROOT
        )
        self.procs.append(proc)
        return proc

    def trainer(self, out: Path, *extra: str) -> subprocess.Popen:
        return self.spawn(
            ["train", *TINY, "--server", self.service.url, "--token", self.trainer_token, "--out", str(out), *extra],
            "trainer.log",
        )

    def teacher(self, *extra: str) -> subprocess.Popen:
        return self.spawn(
            [
                "teacher",
                "--preset",
                "oracle",
                "--server",
                self.service.url,
                "--token",
                self.teacher_token,
                "--poll",
                "0.2",
                *extra,
            ],
            "teacher.log",
        )

    def get(self, path: str, **params) -> dict | list:
        response = httpx.get(
            f"{self.service.url}{path}", params=params, timeout=30, headers={"Authorization": f"Bearer {self.admin}"}
        )
        assert response.status_code == 200, response.text
        return response.json()

    def log(self, name: str) -> str:
        path = self.tmp / name
        return path.read_text()[-3000:] if path.exists() else ""

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
        self.service.stop()


@pytest.fixture
def system(request, tmp_path):
    s = System(request, tmp_path)
    s.service.start()
    yield s
    s.close()


def wait_for(proc: subprocess.Popen, timeout_s: float, system: System) -> None:
    try:
        code = proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(
            f"trainer did not finish in {timeout_s} s:\n{system.log('trainer.log')}\n{system.log('teacher.log')}"
        )
    assert code == 0, f"trainer exited {code}:\n{system.log('trainer.log')}\n{system.log('service.log')}"


@pytest.fixture(scope="module")
def two_runs(request, tmp_path_factory) -> Iterator[tuple[System, Path]]:
    """One service and one REST teacher, and two trainers run to their end: the tiny preset's DUO
    on walker_walk (in <tmp>/walker) and entropy on cheetah_run (in <tmp>/cheetah), with tokens
    of their own. The whole-loop test checks the walker run, the two-runs test both: one set-up,
    not two. Both tests are in one xdist group, so that it is made once."""
    tmp = tmp_path_factory.mktemp("two-runs")
    system = System(request, tmp)
    system.service.start()
    try:
        second_token = token(system.database_url, "trainer", "trainer-2")
        first = system.trainer(tmp / "walker")
        second = system.spawn(
            [
                "train",
                *TINY,
                "--env",
                "cheetah_run",
                "--scheme",
                "entropy",
                "--server",
                system.service.url,
                "--token",
                second_token,
                "--out",
                str(tmp / "cheetah"),
            ],
            "trainer-2.log",
        )
        system.teacher()  # takes whatever is next, from either run
        wait_for(first, 420, system)
        wait_for(second, 420, system)
        yield system, tmp
    finally:
        system.close()


@pytest.mark.xdist_group("e2e-two-runs")
def test_trainer_service_and_rest_teacher_run_the_whole_loop(two_runs):
    system, tmp_path = two_runs
    summary = json.loads((tmp_path / "walker" / "summary.json").read_text())
    run_id = json.loads((tmp_path / "walker" / "service-run.json").read_text())["run_id"]
    run = system.get(f"/api/v1/runs/{run_id}")
    # labels reached the trainer and the ensemble trained on them; both sides count the same
    assert summary["queries"] > 0 and summary["labels"] == summary["queries"] and summary["pending"] == 0
    assert 0.5 <= summary["reward_accuracy"] <= 1.0
    assert (run["n_queries"], run["n_labels"], run["n_labeled"]) == (summary["queries"],) * 3
    assert run["status"] == "finished" and run["method"] == "duo"
    curves = system.get(f"/api/v1/runs/{run_id}/metrics")
    assert {p["name"] for p in curves} >= {"eval_return", "reward_accuracy", "queries"}
    # every uploaded video decodes: one frame per step, not blank, and the two sides differ
    batches = system.get(f"/api/v1/runs/{run_id}/batches")
    assert len(batches) == summary["sessions"]
    decoded = 0
    for batch in batches:
        for query in system.get(f"/api/v1/batches/{batch['id']}")["queries"]:
            assert query["status"] == "labeled" and query["video"]["frames"] == query["segments"][0]["length"]
            assert "interval_length" in query["selection"] or query["selection"]["scheme"] == "uniform"
            frames = [
                decode_frames(httpx.get(f"{system.service.url}{query['videos'][side]}", timeout=30).content)
                for side in ("left", "right")
            ]
            for f, segment in zip(frames, query["segments"]):
                assert f.shape == (segment["length"], 96, 96, 3)
                assert f.std() > 10 and len(np.unique(f.reshape(-1, 3), axis=0)) > 50  # a scene, not a flat colour
                assert np.abs(np.diff(f.astype(np.int16), axis=0)).mean() > 0.1  # the body moves
            assert np.abs(frames[0].astype(np.int16) - frames[1]).mean() > 1.0
            # the oracle's canonical outcome names the segment with the larger true return
            first, second = (sum(s["true_rewards"]) for s in query["segments"])
            (label,) = query["labels"]
            assert label["source"] == "scripted" and label["outcome"] == ("second" if second > first else "first")
            decoded += 1
    assert decoded == summary["queries"]
    # one policy video per evaluation, listed latest first with the step and queries of eval.csv
    with open(tmp_path / "walker" / "eval.csv") as handle:
        evals = list(csv.DictReader(handle))
    videos = system.get(f"/api/v1/runs/{run_id}/evaluations")
    assert [(v["step"], v["queries"]) for v in videos] == [(int(e["step"]), int(e["queries"])) for e in reversed(evals)]
    for video in videos:  # a whole episode, in real time at up to 30 fps (walker: 1000 steps at 40 per s)
        frames = decode_frames(httpx.get(f"{system.service.url}{video['video']}", timeout=30).content)
        assert frames.shape == (501, 96, 96, 3) and frames.std() > 10
        assert np.abs(np.diff(frames.astype(np.int16), axis=0)).mean() > 0.1


def test_service_restart_while_the_trainer_waits_loses_and_doubles_nothing(system, tmp_path):
    trainer = system.trainer(tmp_path / "run")  # no teacher yet: the first session waits for labels
    deadline = time.monotonic() + 240
    run_id = None
    while time.monotonic() < deadline:
        marker = tmp_path / "run" / "service-run.json"
        if marker.exists():
            run_id = json.loads(marker.read_text())["run_id"]
            if system.get(f"/api/v1/runs/{run_id}")["n_queries"] > 0:
                break
        assert trainer.poll() is None, system.log("trainer.log")
        time.sleep(0.5)
    else:
        pytest.fail(f"no batch posted:\n{system.log('trainer.log')}")
    system.service.kill()  # the trainer is now waiting on a dead service
    time.sleep(3)
    system.service.start()
    teacher = system.teacher()
    wait_for(trainer, 420, system)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    run = system.get(f"/api/v1/runs/{run_id}")
    labels = system.get(f"/api/v1/runs/{run_id}/labels", after=0)["labels"]
    assert summary["labels"] == summary["queries"] == run["n_queries"] == run["n_labels"] == len(labels)
    assert len({label["query_id"] for label in labels}) == len(labels)  # each query labelled once
    assert "retrying" in system.log("trainer.log")  # it did see the service go away
    teacher.terminate()
    assert teacher.wait(20) == 0
    assert f"labelled {len(labels)} queries" in system.log("teacher.log")


def test_demo_runs_the_loop_with_nobody_at_the_keyboard(tmp_path):
    port = free_port()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "server",
            "demo",
            "--preset",
            "tiny",
            "--steps",
            "1200",
            "--teacher",
            "oracle",
            "--exit-when-done",
            "--port",
            str(port),
            "--data-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=420,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stdout + done.stderr + (tmp_path / "logs" / "trainer.log").read_text()[-2000:]
    assert f"label pairs at     http://127.0.0.1:{port}/" in done.stdout
    assert "labeler token      rlhf_" in done.stdout and "training done" in done.stdout
    database = Database(make_engine(f"sqlite:///{tmp_path / 'rlhf.sqlite3'}", pool_size=1))
    try:
        with database.session(write=False) as session:
            counts = repository.table_counts(session)
            (run,) = repository.run_public(session, list(session.scalars(select(Run))))
    finally:
        database.dispose()
    assert run.n_queries > 0 and run.n_labels == run.n_queries and run.status == "finished"
    assert run.max_skips == 1  # the teacher is the only annotator: a skip it gives is final
    # every pair rendered and stored, and one video of the policy per evaluation
    assert counts["evaluations"] >= 2 and counts["videos"] == 2 * run.n_queries + counts["evaluations"]


def test_a_trainer_killed_mid_batch_resumes_and_uses_each_label_once(system, tmp_path):
    out = tmp_path / "run"
    trainer = system.trainer(out, "--checkpoint-every-steps", "500")
    deadline = time.monotonic() + 240
    run_id = None
    while time.monotonic() < deadline:  # wait until a batch is posted and nobody has labelled it yet
        marker = out / "service-run.json"
        if marker.exists():
            run_id = json.loads(marker.read_text())["run_id"]
            if system.get(f"/api/v1/runs/{run_id}")["n_queries"] > 0 and (out / "checkpoint" / "state.pt").exists():
                break
        assert trainer.poll() is None, system.log("trainer.log")
        time.sleep(0.5)
    else:
        pytest.fail(f"no batch posted:\n{system.log('trainer.log')}")
    trainer.kill()  # mid-batch: its queries are in the service, unlabelled
    trainer.wait(20)
    posted = system.get(f"/api/v1/runs/{run_id}")["n_queries"]
    system.teacher()
    resumed = system.trainer(out, "--checkpoint-every-steps", "500", "--resume")
    wait_for(resumed, 420, system)
    summary = json.loads((out / "summary.json").read_text())
    run = system.get(f"/api/v1/runs/{run_id}")
    labels = system.get(f"/api/v1/runs/{run_id}/labels", after=0)["labels"]
    assert run["n_queries"] >= posted and len(system.get("/api/v1/runs")) == 1  # the same run, no batch twice
    assert summary["labels"] == summary["queries"] == run["n_queries"] == len(labels) == run["n_labeled"]
    assert len({label["query_id"] for label in labels}) == len(labels)


@pytest.mark.xdist_group("e2e-two-runs")
def test_two_trainer_runs_share_one_service_and_one_teacher(two_runs):
    system, tmp_path = two_runs
    runs = {r["env"]: r for r in system.get("/api/v1/runs")}
    assert set(runs) == {"walker_walk", "cheetah_run"}
    for env, folder in (("walker_walk", "walker"), ("cheetah_run", "cheetah")):
        summary = json.loads((tmp_path / folder / "summary.json").read_text())
        run = runs[env]
        labels = system.get(f"/api/v1/runs/{run['id']}/labels", after=0)["labels"]
        assert summary["labels"] == summary["queries"] == run["n_queries"] == len(labels) > 0
        assert {label["run_id"] for label in labels} == {run["id"]}  # each trainer got its own run's labels only


def test_two_teachers_per_query_and_the_trainer_trains_on_both(system, tmp_path):
    second = token(system.database_url, "teacher", "second-opinion")
    system.teacher()
    system.spawn(
        ["teacher", "--preset", "oracle", "--server", system.service.url, "--token", second, "--poll", "0.2"],
        "teacher-2.log",
    )
    trainer = system.trainer(tmp_path / "run", "--labels-per-query", "2")
    wait_for(trainer, 420, system)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    run_id = json.loads((tmp_path / "run" / "service-run.json").read_text())["run_id"]
    run = system.get(f"/api/v1/runs/{run_id}")
    assert run["labels_per_query"] == 2 and summary["queries"] > 0 and summary["pending"] == 0
    # each query answered by both teachers; the trainer took each query once, when it was final
    assert (run["n_queries"], run["n_labels"], run["n_labeled"]) == (
        summary["queries"],
        2 * summary["queries"],
        summary["queries"],
    )
    assert summary["labels"] == summary["queries"]
    for batch in system.get(f"/api/v1/runs/{run_id}/batches"):
        for query in system.get(f"/api/v1/batches/{batch['id']}")["queries"]:
            assert sorted(label["annotator"] for label in query["labels"]) == ["oracle", "second-opinion"]


def test_with_a_paced_teacher_the_run_never_has_more_than_the_cap_unanswered(system, tmp_path):
    cap, out = 5, tmp_path / "run"
    trainer = system.trainer(out, "--no-wait", "--max-unanswered", str(cap), "--max-skips", "1", "--steps", "5000")
    deadline = time.monotonic() + 300
    while "session deferred" not in system.log("trainer.log"):  # nobody answers yet: the cap is reached
        assert trainer.poll() is None and time.monotonic() < deadline, system.log("trainer.log")
        time.sleep(0.2)
    system.teacher("--pace", "1")  # then a person's pace, slower than the trainer asks
    wait_for(trainer, 420, system)
    summary = json.loads((out / "summary.json").read_text())
    run_id = json.loads((out / "service-run.json").read_text())["run_id"]
    run = system.get(f"/api/v1/runs/{run_id}")
    batches = system.get(f"/api/v1/runs/{run_id}/batches")
    labels = system.get(f"/api/v1/runs/{run_id}/labels", after=0)["labels"]
    assert summary["sessions_deferred"] >= 1 and len(batches) == summary["sessions"] >= 2
    assert run["n_queries"] == summary["queries"] < 30  # the budget counts only what was asked
    assert [b["n_queries"] for b in batches][0] == cap  # the first session asked no more than the cap
    # right after each batch was posted (the most the run ever had waiting): at most the cap unanswered
    for batch in batches:
        posted = sum(b["n_queries"] for b in batches if b["created_at"] <= batch["created_at"])
        answered = sum(label["created_at"] < batch["created_at"] for label in labels)
        assert posted - answered <= cap, (batch, posted, answered)
    # each answer's age is recorded; the first batch waited through the deferral, an episode or more
    assert labels and all(label["age_s"] > 0 and label["age_steps"] is not None for label in labels)
    assert max(label["age_steps"] for label in labels if label["batch_id"] == batches[0]["id"]) >= 1000
    pace = system.get(f"/api/v1/runs/{run_id}/pace")
    assert pace["asked"] == summary["queries"] and pace["labels"] == len(labels) >= summary["labels"]


def test_a_behaviour_taught_with_no_task_reward(system, tmp_path):
    """`--no-task-reward`: a person stand-in labels through the REST API (a labeler token, as the
    browser does); no true reward reaches the service, scripted teachers are refused with a clear
    message, and the run is evaluated by its policy videos and the learned reward's return.

    The run's instructions (issue 40) come from `--instructions @file.md`; the stand-in does what
    the labelling page does, reading them with each pair and sending their version back with the
    label; an admin edits them after the first answer, and every label, in the feed and the export,
    carries the version its pair was shown with."""
    person = token(system.database_url, "labeler", "person")
    first_text = "Prefer the walker that **stands still** on one leg.\n\n- upright\n- torso high\n"
    second_text = "Prefer the walker that *waves* its right leg while standing."
    (tmp_path / "wave.md").write_text(first_text)
    trainer = system.trainer(
        tmp_path / "run",
        "--no-task-reward",
        "--budget",
        "12",
        "--run-name",
        "wave the right hind leg",
        "--instructions",
        f"@{tmp_path / 'wave.md'}",
    )
    run_id, shown, edited = None, {}, False
    admin = {"Authorization": f"Bearer {system.admin}"}
    with httpx.Client(base_url=system.service.url, headers={"Authorization": f"Bearer {person}"}, timeout=30) as http:
        deadline = time.monotonic() + 400
        while trainer.poll() is None and time.monotonic() < deadline:
            marker = tmp_path / "run" / "service-run.json"
            if run_id is None and marker.exists():
                run_id = json.loads(marker.read_text())["run_id"]
            response = http.get("/api/v1/queries/next")
            if response.status_code == 204:
                time.sleep(0.2)
                continue
            query = response.json()
            assert all(s["true_rewards"] is None for s in query["segments"]) and query["reference_step_reward"] is None
            if run_id is not None and query["run_id"] == run_id:
                # a scripted teacher is refused, by run and by label, and is never handed the run's pairs
                with httpx.Client(
                    base_url=system.service.url, timeout=30, headers={"Authorization": f"Bearer {system.teacher_token}"}
                ) as teacher:
                    refused = teacher.get("/api/v1/queries/next", params={"run_id": run_id})
                    assert refused.status_code == 403 and "no task reward" in refused.json()["detail"]
                    assert teacher.get("/api/v1/queries/next").status_code == 204  # although this one is open
                    label = teacher.post(f"/api/v1/queries/{query['id']}/labels", json={"choice": "left"})
                    assert label.status_code == 403 and "scripted teachers are refused" in label.json()["detail"]
            version = query["instructions_version"]
            assert query["instructions"] == {1: first_text, 2: second_text}[version]
            assert version == (2 if edited else 1)
            shown[query["id"]] = version
            answer = http.post(
                f"/api/v1/queries/{query['id']}/labels",
                json={"choice": "left", "response_ms": 900, "instructions_version": version},
            )
            assert answer.status_code == 201, answer.text
            assert answer.json()["instructions_version"] == version
            if not edited:  # an admin edits them on the dashboard after the first answer
                put = http.put(
                    f"/api/v1/runs/{query['run_id']}/instructions",
                    json={"instructions": second_text, "version": 1},
                    headers=admin,
                )
                assert put.status_code == 200 and put.json()["version"] == 2, put.text
                edited = True
    wait_for(trainer, 60, system)
    run = system.get(f"/api/v1/runs/{run_id}")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert run["task_reward"] is False and run["config"]["task_reward"] is False
    assert (run["instructions"], run["instructions_version"]) == (second_text, 2)
    feed = system.get(f"/api/v1/runs/{run_id}/labels")["labels"]
    assert {label["query_id"]: label["instructions_version"] for label in feed} == shown
    assert set(shown.values()) == {1, 2}
    export = httpx.get(f"{system.service.url}/api/v1/runs/{run_id}/export", headers=admin, timeout=30)
    lines = [json.loads(line) for line in export.text.splitlines()]
    assert lines[0]["instructions_version"] == 2 and lines[0]["instructions"] == second_text
    # each version's words, so a label's version reads back as what its pair was shown with
    assert [(v["version"], v["instructions"]) for v in lines[0]["instructions_history"]] == [
        (1, first_text),
        (2, second_text),
    ]
    exported = {q["id"]: [x["instructions_version"] for x in q["labels"]] for q in lines[1:] if q["labels"]}
    assert exported == {query_id: [version] for query_id, version in shown.items()}
    assert 0 < run["n_labels"] == run["n_queries"] == summary["labels"] == summary["queries"]
    for batch in system.get(f"/api/v1/runs/{run_id}/batches"):  # nothing true reached the service
        for query in system.get(f"/api/v1/batches/{batch['id']}")["queries"]:
            assert query["reference_step_reward"] is None and all(s["true_rewards"] is None for s in query["segments"])
    names = {m["name"] for m in system.get(f"/api/v1/runs/{run_id}/metrics")}
    assert "learned_return" in names and not names & {"eval_return", "eval_success", "onpolicy_accuracy"}
    stats = system.get(f"/api/v1/runs/{run_id}/stats")
    assert all(a["agreement"] is None for a in stats["annotators"])
    assert len(system.get(f"/api/v1/runs/{run_id}/evaluations")) >= 2  # judged by its videos
    teacher = subprocess.run(
        [
            sys.executable,
            "-m",
            "server",
            "teacher",
            "--server",
            system.service.url,
            "--token",
            system.teacher_token,
            "--run",
            str(run_id),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert teacher.returncode != 0 and "no task reward" in teacher.stderr
    local = subprocess.run(
        [
            sys.executable,
            "-m",
            "server",
            "train",
            "--preset",
            "tiny",
            "--no-task-reward",
            "--out",
            str(tmp_path / "local"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert local.returncode == 2 and "needs people to label it" in local.stderr
    untold = subprocess.run(
        [sys.executable, "-m", "server", "train", "--preset", "tiny", "--no-task-reward", "--out", str(tmp_path / "x")]
        + ["--server", system.service.url, "--token", system.trainer_token],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert untold.returncode == 2 and "--instructions" in untold.stderr and "known only to you" in untold.stderr
