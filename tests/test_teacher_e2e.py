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
ITERS = 160  # 80 plain, then 4 rounds every 20 (validation every 5); the teacher trains 3 x 160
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
        "--set", f"optimizers.means.scheduler.max_steps={ITERS}"]
SEEDS = [0, 1, 2]
"""A perfect teacher's gain at this size is smaller than what a change of set-up can do to one seed: the same commands
and training code gave plain 17.02 dB / LPIPS 0.405 on 2026-12-21 and 17.44 / 0.376 on 2026-12-24 (an unidentified
set-up difference: another machine, packages installed afresh), and seed 0's score margin fell from +0.48 to +0.02.
So the claims below are means over three seeds, and each margin sits about one standard error under its measured mean
(docs/experiments/2026-12-24-teacher-test-seeds.md)."""
SCORE_MARGIN = 0.1
"""The teacher-fed rows' PSNR − 10·LPIPS must beat their plain twins' by this much on average (measured 2026-12-25,
with the teacher kept off the validation views and the plain twin's loss bounds: +0.32; per seed 0.00 (seed 0 ends
as its twin: it validated 0.235 dB below it), +0.72, +0.25)."""
LPIPS_MARGIN = 0.01
"""... their LPIPS be lower by this much on average (measured: −0.032; per seed 0.000, −0.071, −0.024)."""
PSNR_COST_DB = 0.3
"""... and their PSNR fall by less than this on average (measured: +0.004; per seed 0.000, +0.008, +0.003)."""
ROWS = ["dualdiff3d-plain", "dualdiff3d-teacher", "dualdiff3d-teacher-noise-1"]


@pytest.fixture(scope="module")
def table(tmp_path_factory, lpips_weights_dir):
    root = tmp_path_factory.mktemp("teacher")
    run_cli([str(BIN / "dualdiff3d-sample"), str(root / "scenes" / "sample"), "--width", "80", "--height", "60",
             "--num-views", "16"], timeout=HANG_S, cwd=REPO)
    out = root / "out" / "results.jsonl"
    # About 12 minutes on the dev VM; HANG_S per call is sized for a slow, busy 2-core machine. The corrupted
    # teacher's row needs one seed (it is refused whole), so a second call adds seeds 1 and 2 of the two rows the
    # means are taken over: their teachers, plain and teacher-fed runs (6 runs; a teacher is per scene and seed).
    for methods, seeds in ((ROWS, SEEDS[:1]), (ROWS[:2], SEEDS[1:])):
        run_cli([sys.executable, "-m", "dualdiff3d_ns.jobs.benchmarks.sparse_view", "--data-root", str(root / "scenes"),
                 "--views", "3", "--methods", *methods, "--seeds", *map(str, seeds), "--iters", str(ITERS),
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


def _score(metrics):
    """The loop's own yardstick (rro.validation_lpips_db = 10), here on the test views: PSNR − 10·LPIPS."""
    return metrics["psnr"] - 10.0 * metrics["lpips"]


def _metric(record, key):
    return _score(record["metrics"]) if key == "score" else record["metrics"][key]


def _mean_delta(table, key):
    """The teacher-fed rows minus their plain twins (same seed), averaged over SEEDS."""
    rows = table["records"]
    deltas = [_metric(rows["dualdiff3d-teacher", s], key) - _metric(rows["dualdiff3d-plain", s], key) for s in SEEDS]
    return sum(deltas) / len(deltas)


def test_teacher_fed_runs_end_above_their_plain_twins(table):
    """Above = a higher PSNR − 10·LPIPS on the test views (the loop's own yardstick), with LPIPS lower, on average over
    three seeds. A seed whose loop the guard reverted counts with Δ 0. PSNR is *not* raised at this size: 16 pseudo-views
    of a 27–30 dB teacher in 80 iterations buy sharpness, not PSNR (docs/experiments/2026-12-21-teacher-test-regime.md;
    with 240 iterations, 120 of them plain, plain reached ~19 dB and the guard kept the plain twin on every seed:
    docs/experiments/2026-12-24-teacher-test-seeds.md). The PSNR bound keeps that cost from growing unseen; raising
    PSNR is issue 21's open target."""
    rows = table["records"]
    for seed in SEEDS:
        fed = rows["dualdiff3d-teacher", seed]
        assert fed["accepted_views"] > 0, seed
        info = fed["teacher"]
        assert info["corruption"] == "none" and len(info["candidates"]) == fed["accepted_views"] + fed["rejected_views"]
        assert all(c["refined_psnr"] is not None for c in info["candidates"])  # the teacher scored every candidate
    per_seed = {s: (rows["dualdiff3d-teacher", s]["metrics"], rows["dualdiff3d-plain", s]["metrics"]) for s in SEEDS}
    assert _mean_delta(table, "score") > SCORE_MARGIN, per_seed
    assert _mean_delta(table, "lpips") < -LPIPS_MARGIN, per_seed
    assert _mean_delta(table, "psnr") > -PSNR_COST_DB, per_seed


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
