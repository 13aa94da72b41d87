"""What a finished benchmark run logged, read back for its record: the tensorboard events (peak GPU memory,
nerfstudio's train time, the latest CDW mask M and refined pseudo-view), the loop's ``rro_summary.json`` (rounds,
rollbacks, time inside rounds) and, for a teacher-fed run, every candidate view's CDW decision (``rro_log.jsonl``)
joined with the teacher's score of it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Tuple

from dualdiff3d_ns.jobs.run_files import latest_pseudo_view, pseudo_view_images


def read_events(run_dir: Path) -> Dict[str, Any]:
    """From the run's tensorboard events (every segment): peak GPU memory, nerfstudio's train time, and the latest
    CDW mask M / refined image of the lowest-numbered logged pseudo-view."""
    out: Dict[str, Any] = dict.fromkeys(("peak_gpu_mb", "train_s", "cdw_mask", "pseudo_view", "cdw_step"))
    files = sorted(run_dir.glob("events.out.tfevents.*"))
    if not files:
        return out
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train_total: List[float] = []
    for events in files:
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0, "images": 1})
        acc.Reload()
        tags = acc.Tags()
        for tag in tags.get("scalars", []):
            values = [e.value for e in acc.Scalars(tag)]
            if "GPU Memory" in tag and values:
                out["peak_gpu_mb"] = max(values + ([out["peak_gpu_mb"]] if out["peak_gpu_mb"] is not None else []))
            if tag == "Train Total (time)" and values:
                train_total.append(values[-1])
    out["train_s"] = sum(train_total) if train_total else None
    logged = pseudo_view_images(run_dir)
    if logged:
        _, step, images = latest_pseudo_view(logged)
        out["cdw_mask"], out["pseudo_view"], out["cdw_step"] = images.get("M"), images.get("refined"), step
    return out


def read_rro_summary(run_dir: Path) -> Dict[str, Any]:
    """Round count, rollbacks and the seconds spent inside refinement rounds, from the loop's rro_summary.json."""
    path = run_dir / "rro_summary.json"
    if not path.is_file():
        return dict.fromkeys(("refine_s", "refine_rounds", "rollbacks", "accepted_views", "rejected_views",
                              "refiner_mode", "refiner_weights", "validation_views", "final_guard"))
    summary = json.loads(path.read_text())
    history = summary.get("history", [])
    return {
        "refine_s": round(sum(float(h.get("seconds", 0.0)) for h in history), 3),
        "refine_rounds": int(summary.get("rounds", len(history))),
        "rollbacks": int(summary.get("rollbacks", 0)),
        "accepted_views": int(summary.get("accepted_views", 0)),
        "rejected_views": int(summary.get("rejected_views", 0)),
        # Which real views the rollback (and the final guard) validated on: the table labels each row with it.
        "validation_views": summary.get("validation_views"),
        # What the final guard compared and kept ({"kept": "final" | "best", "final_score", "best_score", ...}).
        "final_guard": summary.get("final_guard"),
        "refiner_mode": summary.get("refiner_mode"),
        # None (runs of older versions, which did not record it): the default weights of their day.
        "refiner_weights": summary.get("refiner_weights") or "default",
    }


def teacher_candidates(run_dir: Path, quality_log: Path) -> List[Dict[str, Any]]:
    """Every candidate view of a teacher-fed run: the loop's decision (rro_log.jsonl) joined by camera position with
    the teacher's score of it (PSNR of I_refine and of I_low against the teacher's render)."""
    from .teacher import read_quality

    scores: Dict[Tuple[float, ...], Dict[str, Any]] = {}
    for line in read_quality(quality_log):
        scores[tuple(line["position"])] = line  # a round repeated after a resume: its latest score
    out = []
    log = run_dir / "rro_log.jsonl"
    events = [json.loads(x) for x in log.read_text().splitlines() if x.strip()] if log.is_file() else []
    for e in events:
        if e.get("event") != "decision":
            continue
        score = scores.get(tuple(e.get("position", ())), {})
        out.append({"round": e["round"], "view": e["view"], "accepted": bool(e["accepted"]),
                    "mean_confidence": e["mean_confidence"], "kept_fraction": e["kept_fraction"],
                    "detail_ratio": e.get("detail_ratio"), "reprojection_ratio": e.get("reprojection_ratio"),
                    "refined_psnr": score.get("refined_psnr"), "low_psnr": score.get("low_psnr")})
    return out
