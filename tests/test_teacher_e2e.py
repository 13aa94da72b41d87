"""End to end on CPU (issue 21): the RRO loop fed by a tiny teacher on the sample scene, through the real harness,
ns-train and ns-eval. Teacher-fed runs end above the plain runs of the same schedule and seed, on average over three
seeds; a strongly corrupted teacher is refused (every view rejected) and the run is then the plain run exactly; the
records carry what the loop was handed and how CDW judged it, and the report tables them beside their base."""

from __future__ import annotations

import sys

import pytest

from dualdiff3d_ns.jobs.benchmarks import schema
from dualdiff3d_ns.jobs.benchmarks.report import load_inputs, write_report
from tests.conftest import BIN, HANG_S, REPO, run_cli

pytestmark = pytest.mark.slow
ITERS = 240  # 80 plain, then 8 rounds every 20 (validation every 5); the teacher trains 3 x 240
PLAIN_ITERS = 80
TINY = ["--downscale-factor", "1", "--set", "pipeline.model.rasterizer_backend=torch",
        "--set", "pipeline.model.num_downscales=0", "--set", "pipeline.model.num_random=1000",
        "--set", "pipeline.model.warmup_length=10", "--set", "pipeline.model.refine_every=10",
        "--set", "pipeline.model.sh_degree_interval=40", "--set", "pipeline.datamanager.rro.psf.num_candidates=4",
        # Random initial points: the regime this study is about, a student that its teacher clearly beats. From
        # triangulated points the 3-view student already matches the 14-view teacher here (measured 2026-12-18:
        # 26.58 vs 26.77 dB), so there would be nothing to transfer.
        "--set", "pipeline.model.init=random",
        # The position learning rate decays over the whole run, not the plain phase alone, so the pseudo-views can
        # still move the geometry (the schedule that transferred most in docs/experiments/2026-12-18-teacher-loop.md,
        # round 4). Measured 2026-12-21 with the plain phase's decay instead: the same signs but a score margin of
        # 0.05 (PSNR 16.65 vs 16.84, LPIPS 0.351 vs 0.375), too thin to say anything.
        "--set", f"optimizers.means.scheduler.max_steps={ITERS}",
        # Pseudo-views trained beside every real iteration, not instead of some, with the masked L1 alone: at 80x60
        # the real views are still gaining at every iteration and AlexNet's deeper maps are a few pixels wide, and
        # with the defaults (replace, eta 0.1) the fed rows validated 0.9-1.5 dB below their twins here
        # (docs/experiments/2026-12-24-pseudo-view-path.md, part 2; docs/experiments/2026-12-25-guard-margin.md).
        "--set", "pipeline.datamanager.rro.mixing=alongside", "--set", "pipeline.datamanager.rro.lpips_weight=0"]
SEEDS = [0, 1, 2]
"""A perfect teacher's gain at this size is of the order of what a change of machine does to one seed (plain fern at
the CPU scale: 23.98 dB on an AVX-512 VM, 24.29 on an AVX2 one, same commands), so the claims below are means over
three seeds: the PSNR margin is about half its measured mean, the LPIPS one only asks for the sign
(docs/experiments/2026-12-25-guard-margin.md)."""
PSNR_MARGIN_DB = 0.3
"""The teacher-fed rows' PSNR must beat their plain twins' by this much on average (measured 2026-12-25 on the AVX2
dev VM, the guard asking for a 0.1 dB validation gain: +0.64; per seed +0.54, +0.55, +0.84, each the RRO result)."""
LPIPS_MARGIN = 0.0
"""... and their LPIPS be lower on average (measured: −0.008; per seed −0.005, +0.001, −0.021)."""
ROWS = ["dualdiff3d-plain", "dualdiff3d-teacher", "dualdiff3d-teacher-noise-1"]


@pytest.fixture(scope="module")
def table(tmp_path_factory, lpips_weights_dir):
    root = tmp_path_factory.mktemp("teacher")
    run_cli([str(BIN / "dualdiff3d-sample"), str(root / "scenes" / "sample"), "--width", "80", "--height", "60",
             "--num-views", "16"], timeout=HANG_S, cwd=REPO)
    out = root / "out" / "results.jsonl"
    # About 10 minutes on the dev VM; HANG_S per call is sized for a slow, busy 2-core machine. The corrupted
    # teacher's row needs one seed (it is refused whole), so a second call adds seeds 1 and 2 of the two rows the
    # means are taken over: their teachers, plain and teacher-fed runs (6 runs; a teacher is per scene and seed).
    for methods, seeds in ((ROWS, SEEDS[:1]), (ROWS[:2], SEEDS[1:])):
        run_cli([sys.executable, "-m", "dualdiff3d_ns.jobs.benchmarks.sparse_view", "--data-root", str(root / "scenes"),
                 "--views", "3", "--methods", *methods, "--seeds", *map(str, seeds), "--iters", str(ITERS),
                 "--plain-iters", str(PLAIN_ITERS),
                 "--refine-every", "20", "--validate-every", "5", *TINY, "--runs-dir", str(root / "runs"), "--out",
                 str(out), "--jobs", "2"], timeout=HANG_S, cwd=REPO)
    lines = schema.read_records(out)
    records = {(r["method"], r["seed"]): r for r in lines}
    assert len(lines) == len(records) == len(ROWS) + 2 * (len(SEEDS) - 1) + len(SEEDS)  # nothing trained twice
    return {"root": root, "out": out, "records": records}


def test_the_teacher_trains_once_on_every_view_the_student_is_not_judged_on_in_the_students_frame(table):
    for seed in SEEDS:
        teacher, plain = table["records"]["teacher", seed], table["records"]["dualdiff3d-plain", seed]
        assert teacher["status"] == "ok" and teacher["iterations"] == 3 * ITERS
        judged = set(plain["split"]["test"]) | set(plain["split"]["val"])  # test views 0 and 8, two validation views
        assert len(judged) == 4 and sorted(teacher["split"]["train"]) == [i for i in range(16) if i not in judged]
        assert teacher["split"]["test"] == plain["split"]["test"] and teacher["split"]["val"] == plain["split"]["val"]
        assert teacher["overrides"]["pipeline.datamanager.dataparser.split.world_views"] == plain["split"]["train"]


def _mean_delta(table, key):
    """The teacher-fed rows minus their plain twins (same seed), averaged over SEEDS."""
    rows = table["records"]
    deltas = [rows["dualdiff3d-teacher", s]["metrics"][key] - rows["dualdiff3d-plain", s]["metrics"][key] for s in SEEDS]
    return sum(deltas) / len(deltas)


def test_teacher_fed_runs_end_above_their_plain_twins(table):
    """Above = a higher PSNR on the test views with LPIPS lower, on average over three seeds. A seed whose loop the
    guard reverted counts with Δ 0. With 160 iterations (80 plain) the same teacher bought LPIPS but no PSNR (test
    views +0.004 dB), and the guard, which now asks for a 0.1 dB validation gain, kept the plain twin on every seed;
    with 240 (80 plain) the loop has the iterations to turn pseudo-views into PSNR."""
    rows = table["records"]
    for seed in SEEDS:
        fed = rows["dualdiff3d-teacher", seed]
        assert fed["accepted_views"] > 0, seed
        info = fed["teacher"]
        assert info["corruption"] == "none" and len(info["candidates"]) == fed["accepted_views"] + fed["rejected_views"]
        assert all(c["refined_psnr"] is not None for c in info["candidates"])  # the teacher scored every candidate
    per_seed = {s: (rows["dualdiff3d-teacher", s]["metrics"], rows["dualdiff3d-plain", s]["metrics"]) for s in SEEDS}
    assert _mean_delta(table, "psnr") > PSNR_MARGIN_DB, per_seed
    assert _mean_delta(table, "lpips") < -LPIPS_MARGIN, per_seed


def test_a_strongly_corrupted_teacher_is_refused_and_the_run_is_the_plain_run(table):
    plain, bad = table["records"]["dualdiff3d-plain", 0], table["records"]["dualdiff3d-teacher-noise-1", 0]
    assert bad["accepted_views"] == 0 and bad["rejected_views"] > 0
    assert bad["final_guard"]["kept"] == "final"
    # Nothing was trained on a pseudo-view and the refiner moved no random stream: the same scene, to the bit.
    for key in ("psnr", "ssim", "lpips"):
        assert bad["metrics"][key] == plain["metrics"][key]
    assert bad["teacher"]["pseudo_psnr"] < bad["teacher"]["low_psnr"] + 10  # a real, finite score of a bad view


def test_the_report_tables_the_rows_beside_their_base_with_the_transfer_plot(table):
    report = write_report(load_inputs([table["out"]]), table["root"] / "docs" / "results.md")
    text = report.read_text()
    assert "The loop on pseudo-views of known quality" in text and "teacher + noise 1" in text
    assert (report.parent / "results" / "teacher_transfer-cpu.png").is_file()
    assert "ROC-AUC" in text
