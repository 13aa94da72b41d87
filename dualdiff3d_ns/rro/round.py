"""The round step of the RRO loop (paper §DualDiff3D, Render and Refine): the round's psf_cameras from the training
cameras, a render of each, K refinements of each (I_refine = their mean), CDW's confidence_mask M and the view's
acceptance, and the accepted views into the pool - all or nothing: a round skipped for a non-finite refinement or
running out of memory leaves the pool as it was and asks the trainer for a checkpoint."""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras

from dualdiff3d_ns.errors import DualDiff3DError
from dualdiff3d_ns.geometry import intrinsics_matrix, make_cameras, pose_distance, scene_scale
from dualdiff3d_ns.rro.cdw import CDWResult, ConfidenceWeighting
from dualdiff3d_ns.rro.config import RROConfig
from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.psf import PSFCandidates, make_sampler
from dualdiff3d_ns.rro.refiner_protocol import Refiner, wants_cameras
from dualdiff3d_ns.rro.schedule import Stream
from dualdiff3d_ns.rro.telemetry import Telemetry
from dualdiff3d_ns.rro.views import ViewSet, eval_mode, to_float_rgb
from dualdiff3d_ns.seeding import loop_stream_seed


class NonFiniteRefinement(DualDiff3DError, RuntimeError):
    """The refiner (or the render it was given) produced NaN / inf: the round is skipped."""


def _is_oom(err: BaseException) -> bool:
    return isinstance(err, torch.cuda.OutOfMemoryError) or (
        isinstance(err, RuntimeError) and "out of memory" in str(err).lower()
    )


def _fit(image: Tensor, hw) -> Tensor:
    """The reference view at the render's size (the refiner pairs them pixel-grid to pixel-grid)."""
    if tuple(image.shape[-2:]) == tuple(hw):
        return image
    return F.interpolate(image[None], size=tuple(hw), mode="bilinear", align_corners=False, antialias=True)[0]


@dataclass
class RoundState:
    """What the round step carries between rounds (checkpointed, plain types)."""

    rounds_done: List[int] = field(default_factory=list)
    """Rounds that ran (or were skipped), in order: a resumed run does not repeat them."""
    history: List[Dict[str, Any]] = field(default_factory=list)
    """One summary per round (candidates, accepted, pixels kept / zeroed, pool size, seconds, status)."""
    decisions: List[Dict[str, Any]] = field(default_factory=list)
    """One record per candidate view (its cameras, CDW terms, accepted or why not)."""
    checkpoint_request: Optional[str] = None
    """Why the trainer should write a checkpoint before the next iteration (a round skipped for OOM / NaN: the
    device is near its limit; what is trained so far is saved before anything else can fail). Not checkpointed;
    the trainer clears it once saved."""


@dataclass
class RoundOutcome:
    """What one round did (the rest of the loop reacts to it)."""

    status: str = "ok"
    """"ok" or "skipped (<error>)"."""
    accepted: int = 0
    """Views added to the pool."""
    decisions: List[Dict[str, Any]] = field(default_factory=list)
    """The round's candidate records (also in RoundState.decisions)."""


class RefinementRound:
    """Render -> refine -> CDW -> pool, for one round's PSF cameras."""

    def __init__(self, config: RROConfig, train_views: ViewSet, pool: PseudoViewPool,
                 refiner_factory: Optional[Callable[[torch.device], Refiner]], telemetry: Telemetry):
        self.config = config
        self.train_views = train_views
        """PSF sources, refiner references and reprojection targets: the training views."""
        self.pool = pool
        self.telemetry = telemetry
        self.sampler = make_sampler(config.psf)
        self.cdw = ConfidenceWeighting(config.cdw)
        self._refiner_factory = refiner_factory
        self._refiner: Optional[Refiner] = None  # built by the factory at the first round (GPU memory until then)
        self._train_c2w = train_views.cameras.camera_to_worlds.detach().cpu()
        self._train_K = intrinsics_matrix(train_views.cameras).detach().cpu()
        self.state = RoundState()

    def refiner(self, device: torch.device) -> Refiner:
        """The refiner, built on `device` by the factory the first time it is needed."""
        if self._refiner is None:
            if self._refiner_factory is None:
                raise RuntimeError("RROLoop has no refiner factory")
            refiner = self._refiner_factory(device)
            if not isinstance(refiner, Refiner):
                raise TypeError(
                    f"the RRO refiner factory returned a {type(refiner).__name__}, which has no "
                    "refine(rendered [B,3,H,W], refs [B,3,H,W], num_samples, generator) -> [B,K,3,H,W] "
                    "(dualdiff3d_ns.rro.refiner_protocol.Refiner)"
                )
            self._refiner = refiner
        return self._refiner

    def run(self, step: int, round_idx: int, model) -> RoundOutcome:
        """Refine round `round_idx` at `step`; a non-finite refinement or an OOM skips it (pool untouched)."""
        self.state.rounds_done.append(round_idx)
        outcome = RoundOutcome()
        try:
            outcome.accepted, outcome.decisions = self._refine(step, round_idx, model)
        except (NonFiniteRefinement, RuntimeError) as err:
            if not (isinstance(err, NonFiniteRefinement) or _is_oom(err)):
                raise
            outcome.status = f"skipped ({type(err).__name__}: {str(err).splitlines()[0][:160]})"
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            warnings.warn(f"[RRO] round {round_idx} at step {step} skipped: {err}")
            self.state.checkpoint_request = f"round {round_idx + 1} at step {step} {outcome.status}"
        return outcome

    def record(self, step: int, round_idx: int, outcome: RoundOutcome, started: float, baseline: Optional[float],
               num_rounds: int, validation_mode: str) -> Dict[str, Any]:
        """The round's summary (history, event log, scalars, console line); `started`: its perf_counter start."""
        seconds = time.perf_counter() - started
        decisions, accepted, status = outcome.decisions, outcome.accepted, outcome.status
        rejected = len(decisions) - accepted
        kept = sum(round(d["kept_fraction"] * d["pixels"]) for d in decisions if d["accepted"])
        zeroed = sum(d["pixels"] for d in decisions if d["accepted"]) - kept
        rejected_pixels = sum(d["pixels"] for d in decisions if not d["accepted"])
        summary = {
            "round": round_idx, "step": int(step), "status": status, "candidates": len(decisions),
            "accepted": accepted, "rejected": rejected, "kept_pixels": kept, "zeroed_pixels": zeroed,
            "rejected_view_pixels": rejected_pixels, "pool_size": len(self.pool), "seconds": seconds,
            "baseline_psnr": baseline, "width": float(self.sampler.width(round_idx)),
        }
        self.state.history.append(summary)
        self.telemetry.event("round", **summary)
        self.telemetry.scalars(step, {
            "accepted_views": accepted, "rejected_views": rejected, "kept_pixels": kept, "zeroed_pixels": zeroed,
            "rejected_view_pixels": rejected_pixels, "pool_size": len(self.pool), "round_seconds": seconds,
        })
        colour = "green" if status == "ok" else "yellow"
        self.telemetry.say(
            f"[bold {colour}][RRO] round {round_idx + 1}/{num_rounds} @ step {step}: "
            f"{accepted}/{len(decisions)} views accepted ({kept} pixels kept, {zeroed} zeroed), {rejected} rejected, "
            f"pool {len(self.pool)}, "
            f"baseline score {baseline:.2f} ({validation_mode}), {seconds:.1f} s"
            + ("" if status == "ok" else f" — {status}")
        )
        return summary

    def mark_rolled_back(self, round_idx: int, step: int) -> None:
        """The round's views were discarded by a rollback at `step`."""
        for entry in self.state.history:
            if entry["round"] == round_idx:
                entry["rolled_back_at"] = int(step)

    def accepted_views(self) -> int:
        """Pseudo-views accepted over the run (0: nothing ever reached training, the run is the plain run)."""
        return sum(h["accepted"] for h in self.state.history)

    # ------------------------------------------------------------------ render -> refine -> CDW
    def _refine(self, step: int, round_idx: int, model) -> Tuple[int, List[Dict[str, Any]]]:
        """Render -> refine -> CDW for this round's PSF cameras; accepted views go to the pool (all or nothing)."""
        cfg = self.config
        device = model.device
        psf_gen = torch.Generator().manual_seed(loop_stream_seed(cfg.seed, Stream.PSF, round_idx))
        cands = self.sampler.sample(self._train_c2w, round_idx, psf_gen)
        if len(cands) == 0:
            return 0, []
        ref_gen = torch.Generator(device=device).manual_seed(loop_stream_seed(cfg.seed, Stream.REFINER, round_idx))
        new_views: List[Dict[str, Any]] = []
        decisions: List[Dict[str, Any]] = []
        with eval_mode(model):
            background = model.background_color.to(device)
            train_rgb = [to_float_rgb(img.to(device), background).permute(2, 0, 1) for img in self.train_views.images]
            train_depth = self._train_depths(model) if cfg.cdw.enabled else None
            anchors = cands.anchor_indices
            intr = torch.stack([self._train_K[anchors, 0, 0], self._train_K[anchors, 1, 1],
                                self._train_K[anchors, 0, 2], self._train_K[anchors, 1, 2]], dim=1)
            sizes = torch.stack([self.train_views.cameras.width[anchors, 0], self.train_views.cameras.height[anchors, 0]], dim=1)
            cams = make_cameras(cands.camera_to_worlds, intr, sizes)
            # Candidates of one image size are refined together, refine_batch_size at a time.
            order = sorted(range(len(cands)), key=lambda i: (int(sizes[i, 1]), int(sizes[i, 0]), i))
            batches: List[List[int]] = []
            for i in order:
                if batches and len(batches[-1]) < cfg.refine_batch_size and tuple(sizes[batches[-1][0]]) == tuple(sizes[i]):
                    batches[-1].append(i)
                else:
                    batches.append([i])
            for batch in batches:
                renders = [model.get_outputs_for_camera(cams[i : i + 1].to(device)) for i in batch]
                low = torch.stack([r["rgb"].permute(2, 0, 1) for r in renders])  # I_low [B, 3, H, W]
                refs = torch.stack([_fit(train_rgb[int(cands.reference_indices[i])], low.shape[-2:]) for i in batch])
                if not bool(torch.isfinite(low).all()):
                    raise NonFiniteRefinement("non-finite render of a PSF camera")
                refiner = self.refiner(device)
                extra = {"cameras": cams[torch.tensor(batch)]} if wants_cameras(refiner) else {}
                samples = refiner.refine(low, refs, num_samples=cfg.num_refine_samples, generator=ref_gen, **extra)
                if not bool(torch.isfinite(samples).all()):
                    raise NonFiniteRefinement("non-finite refiner output")
                for b, i in enumerate(batch):
                    result = self._confidence(i, cands, cams, samples[b], low[b], renders[b], train_rgb, train_depth)
                    decisions.append(self._decision(step, round_idx, i, cands, result))
                    if i < cfg.num_logged_views:
                        self.telemetry.view_images(
                            step, i,
                            {"low_quality_render": low[b], "refined": samples[b].mean(0), "reference": refs[b]},
                            {"M": result.m, "confidence_mask": result.confidence_mask, **result.terms},
                        )
                    if result.decision.accepted:
                        new_views.append({
                            "camera_to_world": cands.camera_to_worlds[i],
                            "intrinsics": intr[i],
                            "image": samples[b].mean(0).permute(1, 2, 0),  # I_refine = mean of the K samples
                            "confidence_mask": result.confidence_mask,
                            "reference_idx": self.train_views.indices[int(cands.reference_indices[i])],
                        })
        decisions.sort(key=lambda d: d["view"])
        for record in decisions:
            self._report_decision(record)
        for view in new_views:  # only once the whole round succeeded: a skipped round leaves the pool untouched
            self.pool.add(round_idx=round_idx, **view)
        return len(new_views), decisions

    def _train_depths(self, model) -> List[Tensor]:
        """Rendered depth [H, W] of every training view: the occlusion test of C_proj."""
        depths = []
        for i in range(len(self.train_views)):
            out = model.get_outputs_for_camera(self.train_views.cameras[i : i + 1].to(model.device))
            depths.append(out["depth"][..., 0])
        return depths

    def _confidence(self, i, cands: PSFCandidates, cams: Cameras, samples, low, render, train_rgb, train_depth) -> CDWResult:
        cfg = self.config.cdw
        c2w = cands.camera_to_worlds[i]
        chosen = list(range(len(self.train_views)))
        if cfg.enabled and 0 < cfg.max_projection_views < len(chosen):
            dist = pose_distance(c2w[None].double(), self._train_c2w.double(), scene_scale(self._train_c2w), self.config.psf.angle_weight)[0]
            chosen = dist.argsort()[: cfg.max_projection_views].tolist()
        device = samples.device
        depth = render["depth"][..., 0] if render.get("depth") is not None else torch.full(low.shape[-2:], float("nan"), device=device)
        return self.cdw(
            samples,
            low,
            depth,
            intrinsics_matrix(cams[i : i + 1])[0].to(device),
            c2w.to(device),
            [train_rgb[j] for j in chosen],
            self._train_K[chosen].to(device),
            self._train_c2w[chosen].to(device),
            ref_depths=[train_depth[j] for j in chosen] if train_depth is not None else None,
            accumulation=render["accumulation"][..., 0],
        )

    def _decision(self, step, round_idx, i, cands: PSFCandidates, result: CDWResult) -> Dict[str, Any]:
        idx = self.train_views.indices
        return {
            "round": round_idx, "step": int(step), "view": int(i),
            "anchor": idx[int(cands.anchor_indices[i])], "partner": idx[int(cands.partner_indices[i])],
            "t": float(cands.t[i]), "reference": idx[int(cands.reference_indices[i])],
            "position": [round(float(v), 5) for v in cands.camera_to_worlds[i, :3, 3]],
            "pixels": int(result.m.numel()), **result.decision.to_dict(),
        }

    def _report_decision(self, record: Dict[str, Any]) -> None:
        self.state.decisions.append(record)
        self.telemetry.event("decision", **record)
        verdict = "[green]accepted[/green]" if record["accepted"] else f"[red]rejected[/red] ({record['reason']})"
        terms = " ".join(f"{name} {record['mean_' + name]:.2f}" for name in self.config.cdw.weights)
        self.telemetry.say(
            f"[RRO] round {record['round']} view {record['view']}: train {record['anchor']}→{record['partner']} "
            f"t={record['t']:+.2f}, ref {record['reference']}: mean M {record['mean_confidence']:.3f}, kept "
            f"{record['kept_fraction']:.2f}, projected {record['projected_fraction']:.2f} ({terms}) -> {verdict}",
            timestamped=True,
        )

    # ------------------------------------------------------------------ checkpointing (weights_only-loadable)
    def state_dict(self) -> Dict[str, Any]:
        s = self.state
        return {"rounds_done": list(s.rounds_done), "history": [dict(h) for h in s.history],
                "decisions": [dict(d) for d in s.decisions]}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.state.rounds_done = [int(r) for r in state["rounds_done"]]
        self.state.history = [dict(h) for h in state["history"]]
        self.state.decisions = [dict(d) for d in state["decisions"]]
