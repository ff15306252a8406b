"""A checkpoint save never leaves a moment with no checkpoint (trainer/checkpoint.py)."""

from __future__ import annotations

import os
import shutil
from dataclasses import replace

import pytest
import torch

from trainer import checkpoint
from trainer.config import preset
from trainer.loop import Trainer


def write(folder, step: int) -> None:
    folder.mkdir(parents=True)
    (folder / "buffer.npz").write_bytes(b"buffer %d" % step)
    torch.save({"step": step}, folder / checkpoint.STATE)


def step_of(out) -> int:
    return torch.load(checkpoint.state_path(out), weights_only=False)["step"]


def test_publish_replaces_the_checkpoint_and_leaves_nothing_beside_it(tmp_path):
    final, tmp, old = checkpoint.folders(tmp_path)
    write(tmp, 1)
    checkpoint.publish(tmp_path)
    write(tmp, 2)
    checkpoint.publish(tmp_path)
    assert step_of(tmp_path) == 2 and (final / "buffer.npz").read_bytes() == b"buffer 2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]


@pytest.mark.parametrize("cut", ["before the first rename", "between the renames", "before the old one is deleted",
                                 "while the new one was written"])
def test_a_save_cut_off_anywhere_leaves_a_complete_checkpoint(tmp_path, cut):
    """Each state a kill can leave the folders in; the newest complete checkpoint is the one read."""
    final, tmp, old = checkpoint.folders(tmp_path)
    write(tmp, 1)
    checkpoint.publish(tmp_path)  # step 1 is the run's checkpoint; a save of step 2 is under way
    write(tmp, 2)
    if cut == "between the renames":
        os.replace(final, old)
    elif cut == "before the old one is deleted":
        os.replace(final, old)
        os.replace(tmp, final)
    elif cut == "while the new one was written":
        (tmp / checkpoint.STATE).unlink()  # state.pt is written last: the folder is incomplete
        os.replace(final, old)  # (not a state a save makes, but the worst one: only old is whole)
    expected = 1 if cut in ("before the first rename", "while the new one was written") else 2
    assert step_of(tmp_path) == expected
    assert (final / "buffer.npz").read_bytes() == b"buffer %d" % expected  # state and buffer of one save


def test_a_run_killed_between_the_renames_resumes(tmp_path):
    """The trainer's own save and load: with the folders as a kill between the renames leaves them,
    `--resume` finds the newer checkpoint."""
    config = replace(preset("tiny", "walker_walk"), scheme="entropy", steps=600, checkpoint_every_steps=600)
    trainer = Trainer(config, tmp_path)
    trainer.run(progress=False)
    final, tmp, old = checkpoint.folders(tmp_path)
    step = torch.load(final / checkpoint.STATE, weights_only=False)["counters"]["step"]
    shutil.copytree(final, tmp)
    os.replace(final, old)  # the save of a later checkpoint, cut off between its renames
    resumed = Trainer(config, tmp_path)
    assert resumed.load_checkpoint()
    assert resumed.counters.step == step and (final / checkpoint.STATE).exists()
    assert not tmp.exists()
