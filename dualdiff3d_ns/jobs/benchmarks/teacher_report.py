"""The teacher table of docs/results.md (issue 21): the RRO loop fed pseudo-views of known quality.

Each teacher-fed row (``dualdiff3d-teacher...``, schema.teacher_row) stands beside the plain run of the same scene,
seed and schedule: Δ PSNR and Δ LPIPS against it, what CDW accepted, the rollbacks, what the final guard kept, and
the quality of what the loop was handed (PSNR of I_refine against the teacher's render). The transfer curve plots
Δ test PSNR and Δ LPIPS against that quality; the separation table says how well CDW's view decision tells views
the "refiner" made worse than the render from the others.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from dualdiff3d_ns.jobs.figures import pyplot, save_figure

from .init_report import family, init_of
from .schema import TEACHER, teacher_row


def is_teacher_record(record: Mapping[str, Any]) -> bool:
    """A teacher-fed row or a teacher run (both have their own section, not the method tables)."""
    return record["method"] == TEACHER or teacher_row(record["method"]) is not None


def _row_key(record: Mapping[str, Any]) -> Tuple:
    row = teacher_row(record["method"])
    order = {"none": 0, "blend": 1, "colour": 2, "noise": 3, "patches": 4, "refiner": 5}
    return (record["scene"], record["seed"], order[row.corruption], not row.cdw, row.strength)


def _fmt(value: Optional[float], digits: int, signed: bool = False) -> str:
    if value is None:
        return "–"
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def _pair_key(record: Mapping[str, Any]) -> Tuple:
    return (record["scene"], record["views"], record["seed"], record["iterations"], init_of(record))


def paired(records: Sequence[Mapping[str, Any]]) -> List[Tuple[Dict[str, Any], Dict[str, Any]]]:
    """(teacher-fed row, its plain base of the same scene, views, seed, iterations and initial points), in table
    order. The base is found by its family: beside a random-init plain run of another table it is named
    ``dualdiff3d-plain-init-<variant>`` (init_report.normalised)."""
    plain = {_pair_key(r): r for r in records if family(r["method"]) == "dualdiff3d-plain"}
    rows = sorted((r for r in records if teacher_row(r["method"]) is not None), key=_row_key)
    return [(r, plain[k]) for r in rows if (k := _pair_key(r)) in plain]


def teacher_table(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    pairs = paired(records)
    if not pairs:
        return None
    lines = ["| scene | seed | row | PSNR | SSIM | LPIPS | Δ PSNR | Δ LPIPS | accepted / rejected | kept pixels | "
             "rollbacks | guard kept | pseudo-view PSNR vs teacher (I_low's) |", "|" + "---|" * 13]
    teachers = {(r["scene"], r["seed"]): r for r in records if r["method"] == TEACHER}
    shown = set()
    for row, base in pairs:
        key = (row["scene"], row["seed"], row["iterations"])
        if key not in shown:
            shown.add(key)
            m = base["metrics"]
            lines.append(f"| {row['scene']} | {row['seed']} | plain 3DGS | {m['psnr']:.2f} | {m['ssim']:.3f} | "
                         f"{m['lpips']:.3f} | | | | | | | |")
            t = teachers.get(key[:2])
            if t is not None:
                tm = t["metrics"]
                lines.append(f"| {row['scene']} | {row['seed']} | *the teacher itself ({len(t['split']['train'])} views)* | "
                             f"{tm['psnr']:.2f} | {tm['ssim']:.3f} | {tm['lpips']:.3f} | | | | | | | |")
        m, b, info = row["metrics"], base["metrics"], row.get("teacher", {})
        guard_record = row.get("final_guard") or {}
        twin = guard_record.get("plain_twin") or {}
        guard = "plain twin" if twin.get("kept") == "plain twin" else guard_record.get("kept", "–")
        pseudo = info.get("pseudo_psnr")
        quality = "exact" if info.get("corruption") == "none" else _fmt(pseudo, 2)
        lines.append(
            f"| {row['scene']} | {row['seed']} | {row['label']} | {m['psnr']:.2f} | {m['ssim']:.3f} | {m['lpips']:.3f} | "
            f"{_fmt(m['psnr'] - b['psnr'], 2, True)} | {_fmt(m['lpips'] - b['lpips'], 3, True)} | "
            f"{row.get('accepted_views', '–')} / {row.get('rejected_views', '–')} | {_fmt(info.get('kept_fraction'), 2)} | "
            f"{row.get('rollbacks', '–')} | {guard} | {quality} ({_fmt(info.get('low_psnr'), 2)}) |")
    lines += ["", "Δ = the row minus plain 3DGS of the same scene, seed and schedule (test views). Kept pixels: mean "
              "fraction of an accepted view's pixels with M ≥ τ_pix. Guard kept: final / best (a scene validated during "
              "the run) / plain twin (the RRO result failed the plain twin's rule against the plain continuation, docs/rro.md: the row is then plain 3DGS). Pseudo-view PSNR: I_refine (mean of the K "
              "samples) against the teacher's render of the same camera, averaged over every candidate; in brackets "
              "the student's own render I_low against it. \"exact\": the teacher's render itself."]
    return "\n".join(lines)


def auc(scores: Sequence[float], labels: Sequence[bool]) -> Optional[float]:
    """ROC-AUC of `scores` for the positive `labels` (ties count half); None without both classes."""
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    if not pos or not neg:
        return None
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p in pos for n in neg)
    return wins / (len(pos) * len(neg))


def separation_table(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    """How well CDW's decision (accepted, mean M) separates helpful from harmful pseudo-views."""
    rows = [r for r in records if teacher_row(r["method"]) is not None and teacher_row(r["method"]).cdw]
    candidates = [c for r in rows for c in r.get("teacher", {}).get("candidates", [])
                  if c.get("refined_psnr") is not None and c.get("low_psnr") is not None]
    if not rows:
        return None
    lines = ["| row | candidates | accepted | accepted share |", "|---|---|---|---|"]
    for r in sorted(rows, key=_row_key):
        cands = r.get("teacher", {}).get("candidates", [])
        n = len(cands)
        acc = sum(c["accepted"] for c in cands)
        lines.append(f"| {r['scene']} s{r['seed']} {r['label']} | {n} | {acc} | {acc / n:.2f} |" if n else
                     f"| {r['scene']} s{r['seed']} {r['label']} | 0 | – | – |")
    harmful = [c["refined_psnr"] < c["low_psnr"] for c in candidates]
    mean_m = auc([-c["mean_confidence"] for c in candidates], harmful)
    accepted = auc([0.0 if c["accepted"] else 1.0 for c in candidates], harmful)
    lines += ["", f"Over the {len(candidates)} candidates of these rows whose I_refine is farther from the teacher "
              f"than their I_low ({sum(harmful)} harmful, {len(harmful) - sum(harmful)} helpful): ROC-AUC of "
              f"(−mean M) for 'harmful' = {_fmt(mean_m, 3)}; of 'rejected' = {_fmt(accepted, 3)} (1 = CDW refuses "
              "exactly the harmful views, 0.5 = chance)."]
    return "\n".join(lines)


def plot_transfer(records: Sequence[Mapping[str, Any]], path: Path) -> Optional[Path]:
    """Δ test PSNR and Δ LPIPS against the pseudo-views' PSNR vs the teacher: the loop's transfer curve."""
    points = []
    for row, base in paired(records):
        info = row.get("teacher", {})
        quality = info.get("pseudo_psnr")
        if info.get("corruption") == "none":
            quality = 40.0  # the teacher's own render: plotted at the right edge
        if quality is None:
            continue
        points.append((quality, row["metrics"]["psnr"] - base["metrics"]["psnr"],
                       row["metrics"]["lpips"] - base["metrics"]["lpips"], row["scene"], info.get("corruption"),
                       info.get("cdw", True)))
    if not points:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    markers = {"none": "*", "blend": "o", "colour": "s", "noise": "^", "patches": "D", "refiner": "x"}
    scenes = sorted({p[3] for p in points})
    for ax, index, name in ((axes[0], 1, "Δ test PSNR (dB)"), (axes[1], 2, "Δ test LPIPS")):
        for q, *values, scene, kind, cdw in points:
            ax.scatter(q, values[index - 1], marker=markers.get(kind, "o"), color=f"C{scenes.index(scene)}",
                       facecolors="none" if not cdw else None, s=60)
        ax.axhline(0.0, color="grey", lw=0.8)
        limit = -0.1 if index == 1 else 0.01
        ax.axhline(limit, color="red", lw=0.8, ls="--")
        ax.set_xlabel("pseudo-view PSNR vs the teacher (dB; 40 = the teacher itself)")
        ax.set_ylabel(name)
    handles = [plt.Line2D([], [], marker=m, ls="", color="k", label=k) for k, m in markers.items()]
    handles += [plt.Line2D([], [], marker="o", ls="", color=f"C{i}", label=s) for i, s in enumerate(scenes)]
    axes[1].legend(handles=handles, fontsize=7, loc="best")
    fig.suptitle("RRO loop transfer: test-view change against the quality of its pseudo-views (red: the 'never worse' limit)")
    return save_figure(fig, path)


def teacher_sections(records: Sequence[Mapping[str, Any]], assets: Path, tag: str) -> List[str]:
    table = teacher_table(records)
    if table is None:
        return []
    parts = ["", "### The loop on pseudo-views of known quality (teacher)", "", table]
    plot = plot_transfer(records, assets / f"teacher_transfer-{tag}.png")
    if plot is not None:
        parts += ["", f"![transfer curve]({assets.name}/{plot.name})"]
    separation = separation_table(records)
    if separation:
        parts += ["", "#### CDW's view decision", "", separation]
    return parts
