"""End to end on CPU: ``ns-train dualdiff3d`` on the sample scene runs several refinement rounds with the tiny
refiner, logs every decision, writes the pool and RRO state into its checkpoints (never the refiner), resumes from a
mid-RRO checkpoint with the same pool and goes on with the rounds, and ``ns-eval`` evaluates the result."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List

import pytest
import torch
import yaml

from dualdiff3d_ns.checkpoints import checkpoint_file_name
from tests.conftest import BIN, SAMPLE_SCENE_DATA, constant_image_psnr, run_cli as run

pytestmark = pytest.mark.slow

ITERS, MID = 100, 50  # rounds at 40, 60, 80; a checkpoint at 50, inside round 0's validation window
FLAGS = [
    "--vis", "tensorboard", "--logging.steps-per-log", "1",
    "--steps-per-eval-image", "1000", "--steps-per-eval-all-images", "100000",
    "--save-only-latest-checkpoint", "False",
    # nerfstudio's "cpu" image cache pins memory, which needs a CUDA driver; "gpu" means the training device.
    "--pipeline.datamanager.cache-images", "gpu",
    "--pipeline.model.rasterizer-backend", "torch", "--pipeline.model.num-downscales", "0",
    "--pipeline.model.num-random", "2000", "--pipeline.model.warmup-length", "30",
    "--pipeline.model.refine-every", "15", "--pipeline.model.sh-degree-interval", "50",
    "--pipeline.model.stop-split-at", "80", "--optimizers.means.scheduler.max-steps", str(ITERS),
    "--pipeline.datamanager.rro.refine-start", "40", "--pipeline.datamanager.rro.refine-every", "20",
    "--pipeline.datamanager.rro.validate-every", "5", "--pipeline.datamanager.rro.psf.num-candidates", "3",
    "--pipeline.datamanager.rro.num-refine-samples", "2",
    # The refiner is conftest's fast tiny stand-in, which refines nothing: the filters are loosened so that its
    # views enter the pool and exercise the confidence-weighted loss.
    "--pipeline.datamanager.rro.cdw.pixel-threshold", "0.1",
    "--pipeline.datamanager.rro.cdw.min-mean-confidence", "0.1",
    "--pipeline.datamanager.rro.cdw.min-kept-fraction", "0.1",
]
DATA = SAMPLE_SCENE_DATA
TRAINED_MARGIN_DB = 3.0
"""What the 100-iteration run must gain on the test views over the training views' mean colour (a model that learned
only the average colour), as ns-eval reports it (measured 2026-12-22: 15.15 -> 28.50 dB)."""


def ns_train(workdir: Path, data: Path, refiner: Path, timestamp: str, iters: int, extra: List[str]) -> Path:
    cmd = [str(BIN / "ns-train"), "dualdiff3d", "--data", str(data), "--output-dir", str(workdir / "outputs"),
           "--experiment-name", "rro", "--timestamp", timestamp, "--max-num-iterations", str(iters),
           "--steps-per-save", str(MID), "--pipeline.datamanager.rro.refiner-weights", str(refiner), *FLAGS, *extra,
           *DATA]
    run(cmd, cwd=workdir)  # conftest.HANG_S: a limit that catches a hang, not a slow machine
    return workdir / "outputs" / "rro" / "dualdiff3d" / timestamp


def checkpoint(run_dir: Path, step: int) -> dict:
    return torch.load(run_dir / "nerfstudio_models" / checkpoint_file_name(step), map_location="cpu", weights_only=False)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("rro-e2e")


@pytest.fixture(scope="module")
def trained(workdir, sample_scene, loop_refiner, lpips_weights_dir) -> Path:
    return ns_train(workdir, sample_scene, loop_refiner, "full", ITERS, [])


def test_training_runs_refinement_rounds_and_logs_every_decision(trained):
    summary = json.loads((trained / "rro_summary.json").read_text())
    assert summary["rounds"] == 3 and summary["rounds_skipped"] == 0
    assert summary["validation_views"] == "held-out"  # the sample scene has views that are neither train nor test
    split = json.loads((trained / "sparse_split.json").read_text())
    assert not set(split["val"]) & set(split["test"]) and not set(split["val"]) & set(split["train"])
    events = [json.loads(line) for line in (trained / "rro_log.jsonl").read_text().splitlines()]
    decisions = [e for e in events if e["event"] == "decision"]
    assert len(decisions) == 3 * 3 == summary["accepted_views"] + summary["rejected_views"]
    assert summary["accepted_views"] > 0
    for d in decisions:
        assert {"mean_confidence", "kept_fraction", "projected_fraction", "mean_c_var", "mean_c_diff", "mean_c_proj",
                "reason", "reference"} <= d.keys()
        assert d["reference"] in range(6)  # references are training views
    validations = [e["step"] for e in events if e["event"] == "validation"]
    assert validations == list(range(40, ITERS, 5))
    rollbacks = [e for e in events if e["event"] == "rollback"]
    assert len(rollbacks) == summary["rollbacks"]
    # The final guard ran once, after the last iteration, and kept the better of the last and the best validated
    # scene; the final checkpoint holds what it kept (validated again here from the logged numbers).
    guards = [e for e in events if e["event"] == "final_guard"]
    twins = [e for e in events if e["event"] == "plain_twin"]
    assert len(guards) == 1 and {k: v for k, v in summary["final_guard"].items() if k != "plain_twin"} == {
        k: v for k, v in guards[0].items() if k != "event"}
    # Views were accepted, so the plain continuation was trained too and the better-validating scene kept.
    assert len(twins) == 1 and summary["final_guard"]["plain_twin"] == {k: v for k, v in twins[0].items() if k != "event"}
    twin = twins[0]  # the RRO result is kept only with a higher score, 0.1 dB more PSNR and at most 0.01 more LPIPS
    assert twin["rro_lpips"] is not None and twin["twin_lpips"] is not None  # the sample scene is LPIPS-sized
    loses = (twin["twin_score"] >= twin["rro_score"] or twin["rro_psnr"] - twin["twin_psnr"] < 0.1
             or twin["rro_lpips"] - twin["twin_lpips"] > 0.01)
    assert twin["kept"] == ("plain twin" if loses else "rro") and "0.1 dB" in twin["rule"]
    assert twin["rro_score"] == pytest.approx(twin["rro_psnr"] - 10 * twin["rro_lpips"])
    guard = guards[0]
    assert guard["kept"] == ("best" if guard["final_score"] < guard["best_score"] else "final")
    assert guard["best_score"] >= max(e["score"] for e in events if e["event"] == "validation" and e["step"] == 40)


def test_tensorboard_shows_rounds_images_and_the_pseudo_view_loss(trained):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(next(trained.glob("events.out.tfevents.*"))), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    scalars, images = set(acc.Tags()["scalars"]), set(acc.Tags()["images"])
    assert {"RRO/validation_psnr", "RRO/accepted_views", "RRO/rejected_views", "RRO/kept_pixels", "RRO/pool_size"} <= scalars
    assert "Train Loss Dict/pseudo_l1" in scalars and "Train Loss Dict/pseudo_lpips" in scalars
    for name in ("low_quality_render", "refined", "reference", "M", "c_var", "c_diff", "c_proj"):
        assert f"RRO/view_0/{name}" in images


def test_checkpoints_hold_the_pool_and_rro_state_but_not_the_refiner(trained, loop_refiner):
    state = checkpoint(trained, MID)["pipeline"]
    extra = state["datamanager._extra_state"]
    pool, loop = extra["pool"], extra["loop"]
    assert loop["rounds_done"] == [0] and len(pool["images"]) == len(pool["confidence_masks"]) == pool["rounds"].numel()
    assert loop["rollback_state"]["round"] == 0 and loop["rollback_state"]["step"] == 40
    assert loop["refiner"] == {"weights": str(loop_refiner), "mode": "dualdiff"}  # referenced by where it lives
    assert all(k.startswith("_model.") or k.startswith("datamanager.") for k in state)
    assert not any("unet" in k or "vae" in k or "refiner" in k for k in state)


def test_resume_from_a_mid_rro_checkpoint_restores_the_pool_and_continues_rounds(workdir, sample_scene, trained,
                                                                                 loop_refiner):
    from nerfstudio.engine.trainer import TrainerConfig

    saved = checkpoint(trained, MID)["pipeline"]["datamanager._extra_state"]
    config: TrainerConfig = yaml.load((trained / "config.yml").read_text(), Loader=yaml.Loader)
    config.load_dir = trained / "nerfstudio_models"
    config.load_step = MID
    config.vis = "tensorboard"
    config.output_dir = workdir / "resume-check"
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    datamanager = trainer.pipeline.datamanager
    restored = datamanager.pool.state_dict()
    assert len(restored["images"]) == len(saved["pool"]["images"])
    for key in ("camera_to_worlds", "intrinsics", "rounds", "reference_indices"):
        assert torch.equal(restored[key], saved["pool"][key])
    assert all(torch.equal(a, b) for a, b in zip(restored["images"], saved["pool"]["images"]))
    assert all(torch.equal(a, b) for a, b in zip(restored["confidence_masks"], saved["pool"]["confidence_masks"]))
    loop = datamanager.rro_loop
    assert loop.rounds_done == [0] and loop.cache.has_state and loop.history == saved["loop"]["history"]
    # nerfstudio builds the optimizers before loading, and splatfacto's load_state_dict makes new Parameters: the
    # loop's first callback points the optimizers back at the Parameters the model renders.
    model, optimizers = trainer.pipeline.model, trainer.optimizers
    loop.before_iteration(MID + 1, model, optimizers)
    for name, param in model.gauss_params.items():
        assert optimizers.optimizers[name].param_groups[0]["params"][0] is param

    resumed = ns_train(workdir, sample_scene, loop_refiner, "resumed", ITERS - MID - 1,
                       ["--load-dir", str(trained / "nerfstudio_models"), "--load-step", str(MID)])
    summary = json.loads((resumed / "rro_summary.json").read_text())
    assert [h["round"] for h in summary["history"]] == [0, 1, 2]  # round 0 from the checkpoint, 1 and 2 after
    assert [h["step"] for h in summary["history"]] == [40, 60, 80]


def test_ns_eval_evaluates_the_refined_scene_and_the_summary_picture_shows_it(workdir, sample_scene, trained):
    out = workdir / "eval.json"
    renders = workdir / "renders"
    run([str(BIN / "ns-eval"), "--load-config", str(trained / "config.yml"), "--output-path", str(out),
         "--render-output-path", str(renders)], timeout=600, cwd=workdir)
    results = json.loads(out.read_text())["results"]
    assert {"psnr", "ssim", "lpips"} <= results.keys()
    split = json.loads((trained / "sparse_split.json").read_text())
    images = sorted((sample_scene / "images").iterdir())
    baseline = constant_image_psnr(*([images[i] for i in split[part]] for part in ("train", "test")))
    print(f"rro e2e: the training views' mean colour {baseline:.2f} dB -> ns-eval {results['psnr']:.2f} dB")
    assert results["psnr"] >= baseline + TRAINED_MARGIN_DB
    # The README demo's last step: one picture (test view gt | render; a pseudo-view I_low | I_refine | M).
    picture = workdir / "summary.png"
    printed = run([str(BIN / "dualdiff3d-summary"), str(trained), "--eval", str(out), "--renders", str(renders),
                   "--out", str(picture)], timeout=300, cwd=workdir)
    assert str(picture) in printed.stdout
    from PIL import Image

    with Image.open(picture) as image:
        assert image.width >= 900 and image.height >= 500
