"""End to end on CPU: the sparse-view harness trains a tiny matrix (sample scene, 1 view count, plain 3DGS and
DualDiff3D with one refinement round) through the real ns-train / ns-eval, writes schema-valid JSON lines with the
cost columns and per-run images, skips finished runs when run again, and the report renders the table and the image
grids from its bundle."""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
import torch
from PIL import Image

from dualdiff3d_ns.jobs.benchmarks import schema
from tests.conftest import HANG_S, constant_image_psnr

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ITERS = 40  # 20 plain, then one refinement round (validation every 10)
TRAINED_MARGIN_DB = 2.0
"""What each 40-iteration run must gain on the test views over the training views' mean colour (measured
2026-12-22 on the 80x60 sample scene: 15.21 -> 21.00 dB, both rows)."""
# The sample scene at 80x60: full resolution with the torch rasterizer, densification early, few Gaussians.
TINY = ["--downscale-factor", "1", "--set", "pipeline.model.rasterizer_backend=torch",
        "--set", "pipeline.model.num_downscales=0", "--set", "pipeline.model.num_random=1000",
        "--set", "pipeline.model.warmup_length=5", "--set", "pipeline.model.refine_every=5",
        "--set", "pipeline.model.sh_degree_interval=10"]


def run(cmd, timeout=HANG_S):
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))} failed ({proc.returncode}):\n{proc.stdout[-5000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def bench(tmp_path_factory, loop_refiner, lpips_weights_dir):
    root = tmp_path_factory.mktemp("bench")
    run([str(BIN / "dualdiff3d-sample"), str(root / "scenes" / "sample"), "--width", "80", "--height", "60",
         "--num-views", "16"], timeout=HANG_S)
    cmd = [sys.executable, "-m", "dualdiff3d_ns.jobs.benchmarks.sparse_view", "--data-root", str(root / "scenes"),
           "--views", "4", "--methods", "dualdiff3d-plain", "dualdiff3d", "--iters", str(ITERS), "--refine-every", "20",
           "--validate-every", "10", *TINY, "--refiner-weights", str(loop_refiner), "--runs-dir", str(root / "runs"),
           "--out", str(root / "out" / "results.jsonl"),
           "--bundle", str(root / "out" / "bundle.tar")]
    first = run(cmd)
    return {"root": root, "cmd": cmd, "stdout": first.stdout, "results": root / "out" / "results.jsonl"}


def test_one_schema_valid_line_per_run_with_metrics_and_costs(bench):
    records = schema.read_records(bench["results"])  # validates every line
    assert [(r["method"], r["status"]) for r in records] == [("dualdiff3d-plain", "ok"), ("dualdiff3d", "ok")], bench["stdout"][-3000:]
    plain, full = records
    for r in records:
        assert r["scene"] == "sample" and r["views"] == 4 and r["seed"] == 0 and r["iterations"] == ITERS
        assert all(math.isfinite(r["metrics"][k]) for k in ("psnr", "ssim", "lpips"))
        images = sorted((Path(r["data"]) / "images").iterdir())  # llff-data's views, in file order
        baseline = constant_image_psnr(*([images[i] for i in r["split"][part]] for part in ("train", "test")))
        print(f"{r['method']}: the training views' mean colour {baseline:.2f} dB -> {r['metrics']['psnr']:.2f} dB")
        assert r["metrics"]["psnr"] >= baseline + TRAINED_MARGIN_DB
        assert r["card"] == "cpu" and r["peak_gpu_mb"] is None and r["wall_s"] > 0 and r["segments"] == 1
        assert r["git_commit"] == "unknown" or len(r["git_commit"]) == 40
        # What can move the figures between machines is named: the CPU's vector unit and the packages' versions.
        assert r["cpu"].endswith(torch.backends.cpu.get_cpu_capability())
        assert r["packages"]["torch"] == importlib.metadata.version("torch")
        assert r["packages"]["nerfstudio"] == importlib.metadata.version("nerfstudio")
        assert r["omp_num_threads"] == os.environ.get("OMP_NUM_THREADS")  # one job at a time: the threads are not set
        assert len(r["split"]["train"]) == 4 and not set(r["split"]["train"]) & set(r["split"]["test"])
    assert plain["split"] == full["split"]
    shared = lambda r: {k: v for k, v in r["overrides"].items() if not k.startswith(schema.RRO + ".")}  # noqa: E731
    assert shared(plain) == shared(full)
    # The refinement round happened and was timed; plain 3DGS has none.
    assert full["refine_rounds"] == 1 and 0 < full["refine_s"] < full["wall_s"]
    assert plain["refine_rounds"] is None and plain["refine_s"] is None


def test_per_run_images_are_small_pngs(bench):
    plain, full = schema.read_records(bench["results"])
    base = bench["results"].parent
    assert plain["images"]["cdw_mask"] is None
    for key in ("render", "gt", "cdw_mask", "pseudo_view"):
        with Image.open(base / full["images"][key]) as image:
            assert image.size[0] <= 256 and image.size[1] > 0
    with Image.open(base / plain["images"]["render"]) as a, Image.open(base / plain["images"]["gt"]) as b:
        assert a.size == b.size == (80, 60)


def test_finished_runs_are_skipped_when_run_again(bench):
    again = run(bench["cmd"], timeout=HANG_S)
    assert "2 already in" in again.stdout and "0 to do" in again.stdout
    assert len(schema.read_records(bench["results"])) == 2


def test_report_renders_table_and_grid_from_the_bundle(bench):
    bundle = bench["results"].parent / "bundle.tar"
    with tarfile.open(bundle) as tar:
        names = tar.getnames()
    assert "results.jsonl" in names and sum(n.endswith(".png") for n in names) == 5
    out = bench["root"] / "docs" / "results.md"
    run([sys.executable, "-m", "dualdiff3d_ns.jobs.benchmarks.report", str(bundle), "--out", str(out)], timeout=HANG_S)
    text = out.read_text()
    assert "## CPU" in text and "## GPU" not in text  # a CPU run sits under its own heading
    table = text.split("### Main table")[1].split("###")[0]
    assert "| 3DGS (ours) |" in table and "| DualDiff3D (ours) |" in table and "*16.34*" in table
    plain, full = schema.read_records(bench["results"])
    assert f"{full['metrics']['psnr']:.2f}" in table and f"{plain['metrics']['psnr']:.2f}" in table
    with Image.open(out.parent / "results" / "grid-cpu-sample.png") as grid:
        assert grid.width > 4 * 80
    with Image.open(out.parent / "results" / "psnr-cpu.png") as plot:
        assert plot.width > 300
    print(json.dumps({"wall_s": [plain["wall_s"], full["wall_s"]], "refine_s": full["refine_s"]}))
