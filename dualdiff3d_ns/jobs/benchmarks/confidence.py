"""Confidence against error (issue 11, item 7): how well CDW's terms and M predict where a refined view is wrong.

For every triplet of a folder made by `dualdiff3d-make-triplets` (its runs/ hold the trained 3DGS): the run's render
of the view (colour, depth, opacity), the refiner's K samples with the triplet's reference, CDW's terms against the
run's training views (their real images and rendered depths, reprojected as the RRO loop does), and the per-pixel
error of the refined view against the ground truth, e = mean over RGB of |I_refine − I_gt|. Per noise_strength s:

- the Spearman rank correlation of each term (c_var, c_diff, c_proj) and of M with −e, all pixels of all views pooled
  (1 = the term orders pixels exactly by how right they are; 0 = it carries no information);
- per pixel threshold τ: the fraction of pixels kept (M ≥ τ), the mean e of kept and of zeroed pixels, and the
  refinement's gain there (mean |I_low − I_gt| − e: > 0 where the refined pixel is better than the render);
- per view: mean M against the view's PSNR change (refined − rendered), rank-correlated over views, and the mean
  change of the views CDW accepts and rejects with the given image-level thresholds.

    dualdiff3d-confidence --triplets trip/fern-loo --refiner REFINER \\
        --made-with.downscale-factor 32 --made-with.rasterizer-backend torch \\
        --made-with.model-preset refiner-triplets \\
        --out-json confidence-fern-loo.json

`--made-with` must repeat the settings the triplets were made with (the run is rebuilt to load its checkpoint); a
run that does not reproduce its stored render is an error. Nothing in the triplet folder is written.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch
from scipy.stats import spearmanr
import tyro
from nerfstudio.data.datasets.base_dataset import InputDataset

from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.geometry import intrinsics_matrix, pose_distance, scene_scale
from dualdiff3d_ns.jobs.make_triplets import TripletsConfig, load_run
from dualdiff3d_ns.paper import NUM_REFINE_SAMPLES
from dualdiff3d_ns.refiner.loading import load_refiner
from dualdiff3d_ns.refiner.train.triplets import TripletsError, read_manifest
from dualdiff3d_ns.rro.cdw import CDWConfig, ConfidenceWeighting
from dualdiff3d_ns.rro.psf import PSFConfig
from dualdiff3d_ns.torch_utils import default_device, psnr

RENDER_TOLERANCE = 2.0 / 255
"""Largest mean difference between a reloaded run's render and the stored (uint8) one."""


@dataclass
class ConfidenceErrorConfig:
    """Measure how CDW's confidence terms predict the refined views' per-pixel error on triplets."""

    triplets: Path = Path("triplets")
    """Folder made by dualdiff3d-make-triplets (manifest.json, the .npz files and runs/)."""
    made_with: TripletsConfig = field(default_factory=TripletsConfig)
    """The settings the triplets were made with (downscale factor, rasterizer backend, model overrides, seed)."""
    refiner: Optional[Path] = None
    """Refiner weights as load_refiner reads them; None = the package's shipped default."""
    noise_strengths: List[float] = field(default_factory=lambda: [0.0, 0.1, 0.3, 0.5])
    """Refiner forward-noise strengths to measure (DualDiffConfig.noise_strength)."""
    num_samples: int = NUM_REFINE_SAMPLES
    """K refinements per view (paper: 3); their mean is I_refine, their variance C_var's σ²."""
    thresholds: List[float] = field(default_factory=lambda: [0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    """Pixel thresholds τ to report kept / zeroed pixels at."""
    cdw: CDWConfig = field(default_factory=CDWConfig)
    """The CDW settings (term weights, α/β/γ, image-level thresholds, reprojection)."""
    out_json: Optional[Path] = None
    """Write the results here."""
    seed: int = 0
    """Seed of the refiner's posterior / forward noise."""
    device: Optional[str] = None
    """Torch device; None = CUDA if available, else the CPU."""


def _chosen_views(c2w: torch.Tensor, train_c2w: torch.Tensor, cdw: CDWConfig) -> List[int]:
    # The RRO loop's choice: the max_projection_views training views closest in pose (all when 0 or fewer).
    views = list(range(len(train_c2w)))
    if 0 < cdw.max_projection_views < len(views):
        dist = pose_distance(c2w[None].double(), train_c2w.double(), scene_scale(train_c2w), PSFConfig().angle_weight)[0]
        views = dist.argsort()[: cdw.max_projection_views].tolist()
    return views


def _render_entry(entry: Dict[str, Any], arrays, config: ConfidenceErrorConfig, scratch: Path, device) -> List[Dict]:
    """Per view of one manifest entry: low / gt / ref images, depth, opacity, camera, and the CDW reprojection set."""
    pipeline, dataparser = load_run(entry, config.made_with, config.triplets, scratch)
    model = pipeline.model.to(device).eval()
    parser = dataparser.setup()
    train_out = parser.get_dataparser_outputs("train")
    split = {k: list(v) for k, v in train_out.sparse_split.items() if k in ("train", "val", "test")}
    scale = float(getattr(pipeline.datamanager.config, "camera_res_scale_factor", 1.0))
    train_set = InputDataset(train_out, scale_factor=scale)
    train_cams = train_set.cameras
    train_c2w, train_K = train_cams.camera_to_worlds.float(), intrinsics_matrix(train_cams).float()
    with torch.no_grad():
        train_rgb = [train_set.get_image_float32(i)[..., :3].permute(2, 0, 1).to(device) for i in range(len(train_set))]
        train_depth = [model.get_outputs_for_camera(train_cams[i : i + 1].to(device))["depth"][..., 0]
                       for i in range(len(train_set))]
    wanted = {int(v): k for k, v in enumerate(arrays["view_indices"])}
    views = []
    for part in ("test", "val"):
        if not split.get(part):
            continue
        dataset = InputDataset(parser.get_dataparser_outputs(part), scale_factor=scale)
        for j, image_index in enumerate(split[part]):
            k = wanted.pop(int(image_index), None)
            if k is None:
                continue
            camera = dataset.cameras[j : j + 1]
            with torch.no_grad():
                out = model.get_outputs_for_camera(camera.to(device))
            low = out["rgb"].permute(2, 0, 1).clamp(0, 1)
            stored = torch.from_numpy(arrays["rendered"][k]).permute(2, 0, 1).float().to(device) / 255
            if low.shape != stored.shape or float((low - stored).abs().mean()) > RENDER_TOLERANCE:
                raise TripletsError(f"{entry['file']}: view {image_index}: the reloaded run does not reproduce the "
                                    "stored render (give --made-with the settings the triplets were made with)")
            c2w = camera.camera_to_worlds[0].float()
            chosen = _chosen_views(c2w, train_c2w, config.cdw)
            views.append(dict(
                low=low, depth=out["depth"][..., 0], accumulation=out["accumulation"][..., 0],
                gt=torch.from_numpy(arrays["target"][k]).permute(2, 0, 1).float().to(device) / 255,
                ref=torch.from_numpy(arrays["reference"][k]).permute(2, 0, 1).float().to(device) / 255,
                K=intrinsics_matrix(camera)[0].float().to(device), c2w=c2w.to(device),
                ref_images=[train_rgb[i] for i in chosen], ref_depths=[train_depth[i] for i in chosen],
                ref_Ks=train_K[chosen].to(device), ref_c2ws=train_c2w[chosen].to(device),
            ))
    if wanted:
        raise TripletsError(f"{entry['file']}: views {sorted(wanted)} are not held out of the reloaded run")
    del pipeline
    return views


def _rank_correlation(confidence: torch.Tensor, error: torch.Tensor) -> float:
    """Spearman ρ(confidence, −error) with average ranks for ties (NaN when either is constant). scipy's: it ranks
    in float64; torchmetrics 1.9 sums tied ranks in int32, which overflows for the 10⁵ tied pixels a term such as
    C_proj (0 wherever nothing reprojects) has."""
    if confidence.numel() < 2 or float(confidence.std()) == 0.0 or float(error.std()) == 0.0:
        return float("nan")
    return float(spearmanr(confidence.double().numpy(), -error.double().numpy()).statistic)


def _measure(views: List[Dict], refiner, config: ConfidenceErrorConfig, strength: float) -> Dict[str, Any]:
    refiner.config = refiner.config.replace(noise_strength=strength)
    cdw = ConfidenceWeighting(config.cdw)
    generator = torch.Generator(device="cpu").manual_seed(config.seed)
    pixels: Dict[str, List[torch.Tensor]] = {}
    per_view = []
    for v in views:
        samples = refiner.refine(v["low"][None], v["ref"][None], num_samples=config.num_samples, generator=generator)[0]
        result = cdw(samples, v["low"], v["depth"], v["K"], v["c2w"], v["ref_images"], v["ref_Ks"], v["ref_c2ws"],
                     ref_depths=v["ref_depths"], accumulation=v["accumulation"])
        refined = samples.mean(0)
        err = (refined - v["gt"]).abs().mean(0)
        err_low = (v["low"] - v["gt"]).abs().mean(0)
        for name, term in {**result.terms, "M": result.m, "error": err, "error_low": err_low}.items():
            pixels.setdefault(name, []).append(term.flatten().float().cpu())
        per_view.append(dict(mean_m=result.decision.mean_confidence, accepted=result.decision.accepted,
                             psnr_low=float(psnr(v["low"], v["gt"])), psnr_refined=float(psnr(refined, v["gt"]))))
    flat = {name: torch.cat(parts) for name, parts in pixels.items()}
    err, err_low, m = flat["error"], flat["error_low"], flat["M"]
    terms = [name for name in flat if name not in ("error", "error_low")]
    thresholds = []
    for tau in config.thresholds:
        kept = m >= tau
        zeroed = ~kept
        thresholds.append(dict(
            tau=tau, kept_fraction=float(kept.float().mean()),
            error_kept=float(err[kept].mean()) if kept.any() else float("nan"),
            error_zeroed=float(err[zeroed].mean()) if zeroed.any() else float("nan"),
            gain_kept=float((err_low - err)[kept].mean()) if kept.any() else float("nan"),
            gain_zeroed=float((err_low - err)[zeroed].mean()) if zeroed.any() else float("nan"),
        ))
    change = torch.tensor([p["psnr_refined"] - p["psnr_low"] for p in per_view])
    accepted = torch.tensor([p["accepted"] for p in per_view])
    return dict(
        noise_strength=strength,
        rank_correlation={name: _rank_correlation(flat[name], err) for name in terms},
        term_means={name: float(flat[name].mean()) for name in terms},
        error_refined=float(err.mean()), error_rendered=float(err_low.mean()),
        thresholds=thresholds,
        views=dict(
            psnr_change=float(change.mean()),
            rank_correlation_mean_m=_rank_correlation(torch.tensor([p["mean_m"] for p in per_view]), -change),
            accepted=int(accepted.sum()), rejected=int((~accepted).sum()),
            psnr_change_accepted=float(change[accepted].mean()) if accepted.any() else float("nan"),
            psnr_change_rejected=float(change[~accepted].mean()) if (~accepted).any() else float("nan"),
        ),
        per_view=per_view,
    )


def measure_confidence(config: ConfidenceErrorConfig) -> Dict[str, Any]:
    """Render every triplet's run, refine at each noise strength, and measure the terms against the error."""
    start = time.time()
    manifest = read_manifest(Path(config.triplets))
    device = torch.device(config.device) if config.device else default_device()
    if config.num_samples < 1 or not config.noise_strengths:
        raise TripletsError("dualdiff3d-confidence needs num_samples >= 1 and at least one noise strength")
    refiner = load_refiner(config.refiner, device=device)
    for strength in config.noise_strengths:  # a bad value stops the job before any run is loaded
        refiner.config.replace(noise_strength=strength)
    views: List[Dict] = []
    with tempfile.TemporaryDirectory(prefix="dualdiff3d-confidence-") as scratch:
        for entry in manifest["entries"]:
            with np.load(Path(config.triplets) / entry["file"]) as data:
                arrays = {k: data[k] for k in data.files}
            views += _render_entry(entry, arrays, config, Path(scratch), device)
            print(f"confidence: {entry['file']}: {len(views)} views rendered", flush=True)
    results = [_measure(views, refiner, config, s) for s in config.noise_strengths]
    out = dict(triplets=str(config.triplets), refiner=str(config.refiner or "default"), num_views=len(views),
               num_samples=config.num_samples, cdw=asdict(config.cdw), results=results,
               seconds=round(time.time() - start, 1))
    if config.out_json:
        Path(config.out_json).parent.mkdir(parents=True, exist_ok=True)
        Path(config.out_json).write_text(json.dumps(out, indent=1, default=float) + "\n")
    return out


def markdown(out: Dict[str, Any]) -> str:
    """One row per noise strength: the terms' and M's rank correlations, kept vs zeroed error at each τ."""
    names = list(out["results"][0]["rank_correlation"])
    lines = ["| s | " + " | ".join(f"ρ {n}" for n in names) + " | τ: kept, e kept / e zeroed, gain kept / zeroed |",
             "|---|" + "---|" * (len(names) + 1)]
    for r in out["results"]:
        cells = [f"{r['rank_correlation'][n]:.3f}" for n in names]
        taus = "; ".join(f"{t['tau']}: {t['kept_fraction']:.2f}, {t['error_kept']:.3f}/{t['error_zeroed']:.3f}, "
                         f"{t['gain_kept']:+.4f}/{t['gain_zeroed']:+.4f}" for t in r["thresholds"])
        lines.append(f"| {r['noise_strength']} | " + " | ".join(cells) + f" | {taus} |")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    config = tyro.cli(ConfidenceErrorConfig, args=argv)
    try:
        out = measure_confidence(config)
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-confidence")
    print(markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
