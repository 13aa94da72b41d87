"""--load-dir / --load-checkpoint: the checkpoint nerfstudio would load is found the same way, and a missing,
truncated or foreign one is a CheckpointError naming the file (one line through the trainer's error handling)."""

from __future__ import annotations

import pytest
import torch

from dualdiff3d_ns.checkpoints import (
    CHECKPOINT_NAME,
    CheckpointError,
    checkpoint_file_name,
    checkpoint_path,
    checkpoint_steps,
    read_checkpoint,
)


def _ckpt(folder, step, **state):
    path = folder / checkpoint_file_name(step)
    torch.save({"step": step, "pipeline": {}, "optimizers": {}, "scalers": {}, **state}, path)
    return path


def test_checkpoint_file_names_are_nerfstudios_and_read_back_as_their_steps(tmp_path):
    # nerfstudio's Trainer.save_checkpoint writes f"step-{step:09d}.ckpt"; --load-dir parses the same names.
    assert checkpoint_file_name(300) == "step-000000300.ckpt"
    assert CHECKPOINT_NAME.fullmatch(checkpoint_file_name(123456789)).group(1) == "123456789"
    for step in (0, 7, 300, 60000):
        (tmp_path / checkpoint_file_name(step)).touch()
    assert checkpoint_steps(tmp_path) == [0, 7, 300, 60000]


def test_the_latest_checkpoint_or_the_asked_step_is_loaded(tmp_path):
    _ckpt(tmp_path, 99)
    latest = _ckpt(tmp_path, 299)
    (tmp_path / "notes.txt").write_text("a stray file nerfstudio's name parsing would choke on")
    assert checkpoint_path(tmp_path, None) == latest
    assert checkpoint_path(tmp_path, 99) == tmp_path / "step-000000099.ckpt"
    assert read_checkpoint(latest)["step"] == 299
    with pytest.raises(CheckpointError, match=r"step-000000150.ckpt: no such checkpoint \(steps there: 99, 299\)"):
        checkpoint_path(tmp_path, 150)


def test_missing_truncated_and_foreign_checkpoints_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="no-such: no such folder"):
        checkpoint_path(tmp_path / "no-such", None)
    with pytest.raises(CheckpointError, match="no step-NNNNNNNNN.ckpt checkpoint"):
        checkpoint_path(tmp_path, None)
    good = _ckpt(tmp_path, 5)
    truncated = tmp_path / "step-000000006.ckpt"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="step-000000006.ckpt: unreadable checkpoint"):
        read_checkpoint(truncated)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="foreign.ckpt: not a nerfstudio checkpoint .no step, pipeline"):
        read_checkpoint(foreign)
