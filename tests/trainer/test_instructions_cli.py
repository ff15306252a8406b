"""`rlhf train --instructions` (issue 40): the text, a file's, or the task's default; refused
before anything starts when blank, too long, unreadable or HTML."""

from __future__ import annotations

import pytest
import typer

from trainer.cli import DEFAULT_INSTRUCTIONS, MAX_INSTRUCTIONS_CHARS, run_instructions
from trainer.objectives import OBJECTIVES


def test_defaults_per_task_and_objective():
    walker = run_instructions(None, "walker_walk")
    assert walker == DEFAULT_INSTRUCTIONS["walker_walk"]
    assert all(word in walker for word in ("forward", "upright", "steady"))
    assert run_instructions(None, "cheetah_run") == DEFAULT_INSTRUCTIONS["cheetah_run"]
    assert run_instructions(None, "quadruped_walk") == DEFAULT_INSTRUCTIONS["quadruped_walk"]
    assert "drawer open" in run_instructions(None, "drawer-open")
    assert "Hopper-v5" in run_instructions(None, "Hopper-v5")
    objective = OBJECTIVES["quadruped-raise-leg"]
    assert run_instructions(None, "quadruped_walk", "quadruped-raise-leg") == objective.description


def test_text_or_a_file(tmp_path):
    assert run_instructions("Prefer **up**.", "walker_walk") == "Prefer **up**."
    path = tmp_path / "wave.md"
    path.write_text("- stand\n- wave a < b\n")
    assert run_instructions(f"@{path}", "walker_walk") == "- stand\n- wave a < b\n"


@pytest.mark.parametrize(
    ("given", "says"),
    [
        ("  \n", "empty"),
        ("x" * (MAX_INSTRUCTIONS_CHARS + 1), "at most"),
        ("Prefer <b>up</b>", "Markdown without HTML"),
        ("@/nonexistent/instructions.md", "cannot read"),
    ],
)
def test_bad_instructions_are_a_cli_error_naming_the_option(given, says):
    with pytest.raises(typer.BadParameter) as refused:
        run_instructions(given, "walker_walk")
    assert says in str(refused.value) and refused.value.param_hint == "--instructions"
