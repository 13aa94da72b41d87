"""Report of the sparse-view benchmark (paper §Experiments): the JSON lines of ``dualdiff3d-sparse-view`` ->
``docs/results.md`` with the paper-style LLFF table (mean over seeds of scene means), the cost table (wall time, time
inside refinement rounds, overhead over plain 3DGS), the 3-view ablation, a PSNR-vs-views plot and, per scene, an image
grid of one test view (ground truth | each method | one pseudo-view and its CDW mask M).

    dualdiff3d-report bench/sparse_view.jsonl --out docs/results.md
    dualdiff3d-report sparse_view.tar ablation.tar --out docs/results.md   # bundles from the GPU machine

The paper's numbers stand beside ours, marked as reported (not reproduced here). Plots and grids go to
``<out dir>/<out stem>/`` (docs/results/).

One spread everywhere: every "±" (and every error bar) is half the range over the seeds, (max − min) / 2, beside their
mean; a single seed gets none. A cell has 1–3 seeds: too few for a standard deviation to mean anything (from 2 or 3
seeds it is itself uncertain by 75 % or 50 %), and "± std" reads as a confidence interval that it is not. Half the
range claims no more than was measured, how far apart the seeds landed: with 2 seeds, mean ± it is exactly the two
results.
"""

from __future__ import annotations

import argparse
import io
import math
import statistics
import sys
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

from dualdiff3d_ns import paper
from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.jobs.figures import pyplot, save_figure
from .schema import ABLATION, BASE_OF, MAIN_METHODS, METHODS, PAPER_VIEWS, BenchmarkError, parse_records
from .init_report import init_sections, normalised
from .teacher_report import is_teacher_record, teacher_sections

# The paper's numbers (reported, not reproduced): dualdiff3d_ns.paper (LLFF_RESULTS, ABLATION_RESULTS,
# RECONSTRUCTION_TIME_S).
PAPER_ROW_OF = {"dualdiff3d-plain": "3DGS", "dualdiff3d-difix": "DIFIX3D", "dualdiff3d": "DualDiff3D"}
"""The benchmark methods that are rows of the paper's LLFF table, and those rows' names there."""
SPREAD_NOTE = ("± is half the range over the seeds, (max − min) / 2, none for one seed; not a standard deviation: "
               "1–3 seeds are too few for one")
"""The caption line of every table with a ± (the module docstring says why this spread)."""
OVERHEAD_GOAL = 1.3
"""This project's goal for DualDiff3D's wall time over plain 3DGS (the paper's is 10m40s / 6m29s = 1.65x)."""
METRICS = (("psnr", "PSNR↑", 2), ("ssim", "SSIM↑", 4), ("lpips", "LPIPS↓", 4))
COLOURS = {"dualdiff3d-plain": "tab:blue", "dualdiff3d-difix": "tab:orange", "dualdiff3d": "tab:green"}


# ---------------------------------------------------------------------------------------------------------- inputs
@dataclass
class Inputs:
    """Records of every input file and the images they name (from folders or from bundles)."""

    records: List[Dict[str, Any]] = field(default_factory=list)
    images: Dict[str, bytes] = field(default_factory=dict)
    sources: List[str] = field(default_factory=list)

    def image(self, name: Optional[str]):
        """The PIL image a record names, or None."""
        if not name or name not in self.images:
            return None
        from PIL import Image

        return Image.open(io.BytesIO(self.images[name])).convert("RGB")




def load_inputs(paths: Sequence[Path]) -> Inputs:
    """Results files (.jsonl, their images beside them) and bundles (.tar written by sparse_view.py --bundle)."""
    inputs = Inputs()
    for path in paths:
        if not path.exists():
            raise BenchmarkError(f"{path}: not found")
        inputs.sources.append(path.name)
        if tarfile.is_tarfile(path):
            with tarfile.open(path) as tar:
                for member in tar.getmembers():
                    if not member.isfile():
                        continue
                    data = tar.extractfile(member).read()
                    if member.name.endswith(".jsonl"):
                        inputs.records += parse_records(data.decode("utf-8"), f"{path}:{member.name}")
                    elif member.name.endswith(".png"):
                        inputs.images[member.name] = data
            continue
        records = parse_records(path.read_text(encoding="utf-8"), str(path))
        inputs.records += records
        for record in records:
            for name in (record.get("images") or {}).values():
                if name and name not in inputs.images and (path.parent / name).is_file():
                    inputs.images[name] = (path.parent / name).read_bytes()
    return inputs


def latest_ok(records: Iterable[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """One record per (scene, views, method, seed): the last finished one (later files and lines win)."""
    chosen: Dict[Tuple, Dict[str, Any]] = {}
    for r in normalised(list(records)):  # runs that differ only in their init get names that say so
        if r["status"] == "ok":
            chosen[(machine_kind(r), r.get("scale", "paper"), r["scene"], r["views"], r["method"], r["seed"])] = dict(r)
    return list(chosen.values())


def machine_kind(record: Mapping[str, Any]) -> str:
    """ "CPU" or "GPU": the report never puts figures of the two in one column."""
    return "CPU" if record.get("card") == "cpu" else "GPU"


VALIDATION_LABELS = {"held-out": "held-out real views (not train, not test)", "train": "the 3 training views",
                     "leave-one-out": "a withheld training view"}


# ------------------------------------------------------------------------------------------------------ statistics
@dataclass
class Cell:
    """One method at one view count: metric means over the common scenes, then their mean and spread over seeds."""

    mean: Dict[str, float]
    spread: Dict[str, Optional[float]]
    """Half the range over the seeds (None for one seed): the report's one spread."""
    scenes: List[str]
    seeds: List[int]
    iterations: List[int]
    comparable: bool = True
    """False when the methods of this view count share no (scene, seed): each is averaged over its own runs."""


def aggregate(records: Sequence[Mapping[str, Any]], methods: Sequence[str], views: int) -> Dict[str, Cell]:
    """Cells of `methods` at `views`, over the (scene, seed) pairs every one of them finished."""
    rows = [r for r in records if r["views"] == views and r["method"] in methods]
    present = sorted({r["method"] for r in rows}, key=list(methods).index)
    pairs = {m: {(r["scene"], r["seed"]) for r in rows if r["method"] == m} for m in present}
    common = set.intersection(*pairs.values()) if pairs else set()
    cells = {}
    for m in present:
        use = common if common else pairs[m]
        mine = [r for r in rows if r["method"] == m and (r["scene"], r["seed"]) in use]
        seeds = sorted({r["seed"] for r in mine})
        per_seed = {k: [statistics.fmean(r["metrics"][k] for r in mine if r["seed"] == s) for s in seeds]
                    for k, _, _ in METRICS}
        cells[m] = Cell(
            mean={k: statistics.fmean(v) for k, v in per_seed.items()},
            spread={k: half_range(v) for k, v in per_seed.items()},
            scenes=sorted({r["scene"] for r in mine}),
            seeds=seeds,
            iterations=sorted({r["iterations"] for r in mine}),
            comparable=bool(common),
        )
    return cells


def half_range(values: Sequence[float]) -> Optional[float]:
    """The report's one spread: half the range of `values` (one cell's seeds); None for fewer than two."""
    return (max(values) - min(values)) / 2 if len(values) > 1 else None


def _fmt(value: Optional[float], digits: int, spread: Optional[float] = None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    text = f"{value:.{digits}f}"
    return f"{text} ± {spread:.{digits}f}" if spread is not None else text


def _spread(values: Sequence[float], digits: int) -> str:
    """mean ± half the range (over seeds), or the single value."""
    return _fmt(statistics.fmean(values), digits, half_range(values)) if values else "–"


def _first_line(text: Optional[str]) -> str:
    return text.splitlines()[0] if text else ""


def _mean(values: Sequence[Optional[float]]) -> Optional[float]:
    present = [v for v in values if v is not None]
    return statistics.fmean(present) if present else None


def _minutes(seconds: Optional[float]) -> str:
    if seconds is None:
        return "–"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}m{s:02d}s"


def label_of(method: str, records: Sequence[Mapping[str, Any]] = ()) -> str:
    if method in METHODS:
        return METHODS[method].label
    return next((r["label"] for r in records if r["method"] == method), method)


# ---------------------------------------------------------------------------------------------------------- tables
def main_table(records: Sequence[Mapping[str, Any]], methods: Sequence[str] = MAIN_METHODS) -> str:
    views = sorted({r["views"] for r in records if r["method"] in methods} | set(PAPER_VIEWS))
    cells = {v: aggregate(records, methods, v) for v in views}
    head = "| Method | " + " | ".join(f"{v}-view {name}" for v in views for _, name, _ in METRICS) + " |"
    lines = [head, "|" + "---|" * (1 + 3 * len(views))]
    for m in methods:
        if not any(m in cells[v] for v in views):
            continue
        row = [f"{label_of(m, records)} (ours)"]
        for v in views:
            cell = cells[v].get(m)
            for k, _, d in METRICS:
                row.append(_fmt(cell.mean[k], d, cell.spread[k]) + ("" if cell.comparable else " †") if cell else "–")
        lines.append("| " + " | ".join(row) + " |")
    for name in paper.LLFF_RESULTS:
        row = [f"*{name} (paper, reported)*"]
        for v in views:
            values = paper.LLFF_RESULTS[name].get(v)
            row += [f"*{values[i]:.{d}f}*" if values else "–" for i, (_, _, d) in enumerate(METRICS)]
        lines.append("| " + " | ".join(row) + " |")
    notes = []
    refiners = sorted({f"{label_of(r['method'], records)}: {r['refiner_mode']} refiner, weights {r['refiner_weights']}"
                       for r in records if r["method"] in methods and r.get("refiner_mode")})
    if refiners:
        notes.append("refiner of the RRO runs: " + "; ".join(refiners) + " (weights 'default': the package's shipped "
                     "small DualDiff trained on a CPU, which docs/refiner.md measures below its own inputs; no Difix "
                     "weights: these rows measure the loop with that refiner, not the paper's method)")
    for v in views:
        for m, cell in cells[v].items():
            notes.append(f"{v} views, {label_of(m, records)}: {len(cell.scenes)} scene(s) ({', '.join(cell.scenes)}) × "
                         f"{len(cell.seeds)} seed(s), {'/'.join(str(i) for i in cell.iterations)} iterations")
    text = "\n".join(lines)
    if any(c.spread[k] is not None for cs in cells.values() for c in cs.values() for k, _, _ in METRICS):
        notes.append(SPREAD_NOTE)
    if notes:
        text += "\n\n" + "\n".join(f"- {n}" for n in notes)
    if any(not c.comparable for cs in cells.values() for c in cs.values()):
        text += "\n- †: the methods of this view count share no (scene, seed); each is averaged over its own runs"
    return text


def cost_table(records: Sequence[Mapping[str, Any]], methods: Sequence[str] = MAIN_METHODS) -> str:
    """Wall time per run, time inside refinement rounds, and the overhead over plain 3DGS on the same
    (scene, views, seed)."""
    lines = ["| Method | Views | Runs | Wall time | Train time | Refinement rounds | Time in rounds | Rollbacks | "
             "× plain 3DGS wall | Peak GPU MB | Card |", "|" + "---|" * 11]
    plain = {(r["scene"], r["views"], r["seed"]): r["wall_s"] for r in records if r["method"] == "dualdiff3d-plain"}
    for m in methods:
        for v in sorted({r["views"] for r in records if r["method"] == m}):
            rows = [r for r in records if r["method"] == m and r["views"] == v]
            mean = lambda key: _mean([r.get(key) for r in rows])  # noqa: E731
            keys = [(r["scene"], r["views"], r["seed"]) for r in rows]
            ratios = [r["wall_s"] / plain[k] for r, k in zip(rows, keys) if plain.get(k)]
            overhead = "–"
            if ratios and m != "dualdiff3d-plain":
                ratio = statistics.fmean(ratios)
                overhead = f"{ratio:.2f}×" + ((" ✓" if ratio <= OVERHEAD_GOAL else " ✗") if m == "dualdiff3d" else "")
            refine, rounds, rollbacks = mean("refine_s"), mean("refine_rounds"), mean("rollbacks")
            resumed = any(r["segments"] > 1 for r in rows)
            lines.append("| " + " | ".join([
                label_of(m, records), str(v), str(len(rows)),
                _minutes(mean("wall_s")) + (" ‡" if resumed else ""), _minutes(mean("train_s")),
                _fmt(rounds, 0),
                "–" if refine is None else f"{_minutes(refine)} ({100 * refine / mean('wall_s'):.0f}%)",
                _fmt(rollbacks, 1), overhead, _fmt(mean("peak_gpu_mb"), 0),
                ", ".join(sorted({r["card"] for r in rows})),
            ]) + " |")
    for name, seconds in paper.RECONSTRUCTION_TIME_S.items():
        ratio = seconds / paper.RECONSTRUCTION_TIME_S["3DGS"]
        lines.append(f"| *{name} (paper, reported)* | – | – | *{_minutes(seconds)}* | – | – | – | – | *{ratio:.2f}×* | – "
                     f"| *{paper.RUNTIME_CARD}* |")
    return "\n".join(lines) + (
        f"\n\n- Wall time: the ns-train processes (start-up, data loading, training, checkpoints), not ns-eval. Time in "
        f"rounds: render + refine (K samples) + CDW of every refinement round (the loop's rro_summary.json); validation "
        f"and rollback are in the wall time only. Goal: DualDiff3D ≤ {OVERHEAD_GOAL}× plain 3DGS (✓/✗)."
        + ("\n- ‡: some runs were resumed from a checkpoint in a later command; their wall time adds up every process, "
           "including steps redone since the last checkpoint." if any(r["segments"] > 1 for r in records) else "")
    )


def _validation_of(rows: Sequence[Mapping[str, Any]]) -> str:
    kinds = sorted({r.get("validation_views") for r in rows if r.get("validation_views")})
    return ", ".join(kinds) if kinds else "none (real views only)"


def rows_table(records: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> str:
    """Every method on every scene: metrics (mean ± half-range over seeds), validation views and cost."""
    lines = ["| Scene | Views | Method | Validation views | Seeds | PSNR↑ | SSIM↑ | LPIPS↓ | Wall (mean) | In rounds | "
             "Accepted / rejected views | Rollbacks | Final guard kept |", "|" + "---|" * 13]
    for scene, views, m in sorted({(r["scene"], r["views"], r["method"]) for r in records if r["method"] in methods},
                                  key=lambda k: (k[0], k[1], list(methods).index(k[2]))):
        rows = sorted((r for r in records if r["scene"] == scene and r["views"] == views and r["method"] == m),
                      key=lambda r: r["seed"])
        metric = lambda k: [r["metrics"][k] for r in rows]  # noqa: E731
        rro = [r for r in rows if r.get("refine_rounds") is not None]
        guards = [r["final_guard"]["kept"] for r in rro if r.get("final_guard")]
        lines.append("| " + " | ".join([
            scene, str(views), label_of(m, records), _validation_of(rows), "/".join(str(r["seed"]) for r in rows),
            _spread(metric("psnr"), 2), _spread(metric("ssim"), 3), _spread(metric("lpips"), 3),
            _minutes(_mean([r["wall_s"] for r in rows])),
            _minutes(_mean([r.get("refine_s") for r in rro])) if rro else "–",
            " + ".join(f"{r.get('accepted_views')} / {r.get('rejected_views')}" for r in rro) if rro else "–",
            " + ".join(str(r.get("rollbacks")) for r in rro) if rro else "–",
            ", ".join(guards) if guards else "–",
        ]) + " |")
    return "\n".join(lines) + (
        f"\n\n- {SPREAD_NOTE}. Validation views: the real views the RRO loop's rollback "
        "and final guard validate on (" + "; ".join(f"{k}: {v}" for k, v in VALIDATION_LABELS.items()) + "); the "
        "rows without RRO see only the training views. Final guard kept: final = the last scene, best = an earlier, "
        "better-validating scene (RROConfig.final_guard); one entry per seed. Rows with other seed sets are not "
        "directly comparable: compare seed by seed in the next table.")


def base_table(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    """Every RRO row against its own base on the same scene and seed: the "never below its base" check."""
    lines = ["| Scene | Method | Base | Seeds | Δ PSNR | Δ SSIM | Δ LPIPS | PSNR below its base? |", "|" + "---|" * 8]
    found = False
    for scene in sorted({r["scene"] for r in records}):
        for m, base in BASE_OF.items():
            pairs = [(r, b) for r in records for b in records
                     if r["scene"] == b["scene"] == scene and r["method"] == m and b["method"] == base
                     and r["seed"] == b["seed"] and r["views"] == b["views"]]
            if not pairs:
                continue
            found = True
            delta = lambda k: [r["metrics"][k] - b["metrics"][k] for r, b in pairs]  # noqa: E731
            below = [d < 0 for d in delta("psnr")]
            lines.append("| " + " | ".join([
                scene, label_of(m, records), label_of(base, records), "/".join(str(r["seed"]) for r, _ in pairs),
                _spread(delta("psnr"), 2), _spread(delta("ssim"), 3), _spread(delta("lpips"), 3),
                f"{sum(below)} of {len(below)} seeds" if any(below) else "no",
            ]) + " |")
    return "\n".join(lines) + ("\n\n- Δ = method − base on the test views, paired by seed (same scene, seed, schedule); "
                               f"a positive Δ LPIPS is worse. {SPREAD_NOTE} (here: of the paired Δ).") if found else None


def ablation_table(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    by_preset = {v.preset: v for v in ABLATION}
    rows = [r for r in records if r["method"] in by_preset]
    if not rows:
        return None
    views = sorted({r["views"] for r in rows})
    cells = {v: aggregate(rows, list(by_preset), v) for v in views}
    lines = []
    for v in views:
        lines += [f"**{v} views**", "",
                  "| Variant | PSF | CDW | DualDiff PSNR↑ | SSIM↑ | LPIPS↓ | DIFIX PSNR↑ | SSIM↑ | LPIPS↓ |", "|" + "---|" * 9]
        for variant in ("a", "b", "c", "d"):
            group = {a.refiner: a for a in ABLATION if a.variant == variant}
            psf, cdw = group["dualdiff"].psf, group["dualdiff"].cdw
            ours = [f"({variant})", "✓" if psf else "", "✓" if cdw else ""]
            theirs = [f"*({variant}) paper, reported*", "✓" if psf else "", "✓" if cdw else ""]
            for refiner in ("dualdiff", "difix"):
                cell = cells[v].get(group[refiner].preset)
                ours += [_fmt(cell.mean[k], d, cell.spread[k]) if cell else "–" for k, _, d in METRICS]
                reported = paper.ABLATION_RESULTS[(variant, refiner)] if v == 3 else None
                theirs += [f"*{reported[i]:.{d}f}*" if reported else "–" for i, (_, _, d) in enumerate(METRICS)]
            lines.append("| " + " | ".join(ours) + " |")
            lines.append("| " + " | ".join(theirs) + " |")
        lines.append("")
    spread = any(c.spread[k] is not None for cs in cells.values() for c in cs.values() for k, _, _ in METRICS)
    return "\n".join(lines).rstrip() + ("\n\n- " + SPREAD_NOTE if spread else "") + (
        "\n\nThe paper also reports FID, which this harness does not compute.")


def summary_table(records: Sequence[Mapping[str, Any]]) -> str:
    """One row per run (what the harness prints at the end)."""
    lines = ["| run | status | PSNR | SSIM | LPIPS | wall | in rounds | peak GPU MB | card |", "|" + "---|" * 9]
    for r in records:
        if r["status"] != "ok":
            lines.append(f"| {r['run_id']} | error | | | | | | | {r['card']} |")
            continue
        m = r["metrics"]
        peak = _fmt(r["peak_gpu_mb"], 0)
        lines.append(f"| {r['run_id']} | ok | {m['psnr']:.2f} | {m['ssim']:.4f} | {m['lpips']:.4f} | {_minutes(r['wall_s'])} | "
                     f"{_minutes(r['refine_s'])} | {peak} | {r['card']} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------- figures
def plot_psnr_vs_views(records: Sequence[Mapping[str, Any]], path: Path, methods: Sequence[str] = MAIN_METHODS) -> Path:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=120)
    views = sorted({r["views"] for r in records if r["method"] in methods})
    for m in dict.fromkeys([*methods, *PAPER_ROW_OF]):  # ours, then the paper's rows even where we have no run
        xs, ys, es = [], [], []
        for v in views:
            cell = aggregate(records, methods, v).get(m) if m in methods else None
            if cell:
                xs.append(v)
                ys.append(cell.mean["psnr"])
                es.append(cell.spread["psnr"] or 0.0)
        colour = COLOURS.get(m)
        if xs:
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, color=colour, label=f"{label_of(m, records)} (ours)")
        row_name = PAPER_ROW_OF.get(m)
        if row_name:
            pv = sorted(paper.LLFF_RESULTS[row_name])
            ax.plot(pv, [paper.LLFF_RESULTS[row_name][v][0] for v in pv], linestyle="--", marker="x", color=colour,
                    alpha=0.7, label=f"{row_name} (paper, reported)")
    ax.set_xlabel("training views")
    ax.set_ylabel("test PSNR (dB)")
    ax.set_xticks(sorted(set(views) | set(PAPER_VIEWS)))
    scenes = sorted({r["scene"] for r in records if r["method"] in methods})
    ax.set_title(f"LLFF: ours on {', '.join(scenes)} (error bars: half the range over seeds); paper: mean of 8 "
                 "scenes", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def image_grid(inputs: Inputs, records: Sequence[Mapping[str, Any]], scene: str, path: Path,
               methods: Sequence[str] = MAIN_METHODS) -> Optional[Path]:
    """Rows: view counts of `scene`; columns: ground truth | each method | a pseudo-view and its CDW mask M."""
    plt = pyplot()

    rows = [r for r in records if r["scene"] == scene and r["method"] in methods]
    views = sorted({r["views"] for r in rows})
    present = [m for m in methods if any(r["method"] == m for r in rows)]
    if not views:
        return None
    columns = ["ground truth"] + [label_of(m, records) for m in present] + ["pseudo-view (refined)", "CDW mask M"]
    fig, axes = plt.subplots(len(views), len(columns), figsize=(2.2 * len(columns), 1.9 * len(views) + 0.4), dpi=110,
                             squeeze=False)
    for i, v in enumerate(views):
        at_v = [r for r in rows if r["views"] == v]
        seed = min(r["seed"] for r in at_v)
        runs = {r["method"]: r for r in at_v if r["seed"] == seed}
        gt = next((inputs.image(r["images"]["gt"]) for r in runs.values() if r["images"]["gt"]), None)
        cells: List[Tuple[Any, str]] = [(gt, f"{v} views, seed {seed}")]
        for m in present:
            r = runs.get(m)
            cells.append((inputs.image(r["images"]["render"]) if r else None,
                          f"PSNR {r['metrics']['psnr']:.2f}" if r else "not run"))
        order = ("dualdiff3d", "dualdiff3d-difix", *present)  # the mask of DualDiff3D's run when there is one
        with_mask = [runs[m] for m in order if m in runs and runs[m]["images"]["cdw_mask"]]
        rro = with_mask[0] if with_mask else None
        note = f"{label_of(rro['method'], records)}, step {rro.get('cdw_step')}" if rro else "no RRO run"
        cells.append((inputs.image(rro["images"]["pseudo_view"]) if rro else None, note))
        cells.append((inputs.image(rro["images"]["cdw_mask"]) if rro else None, note))
        for j, (image, caption) in enumerate(cells):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if image is not None:
                ax.imshow(image)
            else:
                ax.text(0.5, 0.5, "–", ha="center", va="center", transform=ax.transAxes)
            ax.set_xlabel(caption, fontsize=7)
            if i == 0:
                ax.set_title(columns[j], fontsize=8)
    test_image = next((r.get("grid_test_image") for r in rows), None)
    fig.suptitle(f"{scene}: test image {test_image}", fontsize=9)
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------------------------- document
def plot_psnr_bars(records: Sequence[Mapping[str, Any]], path: Path, methods: Sequence[str]) -> Path:
    """Test PSNR per scene and method. Bars: the mean over the seeds every method of that scene ran (so the bars
    compare like with like); dots: every seed of the method."""
    plt = pyplot()
    scenes = sorted({r["scene"] for r in records})
    present = [m for m in methods if any(r["method"] == m for r in records)]
    fig, ax = plt.subplots(figsize=(max(4.5, 1.2 + 1.1 * len(scenes) * max(1, len(present)) / 2), 3.6), dpi=120)
    width = 0.8 / max(1, len(present))
    for i, scene in enumerate(scenes):
        at = [r for r in records if r["scene"] == scene]
        seed_sets = [{r["seed"] for r in at if r["method"] == m} for m in present if any(r["method"] == m for r in at)]
        shared = set.intersection(*seed_sets) if seed_sets else set()
        for j, m in enumerate(present):
            mine = [r for r in at if r["method"] == m]
            if not mine:
                continue
            x = i + (j - (len(present) - 1) / 2) * width
            values = [r["metrics"]["psnr"] for r in mine if r["seed"] in shared] or [r["metrics"]["psnr"] for r in mine]
            mean = statistics.fmean(values)
            ax.bar(x, mean, width, color=f"C{j}", label=label_of(m, records) if i == 0 else None)
            ax.plot([x] * len(mine), [r["metrics"]["psnr"] for r in mine], "k.", markersize=4)
            ax.text(x, mean + 0.1, f"{mean:.2f}", ha="center", va="bottom", fontsize=6, rotation=90)
    low = min((r["metrics"]["psnr"] for r in records), default=0.0)
    ax.set_ylim(max(0.0, low - 3), None)
    ax.set_xticks(range(len(scenes)))
    ax.set_xticklabels(scenes)
    ax.set_ylabel("test PSNR (dB)")
    ax.set_title("bars: the seeds every row of the scene ran; dots: each seed", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=6, loc="lower right")
    return save_figure(fig, path)


GROUP_TITLES = {"CPU": "CPU (no GPU: the torch rasterizer)", "GPU": "GPU (gsplat)"}


def _group_sections(inputs: Inputs, records: List[Dict[str, Any]], assets: Path, kind: str) -> List[str]:
    """The sections of one machine kind (CPU or GPU figures, never mixed)."""
    rel = lambda p: f"{assets.name}/{p.name}"  # noqa: E731
    tag = kind.lower()
    cards = sorted({r["card"] for r in records})
    commits = sorted({r["git_commit"] for r in records})
    dates = sorted(r["finished_at"][:10] for r in records)
    hosts = sorted({r.get("host", "?") for r in records})
    scales = sorted({r.get("scale", "paper") for r in records})
    parts = ["", f"## {GROUP_TITLES[kind]}", "",
             f"{len(records)} finished runs, {dates[0]} to {dates[-1]}; card: {', '.join(cards)}; host: "
             f"{', '.join(hosts)}; scale: {', '.join(scales)}; commit: {', '.join(c[:12] for c in commits)}."]
    teacher_parts = teacher_sections(records, assets, tag)  # the teacher and init rows have their own sections
    init_parts = init_sections(records)
    records = [r for r in records if not is_teacher_record(r)]
    main_methods = [m for m in MAIN_METHODS if any(r["method"] == m for r in records)]
    listed = [m for m in METHODS if any(r["method"] == m for r in records)]
    others = sorted({r["method"] for r in records} - set(METHODS) - {a.preset for a in ABLATION})
    every = listed + others
    if every:
        plot = plot_psnr_bars(records, assets / f"psnr-{tag}.png", every)
        parts += ["", "### Every row", "", rows_table(records, every), "", f"![test PSNR per scene]({rel(plot)})"]
        base = base_table(records)
        if base:
            parts += ["", "### Against its own base", "", base]
    if main_methods:
        parts += ["", "### Main table (paper layout)", "", main_table(records, main_methods)]
        if len({r["views"] for r in records if r["method"] in main_methods}) > 1:
            plot = plot_psnr_vs_views(records, assets / f"psnr_vs_views-{tag}.png", main_methods)
            parts += ["", f"![PSNR vs views]({rel(plot)})"]
    if main_methods:
        parts += ["", "### Cost", "", cost_table(records, main_methods)]
    ablation = ablation_table(records)
    if ablation:
        parts += ["", "### Ablation (PSF × CDW, DualDiff vs Difix-mode refiner)", "", ablation]
    if main_methods:
        parts += ["", "### Test views", ""]
        for scene in sorted({r["scene"] for r in records if r["method"] in main_methods}):
            grid = image_grid(inputs, records, scene, assets / f"grid-{tag}-{scene}.png", main_methods)
            if grid:
                parts += [f"![{scene}]({rel(grid)})", ""]
    return parts + init_parts + teacher_parts


def write_report(inputs: Inputs, out: Path, preamble: Optional[str] = None) -> Path:
    records = latest_ok(inputs.records)
    if not records:
        raise BenchmarkError(f"no finished run in {', '.join(inputs.sources)}")
    assets = out.parent / out.stem
    finished = {(r["run_id"], r["config_hash"]) for r in inputs.records if r["status"] == "ok"}
    errors = [r for r in inputs.records if r["status"] == "error" and (r["run_id"], r["config_hash"]) not in finished]
    parts = [
        "# Sparse-view results (LLFF)",
        "",
        f"Generated by `dualdiff3d-report {' '.join(inputs.sources)}` from {len(records)} finished runs of "
        "`dualdiff3d-sparse-view`. Metrics are ns-eval's (PSNR, SSIM, LPIPS-alex) on the test views (every 8th "
        "image); the training views are spaced uniformly over the rest (FSGS protocol). CPU and GPU figures sit under "
        "their own headings and are never averaged together. *Italic rows are the paper's numbers as reported (mean "
        "of its 8 LLFF scenes), not reproduced here.*",
    ]
    if preamble:
        parts += ["", preamble.strip()]
    for kind in ("CPU", "GPU"):
        group = [r for r in records if machine_kind(r) == kind]
        if group:
            parts += _group_sections(inputs, group, assets, kind)
    if errors:
        parts += ["", "## Failed runs", ""]
        parts += [f"- {r['run_id']} ({r['finished_at']}): {_first_line(r.get('error'))}" for r in errors]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(parts).rstrip() + "\n", encoding="utf-8")
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="dualdiff3d-report", description=__doc__.split("\n\n")[0])
    parser.add_argument("inputs", type=Path, nargs="+", help="results .jsonl files or .tar bundles of sparse_view.py")
    parser.add_argument("--out", type=Path, default=Path("docs/results.md"), help="markdown file (figures beside it)")
    parser.add_argument("--preamble", type=Path, default=None,
                        help="a markdown file whose text goes under the title (how the figures were made)")
    args = parser.parse_args(argv)
    try:
        preamble = args.preamble.read_text(encoding="utf-8") if args.preamble else None
        path = write_report(load_inputs(args.inputs), args.out, preamble)
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-report")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
