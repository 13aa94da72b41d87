"""The benchmark report (dualdiff3d-report): paper-style means ± half the range over seeds of scene means, compared on the runs
every method finished, the paper's numbers beside ours marked as reported, the RRO overhead over plain 3DGS, and a
markdown page with a PSNR plot and per-scene image grids, from result files or GPU bundles."""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dualdiff3d_ns import paper
from dualdiff3d_ns.jobs.benchmarks import report
from dualdiff3d_ns.jobs.benchmarks import schema
from dualdiff3d_ns.jobs.benchmarks.bundle import write_bundle
from dualdiff3d_ns.jobs.benchmarks.plan import resolve_method


def _record(scene, views, method, seed, psnr, wall=100.0, refine=None, images=None, **kw):
    record = {
        "schema": schema.SCHEMA_VERSION, "run_id": f"{scene}-{views}v-{method}-s{seed}", "status": "ok", "scene": scene,
        "views": views, "method": method, "label": resolve_method(method).label, "seed": seed, "iterations": 1000,
        "schedule": {}, "overrides": {}, "config_hash": "0000aaaa", "git_commit": "c" * 40, "card": "NVIDIA H100",
        "finished_at": "2026-01-02T03:04:05+00:00", "split": {"train": [1, 4, 7], "test": [0, 8]},
        "metrics": {"psnr": psnr, "ssim": psnr / 40, "lpips": 1 - psnr / 40}, "wall_s": wall, "train_s": wall - 5,
        "step_ms": 1.0, "segments": 1, "peak_gpu_mb": 2048.0, "refine_s": refine, "refine_rounds": 15 if refine else None,
        "rollbacks": 1 if refine else None, "images": images or {k: None for k in schema.IMAGE_KEYS},
    }
    record.update(kw)
    schema.validate_record(record)
    return record


def test_cells_are_means_over_scenes_then_mean_and_half_range_over_seeds():
    psnr = {("fern", 0): 14.0, ("fern", 1): 15.0, ("flower", 0): 16.0, ("flower", 1): 19.0}
    records = [_record(s, 3, "dualdiff3d", seed, v) for (s, seed), v in psnr.items()]
    cell = report.aggregate(records, ["dualdiff3d"], 3)["dualdiff3d"]
    per_seed = [np.mean([psnr[("fern", k)], psnr[("flower", k)]]) for k in (0, 1)]
    assert cell.mean["psnr"] == pytest.approx(np.mean(per_seed))
    assert cell.spread["psnr"] == pytest.approx((max(per_seed) - min(per_seed)) / 2)
    assert cell.scenes == ["fern", "flower"] and cell.seeds == [0, 1] and cell.comparable


def test_methods_are_compared_on_the_runs_they_all_finished():
    records = [_record("fern", 3, "dualdiff3d-plain", 0, 14.0), _record("flower", 3, "dualdiff3d-plain", 0, 20.0),
               _record("fern", 3, "dualdiff3d", 0, 16.0)]
    cells = report.aggregate(records, schema.MAIN_METHODS, 3)
    assert cells["dualdiff3d-plain"].mean["psnr"] == 14.0 and cells["dualdiff3d-plain"].scenes == ["fern"]
    assert report.aggregate(records, ["dualdiff3d-plain"], 3)["dualdiff3d-plain"].mean["psnr"] == 17.0


def test_main_table_puts_the_papers_numbers_beside_ours_as_reported():
    records = [_record("fern", 3, m, s, 14.0 + i + 0.5 * s) for i, m in enumerate(schema.MAIN_METHODS) for s in (0, 1)]
    table = report.main_table(records)
    rows = {line.split(" | ")[0].strip("| "): line for line in table.splitlines() if line.startswith("| ")}
    assert rows["DualDiff3D (ours)"].split(" | ")[1] == "16.25 ± 0.25"  # seeds 16.0 and 16.5: half their range
    assert report.SPREAD_NOTE in table
    for name, values in paper.LLFF_RESULTS.items():
        row = rows[f"*{name} (paper, reported)*"]
        assert all(f"*{values[v][0]:.2f}*" in row for v in (3, 6, 9))
    assert "16.34" in rows["*DualDiff3D (paper, reported)*"] and "14.11" in rows["*3DGS (paper, reported)*"]


def test_cost_table_shows_the_rro_overhead_over_plain_3dgs():
    records = [_record("fern", 3, "dualdiff3d-plain", 0, 14.0, wall=400.0),
               _record("fern", 3, "dualdiff3d", 0, 16.0, wall=480.0, refine=60.0),
               _record("fern", 3, "dualdiff3d-difix", 0, 15.0, wall=600.0, refine=100.0)]
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in report.cost_table(records).splitlines()}
    assert rows["DualDiff3D"][8] == "1.20× ✓"  # 480 / 400, within the 1.3x goal
    assert rows["Difix-mode"][8] == "1.50×"
    assert rows["DualDiff3D"][6] == "1m00s (12%)" and rows["DualDiff3D"][3] == "8m00s"
    assert rows["*DualDiff3D (paper, reported)*"][3] == "*10m40s*"


def test_ablation_table_only_with_ablation_runs():
    main = [_record("fern", 3, "dualdiff3d", 0, 16.0)]
    assert report.ablation_table(main) is None
    records = main + [_record("fern", 3, v.preset, 0, 15.0 + 0.1 * i) for i, v in enumerate(schema.ABLATION)]
    table = report.ablation_table(records)
    d_ours = next(line for line in table.splitlines() if line.startswith("| (d) |"))
    d_full = next(v for v in schema.ABLATION if v.variant == "d" and v.refiner == "dualdiff")
    assert d_ours.split(" | ")[3] == f"{15.0 + 0.1 * schema.ABLATION.index(d_full):.2f}"
    assert "*16.34*" in table and "*15.21*" in table


def _png(path: Path, colour, size=(24, 18)) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, colour).save(path)
    return f"{path.parent.name}/{path.name}"


def test_report_renders_table_plot_and_grids_from_results_or_a_bundle(tmp_path):
    results = tmp_path / "bench" / "results.jsonl"
    images = results.parent / "results-images"
    records = []
    for scene in ("fern", "flower"):
        gt = _png(images / f"{scene}-gt.png", (200, 10, 10))
        for views in (3, 6):
            for i, method in enumerate(schema.MAIN_METHODS):
                names = {"render": _png(images / f"{scene}-{views}-{method}.png", (10, 40 * i, 10)), "gt": gt,
                         "cdw_mask": None, "pseudo_view": None}
                if method != "dualdiff3d-plain":
                    names["cdw_mask"] = _png(images / f"{scene}-{views}-{method}-m.png", (128, 128, 128))
                    names["pseudo_view"] = _png(images / f"{scene}-{views}-{method}-p.png", (0, 0, 200))
                records.append(_record(scene, views, method, 0, 14.0 + i + views, images=names, cdw_step=900))
    failed = {k: v for k, v in _record("fern", 9, "dualdiff3d", 0, 1.0).items() if k not in schema.OK_FIELDS}
    results.write_text("\n".join(json.dumps(r) for r in records + [dict(failed, status="error", error="boom")]) + "\n")

    out = report.write_report(report.load_inputs([results]), tmp_path / "docs" / "results.md")
    text = out.read_text()
    assert "## GPU (gsplat)" in text and "## CPU" not in text
    assert "### Main table" in text and "(paper, reported)" in text and "### Cost" in text and "### Every row" in text
    assert "boom" in text  # the failed run is listed
    for name in ("psnr_vs_views-gpu.png", "grid-gpu-fern.png", "grid-gpu-flower.png", "psnr-gpu.png"):
        assert f"results/{name}" in text
        with Image.open(out.parent / "results" / name) as image:
            assert image.width > 300 and image.height > 150
    # The grid shows the saved images: the ground-truth red of the test view is in it.
    grid = np.asarray(Image.open(out.parent / "results" / "grid-gpu-fern.png").convert("RGB")).reshape(-1, 3)
    assert ((grid[:, 0] == 200) & (grid[:, 1] == 10) & (grid[:, 2] == 10)).sum() > 50

    bundle = write_bundle(results, tmp_path / "bundle.tar")
    with tarfile.open(bundle) as tar:
        assert "results.jsonl" in tar.getnames() and any(n.startswith("results-images/") for n in tar.getnames())
    from_bundle = report.load_inputs([bundle])
    from_files = report.load_inputs([results])
    assert from_bundle.records == from_files.records and from_bundle.images.keys() == from_files.images.keys()
    assert report.main([str(bundle), "--out", str(tmp_path / "b" / "results.md")]) == 0


def test_the_report_reads_records_without_importing_the_harness():
    """The harness and the report share schema.py; the report alone loads no module of the harness."""
    harness = ("sparse_view", "plan", "scales", "triage", "supervise", "events", "records", "bundle")
    code = ("import sys, dualdiff3d_ns.jobs.benchmarks.report; "
            f"print([m for m in {harness!r} if 'dualdiff3d_ns.jobs.benchmarks.' + m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"


def test_cpu_and_gpu_figures_get_their_own_sections_and_rows_name_their_validation_views(tmp_path):
    guard = {"kept": "best", "final_score": 15.0, "best_score": 15.5, "best_step": 500}
    records = [
        _record("fern", 3, "dualdiff3d-plain", 0, 17.0, card="cpu", scale="cpu"),
        _record("fern", 3, "dualdiff3d-plain", 1, 17.4, card="cpu", scale="cpu"),
        _record("fern", 3, "dualdiff3d", 0, 16.5, card="cpu", scale="cpu", refine=20.0, validation_views="held-out",
                final_guard=guard, accepted_views=30, rejected_views=15),
        _record("fern", 3, "dualdiff3d", 1, 17.6, card="cpu", scale="cpu", refine=20.0, validation_views="held-out",
                final_guard=dict(guard, kept="final"), accepted_views=28, rejected_views=17),
        _record("fern", 3, "dualdiff3d-trainval", 0, 17.1, card="cpu", scale="cpu", refine=20.0,
                validation_views="train", final_guard=guard, accepted_views=30, rejected_views=15),
        _record("fern", 3, "dualdiff3d-plain", 0, 18.0),  # a GPU run of the same cell: kept apart, not replacing
    ]
    results = tmp_path / "r.jsonl"
    results.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    text = report.write_report(report.load_inputs([results]), tmp_path / "results.md").read_text()
    cpu, gpu = text.split("## GPU (gsplat)")
    assert "## CPU" in cpu and "18.00" not in cpu and "18.00" in gpu
    every, against = cpu.split("### Against its own base")
    rows = {line.split(" | ")[2]: line for line in every.splitlines() if line.startswith("| fern | 3 | ")}
    main = cpu.split("### Main table")[1]
    # One spread in every table: the main table's 3DGS cell (one scene, seeds 17.0 / 17.4) is the every-row cell.
    assert "17.20 ± 0.20" in rows["3DGS"] and "| 3DGS (ours) | 17.20 ± 0.20 |" in main
    assert "17.20 ± 0.20" in rows["3DGS"] and "none (real views only)" in rows["3DGS"] and "0/1" in rows["3DGS"]
    assert "held-out" in rows["DualDiff3D"] and "best, final" in rows["DualDiff3D"] and "30 / 15 + 28 / 17" in rows["DualDiff3D"]
    assert "| train |" in rows["DualDiff3D (val: train)"]
    base = next(line for line in against.splitlines() if line.startswith("| fern | DualDiff3D | 3DGS"))
    # seed 0: 16.5 - 17.0 = -0.5, seed 1: 17.6 - 17.4 = +0.2 -> mean -0.15 ± 0.35, below on one seed
    assert "-0.15 ± 0.35" in base and "1 of 2 seeds" in base


def test_a_run_is_named_by_how_it_was_initialised():
    """Runs that differ only in their init are told apart by name: the random one bare, the others -init-<x>."""
    from dualdiff3d_ns.jobs.benchmarks.init_report import init_table, normalised

    def rec(method, init, psnr, lpips, label="3DGS"):
        return {"method": method, "label": label, "scene": "fern", "views": 3, "seed": 0, "iterations": 600,
                "initialisation": None if init is None else {"method": init, "points": 9, "used_points": 9,
                                                             "random_points": 1, "seconds": 1.0},
                "metrics": {"psnr": psnr, "ssim": 0.5, "lpips": lpips}, "status": "ok"}

    new_default = rec("dualdiff3d-plain", "stereo", 24.0, 0.10)  # after the default became triangulated
    paper = rec("dualdiff3d-plain-init-random", None, 17.0, 0.35, label="3DGS, init random")
    assert normalised([new_default])[0]["method"] == "dualdiff3d-plain"  # alone: a run keeps its name
    named, random_run = normalised([new_default, paper])  # beside a random twin: the names say the init
    assert named["method"] == "dualdiff3d-plain-init-stereo" and named["label"] == "3DGS, init stereo"
    assert random_run["method"] == "dualdiff3d-plain" and random_run["label"] == "3DGS"
    table = init_table([named, random_run])
    assert "| fern | 3 | dualdiff3d-plain | 0 | stereo | 9 + 1 (of 9) | 1.0 | 24.00 | 0.500 | 0.100 | +7.00 | -0.250 |" in table
