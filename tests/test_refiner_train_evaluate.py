"""Refiner evaluation (the paper's refinement table, issue 6): held-out triplets scored with ns-eval's metrics for
the degraded renders and for each refiner, in JSON, markdown and an example grid."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from dualdiff3d_ns.refiner import save_refiner
from dualdiff3d_ns.refiner.testing import tiny_refiner
from dualdiff3d_ns.refiner.train import TripletDataset
from dualdiff3d_ns.refiner.train.evaluate import DEGRADED, EvalConfigError, RefinerEvalConfig, evaluate, main, parse_refiners
from tests.test_refiner_train_trainer import SIZE, triplet_dir  # noqa: F401 - the shared triplet fixture

torch.set_num_threads(1)


@pytest.fixture()
def checkpoints(tmp_path):
    dual = save_refiner(tiny_refiner(seed=1), tmp_path / "dual")
    difix = save_refiner(tiny_refiner(seed=2, mode="difix"), tmp_path / "difix")
    return dual, difix


def test_degraded_row_is_the_psnr_of_the_stored_renders(triplet_dir, checkpoints, tmp_path, lpips_weights_dir):
    dual, difix = checkpoints
    config = RefinerEvalConfig(triplets=triplet_dir, refiners=[f"dual={dual}", f"difix={difix}"], num_samples=2,
                               out_json=tmp_path / "eval.json", out_md=tmp_path / "eval.md", grid=tmp_path / "grid.png",
                               num_examples=3, device="cpu")
    results = evaluate(config)
    data = TripletDataset(triplet_dir, "eval")
    psnrs = [float(10 * torch.log10(1 / torch.mean((it["rendered"] - it["target"]) ** 2)))
             for it in (data[i] for i in range(len(data)))]
    degraded = results["methods"][DEGRADED]["all"]
    assert degraded["n"] == len(data) == 6
    assert degraded["psnr"] == pytest.approx(float(np.mean(psnrs)), abs=1e-3)
    assert set(results["methods"]) == {DEGRADED, "dual", "difix"}
    assert results["refiners"]["difix"]["mode"] == "difix" and results["refiners"]["dual"]["mode"] == "dualdiff"
    # Every method is scored per training-view count too (all triplets here come from 3-view runs).
    assert all(list(m["by_views"]) == ["3"] for m in results["methods"].values())
    assert json.loads((tmp_path / "eval.json").read_text())["methods"]["dual"]["all"]["n"] == 6
    table = (tmp_path / "eval.md").read_text()
    assert "| dual | all | 6 |" in table and "| difix | 3 | 6 |" in table
    # Grid: 3 example rows x (rendered, dual, difix, ground truth, reference) columns.
    assert Image.open(tmp_path / "grid.png").size == (5 * SIZE, 3 * SIZE)


def test_same_seed_same_scores(triplet_dir, checkpoints, lpips_weights_dir):
    dual, _ = checkpoints
    config = RefinerEvalConfig(triplets=triplet_dir, refiners=[f"dual={dual}"], num_samples=2, device="cpu")
    first, second = evaluate(config), evaluate(config)
    assert first["methods"]["dual"] == second["methods"]["dual"]


def test_bad_refiner_entries_give_one_clear_error(triplet_dir, tmp_path, capsys):
    with pytest.raises(EvalConfigError, match="NAME=PATH"):
        parse_refiners(["just-a-path"])
    with pytest.raises(EvalConfigError, match="duplicate"):
        parse_refiners(["a=x", "a=y"])
    assert parse_refiners(["shipped=default", "e=embedded"]) == [("shipped", "embedded"), ("e", "embedded")]
    assert main(["--triplets", str(triplet_dir), "--refiners", f"x={tmp_path / 'missing'}", "--device", "cpu"]) == 2
    assert "dualdiff3d-eval-refiner: error:" in capsys.readouterr().err
