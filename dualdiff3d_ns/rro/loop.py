"""The reliability-enhanced RRO loop itself (paper §DualDiff3D): at each round, cache the scene (rollback_state),
render PSF cameras, refine each K times, weight and filter them with CDW, add the accepted ones to the pool; between
rounds, validate and roll back after repeated non-improvement; serve pseudo-views to training at the real-view ratio.

`RROLoop.before_iteration` is the single entry point the training callback calls, BEFORE the training iteration:
that is the only moment where the scene may be rendered for RRO or replaced by a rollback — after an iteration
splatfacto's densification still needs the ``info`` of that iteration's render and the current Gaussian count.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.utils import writer
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.errors import DualDiff3DError
from dualdiff3d_ns.geometry import intrinsics_matrix, make_cameras, pose_distance, scene_scale
from dualdiff3d_ns.torch_utils import psnr
from dualdiff3d_ns.rro.cdw import ConfidenceWeighting, CDWResult
from dualdiff3d_ns.rro.config import RROConfig
from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.psf import PSFCandidates, make_sampler
from dualdiff3d_ns.rro.refiner_protocol import Refiner, wants_cameras
from dualdiff3d_ns.gaussian_optimizers import rebind_optimizers
from dualdiff3d_ns.rro.rollback import RollbackCache
from dualdiff3d_ns.rro.schedule import RROSchedule, ValidationMonitor


LPIPS_MIN_SIZE = 32
"""Smallest image side LPIPS-alex can take (its pooling stack); smaller validation views are scored by PSNR alone."""


class NonFiniteRefinement(DualDiff3DError, RuntimeError):
    """The refiner (or the render it was given) produced NaN / inf: the round is skipped."""


@dataclass
class ViewSet:
    """Real views with their cameras: images [H, W, 3|4] (uint8 or float in [0, 1]) and `indices` into the split."""

    cameras: Cameras
    images: List[Tensor]
    indices: List[int]
    name: str = ""

    def __len__(self) -> int:
        return len(self.images)


def _is_oom(err: BaseException) -> bool:
    return isinstance(err, torch.cuda.OutOfMemoryError) or (
        isinstance(err, RuntimeError) and "out of memory" in str(err).lower()
    )


@contextmanager
def eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """Render as for evaluation (no dropping, no random background, full resolution), then restore the mode."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        model.train(was_training)


def to_float_rgb(image: Tensor, background: Optional[Tensor] = None) -> Tensor:
    """[H, W, 3|4] uint8/float image -> float [H, W, 3] in [0, 1]; RGBA is composited over `background` (as
    splatfacto composites ground truth)."""
    img = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
    if img.shape[-1] == 4:
        bg = background.to(img.device, img.dtype) if background is not None else torch.ones(3, device=img.device)
        img = img[..., :3] * img[..., 3:4] + bg * (1.0 - img[..., 3:4])
    return img[..., :3]


def _gray(x: Tensor) -> Tensor:
    """[H, W] map in [0, 1] -> [H, W, 3] for tensorboard."""
    return x.float().clamp(0, 1)[..., None].expand(*x.shape, 3).cpu()


class RROLoop:
    """State and steps of the RRO loop; owned by the RRO datamanager, driven by its training callback."""

    def __init__(
        self,
        config: RROConfig,
        pool: PseudoViewPool,
        train_views: ViewSet,
        validation_views: ViewSet,
        validation_mode: str,
        refiner_factory: Optional[Callable[[torch.device], Refiner]] = None,
    ):
        self.config = config
        self.pool = pool
        self.train_views = train_views
        self.validation_views = validation_views
        self.validation_mode = validation_mode
        self.sampler = make_sampler(config.psf)
        self.cdw = ConfidenceWeighting(config.cdw)
        self.cache = RollbackCache(storage_device="cpu" if config.rollback_storage == "cpu" else None)
        self.monitor = ValidationMonitor(config.rollback_patience, config.rollback_min_delta)
        # The final guard's candidate: the best validated scene so far (often the same dict as the round cache).
        self.best = RollbackCache(storage_device=self.cache.storage_device)
        self._refiner_factory = refiner_factory
        self._refiner: Optional[Refiner] = None  # built by the factory at the first round (GPU memory until then)
        self.suspended = False
        """True while the trainer trains the plain twin (rro.final_guard_plain_twin): no validation, no round, no
        pseudo-view; the loop's state stays as the RRO phase left it."""
        self.checkpoint_request: Optional[str] = None
        """Why the trainer should write a checkpoint before the next iteration (a round skipped for OOM / NaN: the
        device is near its limit; what is trained so far is saved before anything else can fail). The trainer
        clears it once saved."""
        self.schedule: Optional[RROSchedule] = None
        self.log_path: Optional[Path] = None
        self._bound_step: Optional[int] = None
        # Plain-python state (checkpointed).
        self.pseudo_active = False
        self.rounds_done: List[int] = []
        self.rollbacks = 0
        self.history: List[Dict[str, Any]] = []  # one summary per round
        self.decisions: List[Dict[str, Any]] = []  # one record per candidate view
        self.validation_curve: List[Tuple[int, float]] = []
        self.baseline_psnr: Optional[float] = None  # PSNR of the cached scene of the current round
        self.best_psnr: Optional[float] = None  # validation PSNR of self.best's scene
        self.guard: Optional[Dict[str, Any]] = None  # what the final guard saw and kept (finish())
        ratio = Fraction(config.real_view_ratio).limit_denominator(1000)
        self._pseudo_share = 1 - ratio  # exact: p pseudo-views in every block of d iterations
        self._train_c2w = train_views.cameras.camera_to_worlds.detach().cpu()
        self._train_K = intrinsics_matrix(train_views.cameras).detach().cpu()

    # ------------------------------------------------------------------ set-up
    def set_schedule(self, last_iteration: Optional[int]) -> RROSchedule:
        """Fix the schedule once the trainer's length is known (refine_stop=None -> its last iteration + 1)."""
        cfg = self.config
        stop = cfg.refine_stop if cfg.refine_stop is not None else (last_iteration if last_iteration is not None else 0)
        if not cfg.enabled:
            stop = cfg.refine_start  # no rounds
        self.schedule = RROSchedule(cfg.refine_start, cfg.refine_every, stop, cfg.validate_every)
        return self.schedule

    def describe(self) -> str:
        s = self.schedule
        rounds = f"{s.num_rounds} rounds at {s.refine_start}..{s.round_steps()[-1]} every {s.refine_every}" if s and s.num_rounds else "no rounds"
        return (
            f"[RRO] {rounds}; {len(self.train_views)} training views; validation on {self.validation_mode} views "
            f"{self.validation_views.indices} ({len(self.validation_views)}); refiner {self.config.refiner_mode} "
            f"({self.config.refiner_weights or 'default weights'}); PSF {'on' if self.config.psf.enabled else 'off (random poses)'}; "
            f"CDW {'on' if self.config.cdw.enabled else 'off (M = 1)'}"
        )

    @property
    def refiner(self) -> Refiner:
        if self._refiner is None:
            if self._refiner_factory is None:
                raise RuntimeError("RROLoop has no refiner factory")
            refiner = self._refiner_factory(self._device)
            if not isinstance(refiner, Refiner):
                raise TypeError(
                    f"the RRO refiner factory returned a {type(refiner).__name__}, which has no "
                    "refine(rendered [B,3,H,W], refs [B,3,H,W], num_samples, generator) -> [B,K,3,H,W] "
                    "(dualdiff3d_ns.rro.refiner_protocol.Refiner)"
                )
            self._refiner = refiner
        return self._refiner

    # ------------------------------------------------------------------ the training callback
    def before_iteration(self, step: int, model, optimizers) -> None:
        """Run whatever the schedule asks at `step`: validation (and rollback), then a refinement round."""
        if self.schedule is None:
            raise RuntimeError("RROLoop.set_schedule must run before training")
        if self.suspended:
            return
        self._device = model.device
        if self._bound_step is None:
            # A resumed model got new Parameters from load_state_dict after the optimizers were built.
            if rebind_optimizers(model.gauss_params, optimizers):
                CONSOLE.log("[RRO] re-pointed the Gaussian optimizers at the loaded parameters")
            self._bound_step = step
        round_idx = self.schedule.round_index(step)
        if self.schedule.is_validation_step(step):
            self._validate(step, model, optimizers, round_start=round_idx is not None)
        if round_idx is not None and round_idx not in self.rounds_done:
            self._run_round(step, round_idx, model, optimizers)

    def pseudo_view_index(self, step: int) -> Optional[int]:
        """Pool index to train on at `step`, or None for a real view.

        With real_view_ratio = 1 - p/d, every block of d consecutive iterations holds exactly p pseudo-views, at
        positions drawn per block from the seed, so pseudo-views never lock onto periodic events (logging,
        densification, opacity resets). A pure function of (seed, step, pool size): a resumed run serves exactly
        what the original would have. Pseudo-views are visited in a seeded permutation per pass over the pool.
        """
        if self.suspended or not self.pseudo_active or len(self.pool) == 0:
            return None
        p, d = self._pseudo_share.numerator, self._pseudo_share.denominator
        if p == 0:
            return None
        block, pos = divmod(step, d)
        slots = torch.randperm(d, generator=torch.Generator().manual_seed(self._mix_seed(block)))[:p]
        if pos not in set(slots.tolist()):
            return None
        ordinal = block * p + int((slots < pos).sum())  # pseudo-views served before this one
        n = len(self.pool)
        epoch, k = divmod(ordinal, n)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(self._mix_seed(-1 - epoch)))
        return int(order[k])

    def _mix_seed(self, key: int) -> int:
        return (self.config.seed * 1_000_003 + 15_485_863 * key) % (2**63 - 1)

    # ------------------------------------------------------------------ validation and rollback
    @torch.no_grad()
    def validation_metrics(self, model) -> Dict[str, float]:
        """Mean PSNR and LPIPS of the current scene on the validation views (never the test split), and the score
        the rollback and the final guard compare: PSNR − rro.validation_lpips_db · LPIPS (dB)."""
        values, perceptual = [], []
        weight = self.config.validation_lpips_db
        with eval_mode(model):
            background = model.background_color.to(model.device)  # what eval renders composite over
            for i, image in enumerate(self.validation_views.images):
                out = model.get_outputs_for_camera(self.validation_views.cameras[i : i + 1].to(model.device))
                gt = to_float_rgb(image.to(model.device), background)
                values.append(psnr(out["rgb"], gt))
                if weight > 0 and min(gt.shape[:2]) >= LPIPS_MIN_SIZE:
                    to_batch = lambda im: im.permute(2, 0, 1)[None].clamp(0, 1)  # noqa: E731
                    perceptual.append(float(model.perceptual("alex")(to_batch(out["rgb"]), to_batch(gt))))
        metrics = {"psnr": float(sum(values) / len(values))}
        metrics["lpips"] = float(sum(perceptual) / len(perceptual)) if perceptual else float("nan")
        metrics["score"] = metrics["psnr"] - (weight * metrics["lpips"] if perceptual else 0.0)
        return metrics

    def validation_psnr(self, model) -> float:
        """The validation score (PSNR − rro.validation_lpips_db · LPIPS; plain PSNR when that weight is 0)."""
        return self.validation_metrics(model)["score"]

    def _validate(self, step: int, model, optimizers, round_start: bool) -> None:
        metrics = self.validation_metrics(model)
        value = metrics["score"]
        self.validation_curve.append((int(step), value))
        writer.put_scalar(name="RRO/validation_psnr", scalar=metrics["psnr"], step=step)
        writer.put_scalar(name="RRO/validation_score", scalar=value, step=step)
        verdict = self.monitor.update(value)
        self._log({"event": "validation", "step": step, "psnr": metrics["psnr"], "lpips": metrics["lpips"],
                   "score": value, "verdict": verdict, "views": self.validation_mode})
        if verdict != "idle":
            CONSOLE.log(f"[RRO] step {step}: validation PSNR {metrics['psnr']:.2f} dB, LPIPS {metrics['lpips']:.3f}, "
                        f"score {value:.2f} ({self.validation_mode} views) -> {verdict}")
        if verdict == "rollback":
            self._rollback(step, model, optimizers)  # the baseline becomes the cached scene's PSNR
        elif round_start:
            self.baseline_psnr = value  # the round's cache (taken next) is the guard's candidate
        else:
            self._keep_if_best(step, value, model, optimizers)

    def _rollback(self, step: int, model, optimizers) -> None:
        state = self.cache.rollback_state
        if state is None:
            warnings.warn(f"[RRO] step {step}: rollback requested but no rollback_state is cached; continuing")
            return
        self.cache.restore(model.gauss_params, optimizers, model.strategy_state)
        removed = self.pool.discard_round(state["round"])
        self.pseudo_active = False  # real views only until the next round
        self.rollbacks += 1
        # The restored scene is the cached one, whose PSNR was measured when it was cached.
        self.baseline_psnr = state.get("baseline_psnr", self.baseline_psnr)
        writer.put_scalar(name="RRO/rollbacks", scalar=self.rollbacks, step=step)
        for entry in self.history:
            if entry["round"] == state["round"]:
                entry["rolled_back_at"] = int(step)
        self._log({"event": "rollback", "step": step, "round": state["round"], "cached_step": state["step"],
                   "discarded_views": removed, "rollbacks": self.rollbacks})
        CONSOLE.print(
            f"[bold yellow][RRO] step {step}: {self.config.rollback_patience} validations without improvement -> "
            f"rolled back to the cache of round {state['round']} (step {state['step']}), discarded {removed} "
            f"pseudo-views; real views only until the next round"
        )

    # ------------------------------------------------------------------ the final guard
    def _keep_if_best(self, step: int, value: float, model, optimizers, cached: Optional[Dict[str, Any]] = None) -> None:
        """Remember the scene validated at `step` if it beats every earlier one (`cached`: it is already copied)."""
        if not self.config.final_guard or (self.best_psnr is not None and value <= self.best_psnr):
            return
        if cached is not None:
            self.best.rollback_state = cached  # shared with the round cache: restores copy out, neither is mutated
        else:
            self.best.snapshot(model.gauss_params, optimizers, model.strategy_state, step, self.schedule.current_round(step))
        self.best.rollback_state["baseline_psnr"] = value
        self.best_psnr = value

    @torch.no_grad()
    def accepted_views(self) -> int:
        """Pseudo-views accepted over the run (0: nothing ever reached training, the run is the plain run)."""
        return sum(h["accepted"] for h in self.history)

    def record_plain_twin(self, twin: Dict[str, Any]) -> None:
        """What the trainer's plain-twin comparison saw and kept (part of the final guard's record)."""
        if self.guard is not None:
            self.guard["plain_twin"] = twin
        self._log({"event": "plain_twin", **twin})

    def finish(self, step: int, model, optimizers) -> Optional[Dict[str, Any]]:
        """The final guard (config.final_guard), after the last iteration and before the final checkpoint: validate
        the final scene; if the best validated scene scored higher, restore it exactly. Returns what it did (also in
        rro_summary.json as "final_guard"), None when it had nothing to compare (disabled or no round ran)."""
        if not self.config.final_guard or self.best.rollback_state is None or self.schedule is None:
            return None
        self._device = model.device
        value = self.validation_psnr(model)
        best = self.best.rollback_state
        # A run whose every candidate was refused never trained on a pseudo-view: it IS the plain run of its seed, so
        # it is kept as it is, whatever an earlier validation of that same training scored.
        accepted = self.accepted_views()
        keep_best = value < self.best_psnr and accepted > 0
        if keep_best:
            self.cache.rollback_state = None  # the round cache may be the same dict; nothing may restore it later
            self.best.restore(model.gauss_params, optimizers, model.strategy_state)
        self.guard = {"step": int(step), "final_score": value, "best_score": self.best_psnr, "best_step": int(best["step"]),
                      "kept": "best" if keep_best else "final", "views": self.validation_mode,
                      "score": "psnr - %g * lpips" % self.config.validation_lpips_db,
                      "accepted_views": accepted}
        self._log({"event": "final_guard", **self.guard})
        writer.put_scalar(name="RRO/final_guard_kept_best", scalar=float(keep_best), step=step)
        kept, style = (f"step {best['step']}'s", "bold yellow") if keep_best else ("the last", "bold")
        CONSOLE.print(
            f"[{style}][RRO] final guard: the last scene validates at {value:.2f}, the best earlier one (step "
            f"{best['step']}) at {self.best_psnr:.2f} (score PSNR − {self.config.validation_lpips_db:g}·LPIPS, "
            f"{self.validation_mode} views; {accepted} pseudo-views accepted) -> kept {kept}"
        )
        return self.guard

    # ------------------------------------------------------------------ one refinement round
    def _run_round(self, step: int, round_idx: int, model, optimizers) -> None:
        t0 = time.perf_counter()
        if not self.schedule.is_validation_step(step):  # refine_every is not a multiple of validate_every
            self.baseline_psnr = self.validation_psnr(model)
        self.cache.snapshot(model.gauss_params, optimizers, model.strategy_state, step, round_idx)
        self.cache.rollback_state["baseline_psnr"] = self.baseline_psnr
        self._keep_if_best(step, self.baseline_psnr, model, optimizers, cached=self.cache.rollback_state)
        self.rounds_done.append(round_idx)
        status, accepted, decisions = "ok", 0, []
        try:
            accepted, decisions = self._refine(step, round_idx, model)
        except (NonFiniteRefinement, RuntimeError) as err:
            if not (isinstance(err, NonFiniteRefinement) or _is_oom(err)):
                raise
            status = f"skipped ({type(err).__name__}: {str(err).splitlines()[0][:160]})"
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            warnings.warn(f"[RRO] round {round_idx} at step {step} skipped: {err}")
            self.checkpoint_request = f"round {round_idx + 1} at step {step} {status}"
        self.pseudo_active = len(self.pool) > 0
        self.monitor.start_round(self.baseline_psnr, watch=accepted > 0)
        seconds = time.perf_counter() - t0
        rejected = len(decisions) - accepted
        kept = sum(round(d["kept_fraction"] * d["pixels"]) for d in decisions if d["accepted"])
        zeroed = sum(d["pixels"] for d in decisions if d["accepted"]) - kept
        rejected_pixels = sum(d["pixels"] for d in decisions if not d["accepted"])
        summary = {
            "round": round_idx, "step": int(step), "status": status, "candidates": len(decisions),
            "accepted": accepted, "rejected": rejected, "kept_pixels": kept, "zeroed_pixels": zeroed,
            "rejected_view_pixels": rejected_pixels, "pool_size": len(self.pool), "seconds": seconds,
            "baseline_psnr": self.baseline_psnr, "width": float(self.sampler.width(round_idx)),
        }
        self.history.append(summary)
        self._log({"event": "round", **summary})
        for name, value in (("accepted_views", accepted), ("rejected_views", rejected), ("kept_pixels", kept),
                            ("zeroed_pixels", zeroed), ("rejected_view_pixels", rejected_pixels),
                            ("pool_size", len(self.pool)), ("round_seconds", seconds)):
            writer.put_scalar(name=f"RRO/{name}", scalar=value, step=step)
        colour = "green" if status == "ok" else "yellow"
        CONSOLE.print(
            f"[bold {colour}][RRO] round {round_idx + 1}/{self.schedule.num_rounds} @ step {step}: "
            f"{accepted}/{len(decisions)} views accepted ({kept} pixels kept, {zeroed} zeroed), {rejected} rejected, "
            f"pool {len(self.pool)}, "
            f"baseline score {self.baseline_psnr:.2f} ({self.validation_mode}), {seconds:.1f} s"
            + ("" if status == "ok" else f" — {status}")
        )

    def _refine(self, step: int, round_idx: int, model) -> Tuple[int, List[Dict[str, Any]]]:
        """Render -> refine -> CDW for this round's PSF cameras; accepted views go to the pool (all or nothing)."""
        cfg = self.config
        device = model.device
        cands = self.sampler.sample(self._train_c2w, round_idx, torch.Generator().manual_seed(self._seed(round_idx)))
        if len(cands) == 0:
            return 0, []
        ref_gen = torch.Generator(device=device).manual_seed(self._seed(round_idx) + 1)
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
                refs = torch.stack([self._fit(train_rgb[int(cands.reference_indices[i])], low.shape[-2:]) for i in batch])
                if not bool(torch.isfinite(low).all()):
                    raise NonFiniteRefinement("non-finite render of a PSF camera")
                extra = {"cameras": cams[torch.tensor(batch)]} if wants_cameras(self.refiner) else {}
                samples = self.refiner.refine(low, refs, num_samples=cfg.num_refine_samples, generator=ref_gen, **extra)
                if not bool(torch.isfinite(samples).all()):
                    raise NonFiniteRefinement("non-finite refiner output")
                for b, i in enumerate(batch):
                    result = self._confidence(i, cands, cams, samples[b], low[b], renders[b], train_rgb, train_depth)
                    record = self._record(step, round_idx, i, cands, result)
                    decisions.append(record)
                    if i < cfg.num_logged_views:
                        self._log_images(step, i, low[b], samples[b].mean(0), refs[b], result)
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
            self._log_decision(record)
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

    @staticmethod
    def _fit(image: Tensor, hw) -> Tensor:
        """The reference view at the render's size (the refiner pairs them pixel-grid to pixel-grid)."""
        if tuple(image.shape[-2:]) == tuple(hw):
            return image
        return F.interpolate(image[None], size=tuple(hw), mode="bilinear", align_corners=False, antialias=True)[0]

    def _seed(self, round_idx: int) -> int:
        return self.config.seed * 1_000_003 + 7919 * (round_idx + 1)

    # ------------------------------------------------------------------ visibility
    def _record(self, step, round_idx, i, cands: PSFCandidates, result: CDWResult) -> Dict[str, Any]:
        idx = self.train_views.indices
        return {
            "round": round_idx, "step": int(step), "view": int(i),
            "anchor": idx[int(cands.anchor_indices[i])], "partner": idx[int(cands.partner_indices[i])],
            "t": float(cands.t[i]), "reference": idx[int(cands.reference_indices[i])],
            "position": [round(float(v), 5) for v in cands.camera_to_worlds[i, :3, 3]],
            "pixels": int(result.m.numel()), **result.decision.to_dict(),
        }

    def _log_decision(self, record: Dict[str, Any]) -> None:
        self.decisions.append(record)
        self._log({"event": "decision", **record})
        verdict = "[green]accepted[/green]" if record["accepted"] else f"[red]rejected[/red] ({record['reason']})"
        terms = " ".join(f"{name} {record['mean_' + name]:.2f}" for name in self.config.cdw.weights)
        CONSOLE.log(
            f"[RRO] round {record['round']} view {record['view']}: train {record['anchor']}→{record['partner']} "
            f"t={record['t']:+.2f}, ref {record['reference']}: mean M {record['mean_confidence']:.3f}, kept "
            f"{record['kept_fraction']:.2f}, projected {record['projected_fraction']:.2f} ({terms}) -> {verdict}"
        )

    def _log_images(self, step: int, i: int, low: Tensor, refined: Tensor, ref: Tensor, result: CDWResult) -> None:
        tag = f"RRO/view_{i}"
        writer.put_image(name=f"{tag}/low_quality_render", image=low.permute(1, 2, 0).clamp(0, 1).cpu(), step=step)
        writer.put_image(name=f"{tag}/refined", image=refined.permute(1, 2, 0).clamp(0, 1).cpu(), step=step)
        writer.put_image(name=f"{tag}/reference", image=ref.permute(1, 2, 0).clamp(0, 1).cpu(), step=step)
        writer.put_image(name=f"{tag}/M", image=_gray(result.m), step=step)
        writer.put_image(name=f"{tag}/confidence_mask", image=_gray(result.confidence_mask), step=step)
        for name, term in result.terms.items():
            writer.put_image(name=f"{tag}/{name}", image=_gray(term), step=step)

    def _log(self, event: Dict[str, Any]) -> None:
        if self.log_path is None:
            return
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        clean = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in event.items()}
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(clean) + "\n")  # strict JSON: NaN / inf (no LPIPS, no projection) are written as null

    def summary(self) -> Dict[str, Any]:
        """Totals of the run (also written as rro_summary.json at the end of training)."""
        return {
            "validation_views": self.validation_mode,
            "validation_indices": list(self.validation_views.indices),
            "rounds": len(self.history),
            "rounds_skipped": sum(1 for h in self.history if h["status"] != "ok"),
            "accepted_views": sum(h["accepted"] for h in self.history),
            "rejected_views": sum(h["rejected"] for h in self.history),
            "rollbacks": self.rollbacks,
            "pool_size": len(self.pool),
            "refiner_mode": self.config.refiner_mode,
            "refiner_weights": str(self.config.refiner_weights) if self.config.refiner_weights else None,
            "refiner_options": {k: str(v) if isinstance(v, Path) else v
                                for k, v in self.config.refiner.load_arguments().items()},
            "psf": self.config.psf.enabled,
            "cdw": self.config.cdw.enabled,
            "cdw_weights": dict(self.config.cdw.weights),
            "history": self.history,
            "validation_curve": self.validation_curve,
            "final_guard": self.guard,
        }

    # ------------------------------------------------------------------ checkpointing (weights_only-loadable)
    def state_dict(self) -> Dict[str, Any]:
        return {
            "version": 1,
            "pseudo_active": self.pseudo_active,
            "rounds_done": list(self.rounds_done),
            "rollbacks": self.rollbacks,
            "history": [dict(h) for h in self.history],
            "decisions": [dict(d) for d in self.decisions],
            "validation_curve": [[int(s), float(v)] for s, v in self.validation_curve],
            "baseline_psnr": self.baseline_psnr,
            "monitor": self.monitor.state_dict(),
            "rollback_state": self.cache.state_dict() if self.config.checkpoint_rollback_state else None,
            "best_state": self.best.state_dict() if self.config.checkpoint_rollback_state else None,
            "best_psnr": self.best_psnr,
            "final_guard": self.guard,
            "validation_views": self.validation_mode,
            # The refiner is referenced, never stored: scene checkpoints stay small and weights stay where they are.
            "refiner": {"weights": str(self.config.refiner_weights) if self.config.refiner_weights else None,
                        "mode": self.config.refiner_mode},
        }

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.pseudo_active = bool(state["pseudo_active"])
        self.rounds_done = [int(r) for r in state["rounds_done"]]
        self.rollbacks = int(state["rollbacks"])
        self.history = [dict(h) for h in state["history"]]
        self.decisions = [dict(d) for d in state["decisions"]]
        self.validation_curve = [(int(s), float(v)) for s, v in state["validation_curve"]]
        self.baseline_psnr = state["baseline_psnr"]
        self.monitor.load_state_dict(state["monitor"])
        self.cache.load_state_dict(state["rollback_state"])
        # Checkpoints written before the final guard existed have no best state: the guard starts from here.
        self.best.load_state_dict(state.get("best_state"))
        self.best_psnr = state.get("best_psnr") if self.best.has_state else None
        self.guard = state.get("final_guard")
        if state["rollback_state"] is None and self.monitor.watching:
            CONSOLE.log("[yellow][RRO] the checkpoint has no rollback_state: this round can no longer roll back")
            self.monitor.stop()
        if state.get("validation_views") not in (None, self.validation_mode):
            CONSOLE.log(
                f"[yellow][RRO] the checkpoint validated on {state['validation_views']} views, this run on "
                f"{self.validation_mode} views"
            )
