"""The teacher instrument (jobs/benchmarks/teacher.py): graded corruptions, K samples that differ where the corruption
is, the spec file, the shared world frame, and the opt-in cameras= seam of the loop."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dualdiff3d_ns.data.sparse_split import SparseSplitConfig, sparse_split_indices, world_fit_indices
from dualdiff3d_ns.errors import DualDiff3DError
from dualdiff3d_ns.jobs.benchmarks.plan import DATAPARSER, Run, teacher_split
from dualdiff3d_ns.jobs.benchmarks.schema import (
    BASE_OF,
    TEACHER,
    TEACHER_PLUGIN,
    BenchmarkError,
    teacher_method,
    teacher_row,
    teacher_table_methods,
)
from dualdiff3d_ns.jobs.benchmarks.teacher import (
    CORRUPTIONS,
    TeacherError,
    TeacherRefiner,
    TeacherSpec,
    corrupted,
    samples_around,
)
from dualdiff3d_ns.rro.config import RROConfig, RROConfigError
from dualdiff3d_ns.rro.refiner_factory import make_refiner
from dualdiff3d_ns.rro.refiner_protocol import Refiner, wants_cameras


def _images(seed=0, b=2, h=24, w=32):
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(b, 3, h, w, generator=g) for _ in range(3)]


def test_strength_zero_is_the_teacher_and_every_kind_grows_with_strength():
    teacher, low, refs = _images()
    for kind in CORRUPTIONS[:-1]:  # "refiner" hands over to a real refiner
        assert torch.equal(corrupted(teacher, low, refs, kind, 0.0), teacher)
    errors = {}
    for kind in ("blend", "colour", "noise", "patches"):
        errors[kind] = [float((corrupted(teacher, low, refs, kind, s, torch.Generator().manual_seed(1)) - teacher)
                              .abs().mean()) for s in (0.25, 0.5, 1.0)]
        assert errors[kind][0] < errors[kind][1] < errors[kind][2], (kind, errors[kind])
    # blend is exactly the partial fix (1 - s)·teacher + s·I_low
    assert torch.allclose(corrupted(teacher, low, refs, "blend", 0.5), 0.5 * teacher + 0.5 * low)


def test_patches_replace_the_stated_fraction_with_content_of_another_view():
    teacher, low, refs = _images(h=64, w=64)
    out = corrupted(teacher, low, refs, "patches", 0.5, torch.Generator().manual_seed(3))
    changed = (out != teacher).any(dim=1).float().mean(dim=(1, 2))
    assert torch.allclose(changed, torch.full_like(changed, 0.5), atol=0.02)  # 32 of 64 cells of 8x8
    # every changed pixel now holds a pixel of the reference view
    diff = (out != teacher).any(dim=1)
    ref_values = set(refs[0].flatten().tolist())
    assert all(v in ref_values for v in out[0][:, diff[0]].flatten()[:200].tolist())


def test_k_samples_differ_in_proportion_to_strength_and_only_where_the_corruption_is():
    teacher, low, refs = _images(h=32, w=32)
    teacher[:, :, :16] = low[:, :, :16]  # the top half: the student's render already equals the teacher there
    spreads = []
    for s in (0.25, 1.0):
        damaged = corrupted(teacher, low, refs, "blend", s)
        samples = samples_around(teacher, damaged, 3, 1.0, torch.Generator().manual_seed(0))
        assert samples.shape == (2, 3, 3, 32, 32)
        var = samples.var(dim=1).sum(dim=1)
        assert float(var[:, :16].max()) == 0.0  # no corruption there: the K samples agree exactly
        spreads.append(float(var[:, 16:].mean()))
    assert spreads[1] > 4 * spreads[0]


def test_spec_round_trips_and_bad_specs_are_refused(tmp_path):
    spec = TeacherSpec(teacher_config=tmp_path / "t" / "config.yml", corruption="noise", strength=0.5,
                       quality_log=tmp_path / "q.jsonl")
    loaded = TeacherSpec.load(spec.save(tmp_path / "spec.json"))
    assert loaded == spec
    with pytest.raises(TeacherError, match="corruption"):
        TeacherSpec(teacher_config=tmp_path, corruption="blur")
    with pytest.raises(TeacherError, match="strength"):
        TeacherSpec(teacher_config=tmp_path, strength=1.5)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(TeacherError, match="not a teacher spec"):
        TeacherSpec.load(tmp_path / "bad.json")
    assert issubclass(TeacherError, DualDiff3DError)


def test_row_names_map_to_the_plugin_and_the_plain_base():
    assert teacher_row("dualdiff3d-teacher").corruption == "none"
    assert not teacher_row("dualdiff3d-teacher-nocdw").cdw
    assert teacher_row("dualdiff3d-teacher-patches-0.25").strength == 0.25
    assert teacher_row("dualdiff3d") is None
    with pytest.raises(BenchmarkError, match="corruption"):
        teacher_row("dualdiff3d-teacher-blur-0.5")
    method = teacher_method("dualdiff3d-teacher-colour-1")
    assert method.base == "dualdiff3d" and method.overrides["pipeline.datamanager.rro.refiner_plugin"] == TEACHER_PLUGIN
    assert teacher_method("teacher").base == "dualdiff3d-plain"
    table = teacher_table_methods()
    assert len(table) == 2 + 4 * 3 + 1 and all(BASE_OF[m] == "dualdiff3d-plain" for m in table)


def test_world_views_give_a_teacher_the_students_frame():
    student = sparse_split_indices(20, SparseSplitConfig(num_train_views=3))
    teacher_cfg = SparseSplitConfig(num_train_views=17, world_views=student["train"])
    teacher = sparse_split_indices(20, teacher_cfg)
    assert set(student["train"]) < set(teacher["train"]) and not set(teacher["train"]) & set(teacher["test"])
    assert world_fit_indices(teacher, teacher_cfg, 20) == student["train"]
    assert world_fit_indices(student, SparseSplitConfig(num_train_views=3), 20) == student["train"]
    with pytest.raises(DualDiff3DError, match="world_views"):
        world_fit_indices(teacher, SparseSplitConfig(num_train_views=17, world_views=[0]), 20)  # a test view


def test_a_teacher_never_trains_on_a_view_the_student_is_tested_or_validated_on(tmp_path):
    """fern's 20 images: test 0, 8, 16; the student's two validation views stay out of the teacher's 15 training views
    (and follow a --set of the student's split); the teacher validates on them too and shares the student's frame."""
    np.save(tmp_path / "poses_bounds.npy", np.zeros((20, 17)))
    run = Run(tmp_path, 3, TEACHER, 0)
    student = sparse_split_indices(20, SparseSplitConfig(num_train_views=3))
    fields = teacher_split(run, {})
    split = f"{DATAPARSER}.split"
    judged = set(student["test"]) | set(student["val"])
    assert len(judged) == 5 and fields[f"{split}.train_views"] == [i for i in range(20) if i not in judged]
    assert fields[f"{split}.num_train_views"] == 15 and fields[f"{split}.val_views"] == student["val"]
    assert fields[f"{split}.world_views"] == student["train"]
    wider = teacher_split(run, {f"{split}.num_val_views": 6})  # the student's fields as plan_run hands them over
    assert fields[f"{split}.world_views"] == wider[f"{split}.world_views"] and len(wider[f"{split}.val_views"]) == 6
    assert wider[f"{split}.num_train_views"] == 11
    assert not set(wider[f"{split}.train_views"]) & set(wider[f"{split}.val_views"])
    teacher = sparse_split_indices(20, SparseSplitConfig(
        num_train_views=15, train_views=fields[f"{split}.train_views"], val_views=fields[f"{split}.val_views"]))
    assert teacher["val"] == student["val"] and teacher["test"] == student["test"]  # the dataparser accepts it
    # A student validated on its own training views hides nothing from the teacher: every non-test view trains it.
    on_train = teacher_split(run, {f"{split}.validation": "train"})
    assert on_train[f"{split}.train_views"] == [i for i in range(20) if i % 8] and f"{split}.val_views" not in on_train
    sparse_split_indices(20, SparseSplitConfig(num_train_views=17, train_views=on_train[f"{split}.train_views"]))
    # An explicit student split moves the teacher's frame and held-out views with it.
    chosen = teacher_split(run, {f"{split}.train_views": [2, 9, 18]})
    assert chosen[f"{split}.world_views"] == [2, 9, 18] and not {2, 9, 18} & set(chosen.get(f"{split}.val_views", []))


def test_the_llff_world_frame_of_a_teacher_equals_the_students(sample_scene):
    from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig

    n = len(list((sample_scene / "images").iterdir()))
    student_split = SparseSplitConfig(num_train_views=3)
    student = LLFFDataParserConfig(data=sample_scene, downscale_factor=1, split=student_split).setup()
    train = sparse_split_indices(n, student_split)["train"]
    non_test = n - len(range(0, n, 8))
    teacher = LLFFDataParserConfig(data=sample_scene, downscale_factor=1, split=SparseSplitConfig(
        num_train_views=non_test, world_views=train)).setup()
    s_out, t_out = student.get_dataparser_outputs("test"), teacher.get_dataparser_outputs("test")
    assert torch.allclose(s_out.cameras.camera_to_worlds, t_out.cameras.camera_to_worlds, atol=1e-6)
    assert math.isclose(s_out.dataparser_scale, t_out.dataparser_scale, rel_tol=1e-6)


class _FakeModel:
    """Renders a constant colour per camera x position: enough to see which camera the teacher was asked about."""

    device = torch.device("cpu")

    def get_outputs_for_camera(self, camera):
        x = float(camera.camera_to_worlds[0, 0, 3])
        return {"rgb": torch.full((int(camera.height[0, 0]), int(camera.width[0, 0]), 3), x)}


def test_the_loop_passes_cameras_only_to_a_refiner_that_asks(tmp_path):
    from dualdiff3d_ns.geometry import make_cameras

    spec = TeacherSpec(teacher_config=tmp_path / "config.yml", quality_log=tmp_path / "q.jsonl")
    refiner = TeacherRefiner(_FakeModel(), spec)
    assert isinstance(refiner, Refiner) and wants_cameras(refiner)
    c2w = torch.eye(4)[:3].repeat(2, 1, 1)
    c2w[0, 0, 3], c2w[1, 0, 3] = 0.25, 0.75
    cams = make_cameras(c2w, torch.tensor([[20.0, 20.0, 8.0, 6.0]] * 2), torch.tensor([[16, 12]] * 2))
    low = torch.zeros(2, 3, 12, 16)
    out = refiner.refine(low, low, num_samples=3, cameras=cams)
    assert out.shape == (2, 3, 3, 12, 16) and torch.allclose(out[1], torch.full_like(out[1], 0.75))
    lines = [json.loads(x) for x in (tmp_path / "q.jsonl").read_text().splitlines()]
    assert [line["position"][0] for line in lines] == [0.25, 0.75]
    assert lines[0]["low_psnr"] == pytest.approx(-10 * np.log10(0.25 ** 2), abs=1e-4)
    with pytest.raises(TeacherError, match="cameras"):
        refiner.refine(low, low, num_samples=3)


def test_a_plugin_refiner_is_built_by_name_and_a_bad_name_is_one_error(tmp_path):
    with pytest.raises(RROConfigError, match="package.module:factory"):
        RROConfig(refiner_plugin="no_colon")
    with pytest.raises(RROConfigError, match="cannot import"):
        make_refiner(RROConfig(refiner_plugin="dualdiff3d_ns.nothing_here:make"), "cpu")
    with pytest.raises(TeacherError, match="teacher run config not found"):
        spec = TeacherSpec(teacher_config=tmp_path / "missing" / "config.yml").save(tmp_path / "spec.json")
        make_refiner(RROConfig(refiner_plugin=TEACHER_PLUGIN, refiner_weights=spec), "cpu")
