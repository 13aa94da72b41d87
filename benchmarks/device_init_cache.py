"""Triangulated initial points for a GPU machine without pycolmap (its wheel does not fit what travels there).

``init=triangulated`` caches its points by the training views' content and the triangulation settings
(``dualdiff3d_ns/data/triangulate.py``), so points computed here are read there. This plans the harness runs that a
``dualdiff3d-sparse-view`` command line asks for (the teacher runs of teacher-fed rows included), triangulates each
distinct set of training views once, here, by one CPU iteration of the run's own training command, and writes each
cache entry cut to the points the model keeps (``pipeline.model.num_random``; the model's seeded subset,
``triangulate.kept_subset``), a few hundred kB instead of up to 55 MB:

    python benchmarks/device_init_cache.py --out .whl/init_cache -- --scale paper --data-root ../shared/data/llff \\
        --scene-names fern flower --views 3 --seeds 0 1 --methods dualdiff3d-plain dualdiff3d-teacher --out unused.jsonl
    # on the GPU machine (carry [".whl"]; benchmarks/device_env.sh puts a pycolmap stand-in on the path):
    python3 -m dualdiff3d_ns.jobs.benchmarks.sparse_view <the same arguments> \\
        --set pipeline.model.triangulation.cache_dir=$PWD/.whl/init_cache

A cut entry holds exactly the points the model keeps, so a run there starts from the same points as here. It serves
that ``num_random`` only: a run of the same views with another one would read the entry and start from other points
(fewer, or another subset), so each entry records the count it was cut to (``cut_to``) and the tool refuses to
overwrite an entry cut to another count.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from dualdiff3d_ns.config_fields import RRO, get_field, set_field
from dualdiff3d_ns.data.triangulate import kept_subset
from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.jobs.benchmarks.plan import (
    DATAPARSER,
    PlannedRun,
    Settings,
    check_common_overrides,
    plan_run,
    teacher_runs,
    train_command,
)
from dualdiff3d_ns.jobs.benchmarks.schema import (
    INIT,
    NUM_RANDOM,
    RASTERIZER,
    TRIANGULATION,
    TRIANGULATION_CACHE,
    BenchmarkError,
)
from dualdiff3d_ns.jobs.benchmarks.sparse_view import build_parser, plan_from_args


def _views_key(p: PlannedRun, config: Any) -> Tuple[str, str]:
    """What decides a run's triangulated points: its scene, and its dataparser and triangulation settings as the run
    resolves them (the method's or preset's own values with the harness's overrides on top)."""
    resolved = copy.deepcopy(config)
    for dotted, value in p.overrides.items():
        if dotted.startswith(DATAPARSER + ".") or dotted.startswith(TRIANGULATION + "."):
            set_field(resolved, dotted, value)
    return str(p.run.scene), repr((get_field(resolved, DATAPARSER), get_field(resolved, TRIANGULATION)))


def triangulating_runs(harness_args: Sequence[str]) -> Tuple[List[Tuple[PlannedRun, int]], Settings]:
    """One planned run per distinct set of training views among those the command line asks for that start from
    triangulated points, with the number of points its model keeps; and the command line's settings."""
    args = build_parser().parse_args(list(harness_args))
    runs, settings = plan_from_args(args, time.time())
    configs: Dict[str, object] = {}
    planned = [plan_run(r, settings, configs) for r in runs]
    check_common_overrides(settings.common, configs)  # a mistyped --set fails here, not on the GPU machine
    planned += list(teacher_runs(planned, settings, configs).values())
    chosen: Dict[Tuple[str, str], Tuple[PlannedRun, int]] = {}
    for p in planned:
        config = configs[p.run.method]
        if p.overrides.get(INIT, get_field(config, INIT, None)) != "triangulated":
            continue
        keep = int(p.overrides.get(NUM_RANDOM, get_field(config, NUM_RANDOM)))
        key = _views_key(p, config)
        if key in chosen and chosen[key][1] != keep:
            raise BenchmarkError(f"runs of the same views keep {chosen[key][1]} and {keep} initial points "
                                 f"({NUM_RANDOM}); one cut entry serves one count")
        chosen.setdefault(key, (p, keep))
    return list(chosen.values()), settings


def one_iteration(p: PlannedRun, cache_dir: Path) -> PlannedRun:
    """The run's own command for one CPU iteration that fills the full cache (the RRO loop off: no refiner loads)."""
    overrides = dict(p.overrides, max_num_iterations=1)
    overrides[RASTERIZER] = "torch"
    overrides[TRIANGULATION_CACHE] = str(cache_dir)
    if any(k.startswith(RRO + ".") for k in overrides):
        overrides = {k: v for k, v in overrides.items() if not k.startswith(RRO + ".")}
        overrides[f"{RRO}.enabled"] = False
    return dataclasses.replace(p, overrides=overrides)


def cut(entry: Path, keep: int, out_dir: Path) -> Path:
    """The cache entry with only the points a model keeping `keep` uses, in the order it uses them."""
    out = out_dir / entry.name
    if out.is_file():
        with np.load(out, allow_pickle=False) as data:
            before = json.loads(str(data["record"])).get("cut_to")
        if before != keep:
            raise BenchmarkError(f"{out} was cut to {before} points, these runs keep {keep}: use another --out")
    with np.load(entry, allow_pickle=False) as data:
        xyz, rgb, record = data["xyz"], data["rgb"], json.loads(str(data["record"]))
    subset = kept_subset(len(xyz), keep)
    if subset is not None:
        index = subset.numpy()
        xyz, rgb = xyz[index], rgb[index]
    record["cut_to"] = keep
    np.savez(out, xyz=xyz, rgb=rgb, record=json.dumps(record))
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print(__doc__, file=sys.stderr)
        return 2
    split = argv.index("--")
    parser = argparse.ArgumentParser(prog="device_init_cache.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder of cut cache entries (carried to the device)")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    ours = parser.parse_args(argv[:split])
    try:
        todo, settings = triangulating_runs(argv[split + 1:])
        if not todo:
            print("[init-cache] no run of this command starts from triangulated points: nothing to do", flush=True)
            return 0
        ours.out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            work = ours.work or Path(tmp)
            for i, (p, keep) in enumerate(todo, start=1):
                full = work / "full" / str(i)  # a fresh cache per run: its one entry holds that run's views' points
                shutil.rmtree(full, ignore_errors=True)
                full.mkdir(parents=True)
                start = time.time()
                cmd = train_command(one_iteration(p, full), dataclasses.replace(settings, runs_dir=work / "runs"))
                log = work / f"{p.run.run_id}.log"
                with open(log, "w") as f:
                    rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
                new = sorted(full.glob("*.npz"))
                if rc != 0 or len(new) != 1:
                    what = f"exit {rc}" if rc != 0 else f"{len(new)} cache entries instead of 1"
                    print(f"[init-cache] {p.run.run_id}: {what}; log {log}:\n{log.read_text()[-1500:]}", flush=True)
                    return 1
                out = cut(new[0], keep, ours.out)
                print(f"[init-cache] {i}/{len(todo)} {p.run.run_id}: {out} ({keep} points kept, "
                      f"{time.time() - start:.0f} s)", flush=True)
    except DualDiff3DError as err:
        return report_error(err, "device_init_cache.py")
    return 0


if __name__ == "__main__":
    sys.exit(main())
