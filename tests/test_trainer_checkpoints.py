"""--load-dir / --load-checkpoint: the checkpoint nerfstudio would load is found the same way, and a missing,
truncated or foreign one is a CheckpointError naming the file (one line through the trainer's error handling)."""

from __future__ import annotations

import pytest
import torch

from dualdiff3d_ns.checkpoints import CheckpointError, checkpoint_path, read_checkpoint


def _ckpt(folder, step, **state):
    path = folder / f"step-{step:09d}.ckpt"
    torch.save({"step": step, "pipeline": {}, "optimizers": {}, "scalers": {}, **state}, path)
    return path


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
