"""End to end through the real console scripts, on CPU: ns-train, ns-eval, ns-viewer and ns-export treat
``dualdiff3d-plain`` like any nerfstudio method, and training on the sample scene really learns it."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import List

import numpy as np
import pytest
import torch

from nerfstudio.utils.eval_utils import eval_setup

from dualdiff3d_ns.jobs.make_triplets import render_triplets
from dualdiff3d_ns.presets import cli_flags, preset_overrides
from dualdiff3d_ns.refiner import load_refiner
from dualdiff3d_ns.refiner.config import EMBEDDED
from dualdiff3d_ns.refiner.train.evaluate import Metrics
from tests.conftest import BIN, HANG_S, constant_image_psnr, needs_open3d, run_cli as run, shared_path

pytestmark = pytest.mark.slow

TRAIN_ITERS = 150
# The sample scene is 160x120: the sample-scene preset's 3DGS (full resolution, the torch rasterizer, early
# densification); the plain runs decay the means' learning rate over all their iterations.
SAMPLE_FLAGS = [*cli_flags(preset_overrides("sample-scene", under="pipeline.model")),
                "--optimizers.means.scheduler.max-steps", str(TRAIN_ITERS), "--steps-per-eval-all-images", "100000"]


SAMPLE_SPLIT = cli_flags(preset_overrides("sample-scene"), under="pipeline.datamanager.dataparser")  # after llff-data
EMBEDDED_MARGIN_DB = 0.3
"""What the embedded refiner must add to the renders of the sample scene's unseen views (measured on the dev VM,
2026-12-25, with the fine-tuned refiner, this test's own print under pytest -s: 31.45 -> 32.37 dB over 5 views,
LPIPS 0.0222 -> 0.0190)."""
FERN_MARGIN_DB = 3.0
"""What 30 iterations on fern's 3 views must gain over the training views' mean colour on its test views (measured:
16.63 dB against 12.10 dB)."""


def ns_train(workdir: Path, data: Path, method: str, iters: int, timestamp: str, extra: List[str], split: List[str]) -> Path:
    cmd = [str(BIN / "ns-train"), method, "--data", str(data), "--output-dir", str(workdir / "outputs"),
           "--experiment-name", "e2e", "--timestamp", timestamp, "--vis", "tensorboard",
           "--max-num-iterations", str(iters), "--steps-per-save", str(iters), *extra, "llff-data", *split]
    run(cmd, cwd=workdir)
    config = workdir / "outputs" / "e2e" / method / timestamp / "config.yml"
    assert config.is_file(), f"ns-train wrote no {config}"
    return config


def ns_eval(workdir: Path, config: Path, name: str) -> dict:
    out = workdir / f"{name}.json"
    run([str(BIN / "ns-eval"), "--load-config", str(config), "--output-path", str(out)], cwd=workdir)
    return json.loads(out.read_text())["results"]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("e2e")


@pytest.fixture(scope="module")
def trained(workdir, sample_scene, lpips_weights_dir) -> Path:
    return ns_train(workdir, sample_scene, "dualdiff3d-plain", TRAIN_ITERS, "trained", SAMPLE_FLAGS,
                    SAMPLE_SPLIT)


def test_ns_train_lists_both_methods(workdir):
    proc = run([str(BIN / "ns-train"), "--help"], cwd=workdir)
    assert "dualdiff3d-plain" in proc.stdout and "dualdiff3d " in proc.stdout.replace("\n", " ")


def test_train_writes_config_checkpoint_and_split(trained):
    run_dir = trained.parent
    checkpoints = sorted((run_dir / "nerfstudio_models").glob("step-*.ckpt"))
    assert checkpoints, "no checkpoint written"
    split = json.loads((run_dir / "sparse_split.json").read_text())
    assert len(split["train"]) == 6
    assert not set(split["train"]) & set(split["test"]) and not set(split["val"]) & set(split["test"])
    # The default initialisation read the six training images and nothing else, and says so beside the split.
    init = split["initialisation"]
    assert sorted(Path(p).name for p in init["images"]) == sorted(Path(n).name for n in split["image_filenames"]["train"])
    assert init["method"] == "stereo" and init["used_points"] > 0


def test_eval_reports_metrics_and_training_learns(workdir, sample_scene, trained):
    after = ns_eval(workdir, trained, "trained")
    assert {"psnr", "ssim", "lpips"} <= after.keys()
    untrained = ns_train(workdir, sample_scene, "dualdiff3d-plain", 1, "untrained", SAMPLE_FLAGS,
                         SAMPLE_SPLIT)
    before = ns_eval(workdir, untrained, "untrained")
    print(f"sample scene test PSNR: untrained {before['psnr']:.2f} dB -> trained {after['psnr']:.2f} dB")
    assert after["psnr"] >= before["psnr"] + 3.0
    assert after["lpips"] < before["lpips"]


def test_the_embedded_refiner_improves_the_renders_of_the_sample_scene_it_never_saw(trained):
    """The embedded refiner is trained on procedural scenes of other seeds than the README's sample scene
    (benchmarks/embedded_refiner.sh: seeds 1-16, plain runs of the sample-scene model, 3 and 6 views, 150
    iterations). This module's run is such a run of the sample scene itself: on every view it did not train on, the
    mean of K = 3 refinements (the loop's I_refine) must beat the render in PSNR and in LPIPS (ns-eval's metrics)."""
    _, pipeline, _, _ = eval_setup(trained, test_mode="test")
    arrays, _ = render_triplets(pipeline, pipeline.datamanager.config.dataparser)
    tensor = lambda key: torch.from_numpy(arrays[key]).permute(0, 3, 1, 2).float() / 255  # noqa: E731
    rendered, target, reference = tensor("rendered"), tensor("target"), tensor("reference")
    refiner = load_refiner(EMBEDDED, device="cpu")
    generator = torch.Generator().manual_seed(0)
    refined = torch.cat([refiner.refine(rendered[i:i + 6], reference[i:i + 6], num_samples=3,
                                        generator=generator).mean(1) for i in range(0, len(rendered), 6)])
    metrics = Metrics(torch.device("cpu"))
    before = [metrics(rendered[i:i + 1], target[i:i + 1]) for i in range(len(rendered))]
    after = [metrics(refined[i:i + 1], target[i:i + 1]) for i in range(len(rendered))]
    mean = lambda rows, key: float(np.mean([r[key] for r in rows]))  # noqa: E731
    print(f"embedded refiner on {len(rendered)} unseen views of the sample scene: PSNR {mean(before, 'psnr'):.2f} -> "
          f"{mean(after, 'psnr'):.2f} dB, LPIPS {mean(before, 'lpips'):.4f} -> {mean(after, 'lpips'):.4f}")
    assert mean(after, "psnr") >= mean(before, "psnr") + EMBEDDED_MARGIN_DB
    assert mean(after, "lpips") < mean(before, "lpips")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_starts_and_answers_http(workdir, trained):
    port = _free_port()
    proc = subprocess.Popen([str(BIN / "ns-viewer"), "--load-config", str(trained), "--viewer.websocket-port", str(port)],
                            cwd=workdir, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy())
    try:
        deadline = time.time() + HANG_S
        status = None
        while time.time() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as response:
                    status = response.status
                    break
            except OSError:
                time.sleep(1)
        assert status == 200, f"ns-viewer did not answer on port {port}: {proc.stdout.read() if proc.poll() is not None else ''}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


# ns-export skips Gaussians the CUDA rasterizer would skip: opacity below 1/255, i.e. logit below this.
_EXPORT_MIN_OPACITY_LOGIT = -5.5373


def _read_ply_vertices(path: Path) -> "dict[str, np.ndarray]":
    """Properties of a binary little-endian PLY with float32 vertex properties only (what ns-export writes)."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode().splitlines()
    assert "format binary_little_endian 1.0" in header
    count = int(next(line.split()[-1] for line in header if line.startswith("element vertex")))
    names = [line.split()[-1] for line in header if line.startswith("property float")]
    assert len(names) == sum(line.startswith("property") for line in header), "non-float property"
    body = np.frombuffer(raw[end:], dtype="<f4").reshape(count, len(names))
    return {name: body[:, i] for i, name in enumerate(names)}


def test_export_gaussian_splat_writes_every_visible_gaussian(workdir, trained):
    needs_open3d()  # ns-export imports open3d at start-up, whatever it exports
    out = workdir / "export"
    run([str(BIN / "ns-export"), "gaussian-splat", "--load-config", str(trained), "--output-dir", str(out)], cwd=workdir)
    ply = _read_ply_vertices(out / "splat.ply")
    ckpt = sorted((trained.parent / "nerfstudio_models").glob("step-*.ckpt"))[-1]
    params = torch.load(ckpt, map_location="cpu", weights_only=False)["pipeline"]
    means = params["_model.gauss_params.means"].numpy()
    opacities = params["_model.gauss_params.opacities"].numpy()[:, 0]
    visible = np.isfinite(means).all(axis=1) & (opacities >= _EXPORT_MIN_OPACITY_LOGIT)
    assert visible.sum() > 0.5 * len(means), "training left most Gaussians invisible"
    exported = np.stack([ply["x"], ply["y"], ply["z"]], axis=1)
    np.testing.assert_array_equal(exported, means[visible].astype(np.float32))
    np.testing.assert_array_equal(ply["opacity"], opacities[visible].astype(np.float32))


def test_short_run_on_real_fern_three_views(workdir, lpips_weights_dir):
    fern = shared_path("data", "llff", "fern")
    config = ns_train(workdir, fern, "dualdiff3d-plain", 30, "fern", ["--pipeline.model.rasterizer-backend", "torch"],
                      ["--split.num-train-views", "3"])
    split = json.loads((config.parent / "sparse_split.json").read_text())
    assert split["test"] == [0, 8, 16] and len(split["train"]) == 3
    results = ns_eval(workdir, config, "fern")
    train, test = ([fern / name for name in split["image_filenames"][part]] for part in ("train", "test"))
    baseline = constant_image_psnr(train, test)
    print(f"fern test PSNR: the training views' mean colour {baseline:.2f} dB -> trained {results['psnr']:.2f} dB")
    assert results["psnr"] >= baseline + FERN_MARGIN_DB
    shutil.rmtree(config.parent / "nerfstudio_models")
