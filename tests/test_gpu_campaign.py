"""CPU dry run of the GPU campaign (issue 15): every step runs at tiny sizes, packs its folder into <step>.tar with a
status file, the tars unpack into the state folder (less the command logs), and a second call skips every committed
step. The refiner steps (f: leave-one-scene-out, g: scene adaptation) run their stages in order, score every
complete checkpoint and bring back the step's large files beside the tars. Steps c, d and e only plan their harness
runs there (step b trains DualDiff3D through the same code path)."""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from benchmarks import gpu_campaign as gc
from tests.conftest import HANG_S, constant_image_psnr

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TRAINED_MARGIN_DB = 2.0
"""What step b's 40-iteration dualdiff3d run must gain over the training views' mean colour on the test views
(measured: 18.63 dB against 15.21 dB)."""


def campaign(root: Path, out: str, taef2: Path, refiner: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "benchmarks/gpu_campaign.py", "--tiny", "--data-root", str(root / "scenes"),
           "--refiner-weights", str(refiner),
           "--out", str(root / out), "--state-dir", str(root / "state"), "--work-dir", str(root / f"work-{out}"),
           "--runs-dir", str(root / "runs"), "--taef2-dir", str(taef2), "--deadline-minutes", str(HANG_S / 60)]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=HANG_S + 600)


def test_tiny_campaign_runs_every_step_packs_it_and_skips_it_once_committed(tmp_path, loop_refiner,
                                                                           lpips_weights_dir):
    subprocess.run([str(BIN / "dualdiff3d-sample"), str(tmp_path / "scenes" / "sample"), "--width", "80", "--height",
                    "60", "--num-views", "16"], check=True, capture_output=True, timeout=HANG_S)
    taef2 = lpips_weights_dir / "taef2"
    first = campaign(tmp_path, "out1", taef2, loop_refiner)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-3000:]
    status = json.loads((tmp_path / "out1" / "campaign.json").read_text())["steps"]
    assert {k: v["status"] for k, v in status.items()} == {s: "done" for s in "asbcdefgp"}
    assert status["b"]["shared_gpu"] and not status["a"]["shared_gpu"]
    assert list(status["f"]["stages"]) == ["triplets", "train", "eval"]
    assert list(status["g"]["stages"]) == ["triplets", "adapt", "adapt-rest", "eval"]
    with tarfile.open(tmp_path / "out1" / "a.tar") as tar:
        names = set(tar.getnames())
    assert {"a/refiner_latency.json", "a/DONE", "a/step.json", "a/logs/run-cmd0.log"} <= names
    # f: the held-out fold scored with the untrained base and every complete checkpoint of its training (4 steps,
    # saved every 2); the all-scenes refiner's checkpoints back in float16 beside the tars.
    for step, run_id in (("c", "sample-3v-dualdiff3d-s0"), ("d", "sample-3v-dropgaussian-dualdiff3d-s0"),
                         ("e", "sample-3v-dualdiff3d-s0")):
        with tarfile.open(tmp_path / "out1" / f"{step}.tar") as tar:
            planned = tar.extractfile(f"{step}/logs/run-cmd0.log").read().decode()
        assert "1 to do" in planned and f"1/1 {run_id}" in planned and "$ " in planned, planned[-2000:]
    with tarfile.open(tmp_path / "out1" / "f.tar") as tar:
        loso = json.loads(tar.extractfile("f/loso_fern.json").read())
        assert "f/manifest_flower-0.json" in tar.getnames()
    assert {"autoencoder", "dualdiff-2", "dualdiff-4"} <= set(loso["methods"]), loso.keys()
    assert sorted(p.name for p in (tmp_path / "out1" / "f-files").iterdir()) == [
        "all_step-2.tar", "all_step-4.tar", "triplets_fern.tar"]
    with tarfile.open(tmp_path / "out1" / "f-files" / "all_step-4.tar") as tar:
        tar.extractall(tmp_path / "half")
    weights = load_file(tmp_path / "half" / "step-4" / "model.safetensors")
    assert {v.dtype for v in weights.values() if v.is_floating_point()} == {torch.float16}
    # g: the adaptation recipe's DualDiff run (every checkpoint) and the Difix-mode one (its last), scored.
    with tarfile.open(tmp_path / "out1" / "g.tar") as tar:
        adapt = json.loads(tar.extractfile("g/eval_fern.json").read())
    assert {"autoencoder", "dualdiff-2", "dualdiff-4", "difix-4"} <= set(adapt["methods"]), adapt.keys()
    with tarfile.open(tmp_path / "out1" / "b.tar") as tar:
        lines = tar.extractfile("b/fern-dualdiff3d.jsonl").read().decode().splitlines()
    record = json.loads(lines[-1])
    assert record["status"] == "ok" and record["method"] == "dualdiff3d"
    images = sorted((Path(record["data"]) / "images").iterdir())  # llff-data's views, in file order
    baseline = constant_image_psnr(*([images[i] for i in record["split"][part]] for part in ("train", "test")))
    print(f"tiny campaign, sample scene: the training views' mean colour {baseline:.2f} dB -> dualdiff3d "
          f"{record['metrics']['psnr']:.2f} dB")
    assert record["metrics"]["psnr"] >= baseline + TRAINED_MARGIN_DB

    assert gc.unpack(tmp_path / "out1", tmp_path / "state") == sorted("asbcdefgp")
    assert (tmp_path / "state" / "d" / "DONE").is_file() and (tmp_path / "state" / "g" / "eval_fern.md").is_file()
    assert not list((tmp_path / "state").rglob("*.log"))  # the logs stay in the tars
    second = campaign(tmp_path, "out2", taef2, loop_refiner)
    assert second.returncode == 0, second.stdout[-3000:]
    status = json.loads((tmp_path / "out2" / "campaign.json").read_text())["steps"]
    assert all(v["status"] == "done earlier (committed)" for v in status.values())
    assert sorted(p.name for p in (tmp_path / "out2").iterdir()) == ["campaign.json"]


def test_the_refiner_steps_command_lines_parse_back_to_the_packages_recipes():
    """Steps f and g take their recipes from the package's config objects (no restated values): the flags they pass
    are exactly the difference from each CLI's defaults, and parse back to the same config."""
    import tyro

    from dualdiff3d_ns.jobs.adapt_refiner import AdaptRefinerConfig
    from dualdiff3d_ns.jobs.make_triplets import TripletsConfig
    from dualdiff3d_ns.refiner.train.trainer import RefinerTrainConfig

    size = gc.adapt_sizes(tiny=False)[0]
    recipe = gc.adaptation_recipe(size)
    assert (recipe.max_steps, recipe.crop_size, recipe.image_residual) == (200, 64, True)
    assert (recipe.lr, recipe.batch_size, recipe.loss.lambda_gram) == (AdaptRefinerConfig().train.lr,
                                                                       AdaptRefinerConfig().train.batch_size, 0.02)
    flags = gc.cli_flags(recipe)
    assert "--no-mixed-precision" in flags and "--loss.lambda-gram" in flags and "--batch-size" not in flags
    assert tyro.cli(RefinerTrainConfig, args=flags) == recipe
    triplets = TripletsConfig(scenes=[Path("fern")], view_counts=[3], iterations=800, leave_one_out=True,
                              model_overrides={k: str(v) for k, v in gc.TRIPLET_3DGS.items()})
    assert tyro.cli(TripletsConfig, args=gc.cli_flags(triplets)) == triplets
