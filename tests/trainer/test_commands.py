"""The command lines of the trainer and the teacher, and what trainer/ depends on."""

from __future__ import annotations

import ast
import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT
from trainer.rest_teacher import Pace, parse_pace


def rlhf(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "server", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={**os.environ, "COLUMNS": "300"},
    )


def test_the_help_names_the_cap_on_unanswered_queries_and_the_teachers_pace():
    train, teacher = rlhf("train", "--help"), rlhf("teacher", "--help")
    train_help, teacher_help = (" ".join(done.stdout.split()) for done in (train, teacher))  # unwrapped
    assert train.returncode == 0 and "--max-unanswered" in train_help and "--withdraw-superseded" in train_help
    assert "the cap on unanswered queries" in train_help and "default: one session's worth" in train_help
    assert teacher.returncode == 0 and "--pace" in teacher_help and "Answer at a person's pace" in teacher_help


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["teacher", "--pace", "soon", "--token", "x"], "pace 'soon': give seconds (3) or lognormal:MEDIAN:SIGMA"),
        (["teacher", "--pace", "-1", "--token", "x"], "must be finite and at least 0"),
        (["teacher", "--pace", "lognormal:3", "--token", "x"], "lognormal:MEDIAN:SIGMA"),
        (["demo", "--pace", "3"], "--pace is the scripted teacher's: give --teacher too"),
    ],
)
def test_a_bad_pace_is_a_cli_error_before_anything_starts(args, message, tmp_path):
    done = rlhf(*args, *(["--data-dir", str(tmp_path / "demo")] if args[0] == "demo" else []))
    assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "demo").exists()


def test_paces_parse_as_a_fixed_delay_or_a_log_normal_draw():
    import numpy as np

    assert parse_pace("3") == Pace(3.0) and parse_pace(" 0.5 ") == Pace(0.5)
    person = parse_pace("lognormal:3:0.5")
    draws = np.array([person.draw(np.random.default_rng(i)) for i in range(2000)])
    assert (
        abs(np.median(draws) - 3.0) < 0.15 and draws.min() > 0 and draws.mean() > np.median(draws)
    )  # a long right tail
    assert Pace(2.0).draw(np.random.default_rng(0)) == 2.0


def test_the_trainer_imports_nothing_from_the_service():
    """The trainer and the service share only the REST contract (the launcher starts both)."""
    imports = []
    for path in sorted((ROOT / "trainer").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else ([node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            )
            imports += [
                (path.relative_to(ROOT), name) for name in names if name.split(".")[0] in ("server", "launcher")
            ]
    assert imports == []
