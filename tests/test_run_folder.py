"""A failing start leaves the run folder as it found it (issue 24): an earlier run's folder byte for byte, a new
folder not at all, whether the start fails in set-up or in its first iteration."""

from __future__ import annotations

from pathlib import Path

import pytest
from nerfstudio.scripts.train import main as ns_train_main
from nerfstudio.utils import writer

from dualdiff3d_ns.method_configs import load_preset
from dualdiff3d_ns.model import DualDiff3DModel
from dualdiff3d_ns.run_folder import RunFolderGuard
from tests.conftest import digest


def _earlier_run(folder: Path) -> Path:
    """A run folder as a finished run leaves it (its files' contents do not matter here)."""
    (folder / "nerfstudio_models").mkdir(parents=True)
    (folder / "nerfstudio_models" / "step-000000299.ckpt").write_bytes(b"checkpoint" * 1000)
    (folder / "config.yml").write_text("# the earlier run's config\n")
    (folder / "dataparser_transforms.json").write_text('{"earlier": true}\n')
    (folder / "sparse_split.json").write_text('{"earlier": true}\n')
    (folder / "events.out.tfevents.1.host").write_bytes(b"events")
    return folder


def test_restore_undoes_new_changed_and_deleted_files(tmp_path):
    run = _earlier_run(tmp_path / "out" / "exp" / "method" / "ts")
    before = digest(run)
    guard = RunFolderGuard.take(run)
    (run / "config.yml").write_text("# another run\n")
    (run / "sparse_split.json").unlink()
    (run / "events.out.tfevents.2.host").write_bytes(b"new events")
    (run / "new_folder" / "deep").mkdir(parents=True)
    (run / "new_folder" / "deep" / "x.txt").write_text("x")
    message = guard.restore()
    assert digest(run) == before
    assert "removed" in message and "config.yml" in message and "sparse_split.json" in message


def test_symlinks_are_left_alone_and_checkpoints_only_checked(tmp_path):
    run = _earlier_run(tmp_path / "run")
    (run / "latest").symlink_to(run / "nerfstudio_models")
    guard = RunFolderGuard.take(run)
    assert guard.files[run / "nerfstudio_models" / "step-000000299.ckpt"].content is None  # not copied
    (run / "nerfstudio_models" / "step-000000299.ckpt").write_bytes(b"changed")
    message = guard.restore()
    assert (run / "latest").is_symlink()
    assert guard.lost == ["step-000000299.ckpt"] and "could not restore step-000000299.ckpt" in message


def test_restore_of_a_new_folder_removes_it_and_only_the_ancestors_it_made(tmp_path):
    out = tmp_path / "out"
    (out / "exp").mkdir(parents=True)
    guard = RunFolderGuard.take(out / "exp" / "method" / "ts")
    (out / "exp" / "method" / "ts" / "nerfstudio_models").mkdir(parents=True)
    (out / "exp" / "method" / "ts" / "config.yml").write_text("x")
    (out / "exp" / "other-run").mkdir()  # made meanwhile by someone else: kept
    guard.restore()
    assert sorted(p.name for p in (out / "exp").iterdir()) == ["other-run"]


def _config(scene: Path, out: Path, timestamp: str):
    config = load_preset("sample-scene")
    config.pipeline.datamanager.data = scene
    config.output_dir = out
    config.experiment_name = "demo"
    config.timestamp = timestamp
    config.vis = "tensorboard"
    config.max_num_iterations = 2
    config.pipeline.model.init = "random"
    config.pipeline.model.num_random = 300
    return config


@pytest.fixture
def fail_in_first_iteration(monkeypatch):
    def boom(self, *args, **kwargs):
        raise RuntimeError("failure inside the first iteration")

    monkeypatch.setattr(DualDiff3DModel, "get_loss_dict", boom)


@pytest.mark.parametrize("earlier", [True, False], ids=["existing run folder", "new run folder"])
def test_a_start_failing_in_its_first_iteration_leaves_the_folder_as_it_was(sample_scene, lpips_weights_dir,
                                                                           tmp_path, fail_in_first_iteration, earlier):
    config = _config(sample_scene, tmp_path / "outputs", "reused")
    run = config.get_base_dir()
    if earlier:
        _earlier_run(run)
    before = digest(run) if earlier else None
    with pytest.raises(RuntimeError, match="failure inside the first iteration"):
        ns_train_main(config)
    if earlier:
        assert digest(run) == before
    else:
        assert not (tmp_path / "outputs").exists()
    # The start's tensorboard writer was closed before the undo: no writer thread of it is left to write into the
    # folder (or, when the folder is gone, to fail inside whatever this process runs next).
    assert writer.EVENT_WRITERS == [] and writer.EVENT_STORAGE == []


def test_a_start_failing_in_set_up_leaves_the_earlier_run_as_it_was(sample_scene, lpips_weights_dir, tmp_path):
    config = _config(sample_scene, tmp_path / "outputs", "reused")
    config.pipeline.model.rasterizer_backend = "gsplat"  # cannot run on the CPU: refused in set-up
    config.machine.device_type = "cpu"
    run = _earlier_run(config.get_base_dir())
    before = digest(run)
    with pytest.raises(SystemExit) as stopped:
        ns_train_main(config)
    assert stopped.value.code == 2
    assert digest(run) == before


def test_a_ctrl_c_inside_the_first_iteration_exits_2_and_undoes_the_start(sample_scene, lpips_weights_dir, tmp_path,
                                                                          monkeypatch, capsys):
    def ctrl_c(self, *args, **kwargs):  # what our handler raises for a second SIGINT (nerfstudio's launch: exit 0)
        raise KeyboardInterrupt

    monkeypatch.setattr(DualDiff3DModel, "get_loss_dict", ctrl_c)
    config = _config(sample_scene, tmp_path / "outputs", "reused")
    run = _earlier_run(config.get_base_dir())
    before = digest(run)
    with pytest.raises(SystemExit) as stopped:
        ns_train_main(config)
    assert stopped.value.code == 2
    assert "error: second SIGINT at step 0: stopped at once" in capsys.readouterr().err
    assert digest(run) == before
