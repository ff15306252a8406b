"""Where a run folder keeps its checkpoint, and how a save replaces it without a moment with none.

A save writes the new checkpoint into `checkpoint.tmp/` (its `state.pt` last, renamed into place,
so the folder is complete exactly when `state.pt` is there), moves the current one aside to
`checkpoint.old/`, renames the new one to `checkpoint/` and deletes the old one. A run killed
between the two renames leaves no `checkpoint/`, but a complete `checkpoint.tmp/` (the newer)
or `checkpoint.old/`: `state_path` puts the newest complete one back before anything reads it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

STATE = "state.pt"


def folders(out_dir: str | Path) -> tuple[Path, Path, Path]:
    """(checkpoint, checkpoint.tmp, checkpoint.old) of a run folder."""
    out = Path(out_dir)
    return out / "checkpoint", out / "checkpoint.tmp", out / "checkpoint.old"


def state_path(out_dir: str | Path) -> Path:
    """The run folder's `checkpoint/state.pt`, after completing a save that was cut off between its
    renames. The path may not exist: the run has no checkpoint."""
    final, tmp, old = folders(out_dir)
    if not (final / STATE).exists():
        for candidate in (tmp, old):  # the newer first
            if (candidate / STATE).exists():
                shutil.rmtree(final, ignore_errors=True)
                os.replace(candidate, final)
                break
    return final / STATE


def publish(out_dir: str | Path) -> Path:
    """Make the complete `checkpoint.tmp/` the run's checkpoint; returns its folder."""
    final, tmp, old = folders(out_dir)
    assert (tmp / STATE).exists(), "checkpoint.tmp is not complete"
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return final
