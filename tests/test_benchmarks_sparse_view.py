"""The sparse-view harness (dualdiff3d-sparse-view): every method of a comparison gets the same split, seed and
schedule; the command lines it builds are the configs it means; the paper's schedule and ablation grid are what it
runs; results are validated and finished runs are not run twice."""

from __future__ import annotations

import importlib.metadata
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import tyro

from dualdiff3d_ns.config_fields import get_field, has_field
from dualdiff3d_ns.jobs.benchmarks import plan, records, schema, sparse_view, supervise
from dualdiff3d_ns.jobs.benchmarks.records import git_commit
from dualdiff3d_ns.jobs.benchmarks.scales import CPU_TABLE
from dualdiff3d_ns.jobs.benchmarks.triage import training_state

RRO_ONLY = f"{schema.RRO}."


@pytest.fixture(scope="module")
def configs():
    """Base configs of the main methods, built once (nerfstudio's import is the slow part)."""
    return {name: plan.base_config(plan.resolve_method(name)) for name in schema.MAIN_METHODS}


def _scene(root: Path, name: str) -> Path:
    scene = root / name
    scene.mkdir(parents=True)
    (scene / "poses_bounds.npy").write_bytes(b"")
    return scene


def _settings(tmp_path: Path, **kw) -> plan.Settings:
    return plan.Settings(out=tmp_path / "results.jsonl", runs_dir=tmp_path / "runs", **kw)


def test_the_rro_methods_need_the_rro_loop(configs):
    assert has_field(configs["dualdiff3d"], schema.RRO), "dualdiff3d has no RRO loop in this build"
    assert not has_field(configs["dualdiff3d-plain"], schema.RRO)


def test_paper_schedule_is_the_methods_default(configs):
    """The default schedule (30k plain + 15 rounds every 2k, validation every 500) changes nothing the methods
    already set, apart from switching off nerfstudio's periodic full eval (ns-eval evaluates the test views)."""
    schedule = plan.Schedule()
    assert schedule.resolved() == {"iterations": 60000, "plain_iterations": 30000, "refine_every": 2000,
                                   "validate_every": 500, "rounds": 15}
    for name, config in configs.items():
        changed = {k: v for k, v in schedule.overrides(config).items() if get_field(config, k) != v}
        assert changed == {"steps_per_eval_all_images": 0}, name


def test_a_shortened_schedule_keeps_the_papers_shape(configs):
    """10k iterations: half plain, the same 15 rounds as the RRO loop's own schedule counts, 4 validations a round."""
    from dualdiff3d_ns.rro.schedule import RROSchedule

    s = plan.Schedule(10000).resolved()
    assert s["plain_iterations"] == 5000 and s["rounds"] == 15
    assert RROSchedule(s["plain_iterations"], s["refine_every"], s["iterations"], s["validate_every"]).num_rounds == 15
    assert s["refine_every"] // s["validate_every"] == 4
    overrides = plan.Schedule(10000).overrides(configs["dualdiff3d"])
    assert overrides["optimizers.means.scheduler.max_steps"] == 5000  # the position lr has decayed when rounds start
    assert overrides["pipeline.model.stop_split_at"] == 5000
    assert overrides[f"{schema.RRO}.refine_start"] == 5000


def test_methods_share_split_seed_and_schedule(tmp_path, configs):
    scene = _scene(tmp_path, "fern")
    settings = _settings(tmp_path, schedule=plan.Schedule(2000))
    cache = dict(configs)
    plans = {m: plan.plan_run(plan.Run(scene, 6, m, 3), settings, cache) for m in schema.MAIN_METHODS}
    shared = [{k: v for k, v in p.overrides.items() if not k.startswith(RRO_ONLY) and k not in p.method.overrides}
              for p in plans.values()]
    assert all(s == shared[0] for s in shared)
    assert shared[0][f"{plan.DATAPARSER}.split.num_train_views"] == 6 and shared[0]["machine.seed"] == 3
    # The RRO methods differ only in the refiner and the two reliability components.
    difix, dualdiff = plans["dualdiff3d-difix"].overrides, plans["dualdiff3d"].overrides
    assert {k for k in difix if difix[k] != dualdiff.get(k)} == {f"{schema.RRO}.refiner_mode", f"{schema.RRO}.psf.enabled",
                                                                  f"{schema.RRO}.cdw.enabled"}
    assert (difix[f"{schema.RRO}.refiner_mode"], difix[f"{schema.RRO}.psf.enabled"], difix[f"{schema.RRO}.cdw.enabled"]) == ("difix", False, False)
    assert dualdiff[f"{schema.RRO}.seed"] == 3
    assert len({p.config_hash for p in plans.values()}) == 3


def test_command_line_parses_to_the_planned_config(tmp_path, configs):
    """What ns-train's tyro makes of the harness's flags is exactly the planned config."""
    from nerfstudio.engine.trainer import TrainerConfig

    scene = _scene(tmp_path, "fern")
    settings = _settings(tmp_path, schedule=plan.Schedule(3000), downscale_factor=4)
    planned = plan.plan_run(plan.Run(scene, 9, "dualdiff3d-difix", 1), settings, dict(configs))
    cmd = plan.train_command(planned, settings)
    flags = cmd[cmd.index("dualdiff3d") + 1 :]
    parsed = tyro.cli(tyro.conf.FlagConversionOff[TrainerConfig], default=plan.base_config(planned.method), args=flags)
    for dotted, value in planned.overrides.items():
        assert get_field(parsed, dotted) == value, dotted
    # The run trains as the registered method: ns-eval finds its datamanager by config.method_name (a benchmark
    # label such as dualdiff3d-difix, or a preset name, is no registered method and made ns-eval fail).
    assert parsed.method_name == "dualdiff3d" and parsed.timestamp == planned.stamp
    assert plan.run_dir_of(planned, settings) == settings.runs_dir / "fern" / "dualdiff3d" / planned.stamp


def test_resumed_command_trains_only_the_remaining_steps(tmp_path, configs):
    """nerfstudio trains max_num_iterations more steps after a loaded checkpoint: ask for what is left."""
    scene = _scene(tmp_path, "fern")
    settings = _settings(tmp_path, schedule=plan.Schedule(100))
    planned = plan.plan_run(plan.Run(scene, 3, "dualdiff3d-plain", 0), settings, dict(configs))
    cmd = plan.train_command(planned, settings, resume_from=39)
    assert cmd[cmd.index("--max_num_iterations") + 1] == "60"
    assert cmd.count("--max_num_iterations") == 1
    assert cmd[cmd.index("--load_dir") + 1] == str(plan.run_dir_of(planned, settings) / "nerfstudio_models")


def test_training_state_drops_a_truncated_checkpoint(tmp_path):
    models = tmp_path / "run" / "nerfstudio_models"
    models.mkdir(parents=True)
    assert training_state(tmp_path / "run", 99) == ("fresh", None)
    entries = {"pipeline": {}, "optimizers": {}, "scalers": {}}  # what every nerfstudio checkpoint holds
    torch.save({"step": 39, **entries}, models / "step-000000039.ckpt")
    (models / "step-000000059.ckpt").write_bytes(b"PK\x03\x04 truncated by a killed command")
    assert training_state(tmp_path / "run", 99) == ("resume", 39)
    assert not (models / "step-000000059.ckpt").exists()
    torch.save({"step": 99, **entries}, models / "step-000000099.ckpt")
    (tmp_path / "run" / "config.yml").write_text("")
    assert training_state(tmp_path / "run", 99) == ("done", None)


def test_ablation_presets_are_the_papers_grid():
    """(a) neither, (b) PSF, (c) CDW, (d) both, each with the DualDiff and the Difix-mode refiner, 3 views."""
    from dualdiff3d_ns.method_configs import load_preset

    seen = set()
    for variant in schema.ABLATION:
        config = load_preset(variant.preset)
        rro = get_field(config, schema.RRO)
        assert (rro.refiner_mode, rro.psf.enabled, rro.cdw.enabled) == (variant.refiner, variant.psf, variant.cdw)
        assert get_field(config, f"{plan.DATAPARSER}.split.num_train_views") == schema.ABLATION_VIEWS
        seen.add((variant.variant, variant.refiner))
    assert len(seen) == 8 and {v for v, _ in seen} == {"a", "b", "c", "d"}


def test_flags_put_dataparser_fields_after_its_subcommand():
    top, dataparser = plan.flag_tokens({"machine.seed": 1, f"{plan.DATAPARSER}.split.num_train_views": 3,
                                      f"{schema.RRO}.psf.enabled": False, f"{schema.RRO}.refine_stop": None})
    assert top == ["--machine.seed", "1", f"--{schema.RRO}.psf.enabled", "False", f"--{schema.RRO}.refine_stop", "None"]
    assert dataparser == ["--split.num_train_views", "3"]


def test_common_overrides_apply_where_the_field_exists(tmp_path, configs):
    scene = _scene(tmp_path, "fern")
    settings = _settings(tmp_path, common={f"{schema.RRO}.refine_batch_size": 2, "pipeline.model.num_random": 500})
    cache = dict(configs)
    plain = plan.plan_run(plan.Run(scene, 3, "dualdiff3d-plain", 0), settings, cache)
    full = plan.plan_run(plan.Run(scene, 3, "dualdiff3d", 0), settings, cache)
    assert f"{schema.RRO}.refine_batch_size" not in plain.overrides and full.overrides[f"{schema.RRO}.refine_batch_size"] == 2
    assert plain.overrides["pipeline.model.num_random"] == full.overrides["pipeline.model.num_random"] == 500
    with pytest.raises(schema.BenchmarkError, match="pipeline.model.num_randon"):
        plan.check_common_overrides({"pipeline.model.num_randon": 1}, configs)


def test_scenes_are_the_llff_folders_under_the_root_plus_given_ones(tmp_path):
    root = tmp_path / "llff"
    fern, flower = _scene(root, "fern"), _scene(root, "flower")
    (root / "notes").mkdir()
    extra = _scene(tmp_path / "elsewhere", "sample")
    assert plan.find_scenes(root, [extra]) == [fern, flower, extra]
    assert plan.find_scenes(fern) == [fern]
    assert plan.find_scenes(root, names=["flower"]) == [flower]
    with pytest.raises(schema.BenchmarkError, match="no LLFF scene"):
        plan.find_scenes(root / "notes")
    with pytest.raises(schema.BenchmarkError, match="not an LLFF scene"):
        plan.find_scenes(None, [root / "notes"])


def _record(**kw):
    record = {
        "schema": schema.SCHEMA_VERSION, "run_id": "fern-3v-dualdiff3d-s0", "status": "ok", "scene": "fern", "views": 3,
        "method": "dualdiff3d", "label": "DualDiff3D", "seed": 0, "iterations": 100, "schedule": {}, "overrides": {},
        "config_hash": "abcd1234", "git_commit": "unknown", "card": "cpu", "finished_at": "2026-01-01T00:00:00+00:00",
        "metrics": {"psnr": 15.0, "ssim": 0.5, "lpips": 0.4}, "split": {"train": [1, 2, 3], "test": [0]},
        "wall_s": 10.0, "train_s": None, "step_ms": None, "segments": 1, "peak_gpu_mb": None, "refine_s": None,
        "refine_rounds": None, "rollbacks": None, "images": {k: None for k in schema.IMAGE_KEYS},
    }
    record.update(kw)
    return record


def test_record_schema_names_the_bad_field(tmp_path):
    schema.validate_record(_record())
    schema.validate_record({k: v for k, v in _record(status="error").items() if k not in schema.OK_FIELDS})
    with pytest.raises(schema.BenchmarkError, match="'wall_s'"):
        schema.validate_record({k: v for k, v in _record().items() if k != "wall_s"})
    with pytest.raises(schema.BenchmarkError, match="metrics.lpips"):
        schema.validate_record(_record(metrics={"psnr": 1.0, "ssim": 0.1}))
    with pytest.raises(schema.BenchmarkError, match="'views' is str"):
        schema.validate_record(_record(views="3"))
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(_record()) + "\n{not json\n")
    with pytest.raises(schema.BenchmarkError, match="bad.jsonl:2"):
        schema.read_records(bad)


def test_finished_runs_are_skipped(tmp_path, configs):
    """A run whose finished line (same settings) is in --out is not run again; a failed or changed one is."""
    scene = _scene(tmp_path, "fern")
    settings = _settings(tmp_path, schedule=plan.Schedule(100))
    cache = dict(configs)
    done, failed = (plan.plan_run(plan.Run(scene, 3, "dualdiff3d-plain", seed), settings, cache) for seed in (0, 1))
    longer = plan.plan_run(done.run, _settings(tmp_path, schedule=plan.Schedule(200)), cache)
    schema.append_record(settings.out, _record(run_id=done.run.run_id, config_hash=done.config_hash))
    schema.append_record(settings.out, {k: v for k, v in _record(run_id=failed.run.run_id, config_hash=failed.config_hash,
                                                              status="error").items() if k not in schema.OK_FIELDS})
    records = schema.read_records(settings.out)
    assert [r["status"] for r in records] == ["ok", "error"]
    assert plan.pending([done, failed, longer], records) == [failed, longer]


def test_git_commit_is_unknown_outside_a_checkout(tmp_path):
    assert git_commit(tmp_path) == ("unknown", None)
    commit, _ = git_commit()
    assert commit == "unknown" or len(commit) == 40


def test_records_name_the_packages_and_cpu_that_can_move_the_figures(monkeypatch):
    monkeypatch.setattr(records, "NUMERIC_PACKAGES", ("torch", "numpy", "no-such-package-dualdiff3d"))
    versions = records.package_versions()
    assert versions == {"torch": importlib.metadata.version("torch"), "numpy": np.__version__,
                        "no-such-package-dualdiff3d": "absent"}
    assert records.cpu_name().endswith(", " + torch.backends.cpu.get_cpu_capability())


def test_harness_and_report_are_console_scripts_run_from_anywhere(tmp_path):
    from tests.conftest import BIN, run_cli

    for script, usage in (("dualdiff3d-sparse-view", "--data-root"), ("dualdiff3d-report", "inputs")):
        out = run_cli([str(BIN / script), "--help"], timeout=120, cwd=tmp_path).stdout
        assert out.startswith(f"usage: {script}") and usage in out


def test_cpu_scale_plans_the_issue_table_with_two_seeds_for_plain_and_dualdiff3d(tmp_path, capsys):
    """--scale cpu: fern and flower, 3 views, the six rows, 2 seeds where the table averages, the torch rasterizer at
    126x94, the paper's schedule shape at 600 iterations; an explicit flag still wins over the scale."""
    root = tmp_path / "llff"
    for name in ("fern", "flower", "trex"):
        _scene(root, name)
    out = tmp_path / "cpu.jsonl"
    assert sparse_view.main(["--scale", "cpu", "--data-root", str(root), "--out", str(out), "--runs-dir", str(tmp_path / "runs"),
                    "--dry-run"]) == 0
    text = capsys.readouterr().out
    planned = [line.split()[2] for line in text.splitlines() if line.startswith("[sparse-view] ") and "/16 " in line]
    expected = {f"{scene}-3v-{m}-s{seed}" for scene in ("fern", "flower") for m in CPU_TABLE
                for seed in ((0, 1) if m in ("dualdiff3d-plain", "dualdiff3d") else (0,))}
    assert set(planned) == expected and len(planned) == 16
    # Two workers: every run with refinement rounds is started before the shorter base runs (longest first).
    with_rounds = [("-plain-" not in r and "-dropgaussian-s" not in r) for r in planned]
    assert with_rounds == sorted(with_rounds, reverse=True) and sum(with_rounds) == 10
    assert "'iterations': 600, 'plain_iterations': 300" in text and "'rounds': 15" in text
    command = text.split("fern-3v-dropgaussian-s0")[1].split("\n")[1]  # the line after the run's name
    for flag in ("--pipeline.model.rasterizer_backend torch", "--pipeline.model.drop_rate_ramp 600",
                 "configs/dropgaussian.yaml", "--downscale_factor 32"):
        assert flag in command
    assert sparse_view.main(["--scale", "cpu", "--data-root", str(root), "--out", str(out), "--scene-names", "trex",
                    "--seeds", "3", "--iters", "200", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "6 runs" in text and "trex-3v-dualdiff3d-s3" in text and "'iterations': 200" in text


def test_parallel_runs_get_one_share_of_the_cores_each(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert supervise.child_env(jobs=2)["OMP_NUM_THREADS"] == "4" and "OMP_NUM_THREADS" not in supervise.child_env(jobs=1)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert supervise.child_env(jobs=2)["OMP_NUM_THREADS"] == "3"  # the user's setting wins


def test_a_teacher_fed_row_with_other_settings_gets_its_own_spec_and_quality_log(tmp_path, configs):
    """Two harnesses on one runs folder, the same teacher, the same row but another --set: each row reads its own spec
    (and writes its own quality log beside it), while the shared teacher run keeps one id."""
    scene = _scene(tmp_path, "fern")
    np.save(scene / "poses_bounds.npy", np.zeros((20, 17)))  # the teacher's split counts the scene's images
    cache = dict(configs)
    row = plan.Run(scene, 3, schema.TEACHER_PREFIX, 0)
    weights = f"{schema.RRO}.refiner_weights"
    default = plan.plan_run(row, _settings(tmp_path, schedule=plan.Schedule(600)), cache)
    again = plan.plan_run(row, _settings(tmp_path, schedule=plan.Schedule(600)), cache)
    ratio = _settings(tmp_path, schedule=plan.Schedule(600), common={f"{schema.RRO}.real_view_ratio": 0.3})
    other = plan.plan_run(row, ratio, cache)
    assert default.overrides[weights] == again.overrides[weights] and default.config_hash == again.config_hash
    assert default.overrides[weights] != other.overrides[weights] and default.config_hash != other.config_hash
    carried = _settings(tmp_path, schedule=plan.Schedule(600), common={schema.TRIANGULATION_CACHE: "/c"})
    assert plan.plan_run(row, carried, cache).config_hash == default.config_hash  # a carried init cache: same run
    teachers = [plan.plan_run(plan.Run(scene, 3, schema.TEACHER, 0), s, cache)
                for s in (_settings(tmp_path, schedule=plan.Schedule(600)), ratio, carried)]
    assert len({t.config_hash for t in teachers}) == 1  # one teacher serves every row
    # --set cannot point a teacher-fed row's refiner elsewhere: it reads its spec there (--refiner-weights is the way)
    with pytest.raises(schema.BenchmarkError, match="--refiner-weights"):
        plan.plan_run(row, _settings(tmp_path, schedule=plan.Schedule(600), common={weights: "x.pkl"}), cache)
    for p in (default, other):
        spec = Path(p.overrides[weights])
        assert spec.parent == (tmp_path / "runs" / "teacher_specs").resolve()
        assert spec.name.startswith(f"{p.run.run_id}-{teachers[0].config_hash}-") and spec.suffix == ".json"
