"""The initialisation table of docs/results.md (issue 22): each method from random points and from points
triangulated from its training views (``<method>-init-<variant>``, schema.INIT_VARIANTS), beside the same method from
random points on the same scene, views, seed and schedule, in PSNR and LPIPS, with what the initialisation found
(points, seconds)."""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from .schema import INIT_LABEL, INIT_SEPARATOR, INIT_VARIANTS, init_variant, teacher_row, TEACHER

def family(method: str) -> str:
    """The method a row is a variant of (``dualdiff3d-plain-init-random`` -> ``dualdiff3d-plain``)."""
    found = init_variant(method)
    return found[0] if found else method


def init_of(record: Mapping[str, Any]) -> str:
    """How the record's run was initialised: the triangulation method it recorded, else random."""
    info = record.get("initialisation")
    return str(info.get("method")) if isinstance(info, dict) else "random"


def normalised(records: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """The records, each under a name that tells it apart from a run of the same method, scene, views, seed and
    schedule that started from other points: within such a group the random run has the bare name (what a bare name
    meant in every table before triangulated became the default) and the others are ``-init-<variant>`` rows. A
    run with no such twin keeps its name (a bare name is the run's default, whatever that was), and so do the
    teacher study's runs (its section states their init) and an init without a variant name (dataparser)."""
    groups: Dict[Tuple, set] = {}
    for r in records:
        groups.setdefault(_key(r), set()).add(init_of(r))
    out = []
    for record in records:
        r = dict(record)
        init = init_of(r)
        exempt = r["method"] == TEACHER or teacher_row(r["method"]) is not None or init not in INIT_VARIANTS
        if not exempt and len(groups[_key(r)]) > 1:
            base = family(r["method"])
            name = base if init == "random" else f"{base}{INIT_SEPARATOR}{init}"
            if name != r["method"]:
                label = str(r.get("label", base)).split(INIT_LABEL)[0]
                r["method"], r["label"] = name, label if init == "random" else f"{label}{INIT_LABEL}{init}"
        out.append(r)
    return out


def _key(record: Mapping[str, Any]) -> Tuple:
    return (record["scene"], record["views"], family(record["method"]), record["seed"], record["iterations"])


def groups(records: Sequence[Mapping[str, Any]]) -> Dict[Tuple, Dict[str, Dict[str, Any]]]:
    """{(scene, views, method family, seed, iterations): {init: record}} where a random run and another init exist."""
    out: Dict[Tuple, Dict[str, Dict[str, Any]]] = {}
    for r in records:
        out.setdefault(_key(r), {})[init_of(r)] = dict(r)
    return {k: v for k, v in sorted(out.items()) if "random" in v and len(v) > 1}


def _order(init: str) -> int:
    return list(INIT_VARIANTS).index(init) if init in INIT_VARIANTS else len(INIT_VARIANTS)


def init_table(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    found = groups(records)
    if not found:
        return None
    lines = ["| scene | views | method | seed | init | points (triangulated + random) | init s | PSNR | SSIM | LPIPS | "
             "Δ PSNR | Δ LPIPS |", "|" + "---|" * 12]
    for (scene, views, method, seed, _), runs in found.items():
        base = runs["random"]["metrics"]
        for init in sorted(runs, key=_order):
            r = runs[init]
            m = r["metrics"]
            info = r.get("initialisation") or {}
            points = "" if init == "random" else (
                f"{info.get('used_points', '–')} + {info.get('random_points', '–')} (of {info.get('points', '–')})")
            seconds = info.get("seconds")
            delta = "| |" if init == "random" else f"| {m['psnr'] - base['psnr']:+.2f} | {m['lpips'] - base['lpips']:+.3f} |"
            lines.append(f"| {scene} | {views} | {method} | {seed} | {init} | {points} | "
                         f"{'' if seconds is None else f'{seconds:.1f}'} | {m['psnr']:.2f} | {m['ssim']:.3f} | "
                         f"{m['lpips']:.3f} {delta}")
    return "\n".join(lines)


def init_summary(records: Sequence[Mapping[str, Any]]) -> Optional[str]:
    """Mean paired Δ (against random, same seed) per scene, views, method and init, with the number of seeds."""
    deltas: Dict[Tuple, List[Tuple[float, float]]] = {}
    for (scene, views, method, _, _), runs in groups(records).items():
        base = runs["random"]["metrics"]
        for init, r in runs.items():
            if init != "random":
                deltas.setdefault((scene, views, method, _order(init), init), []).append(
                    (r["metrics"]["psnr"] - base["psnr"], r["metrics"]["lpips"] - base["lpips"]))
    if not deltas:
        return None
    lines = ["| scene | views | method | init | seeds | mean Δ PSNR | mean Δ LPIPS |", "|" + "---|" * 7]
    for (scene, views, method, _, init), d in sorted(deltas.items()):
        lines.append(f"| {scene} | {views} | {method} | {init} | {len(d)} | {sum(x[0] for x in d) / len(d):+.2f} | "
                     f"{sum(x[1] for x in d) / len(d):+.3f} |")
    return "\n".join(lines)


def init_sections(records: Sequence[Mapping[str, Any]]) -> List[str]:
    table = init_table(records)
    if table is None:
        return []
    return ["", "### Initialisation: random vs triangulated from the training views", "",
            "Each method from random points and from points triangulated from its training views (sparse: SIFT + "
            "pycolmap; stereo: plane sweep kept where a third view agrees), same scene, views, seed and schedule; Δ "
            "against random. Points: the triangulated points used + the random top-up to num_random (of all "
            "triangulated).", "",
            init_summary(records) or "", "", table]
