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


@pytest.mark.parametrize(
    "cut",
    [
        "before the first rename",
        "between the renames",
        "before the old one is deleted",
        "while the new one was written",
    ],
)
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


class DiskLog:
    """os.fsync, os.replace and shutil.rmtree as they are called, in order, each still done."""

    def __init__(self, monkeypatch, out) -> None:
        self.events: list[tuple] = []
        self.out = out
        fsync, replace, rmtree = os.fsync, os.replace, shutil.rmtree

        def logged_fsync(fd):
            self.events.append(("fsync", self.name(os.readlink(f"/proc/self/fd/{fd}"))))
            fsync(fd)

        def logged_replace(src, dst):
            self.events.append(("replace", self.name(src), self.name(dst)))
            replace(src, dst)

        def logged_rmtree(path, *args, **kwargs):
            if os.path.exists(path):
                self.events.append(("rmtree", self.name(path)))
            rmtree(path, *args, **kwargs)

        monkeypatch.setattr(os, "fsync", logged_fsync)
        monkeypatch.setattr(os, "replace", logged_replace)
        monkeypatch.setattr(shutil, "rmtree", logged_rmtree)

    def name(self, path) -> str:
        return os.path.relpath(os.path.realpath(path), os.path.realpath(self.out))

    def at(self, event: tuple) -> int:
        return self.events.index(event)


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="names the fsynced files by /proc/self/fd")
def test_a_save_fsyncs_the_files_then_the_folders_in_the_order_that_keeps_a_checkpoint(tmp_path, monkeypatch):
    """After a power loss at any instant a complete checkpoint is on the disk: the new one's files
    and folder are synced before the current one is moved aside, and the run folder after each
    rename, so that the old one is deleted only once the new one is `checkpoint/` on the disk."""
    final, tmp, old = checkpoint.folders(tmp_path)
    write(tmp, 1)
    checkpoint.publish(tmp_path)
    write(tmp, 2)
    (tmp / "extra").mkdir()
    (tmp / "extra" / "notes.txt").write_text("a file in a subfolder")
    log = DiskLog(monkeypatch, tmp_path)
    checkpoint.publish(tmp_path)
    aside = log.at(("replace", "checkpoint", "checkpoint.old"))
    into_place = log.at(("replace", "checkpoint.tmp", "checkpoint"))
    files = ["checkpoint.tmp/buffer.npz", f"checkpoint.tmp/{checkpoint.STATE}", "checkpoint.tmp/extra/notes.txt"]
    for name in files:  # each file's data, before anything is moved
        assert log.at(("fsync", name)) < aside, (name, log.events)
    assert log.at(("fsync", "checkpoint.tmp/extra")) > log.at(("fsync", "checkpoint.tmp/extra/notes.txt"))
    tmp_synced = log.at(("fsync", "checkpoint.tmp"))
    assert max(log.at(("fsync", n)) for n in files) < tmp_synced < aside  # the folder's names after its files
    synced_run_folder = [i for i, e in enumerate(log.events) if e == ("fsync", ".")]
    assert any(aside < i < into_place for i in synced_run_folder)
    deleted = log.at(("rmtree", "checkpoint.old"))
    assert any(into_place < i < deleted for i in synced_run_folder)  # the new one in place on the disk first
    assert step_of(tmp_path) == 2 and not old.exists()


def test_the_trainers_save_is_synced_to_the_disk(tmp_path, monkeypatch):
    """trainer/loop.py's own save (state.pt written as .part and renamed, then `publish`)."""
    config = replace(preset("tiny", "walker_walk"), scheme="entropy", steps=600, checkpoint_every_steps=600)
    trainer = Trainer(config, tmp_path)
    log = DiskLog(monkeypatch, tmp_path)
    trainer.save_checkpoint()
    into_place = log.at(("replace", "checkpoint.tmp", "checkpoint"))
    for name in ("checkpoint.tmp/buffer.npz", f"checkpoint.tmp/{checkpoint.STATE}", "checkpoint.tmp"):
        assert log.at(("fsync", name)) < into_place
    assert ("fsync", ".") in log.events[into_place:]
