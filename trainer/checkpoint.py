"""Where a run folder keeps its checkpoint, and how a save replaces it without a moment with none.

A save writes the new checkpoint into `checkpoint.tmp/` (its `state.pt` last, renamed into place,
so the folder is complete exactly when `state.pt` is there), moves the current one aside to
`checkpoint.old/`, renames the new one to `checkpoint/` and deletes the old one. A run killed
between the two renames leaves no `checkpoint/`, but a complete `checkpoint.tmp/` (the newer)
or `checkpoint.old/`: `state_path` puts the newest complete one back before anything reads it.

A power loss is survived too: a rename that is not on the disk yet may be undone by it, and a
file whose data are not there yet may come back empty (`state.pt` renamed into place, the old
checkpoint already deleted). So `publish` fsyncs every file of `checkpoint.tmp/` and the folder
itself before it moves anything, and the run folder after each rename, before the step that
relies on it: the old checkpoint is deleted only once the new one is `checkpoint/` on the disk.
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


def fsync(path: Path) -> None:
    """Put a file's data, or a folder's entries (names made, renamed, deleted), on the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sync_tree(folder: Path) -> None:
    """fsync every file under `folder`, then the folders bottom-up, `folder` itself last."""
    for root, _dirs, files in os.walk(folder, topdown=False):
        for name in sorted(files):
            fsync(Path(root) / name)
        fsync(Path(root))


def state_path(out_dir: str | Path) -> Path:
    """The run folder's `checkpoint/state.pt`, after completing a save that was cut off between its
    renames. The path may not exist: the run has no checkpoint."""
    final, tmp, old = folders(out_dir)
    if not (final / STATE).exists():
        for candidate in (tmp, old):  # the newer first
            if (candidate / STATE).exists():
                shutil.rmtree(final, ignore_errors=True)
                sync_tree(candidate)  # (a save cut off by a power loss may not have)
                os.replace(candidate, final)
                fsync(Path(out_dir))
                break
    return final / STATE


def publish(out_dir: str | Path) -> Path:
    """Make the complete `checkpoint.tmp/` the run's checkpoint; returns its folder."""
    out = Path(out_dir)
    final, tmp, old = folders(out)
    assert (tmp / STATE).exists(), "checkpoint.tmp is not complete"
    sync_tree(tmp)  # the new checkpoint whole on the disk before the current one is moved
    shutil.rmtree(old, ignore_errors=True)  # a save cut off after its renames left it
    if final.exists():
        os.replace(final, old)
        fsync(out)
    os.replace(tmp, final)
    fsync(out)  # the new one is `checkpoint/` on the disk before the old one goes
    shutil.rmtree(old, ignore_errors=True)
    return final
