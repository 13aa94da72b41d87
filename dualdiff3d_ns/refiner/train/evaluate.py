"""Refiner evaluation on held-out triplets (paper's refinement table; issue 6): `dualdiff3d-eval-refiner`.

For every "eval" triplet of a manifest (views of scenes kept out of training): PSNR / SSIM / LPIPS-alex against
the ground truth of the degraded rendering itself and of each given refiner's output (the mean of K samples, as
the RRO loop uses it). Metrics are ns-eval's: torchmetrics PSNR (data range 1), pytorch_msssim SSIM, torchmetrics
LPIPS-alex on [0, 1] images. Results go to JSON and a markdown table (overall and per training-view count), plus a
PNG grid of example triplets: rendered | each refiner | ground truth | reference.

    dualdiff3d-eval-refiner --triplets triplets --refiners dualdiff=runs/dd/final difix=runs/difix/final \\
        --out-json eval.json --out-md eval.md --grid eval.png
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import torch
import tyro

from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.paper import NUM_REFINE_SAMPLES
from dualdiff3d_ns.perceptual import ensure_backbone
from dualdiff3d_ns.torch_utils import default_device
from ..config import EMBEDDED
from ..loading import load_refiner
from .triplets import TripletDataset

DEGRADED = "degraded (rendered)"


class EvalConfigError(DualDiff3DError, ValueError):
    """A `--refiners` entry or another RefinerEvalConfig field is unusable (the message names it)."""


@dataclass
class RefinerEvalConfig:
    """Evaluate refiners on the held-out triplets of a manifest (`dualdiff3d-eval-refiner`)."""

    triplets: Path = Path("triplets")
    """Triplet folder (or its manifest.json) made by `dualdiff3d-make-triplets`."""
    refiners: List[str] = field(default_factory=list)
    """NAME=PATH entries: weights as `load_refiner` reads them (our checkpoint, Difix folder / .pkl, hub id, or
    "embedded": the package's embedded refiner; "default", the older name of the latter, still means it). Each runs
    in the mode its checkpoint was trained in."""
    split: str = "eval"
    """Which triplets: "eval" (held out from training) or "train"."""
    num_samples: int = NUM_REFINE_SAMPLES
    """K samples per view, averaged (the RRO loop's I_refine; paper K = 3)."""
    batch_size: int = 4
    """Views refined per call."""
    out_json: Optional[Path] = None
    """Write the per-method metrics (overall, per training-view count) here."""
    out_md: Optional[Path] = None
    """Write the markdown table here."""
    grid: Optional[Path] = None
    """Write a PNG of example triplets here (rows: triplets; columns: rendered, refiners, ground truth, reference)."""
    num_examples: int = 4
    """Rows of the example grid (spread evenly over the triplets)."""
    seed: int = 0
    """Seed of the refiners' posterior / forward noise."""
    device: Optional[str] = None
    """Torch device; None = CUDA if available, else the CPU."""

    def __post_init__(self) -> None:
        if self.num_samples < 1 or self.batch_size < 1:
            raise EvalConfigError("RefinerEvalConfig.num_samples and batch_size must be >= 1")


def parse_refiners(entries: List[str]) -> List[Tuple[str, str]]:
    """["name=path", ...] -> [(name, path)], names unique ("default" -> "embedded")."""
    out: List[Tuple[str, str]] = []
    for entry in entries:
        name, sep, path = entry.partition("=")
        if not sep or not name or not path:
            raise EvalConfigError(f"--refiners entry {entry!r}: expected NAME=PATH (PATH '{EMBEDDED}' = the embedded "
                                  "refiner)")
        if name in {n for n, _ in out} or name == DEGRADED:
            raise EvalConfigError(f"--refiners: duplicate name {name!r}")
        out.append((name, EMBEDDED if path == "default" else path))
    return out


class Metrics:
    """ns-eval's image metrics on [1, 3, H, W] images in [0, 1]."""

    def __init__(self, device: torch.device) -> None:
        from pytorch_msssim import SSIM
        from torchmetrics.image import PeakSignalNoiseRatio
        from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

        ensure_backbone("alexnet")
        self.psnr = PeakSignalNoiseRatio(data_range=1.0).to(device)
        self.ssim = SSIM(data_range=1.0, size_average=True, channel=3).to(device)
        self.lpips = LearnedPerceptualImagePatchSimilarity(net_type="alex", normalize=True).to(device).eval()

    @torch.no_grad()
    def __call__(self, image: torch.Tensor, target: torch.Tensor) -> Dict[str, float]:
        image, target = image.clamp(0, 1), target.clamp(0, 1)
        return {"psnr": float(self.psnr(image, target)), "ssim": float(self.ssim(image, target)),
                "lpips": float(self.lpips(image, target))}


def _summary(rows: List[Dict[str, float]]) -> Dict[str, float]:
    out: Dict[str, float] = {"n": len(rows)}
    for key in ("psnr", "ssim", "lpips"):
        values = [r[key] for r in rows]
        out[key] = statistics.fmean(values)
        out[f"{key}_std"] = statistics.pstdev(values) if len(values) > 1 else 0.0
    return out


def evaluate(config: RefinerEvalConfig) -> Dict[str, Any]:
    """Metrics of the degraded renders and of every refiner on `config.split` triplets; writes what is asked."""

    refiners = parse_refiners(config.refiners)
    dataset = TripletDataset(config.triplets, config.split)
    device = torch.device(config.device) if config.device else default_device()
    metrics = Metrics(device)
    example_ids = sorted({round(i * (len(dataset) - 1) / max(config.num_examples - 1, 1))
                          for i in range(min(config.num_examples, len(dataset)))})
    per_view: Dict[str, List[Dict[str, float]]] = {DEGRADED: []}
    examples: Dict[int, List[torch.Tensor]] = {i: [dataset[i]["rendered"]] for i in example_ids}
    for i in range(len(dataset)):
        item = dataset[i]
        per_view[DEGRADED].append({**metrics(item["rendered"][None].to(device), item["target"][None].to(device)),
                                   "views": item["num_train_views"]})
    info: Dict[str, Any] = {}
    for name, path in refiners:
        refiner = load_refiner(path, device=device)
        info[name] = {"weights": path, "mode": refiner.config.mode,
                      "params_m": round(sum(p.numel() for p in refiner.parameters()) / 1e6, 3)}
        generator = torch.Generator(device=device).manual_seed(config.seed)
        rows: List[Dict[str, float]] = []
        start = time.perf_counter()
        for first in range(0, len(dataset), config.batch_size):
            items = [dataset[j] for j in range(first, min(first + config.batch_size, len(dataset)))]
            if len({tuple(it["rendered"].shape) for it in items}) > 1:  # mixed sizes: one at a time
                groups = [[it] for it in items]
            else:
                groups = [items]
            for group in groups:
                rendered = torch.stack([it["rendered"] for it in group]).to(device)
                refs = torch.stack([it["reference"] for it in group]).to(device)
                refined = refiner.refine(rendered, refs, num_samples=config.num_samples, generator=generator).mean(1)
                for it, out in zip(group, refined):
                    rows.append({**metrics(out[None], it["target"][None].to(device)), "views": it["num_train_views"]})
                    if it["index"] in examples:
                        examples[it["index"]].append(out.cpu())
        info[name]["seconds"] = round(time.perf_counter() - start, 2)
        per_view[name] = rows
        print(f"dualdiff3d-eval-refiner: {name}: {len(rows)} views in {info[name]['seconds']} s", flush=True)
        del refiner
    results: Dict[str, Any] = {
        "triplets": str(config.triplets), "split": config.split, "num_triplets": len(dataset),
        "scenes": sorted({it[3] for it in dataset.items}), "num_samples": config.num_samples, "seed": config.seed,
        "device": str(device), "refiners": info, "methods": {},
    }
    for name, rows in per_view.items():
        by_views = {str(v): _summary([r for r in rows if r["views"] == v]) for v in sorted({r["views"] for r in rows})}
        results["methods"][name] = {"all": _summary(rows), "by_views": by_views}
    if config.out_json:
        Path(config.out_json).parent.mkdir(parents=True, exist_ok=True)
        Path(config.out_json).write_text(json.dumps(results, indent=1) + "\n")
    if config.out_md:
        Path(config.out_md).parent.mkdir(parents=True, exist_ok=True)
        Path(config.out_md).write_text(markdown(results) + "\n")
    if config.grid and examples:
        write_grid(config.grid, [examples[i] + [dataset[i]["target"], dataset[i]["reference"]] for i in example_ids])
    return results


def markdown(results: Dict[str, Any]) -> str:
    """The table: one row per method, overall and per training-view count (mean ± std over views)."""
    lines = [f"Held-out triplets: {results['num_triplets']} views of {', '.join(results['scenes'])} "
             f"(split '{results['split']}'), K = {results['num_samples']} samples averaged, {results['device']}.", "",
             "| method | train views | n | PSNR ↑ | SSIM ↑ | LPIPS ↓ |", "|---|---|---|---|---|---|"]
    for name, res in results["methods"].items():
        for label, s in [("all", res["all"])] + list(res["by_views"].items()):
            lines.append(f"| {name} | {label} | {s['n']} | {s['psnr']:.2f} ± {s['psnr_std']:.2f} | "
                         f"{s['ssim']:.3f} ± {s['ssim_std']:.3f} | {s['lpips']:.3f} ± {s['lpips_std']:.3f} |")
    return "\n".join(lines)


def write_grid(path: Path, rows: List[List[torch.Tensor]]) -> None:
    """Rows of equally sized [3, H, W] images in [0, 1] -> one PNG."""
    import numpy as np
    from PIL import Image

    image = torch.cat([torch.cat(row, dim=-1) for row in rows], dim=-2).clamp(0, 1)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((image.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)).save(path)


def main(argv: Optional[List[str]] = None) -> int:
    """Console script `dualdiff3d-eval-refiner`."""
    config = tyro.cli(RefinerEvalConfig, args=argv)
    try:
        results = evaluate(config)
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-eval-refiner")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
