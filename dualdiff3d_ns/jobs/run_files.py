"""Reading what a finished nerfstudio run of ours leaves in its folder: ns-eval's test-view renders and the RRO loop's
pseudo-view images in the tensorboard events. Shared by the benchmark harness and the demo's summary picture."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, Tuple

from dualdiff3d_ns.errors import DualDiff3DError

PSEUDO_VIEW_IMAGES = ("low_quality_render", "refined", "reference", "M")
"""Images the RRO loop logs per pseudo-view (rro/loop.py _log_images) that the jobs read back."""


class RunFilesError(DualDiff3DError, ValueError):
    """A run folder lacks a file a job needs; the message names it."""


def test_view_pair(renders_dir: Path, view: int):
    """(ground truth, render) PIL images of test view `view` from ns-eval's --render-output-path (splatfacto writes
    them side by side into eval_img_NNNN.png)."""
    from PIL import Image

    path = Path(renders_dir) / f"eval_img_{view:04d}.png"
    if not path.is_file():
        found = sorted(p.name for p in Path(renders_dir).glob("*.png"))
        raise RunFilesError(f"{path}: no such ns-eval render (found {found[:4]}); run ns-eval with "
                            "--render-output-path, or choose a smaller test view")
    with Image.open(path) as combined:
        combined = combined.convert("RGB")
        if combined.width % 2:
            raise RunFilesError(f"{path}: width {combined.width} is not [ground truth | prediction]")
        half = combined.width // 2
        return combined.crop((0, 0, half, combined.height)), combined.crop((half, 0, combined.width, combined.height))


def pseudo_view_images(run_dir: Path) -> Dict[Tuple[int, int], Dict[str, bytes]]:
    """{(logged view, step): {image name: encoded PNG}} of every pseudo-view the loop logged, over every events file
    of the run (a resumed run has several)."""
    out: Dict[Tuple[int, int], Dict[str, bytes]] = {}
    files = sorted(Path(run_dir).glob("events.out.tfevents.*"))
    if not files:
        return out
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    pattern = re.compile(r"RRO/view_(\d+)/(" + "|".join(PSEUDO_VIEW_IMAGES) + ")")
    for events in files:
        acc = EventAccumulator(str(events), size_guidance={"images": 0, "scalars": 1})
        acc.Reload()
        for tag in acc.Tags().get("images", []):
            match = pattern.fullmatch(tag)
            if match:
                for event in acc.Images(tag):
                    out.setdefault((int(match.group(1)), event.step), {})[match.group(2)] = event.encoded_image_string
    return out


def latest_pseudo_view(images: Dict[Tuple[int, int], Dict[str, bytes]]) -> Tuple[int, int, Dict[str, bytes]]:
    """(view, step, images) of the lowest-numbered logged view at its latest step; raises when nothing was logged."""
    if not images:
        raise RunFilesError("no pseudo-view images in the run's tensorboard events (a run without RRO rounds, or "
                            "trained without --vis tensorboard)")
    view = min(v for v, _ in images)
    step = max(s for v, s in images if v == view)
    return view, step, images[(view, step)]
