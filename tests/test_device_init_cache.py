"""benchmarks/device_init_cache.py: triangulated points computed here travel to a machine without pycolmap as cache
entries cut to the points the model keeps, and a run of the same views there reads them (by content, elsewhere)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import device_init_cache as dic
from dualdiff3d_ns.data.triangulate import kept_subset
from dualdiff3d_ns.jobs.benchmarks import plan
from dualdiff3d_ns.jobs.benchmarks.schema import BenchmarkError
from tests.conftest import HANG_S

KEEP = 300
STANDIN = Path(__file__).resolve().parents[1] / "benchmarks" / "pycolmap_standin"
"""What benchmarks/device_env.sh puts on the path of a machine without pycolmap."""


def _harness_args(data_root: Path, out: Path) -> list:
    return ["--scale", "cpu", "--data-root", str(data_root), "--scene-names", data_root.joinpath("sample").name,
            "--views", "3", "--seeds", "0", "1", "--methods", "dualdiff3d-plain", "dualdiff3d-teacher",
            "--downscale-factor", "1", "--set", f"pipeline.model.num_random={KEEP}", "--out", str(out)]


def test_the_cut_entries_hold_the_points_the_model_keeps_and_are_read_by_content(sample_scene, tmp_path):
    root = tmp_path / "scenes"
    shutil.copytree(sample_scene, root / "sample")
    args = _harness_args(root, tmp_path / "unused.jsonl")
    todo, _ = dic.triangulating_runs(args)
    # the student's 3 views (both seeds and both rows share them) and the teacher's: two sets of views to triangulate
    assert sorted(p.run.method for p, _ in todo) == ["dualdiff3d-plain", "teacher"] and {k for _, k in todo} == {KEEP}
    out, work = tmp_path / "cut", tmp_path / "work"
    assert dic.main(["--out", str(out), "--work", str(work), "--", *args]) == 0
    full = sorted((work / "full").glob("*/*.npz"), key=lambda f: f.name)
    cut = sorted(out.glob("*.npz"))
    assert [p.name for p in cut] == [p.name for p in full] and len(cut) == 2
    for whole, small in zip(full, cut):
        with np.load(whole) as a, np.load(small) as b:
            keep = kept_subset(len(a["xyz"]), KEEP)
            assert keep is not None and len(b["xyz"]) == KEEP  # the scene gives more points than the model keeps
            np.testing.assert_array_equal(b["xyz"], a["xyz"][keep.numpy()])
            np.testing.assert_array_equal(b["rgb"], a["rgb"][keep.numpy()])
            assert kept_subset(len(b["xyz"]), KEEP) is None  # the model there uses the cut entry as it is
    # An entry cut for another num_random is not overwritten (it would start those runs from other points).
    with pytest.raises(BenchmarkError, match=f"cut to {KEEP} points"):
        dic.cut(full[0], KEEP // 2, out)
    # A run of the same harness command on a copy of the scene elsewhere (the device's data path), pointed at the cut
    # entries, with the device's pycolmap stand-in in front of the real one, reads them: nothing is triangulated and no
    # entry is added.
    moved = tmp_path / "elsewhere"
    shutil.copytree(root / "sample", moved / "sample")
    todo, settings = dic.triangulating_runs(_harness_args(moved, tmp_path / "u.jsonl"))
    (p, _), = [t for t in todo if t[0].run.method == "teacher"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(STANDIN), os.environ.get("PYTHONPATH")]))}
    cmd = plan.train_command(dic.one_iteration(p, out), dataclasses.replace(settings, runs_dir=tmp_path / "runs"))
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=HANG_S)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    (split,) = (tmp_path / "runs").glob("*/*/*/sparse_split.json")
    assert json.loads(split.read_text())["initialisation"]["cache"] == "hit"
    assert sorted(out.glob("*.npz")) == cut
    # Pointed at an empty cache, the same run needs pycolmap and stops with the stand-in's line, which says what to do.
    cmd = plan.train_command(dic.one_iteration(p, tmp_path / "empty"),
                             dataclasses.replace(settings, runs_dir=tmp_path / "runs-miss"))
    missed = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=HANG_S)
    assert missed.returncode != 0
    assert "pycolmap is not installed on this machine: carry the triangulation cache" in missed.stdout + missed.stderr


def test_the_pycolmap_stand_in_is_an_ordinary_module_until_pycolmap_is_used():
    code = "\n".join([
        "import pycolmap",
        f"assert pycolmap.__file__.startswith({str(STANDIN)!r})",
        "assert not hasattr(pycolmap, '__version__') and not hasattr(pycolmap, '_repr_html_')",
        "for use in ('pycolmap.Reconstruction', 'from pycolmap import Reconstruction'):",
        "    try:",
        "        exec(use)",
        "    except ImportError as err:",
        "        print(type(err).__name__, err)",
    ])
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_S,
                          env={**os.environ, "PYTHONPATH": str(STANDIN)})
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert len(lines) == 2
    assert all(line.startswith("Missing pycolmap is not installed on this machine") for line in lines)
