"""dualdiff3d-sample: a synthetic forward-facing scene in LLFF layout that llff-data reads unchanged, whose
poses and bounds are exactly those it was rendered with, written atomically."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from dualdiff3d_ns.data import sample_scene
from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig
from dualdiff3d_ns.data.sample_scene import SampleSceneConfig, build_gaussians, write_sample_scene
from dualdiff3d_ns.data.sparse_split import DataError, SparseSplitConfig
from dualdiff3d_ns.rasterize import rasterization

SMALL = dict(num_views=10, width=64, height=48)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()  # tiny renders: as the console script does, one thread (restored after)
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def scene(tmp_path_factory, one_torch_thread) -> Path:
    return write_sample_scene(SampleSceneConfig(tmp_path_factory.mktemp("sample") / "scene", **SMALL), progress=False)


def parse(data: Path, split: str = "train"):
    config = LLFFDataParserConfig(data=data, downscale_factor=None, split=SparseSplitConfig(num_train_views=3))
    return config.setup().get_dataparser_outputs(split)


def test_sample_scene_is_an_llff_scene(scene):
    assert sorted(p.name for p in scene.iterdir()) == ["README.txt", "images", "poses_bounds.npy"]
    images = sorted((scene / "images").iterdir())
    assert [p.name for p in images] == [f"view_{i:03d}.png" for i in range(10)]
    with Image.open(images[0]) as image:
        assert image.size == (64, 48) and image.mode == "RGB"
    rows = np.load(scene / "poses_bounds.npy")
    assert rows.shape == (10, 17) and np.isfinite(rows).all()
    hwf = rows[:, :15].reshape(-1, 3, 5)[:, :, 4]
    assert (hwf[:, :2] == [48, 64]).all()
    assert ((0 < rows[:, 15]) & (rows[:, 15] < rows[:, 16])).all()


def test_llff_data_loads_it(scene):
    out = parse(scene)
    assert [f.name for f in out.image_filenames] == ["view_001.png", "view_005.png", "view_009.png"]
    assert (out.cameras.width == 64).all() and (out.cameras.height == 48).all()
    assert out.cameras.camera_to_worlds[:, :, 3].abs().max() <= 1.0 + 1e-5
    assert 0 < out.metadata["near"] < out.metadata["far"]
    assert [f.name for f in parse(scene, "test").image_filenames] == ["view_000.png", "view_008.png"]


def _opencv_views(out):
    """viewmats [C,4,4] (world -> OpenCV camera) and Ks [C,3,3] of nerfstudio cameras, for rasterization()."""
    bottom = torch.tensor([[[0.0, 0.0, 0.0, 1.0]]]).expand(len(out.cameras), 1, 4)
    c2w_opengl = torch.cat([out.cameras.camera_to_worlds, bottom], dim=1)
    viewmats = torch.linalg.inv(c2w_opengl @ torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0])))  # y, z flipped
    return viewmats, out.cameras.get_intrinsics_matrices()


def _quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def test_parsed_cameras_reproduce_the_written_images(scene):
    # The scene's own Gaussians, moved into llff-data's world, rendered from llff-data's test cameras, must give
    # back the PNGs: this checks the LLFF axes, focal, principal point and normalisation end to end.
    out = parse(scene, "test")
    g = build_gaussians(seed=0)
    R, t, s = out.dataparser_transform[:, :3], out.dataparser_transform[:, 3], out.dataparser_scale
    assert torch.det(R) == pytest.approx(1.0, abs=1e-5)
    q_r = torch.from_numpy(sample_scene.rotation_to_quat(R.double().numpy())).float()
    means = s * (g["means"] @ R.T + t)
    quats = _quat_multiply(q_r.expand_as(g["quats"]), g["quats"])
    viewmats, Ks = _opencv_views(out)
    with torch.no_grad():
        render, _, _ = rasterization(means, quats, s * g["scales"], g["opacities"], g["colors"], viewmats, Ks,
                                     64, 48, backgrounds=torch.tensor([sample_scene.BACKGROUND] * 2), backend="torch")
    for image, path in zip(render, out.image_filenames):
        written = torch.from_numpy(np.asarray(Image.open(path))).float() / 255
        psnr = -10 * torch.log10(((image.clamp(0, 1) - written) ** 2).mean())
        assert psnr > 40.0, f"{path.name}: {psnr:.1f} dB"


def test_bounds_hold_the_depth_each_camera_sees(scene):
    rows = np.load(scene / "poses_bounds.npy")
    g = build_gaussians(seed=0)
    c2w = sample_scene.build_cameras(10, seed=0)
    _, K = sample_scene.intrinsics(64, 48)
    with torch.no_grad():
        depth, alpha, _ = rasterization(g["means"], g["quats"], g["scales"], g["opacities"], g["colors"],
                                        torch.from_numpy(np.linalg.inv(c2w)).float(),
                                        torch.from_numpy(K).float().expand(10, 3, 3), 64, 48, render_mode="ED",
                                        backend="torch")
    for i in range(10):
        seen = depth[i, ..., 0][alpha[i, ..., 0] > 0.5]
        near, far = rows[i, 15:]
        assert near <= float(seen.min()) and float(seen.max()) <= far
        assert float(seen.min()) - near < 0.5  # tight: the nearest object is what sets near


def test_the_same_seed_gives_the_same_scene_and_another_seed_another(tmp_path):
    a = write_sample_scene(SampleSceneConfig(tmp_path / "a", num_views=3, width=32, height=24), progress=False)
    b = write_sample_scene(SampleSceneConfig(tmp_path / "b", num_views=3, width=32, height=24), progress=False)
    c = write_sample_scene(SampleSceneConfig(tmp_path / "c", num_views=3, width=32, height=24, seed=1), progress=False)
    read = lambda d: np.stack([np.asarray(Image.open(p)) for p in sorted((d / "images").iterdir())])  # noqa: E731
    assert np.array_equal(read(a), read(b))
    assert np.array_equal(np.load(a / "poses_bounds.npy"), np.load(b / "poses_bounds.npy"))
    assert not np.array_equal(read(a), read(c))


def test_a_non_empty_directory_is_kept_unless_forced(tmp_path):
    out = tmp_path / "scene"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    with pytest.raises(DataError, match="directory exists and is not empty \\(pass --force"):
        write_sample_scene(SampleSceneConfig(out, num_views=3, width=32, height=24), progress=False)
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    write_sample_scene(SampleSceneConfig(out, num_views=3, width=32, height=24, force=True), progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["README.txt", "images", "poses_bounds.npy"]
    assert [p.name for p in tmp_path.iterdir()] == ["scene"], "no temporary directory may be left behind"


def test_an_empty_directory_is_filled(tmp_path):
    (tmp_path / "scene").mkdir()
    write_sample_scene(SampleSceneConfig(tmp_path / "scene", num_views=3, width=32, height=24), progress=False)
    assert (tmp_path / "scene" / "poses_bounds.npy").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["scene"]


def test_nothing_is_left_when_writing_fails_half_way(tmp_path, monkeypatch):
    def broken(*args, **kwargs):  # fails after the images are written, before poses_bounds.npy
        raise RuntimeError("disk died")

    monkeypatch.setattr(sample_scene, "opencv_to_llff_rows", broken)
    with pytest.raises(RuntimeError, match="disk died"):
        write_sample_scene(SampleSceneConfig(tmp_path / "scene", num_views=3, width=32, height=24), progress=False)
    assert list(tmp_path.iterdir()) == []


def test_console_script_reports_progress_and_one_line_errors(tmp_path, monkeypatch, capsys):
    out = tmp_path / "scene"
    monkeypatch.setattr(sys, "argv", ["dualdiff3d-sample", str(out), "--num-views", "3", "--width", "32",
                                      "--height", "24", "--seed", "2"])
    sample_scene.main()
    err = capsys.readouterr().err
    assert "rendered view 3/3" in err and f"wrote 3 views (32x24) and poses_bounds.npy to {out}" in err
    assert len(list((out / "images").iterdir())) == 3
    with pytest.raises(SystemExit) as exit_info:
        sample_scene.main()  # the directory is now full
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dualdiff3d-sample: error: ") and "--force" in err and "\n" not in err


@pytest.mark.slow
def test_three_views_are_enough_to_learn_the_scene(scene):
    # Plain 3DGS (random init in llff-data's init_aabb, no densification) on 3 training views: the held-out test
    # views must get clearly better, i.e. the scene has learnable structure, not noise.
    torch.manual_seed(0)
    train, test = parse(scene, "train"), parse(scene, "test")
    images = {s: torch.stack([torch.from_numpy(np.asarray(Image.open(f))).float() / 255 for f in o.image_filenames])
              for s, o in (("train", train), ("test", test))}
    views = {"train": _opencv_views(train), "test": _opencv_views(test)}
    lo, hi = train.metadata["init_aabb"]
    n = 2000
    means = (lo + (hi - lo) * torch.rand(n, 3)).requires_grad_()
    log_scales = torch.full((n, 3), float(torch.log((hi - lo).norm() / 100))).requires_grad_()
    quats = torch.randn(n, 4).requires_grad_()
    opacity_logits = torch.full((n,), -2.0).requires_grad_()
    colour_logits = torch.zeros(n, 3).requires_grad_()
    optimizer = torch.optim.Adam([
        {"params": [means], "lr": 1.6e-4 * float((hi - lo).norm())}, {"params": [log_scales], "lr": 5e-3},
        {"params": [quats], "lr": 1e-3}, {"params": [opacity_logits], "lr": 5e-2},
        {"params": [colour_logits], "lr": 2.5e-2},
    ])

    def render(split, idx=slice(None)):
        viewmats, Ks = views[split]
        out, _, _ = rasterization(means, quats, log_scales.exp(), opacity_logits.sigmoid(), colour_logits.sigmoid(),
                                  viewmats[idx], Ks[idx], 64, 48, backend="torch")
        return out

    def test_psnr():
        with torch.no_grad():
            mse = ((render("test").clamp(0, 1) - images["test"]) ** 2).mean(dim=(1, 2, 3))
        return float((-10 * torch.log10(mse)).mean())

    before = test_psnr()
    for step in range(150):
        i = step % 3
        loss = (render("train", slice(i, i + 1)) - images["train"][i : i + 1]).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = test_psnr()
    print(f"sample scene, 3 views, 150 steps: test PSNR {before:.2f} -> {after:.2f} dB")
    assert after > before + 5.0
