"""Sparse-view benchmark harness (paper §Experiments, LLFF): plain 3DGS vs Difix-mode vs DualDiff3D with 3/6/9 views.

For every scene × number of training views × method × seed it trains through the real CLI (``ns-train METHOD`` or
``dualdiff3d-train PRESET``, run as ``python -m`` of their modules, so a GPU run takes gsplat's code path), with the
same sparse split, seed and schedule for every method, evaluates the test views with ``ns-eval`` (PSNR, SSIM,
LPIPS-alex: nerfstudio's own metric code) and appends one JSON line per run to ``--out``. ``dualdiff3d-report``
(``report.py`` beside this file) turns the lines into ``docs/results.md``.

    # every LLFF scene under ../shared/data/llff, 3/6/9 views, the three methods, seed 0, the paper's 60k schedule
    dualdiff3d-sparse-view --out bench/sparse_view.jsonl
    # GPU machine (10-minute commands): stop training cleanly after 7 minutes, bring everything back in one tar
    python3 -m dualdiff3d_ns.jobs.benchmarks.sparse_view --data-root .whl/data/llff --views 3 --deadline-minutes 7 \
        --out bench/sparse_view.jsonl --bundle $OUT/sparse_view.tar
    dualdiff3d-sparse-view --ablation --out bench/ablation.jsonl   # the paper's 3-view PSF x CDW ablation

Resumable: a run whose line is already in ``--out`` (same settings) is skipped; a training that was interrupted
(``--deadline-minutes``) continues from its last checkpoint (``--load-dir``), a finished training that was not
evaluated yet is only evaluated. Per run it also saves, next to ``--out``, a small PNG of one test view (and the
ground truth, and for RRO methods the CDW mask M and the refined image of one pseudo-view, read from the run's
tensorboard events), and records wall time, nerfstudio's train time, the time inside refinement rounds
(``rro_summary.json``), peak GPU memory (the trainer's "GPU Memory (MB)" scalar), the git commit and the card.

The harness in parts: ``plan.py`` (what a run is, its config fields and command line), ``scales.py`` (--scale),
``triage.py`` (a run folder's checkpoints), ``supervise.py`` (training, evaluation, the deadline, the matrix),
``events.py`` (what a run logged), ``records.py`` (its JSON line), ``bundle.py`` (--bundle); this module is the
command line.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from dualdiff3d_ns.config_fields import RRO
from dualdiff3d_ns.errors import DualDiff3DError, report_error

from .bundle import write_bundle
from .plan import DEFAULT_RUNS_DIR, Run, Schedule, Settings, find_scenes, matrix
from .report import summary_table
from .scales import SCALES
from .schema import ABLATION, ABLATION_VIEWS, MAIN_METHODS, METHODS, PAPER_VIEWS, BenchmarkError
from .supervise import run_matrix


DEFAULT_DATA_ROOT = Path("..") / "shared" / "data" / "llff"
"""LLFF scenes used when --data-root is not given and this folder exists (relative to the working directory: the
checkout's root in the documented commands)."""


# -------------------------------------------------------------------------------------------------------------- CLI
def _parse_set(items: Sequence[str]) -> Dict[str, Any]:
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise BenchmarkError(f"--set {item!r}: expected KEY=VALUE (e.g. {RRO}.refine_batch_size=2)")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dualdiff3d-sparse-view", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add = parser.add_argument
    add("--out", type=Path, required=True, help="JSON-lines results file (appended; finished runs are skipped)")
    add("--data-root", type=Path, default=None, help=f"folder of LLFF scenes (default {DEFAULT_DATA_ROOT} if present)")
    add("--scene", type=Path, action="append", default=[], help="an extra LLFF scene folder (repeatable)")
    add("--scene-names", nargs="+", default=None, help="keep only these scenes (folder names)")
    add("--views", type=int, nargs="+", default=None, help=f"training view counts (default {list(PAPER_VIEWS)})")
    add("--methods", nargs="+", default=None,
        help=f"benchmark methods ({', '.join(METHODS)}) or preset names (default: {' '.join(MAIN_METHODS)})")
    add("--scale", choices=sorted(SCALES), default="paper",
        help="defaults of one benchmark size: " + "; ".join(f"{k}: {v.description}" for k, v in SCALES.items()))
    add("--seeds", type=int, nargs="+", default=None, help="seeds of every method (default: the scale's; paper: 0)")
    add("--jobs", type=int, default=None, help="runs trained at once (default: the scale's; cpu: 2)")
    add("--ablation", action="store_true",
        help=f"the paper's ablation: {ABLATION_VIEWS} views, presets {ABLATION[0].preset} ... {ABLATION[-1].preset}")
    add("--iters", type=int, default=None, help="training iterations of every method (default: the scale's; "
        + "; ".join(f"{k}: {v.iterations}" for k, v in SCALES.items()) + ")")
    add("--plain-iters", type=int, default=None, help="iterations before the first round (default iters/2)")
    add("--refine-every", type=int, default=None, help="iterations between rounds (default: 15 rounds, 2000 at 60k)")
    add("--validate-every", type=int, default=None, help="iterations between validations (default refine-every/4)")
    add("--refiner-weights", default=None,
        help="rro.refiner_weights of the RRO methods (default: the scale's; paper: the methods' default, Difix)")
    add("--downscale-factor", type=int, default=None,
        help="LLFF images_N, read at 8/N of images_8 past 8 (default: the scale's; paper: the dataparser's 8)")
    add("--set", dest="common", action="append", default=[], metavar="KEY=VALUE",
        help="a dotted config field (YAML value) for every method that has it, e.g. pipeline.model.num_random=5000")
    add("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR, help="nerfstudio output dir of the runs")
    add("--grid-view", type=int, default=0, help="test view (position in the test split) saved for the grid")
    add("--image-width", type=int, default=256, help="width of the saved PNGs")
    add("--deadline-minutes", type=float, default=None,
        help="stop training after this long (a running training is interrupted and resumes next time)")
    add("--bundle", type=Path, default=None, help="also write the results file + images into this .tar")
    add("--git-commit", default=None, help="commit to record (default: git rev-parse HEAD; 'unknown' outside a checkout)")
    add("--dry-run", action="store_true", help="print the training commands and stop")
    return parser


def plan_from_args(args: argparse.Namespace, start: float) -> Tuple[List[Run], Settings]:
    """The runs and settings a parsed command line asks for (also used by benchmarks/device_init_cache.py)."""
    data_root = args.data_root
    if data_root is None and DEFAULT_DATA_ROOT.is_dir():
        data_root = DEFAULT_DATA_ROOT
    scale = SCALES[args.scale]
    scenes = find_scenes(data_root, args.scene, args.scene_names or scale.scene_names)
    if args.ablation:
        methods = args.methods or [v.preset for v in ABLATION]
        views = args.views or [ABLATION_VIEWS]
    else:
        methods = args.methods or list(scale.methods)
        views = args.views or list(scale.views)
    jobs = args.jobs if args.jobs is not None else scale.jobs
    if jobs < 1:
        raise BenchmarkError(f"--jobs must be >= 1, got {jobs}")
    settings = Settings(
        out=args.out,
        runs_dir=args.runs_dir,
        schedule=Schedule(args.iters if args.iters is not None else scale.iterations, args.plain_iters,
                          args.refine_every, args.validate_every),
        common={**scale.common, **_parse_set(args.common)},
        refiner_weights=args.refiner_weights if args.refiner_weights is not None else scale.refiner_weights,
        downscale_factor=args.downscale_factor if args.downscale_factor is not None else scale.downscale_factor,
        jobs=jobs,
        scale=args.scale,
        grid_view=args.grid_view,
        image_width=args.image_width,
        deadline=None if args.deadline_minutes is None else start + 60 * args.deadline_minutes,
        git_commit=args.git_commit,
        dry_run=args.dry_run,
    )
    seeds = args.seeds if args.seeds is not None else [0]
    runs = matrix(scenes, views, methods, seeds, None if args.seeds is not None else scale.seeds_of)
    return runs, settings


def main(argv: Optional[Sequence[str]] = None) -> int:
    start = time.time()
    args = build_parser().parse_args(argv)
    try:
        runs, settings = plan_from_args(args, start)
        new, errors, out_of_time = run_matrix(runs, settings)
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-sparse-view")
    if args.bundle is not None and not args.dry_run:
        print(f"[sparse-view] bundle: {write_bundle(args.out, args.bundle)}", flush=True)
    if new:
        print("\n" + summary_table(new))
    if out_of_time:
        print("[sparse-view] stopped at the deadline: run the same command again to continue", flush=True)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
