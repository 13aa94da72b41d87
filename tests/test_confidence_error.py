"""Confidence against error (`dualdiff3d-confidence`, issue 11 item 7): the job reloads each triplet run, refines its
views and measures CDW's terms against the refined views' per-pixel error, deterministically and read-only."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from dualdiff3d_ns.jobs.benchmarks.confidence import ConfidenceErrorConfig, _rank_correlation, measure_confidence
from dualdiff3d_ns.jobs.make_triplets import TripletsConfig, make_triplets
from dualdiff3d_ns.refiner.loading import save_refiner
from dualdiff3d_ns.refiner.testing import tiny_refiner
from dualdiff3d_ns.refiner.train.triplets import TripletsError

pytestmark = pytest.mark.usefixtures("one_cpu_thread")


def _made_with(out_dir: Path, **changes) -> TripletsConfig:
    settings = dict(procedural_scenes=1, procedural_views=10, procedural_size=[48, 36], out_dir=out_dir,
                    view_counts=[3], iterations=20, rasterizer_backend="torch", downscale_factor=1,
                    model_overrides={"pipeline.model.num_random": "300", "pipeline.model.num_downscales": "0",
                                     "pipeline.model.sh_degree": "0"})
    settings.update(changes)
    return TripletsConfig(**settings)


@pytest.fixture(scope="module")
def triplets(tmp_path_factory, one_cpu_thread):
    """Leave-one-out triplets of one procedural scene and a tiny refiner, made once for the module's tests."""
    root = tmp_path_factory.mktemp("confidence")
    made_with = _made_with(root / "trip", leave_one_out=True)
    manifest = make_triplets(made_with)
    refiner = root / "refiner"
    save_refiner(tiny_refiner(seed=0), refiner)
    return made_with, manifest, refiner


def _snapshot(folder: Path):
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def _average_ranks(x: torch.Tensor) -> torch.Tensor:
    """1-based ranks, tied values sharing the mean of their ranks (float64 throughout)."""
    ranks = torch.empty_like(x, dtype=torch.float64)
    ranks[x.argsort(stable=True)] = torch.arange(1, len(x) + 1, dtype=torch.float64)
    _, inverse = torch.unique(x, return_inverse=True)
    sums = torch.zeros(int(inverse.max()) + 1, dtype=torch.float64).scatter_add_(0, inverse, ranks)
    return (sums / torch.bincount(inverse).double())[inverse]


def test_rank_correlation_orders_confidence_against_error():
    error = torch.tensor([0.1, 0.2, 0.3, 0.4])
    assert _rank_correlation(torch.tensor([0.9, 0.8, 0.5, 0.1]), error) == pytest.approx(1.0)
    assert _rank_correlation(torch.tensor([0.1, 0.5, 0.8, 0.9]), error) == pytest.approx(-1.0)
    assert math.isnan(_rank_correlation(torch.ones(4), error))  # a constant term carries no information
    # 10^5 tied values (C_proj is 0 wherever nothing reprojects): average ranks, no integer overflow.
    g = torch.Generator().manual_seed(0)
    confidence = torch.rand(200_000, generator=g, dtype=torch.float64)
    confidence[:100_000] = 0.0
    error = 1 - confidence + 0.5 * torch.rand(200_000, generator=g, dtype=torch.float64)
    rc, re = _average_ranks(confidence), _average_ranks(-error)
    pearson = float(((rc - rc.mean()) * (re - re.mean())).mean() / (rc.std(unbiased=False) * re.std(unbiased=False)))
    assert _rank_correlation(confidence, error) == pytest.approx(pearson, abs=1e-9)


def test_confidence_job_measures_every_view_deterministically_and_writes_nothing_in_the_triplets(triplets, tmp_path):
    made_with, manifest, refiner = triplets
    before = _snapshot(made_with.out_dir)
    config = ConfidenceErrorConfig(triplets=manifest.parent, made_with=made_with, refiner=refiner,
                                   noise_strengths=[0.0, 0.5], num_samples=2, thresholds=[0.0, 0.5, 1.01],
                                   out_json=tmp_path / "out.json")
    out = measure_confidence(config)
    assert _snapshot(made_with.out_dir) == before
    assert out["num_views"] == 3  # one left-out training view per leave-one-out run
    for result in out["results"]:
        assert set(result["rank_correlation"]) == {"c_var", "c_diff", "c_proj", "M"}
        assert all(math.isnan(r) or -1 <= r <= 1 for r in result["rank_correlation"].values())
        first, _, last = result["thresholds"]
        assert first["kept_fraction"] == 1.0 and last["kept_fraction"] == 0.0
        assert first["error_kept"] == pytest.approx(result["error_refined"])
        assert result["views"]["accepted"] + result["views"]["rejected"] == 3
        assert all(0.0 <= v <= 1.0 for v in result["term_means"].values())
    assert out["results"][0]["term_means"] != out["results"][1]["term_means"]  # the noise strength is applied
    again = measure_confidence(config.__class__(**{**config.__dict__, "out_json": None}))
    assert json.dumps(again["results"]) == json.dumps(out["results"])  # (NaN != NaN as floats)


def test_settings_that_do_not_reproduce_the_stored_renders_are_one_error(triplets):
    made_with, manifest, refiner = triplets
    wrong = _made_with(made_with.out_dir, leave_one_out=True, downscale_factor=2)
    with pytest.raises(TripletsError, match="does not reproduce the stored render"):
        measure_confidence(ConfidenceErrorConfig(triplets=manifest.parent, made_with=wrong, refiner=refiner,
                                                 noise_strengths=[0.0], num_samples=1))
