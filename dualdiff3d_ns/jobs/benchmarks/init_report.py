"""The initialisation table of docs/results.md (issue 22): each method from random points and from points
triangulated from its training views (``<method>-init-<variant>``, schema.INIT_VARIANTS), beside the same method from
random points on the same scene, views, seed and schedule, in PSNR and LPIPS, with what the initialisation found
(points, seconds)."""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from .schema import INIT_VARIANTS

SEPARATOR = "-init-"


def init_variant(method: str) -> Optional[Tuple[str, str]]:
    """(base method, variant) of a ``<method>-init-<variant>`` row, None for any other name."""
    base, sep, variant = method.rpartition(SEPARATOR)
    return (base, variant) if sep and base and variant in INIT_VARIANTS else None


def is_init_record(record: Mapping[str, Any]) -> bool:
    return init_variant(record["method"]) is not None


def _key(record: Mapping[str, Any], method: str) -> Tuple:
    return (record["scene"], record["views"], record["seed"], record["iterations"], method)


def paired(records: Sequence[Mapping[str, Any]]) -> List[Tuple[Dict[str, Any], Dict[str, Any]]]:
    """(row, the same method from random points on the same scene, views, seed and iterations), in table order."""
    by_key = {_key(r, r["method"]): r for r in records if not is_init_record(r)}
    out = []
    for r in records:
        found = init_variant(r["method"])
        if found is not None and _key(r, found[0]) in by_key:
            out.append((r, by_key[_key(r, found[0])]))
    order = {v: i for i, v in enumerate(INIT_VARIANTS)}
    return sorted(out, key=lambda p: (p[0]["scene"], p[0]["views"], p[1]["method"], p[0]["seed"],
                                      order[init_variant(p[0]["method"])[1]]))


def init_table(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    pairs = paired(records)
    if not pairs:
        return None
    lines = ["| scene | views | method | seed | init | points (triangulated + random) | init s | PSNR | SSIM | LPIPS | "
             "Δ PSNR | Δ LPIPS |", "|" + "---|" * 12]
    shown = set()
    for row, base in pairs:
        key = _key(base, base["method"])
        if key not in shown:
            shown.add(key)
            m = base["metrics"]
            lines.append(f"| {base['scene']} | {base['views']} | {base['label']} | {base['seed']} | random | | | "
                         f"{m['psnr']:.2f} | {m['ssim']:.3f} | {m['lpips']:.3f} | | |")
        m, b = row["metrics"], base["metrics"]
        info = row.get("initialisation") or {}
        points = f"{info.get('used_points', '–')} + {info.get('random_points', '–')} (of {info.get('points', '–')})"
        seconds = info.get("seconds")
        lines.append(f"| {row['scene']} | {row['views']} | {base['label']} | {row['seed']} | "
                     f"{init_variant(row['method'])[1]} | {points} | {'–' if seconds is None else f'{seconds:.1f}'} | "
                     f"{m['psnr']:.2f} | {m['ssim']:.3f} | {m['lpips']:.3f} | {m['psnr'] - b['psnr']:+.2f} | "
                     f"{m['lpips'] - b['lpips']:+.3f} |")
    return "\n".join(lines)


def init_summary(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    """Mean paired Δ per scene, views, method and variant (over seeds), with the number of seeds."""
    groups: Dict[Tuple, List[Tuple[float, float]]] = {}
    for row, base in paired(records):
        key = (row["scene"], row["views"], base["label"], init_variant(row["method"])[1])
        groups.setdefault(key, []).append((row["metrics"]["psnr"] - base["metrics"]["psnr"],
                                           row["metrics"]["lpips"] - base["metrics"]["lpips"]))
    if not groups:
        return None
    lines = ["| scene | views | method | init | seeds | mean Δ PSNR | mean Δ LPIPS |", "|" + "---|" * 7]
    for (scene, views, label, variant), deltas in sorted(groups.items()):
        dp = sum(d[0] for d in deltas) / len(deltas)
        dl = sum(d[1] for d in deltas) / len(deltas)
        lines.append(f"| {scene} | {views} | {label} | {variant} | {len(deltas)} | {dp:+.2f} | {dl:+.3f} |")
    return "\n".join(lines)


def init_sections(records: Sequence[Mapping[str, Any]]) -> List[str]:
    table = init_table(records)
    if table is None:
        return []
    return ["", "### Initialisation: random vs triangulated from the training views", "",
            "Each row beside the same method from random points (same scene, views, seed and schedule). Points: "
            "the triangulated points used + the random top-up to num_random (of all triangulated).", "",
            init_summary(records) or "", "", table]
