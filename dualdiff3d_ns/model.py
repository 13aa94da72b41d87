"""The 3DGS scene model of DualDiff3D (paper §Preliminary / §DualDiff3D): nerfstudio's splatfacto Gaussians,
rendered through ``dualdiff3d_ns.rasterize.rasterization`` so the same model trains on gsplat (CUDA) or on our
pure-torch rasterizer (CPU), initialised from random points inside the training frustums (the paper's fair
comparison) or from SfM points.

It subclasses ``SplatfactoModel`` so nerfstudio's tools (ns-export gaussian-splat, ns-viewer, ns-eval) treat it as a
Gaussian-splatting model; what differs from splatfacto: no hard-coded ``.cuda()`` (the device comes from the
parameters), the rasterizer backend is a config choice, LPIPS is built lazily from offline weights and kept out of
the checkpoint, and pseudo-views of the RRO loop get the confidence-weighted loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Tuple, Type, Union

import torch
from gsplat.strategy import DefaultStrategy
from pytorch_msssim import SSIM

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
from nerfstudio.models.splatfacto import (
    SplatfactoModel,
    SplatfactoModelConfig,
    RGB2SH,
    get_viewmat,
    num_sh_bases,
    random_quat_tensor,
)
from nerfstudio.utils.colors import get_color
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.data.sparse_split import SPLIT_VIEWS_KEY
from dualdiff3d_ns.data.triangulate import TriangulationConfig, kept_subset, triangulate_views
from dualdiff3d_ns.errors import DualDiff3DError
from dualdiff3d_ns.gaussian_optimizers import rebind_optimizers
from dualdiff3d_ns.perceptual import ensure_backbone
from dualdiff3d_ns.rasterize import rasterization
from dualdiff3d_ns.viewer_camera import OpenOnTrainingCamera


InitMethod = Literal["random", "triangulated", "dataparser"]


class ModelConfigError(DualDiff3DError, ValueError):
    """A field of the model config (``pipeline.model.*``) is out of its range; the message names the flag."""


# (field, test, what the value must be): checked at model set-up, before the first iteration (tyro builds the
# config, so an error in __post_init__ would reach the user as tyro's traceback instead of one line).
_RANGES = (
    ("num_random", lambda v: v >= 1, "an integer >= 1 (number of random initial Gaussians)"),
    ("init_opacity", lambda v: 0.0 < v < 1.0, "in (0, 1) (activated opacity)"),
    ("drop_rate_max", lambda v: 0.0 <= v < 1.0, "in [0, 1) (0 = DropGaussian off)"),
    ("drop_rate_ramp", lambda v: v >= 0, ">= 0 (iterations)"),
    ("viewer_start_camera", lambda v: v >= 0 and float(v).is_integer(), "an index >= 0"),
    ("sh_degree", lambda v: 0 <= v <= 4, "in 0..4"),
    ("sh_degree_interval", lambda v: v >= 1, ">= 1 (iterations)"),
    ("refine_every", lambda v: v >= 1, ">= 1 (iterations)"),
    ("reset_alpha_every", lambda v: v >= 1, ">= 1 (densification intervals)"),
    ("ssim_lambda", lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
    ("num_downscales", lambda v: v >= 0, ">= 0"),
    ("resolution_schedule", lambda v: v >= 1, ">= 1 (iterations)"),
)


@dataclass
class DualDiff3DModelConfig(SplatfactoModelConfig):
    """3DGS of DualDiff3D. Densification, learning rates and the resolution schedule are splatfacto's defaults."""

    _target: Type = field(default_factory=lambda: DualDiff3DModel)
    rasterizer_backend: Literal["auto", "gsplat", "torch"] = "auto"
    """auto: gsplat on CUDA when its extension loads, else the pure-torch rasterizer; torch works on any device."""
    init: InitMethod = "triangulated"
    """Initial Gaussians. triangulated: points triangulated from the training views and their known poses
    (`triangulation`; needs a dataparser of this plugin), topped up with random points to num_random; random:
    num_random points in the training frustums' bounding box (the paper's tables: preset paper-random-init);
    dataparser: the SfM points a dataparser gives (COLMAP scenes: triangulated from every image, test views included;
    random when there are none). Measured at the CPU scale: docs/results.md, "Initialisation"."""
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    """init=triangulated: how the points are found (dualdiff3d_ns.data.triangulate)."""
    random_init: Optional[bool] = None
    """Deprecated (use init): True = init random, False = init dataparser. None: init decides."""
    num_random: int = 10000
    """Number of initial Gaussians: all of them random (init random), or the random top-up of triangulated points
    (init triangulated: num_random in all, the triangulated points first, a random subset of them when more)."""
    init_opacity: float = 0.1
    """Initial opacity of every Gaussian (activated value)."""
    drop_rate_max: float = 0.0
    """DropGaussian (Park et al., CVPR 2025) max drop rate γ: each training render drops this share of Gaussians
    (opacity -> 0) and scales the rest by 1/(1-r) so the expected opacity is unchanged; 0 = off. Their LLFF value: 0.2.
    Renders for eval, the viewer and RRO pseudo-views never drop."""
    drop_rate_ramp: int = 10000
    """Iterations over which the drop rate grows linearly from 0 to drop_rate_max (DropGaussian: r_t = γ·t/T, T=10k)."""
    viewer_start_camera: int = 0
    """Training camera (index in the train split) every viewer browser opens on (nerfstudio's own start looks past
    forward-facing scenes)."""

    def check(self) -> None:
        """ModelConfigError naming the first field out of its range (`_RANGES`) or a splatfacto option we refuse."""
        for name, ok, expected in _RANGES:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not ok(value):
                flag = "--pipeline.model." + name.replace("_", "-")
                raise ModelConfigError(f"pipeline.model.{name}={value!r}: must be {expected}; set {flag}")
        if self.init == "triangulated":
            self.triangulation.check()
        if self.use_bilateral_grid:
            raise ModelConfigError(
                "pipeline.model.use_bilateral_grid=True is not supported by dualdiff3d (sparse views cannot "
                "constrain it); leave --pipeline.model.use-bilateral-grid off"
            )


class DualDiff3DModel(SplatfactoModel):
    """Splatfacto's Gaussians with a device-agnostic renderer; see the module docstring."""

    config: DualDiff3DModelConfig

    # ------------------------------------------------------------------ set-up
    def populate_modules(self) -> None:
        self.config.check()  # before anything is built: a bad value is one clear line, not an sklearn traceback
        self.init_record: Optional[Dict] = None
        """What init=triangulated read and found (None for the other inits)."""
        # LPIPS-alex (ns-eval's metric, the pseudo-views' η·LPIPS) needs its ImageNet backbone: fail here, at set-up,
        # not at the first eval image or accepted pseudo-view (MissingWeightsError says what to provide).
        ensure_backbone("alexnet")
        means, colors = self._initial_points()
        distances, _ = self.k_nearest_sklearn(means, 3)
        avg_dist = torch.from_numpy(distances).float().mean(dim=-1, keepdim=True).clamp_min(1e-7)
        num_points = means.shape[0]
        dim_sh = num_sh_bases(self.config.sh_degree)
        if colors is not None:
            features_dc = RGB2SH(colors) if self.config.sh_degree > 0 else torch.logit(colors, eps=1e-10)
        else:
            features_dc = torch.rand(num_points, 3)
        self.gauss_params = torch.nn.ParameterDict(
            {
                "means": torch.nn.Parameter(means),
                "scales": torch.nn.Parameter(torch.log(avg_dist.repeat(1, 3))),
                "quats": torch.nn.Parameter(random_quat_tensor(num_points)),
                "features_dc": torch.nn.Parameter(features_dc),
                "features_rest": torch.nn.Parameter(torch.zeros(num_points, dim_sh - 1, 3)),
                "opacities": torch.nn.Parameter(torch.logit(self.config.init_opacity * torch.ones(num_points, 1))),
            }
        )
        self.camera_optimizer = self.config.camera_optimizer.setup(num_cameras=self.num_train_data, device="cpu")

        from torchmetrics.image import PeakSignalNoiseRatio

        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = SSIM(data_range=1.0, size_average=True, channel=3)
        # Perceptual networks live outside the module tree: built on first use from offline weights, never
        # written into scene checkpoints.
        self._perceptual: Dict[str, torch.nn.Module] = {}
        self.step = 0
        # Found by nerfstudio's viewer on the pipeline (a ViewerControl): opens browsers on a training camera.
        self.viewer_start = OpenOnTrainingCamera(self.config.viewer_start_camera)
        self.crop_box = None
        if self.config.background_color == "random":
            self.background_color = torch.tensor([0.1490, 0.1647, 0.2157])  # viser's background, for eval only
        else:
            self.background_color = get_color(self.config.background_color)
        self.strategy = DefaultStrategy(
            prune_opa=self.config.cull_alpha_thresh,
            grow_grad2d=self.config.densify_grad_thresh,
            grow_scale3d=self.config.densify_size_thresh,
            grow_scale2d=self.config.split_screen_size,
            prune_scale3d=self.config.cull_scale_thresh,
            prune_scale2d=self.config.cull_screen_size,
            refine_scale2d_stop_iter=self.config.stop_screen_size_at,
            refine_start_iter=self.config.warmup_length,
            refine_stop_iter=self.config.stop_split_at,
            reset_every=self.config.reset_alpha_every * self.config.refine_every,
            refine_every=self.config.refine_every,
            pause_refine_after_reset=self.num_train_data + self.config.refine_every,
            absgrad=self.config.use_absgrad,
            revised_opacity=False,
            verbose=False,
        )
        self.strategy_state = self.strategy.initialize_state(scene_scale=1.0)

    def init_method(self) -> InitMethod:
        """`init`, or what the deprecated `random_init` asks for (one log line says so)."""
        if self.config.random_init is None:
            return self.config.init
        method: InitMethod = "random" if self.config.random_init else "dataparser"
        CONSOLE.log(f"[yellow]pipeline.model.random_init is deprecated: use --pipeline.model.init {method}")
        return method

    def _initial_points(self) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """(means [N,3], colours in [0,1] [N,3] or None)."""
        method = self.init_method()
        if method == "dataparser":
            has_sfm = self.seed_points is not None and self.seed_points[0].shape[0] > 0
            if has_sfm:
                assert self.seed_points is not None
                means = self.seed_points[0].float().cpu()
                colors = self.seed_points[1].float().cpu() / 255.0 if self.seed_points[1].shape[0] > 0 else None
                CONSOLE.log(f"Initialising {means.shape[0]} Gaussians from the dataparser's SfM points (for a COLMAP "
                            "scene triangulated from every image, test views included)")
                self.init_record = {"method": "dataparser", "points": int(means.shape[0])}
                return means, colors
            CONSOLE.log("[yellow]init=dataparser but the dataparser gave no SfM points: using random points")
        if method == "triangulated":
            return self._triangulated_points()
        means = self._random_points(self.config.num_random)
        return means, None

    def _random_points(self, count: int) -> torch.Tensor:
        lo, hi = self.init_bounds()
        # The global RNG: nerfstudio seeds it from --machine.seed before the model is built.
        means = lo + (hi - lo) * torch.rand(count, 3)
        CONSOLE.log(f"Initialising {count} random Gaussians in the box {lo.tolist()} .. {hi.tolist()}")
        return means

    def _triangulated_points(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """num_random points: the training views' triangulated ones (a seeded random subset when more), the rest
        random in the frustums' box with random colours. Records what it read in the split record."""
        metadata = self.kwargs.get("metadata") or {}
        views = metadata.get(SPLIT_VIEWS_KEY)
        if views is None:
            raise ModelConfigError("pipeline.model.init=triangulated needs a dataparser of this plugin (llff-data, "
                                   "blender-sparse, nerfstudio-sparse) that gives the training views; use "
                                   "--pipeline.model.init random")
        found = triangulate_views(views, self.config.triangulation)
        total = self.config.num_random
        xyz = torch.from_numpy(found.xyz).float()
        rgb = torch.from_numpy(found.rgb).float() / 255.0
        keep = kept_subset(len(xyz), total)
        if keep is not None:
            xyz, rgb = xyz[keep], rgb[keep]
        fill = total - len(xyz)
        if fill > 0:
            CONSOLE.log(f"init=triangulated: {len(xyz)} points from the training views, {fill} random points to make "
                        f"num_random={total}")
            xyz = torch.cat([xyz, self._random_points(fill)])
            rgb = torch.cat([rgb, torch.rand(fill, 3)])
        # The trainer writes it into the run's sparse_split.json, beside the split it read.
        self.init_record = {**found.record, "used_points": total - fill, "random_points": fill}
        return xyz, rgb.clamp(1e-4, 1 - 1e-4)

    def init_bounds(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """Box for random init: the training frustums' bounding box when the dataparser gives it, else the scene box."""
        aabb = None
        if self.kwargs.get("metadata") is not None:
            aabb = self.kwargs["metadata"].get("init_aabb")
        if aabb is None:
            aabb = self.scene_box.aabb
        aabb = torch.as_tensor(aabb, dtype=torch.float32).reshape(2, 3)
        return aabb[0], aabb[1]

    def perceptual(self, net: Literal["alex", "vgg"] = "alex") -> torch.nn.Module:
        """LPIPS (torchmetrics, as ns-eval reports it), built from offline ImageNet weights on first use."""
        if net not in self._perceptual:
            ensure_backbone("alexnet" if net == "alex" else "vgg16")
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            with torch.random.fork_rng(devices=[]):  # its random init (then overwritten) must not shift training's
                metric = LearnedPerceptualImagePatchSimilarity(net_type=net, normalize=True)  # draws: exact resume
            self._perceptual[net] = metric.to(self.device).eval()
        return self._perceptual[net]

    @property
    def lpips(self) -> torch.nn.Module:  # splatfacto's metric code calls self.lpips(...)
        return self.perceptual("alex")

    def perceptual_loss(self) -> torch.nn.Module:
        """Differentiable LPIPS-alex (the ``lpips`` package) for the η·LPIPS term of pseudo-views, as a per-pixel map
        [B, 1, H, W] (spatial=True: its mean is the usual LPIPS), so that the term can be weighted by M."""
        if "loss_alex" not in self._perceptual:
            ensure_backbone("alexnet")
            import lpips

            with torch.random.fork_rng(devices=[]):  # as above: built on first use, at a step a resume cannot know
                net = lpips.LPIPS(net="alex", spatial=True, verbose=False).to(self.device).eval()
            for p in net.parameters():
                p.requires_grad_(False)
            self._perceptual["loss_alex"] = net
        return self._perceptual["loss_alex"]

    @property
    def device(self) -> torch.device:
        return self.gauss_params["means"].device

    # ------------------------------------------------------------------ checkpoints
    def get_extra_state(self) -> Dict[str, object]:
        """In every checkpoint (``_model._extra_state``): gsplat's densification statistics, so that a resumed run
        grows and prunes exactly as the uninterrupted one would (splatfacto restarts them from zero)."""
        return {"strategy_state": dict(self.strategy_state)}

    def set_extra_state(self, state: Dict[str, object]) -> None:
        device = self.gauss_params["means"].device
        self.strategy_state = {k: v.to(device) if isinstance(v, torch.Tensor) else v
                               for k, v in state["strategy_state"].items()}

    def load_state_dict(self, state_dict, **kwargs):  # type: ignore[override]
        if "_extra_state" not in state_dict:  # a checkpoint written before the model saved its strategy state
            state_dict = {**state_dict, "_extra_state": self.get_extra_state()}
        return super().load_state_dict(state_dict, **kwargs)

    # ------------------------------------------------------------------ training hooks
    def get_training_callbacks(self, training_callback_attributes):
        callbacks = super().get_training_callbacks(training_callback_attributes)
        optimizers = training_callback_attributes.optimizers
        bound = {"done": False}

        def rebind_after_load(step: int) -> None:
            # splatfacto's load_state_dict (ns-train --load-dir) replaces the Gaussian Parameters; nerfstudio's
            # optimizers were built before and would step the orphans. Point them at the live ones once.
            if bound["done"] or optimizers is None:
                return
            bound["done"] = True
            rebind_optimizers(self.gauss_params, optimizers)

        return [TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], rebind_after_load)] + callbacks

    # ------------------------------------------------------------------ rendering
    def drop_rate(self) -> float:
        """DropGaussian rate r_t at the current step (0 outside training)."""
        if not self.training or self.config.drop_rate_max <= 0:
            return 0.0
        ramp = max(self.config.drop_rate_ramp, 1)
        return self.config.drop_rate_max * min(self.step / ramp, 1.0)

    def activated_opacities(self, logits: torch.Tensor) -> torch.Tensor:
        """sigmoid(opacity logits) [N], with DropGaussian's random drop + 1/(1-r) compensation while training."""
        opacities = torch.sigmoid(logits).squeeze(-1)
        rate = self.drop_rate()
        if rate > 0:
            keep = torch.rand(opacities.shape, device=opacities.device) >= rate
            opacities = opacities * keep / (1.0 - rate)
        return opacities

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[torch.Tensor, List]]:
        if not isinstance(camera, Cameras):
            raise TypeError(f"get_outputs expects a Cameras object, got {type(camera).__name__}")
        if self.training:
            if camera.shape[0] != 1:
                raise ValueError("training renders one camera at a time")
            camera_to_world = self.camera_optimizer.apply_to_camera(camera)
        else:
            camera_to_world = camera.camera_to_worlds

        if self.crop_box is not None and not self.training:
            crop_ids = self.crop_box.within(self.means).squeeze()
            if crop_ids.sum() == 0:
                return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)
        else:
            crop_ids = None
        params = {name: (p if crop_ids is None else p[crop_ids]) for name, p in self.gauss_params.items()}
        colors = torch.cat((params["features_dc"][:, None, :], params["features_rest"]), dim=1)

        scale_fac = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale_fac)
        viewmat = get_viewmat(camera_to_world).to(self.device)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        self.last_size = (H, W)
        camera.rescale_output_resolution(scale_fac)

        render_mode = "RGB+ED" if (self.config.output_depth_during_training or not self.training) else "RGB"
        if self.config.sh_degree > 0:
            sh_degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        else:
            colors = torch.sigmoid(colors).squeeze(1)
            sh_degree = None

        render, alpha, self.info = rasterization(
            means=params["means"],
            quats=params["quats"],
            scales=torch.exp(params["scales"]),
            opacities=self.activated_opacities(params["opacities"]),
            colors=colors,
            viewmats=viewmat,
            Ks=K,
            width=W,
            height=H,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode=render_mode,
            sh_degree=sh_degree,
            absgrad=self.strategy.absgrad,
            rasterize_mode=self.config.rasterize_mode,
            backend=self.config.rasterizer_backend,
        )
        if self.training:
            self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info)

        background = self._get_background_color()
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)
        depth = None
        if render_mode == "RGB+ED":
            depth = render[..., 3:4]
            depth = torch.where(alpha > 0, depth, depth.detach().max()).squeeze(0)
        if not self.training:
            background = background.expand(H, W, 3)
        return {"rgb": rgb.squeeze(0), "depth": depth, "accumulation": alpha.squeeze(0), "background": background}

    # ------------------------------------------------------------------ losses
    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        """Real views: splatfacto's (1-λ)·L1 + λ·D-SSIM. Pseudo-views of the RRO pool (batch has
        ``confidence_mask`` M): L_refine = Σ_u M(u)·|I_refine − I_rend|₁ / Σ_u M(u) + η·Σ_u M(u)·LPIPS_u / Σ_u M(u),
        LPIPS_u the per-pixel LPIPS map (the paper writes η·LPIPS; weighting it by M too keeps the pixels CDW
        zeroed out of every term)."""
        if "confidence_mask" not in batch:
            return super().get_loss_dict(outputs, batch, metrics_dict)
        target = self.get_gt_img(batch["image"])[..., :3]
        pred = outputs["rgb"]
        mask = self._downscale_if_required(batch["confidence_mask"].to(self.device).float())
        l1 = (mask * (target - pred).abs()).sum() / (3.0 * mask.sum()).clamp_min(1e-8)
        weight = batch.get("loss_weight", 1.0)  # the pool's weight of the whole L_refine vs real views
        loss = {"pseudo_l1": l1 * weight}
        eta = float(batch.get("lpips_weight", 0.0))
        if eta > 0:
            to_lpips = lambda im: im.permute(2, 0, 1)[None] * 2.0 - 1.0  # noqa: E731  [H,W,3] in [0,1] -> [1,3,H,W] in [-1,1]
            # Weighted by M like the L1: a pixel CDW does not trust pulls the scene towards the refiner by no term.
            distance = self.perceptual_loss()(to_lpips(pred), to_lpips(target))[0, 0]  # [H, W]
            m = mask.reshape(distance.shape)  # M is [H, W, 1] here
            loss["pseudo_lpips"] = weight * eta * (m * distance).sum() / m.sum().clamp_min(1e-8)
        return loss

    def get_metrics_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        if "confidence_mask" in batch:  # pseudo-views have no ground truth: report the Gaussian count only
            return {"gaussian_count": self.num_points}
        return super().get_metrics_dict(outputs, batch)
