"""The nerfstudio methods of this plugin, in one place, and the presets built on them (``dualdiff3d_ns/configs/``).

``dualdiff3d``        3DGS + the RRO loop with the DualDiff refiner (paper §DualDiff3D).
``dualdiff3d-plain``  the same model, data and schedule with refinement off: the plain-3DGS baseline.

Both are registered with nerfstudio through the ``nerfstudio.method_configs`` entry points in pyproject.toml, so
``ns-train dualdiff3d --data SCENE`` works. A preset (a ``.yaml`` file: a base method plus dotted overrides, e.g.
per dataset / view count / ablation) is loaded with :func:`load_preset`, by ``dualdiff3d-train PRESET`` and by the
benchmarks.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Dict, Union

import torch
import yaml

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanagerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig
from dualdiff3d_ns.model import DualDiff3DModelConfig
# The preset lookup lives in presets.py (no nerfstudio import); re-exported: load_preset's callers find it here.
from dualdiff3d_ns.presets import PRESET_DIR, PresetError, find_preset, list_presets, preset_path  # noqa: F401

PAPER_ITERATIONS = 60_000
"""30k plain iterations + 30k with a refinement round every 2k (paper §Implementation Details)."""


def _default_device() -> str:
    # nerfstudio defaults to cuda and fails on machines without a driver; this plugin trains anywhere.
    return "cuda" if torch.cuda.is_available() else "cpu"


def _optimizers(decay_steps: int) -> Dict[str, Dict[str, Any]]:
    """splatfacto's learning rates; the position lr decays over the first (plain) phase and then stays low."""
    adam = lambda lr: AdamOptimizerConfig(lr=lr, eps=1e-15)  # noqa: E731
    return {
        "means": {"optimizer": adam(1.6e-4), "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=decay_steps)},
        "features_dc": {"optimizer": adam(0.0025), "scheduler": None},
        "features_rest": {"optimizer": adam(0.0025 / 20), "scheduler": None},
        "opacities": {"optimizer": adam(0.05), "scheduler": None},
        "scales": {"optimizer": adam(0.005), "scheduler": None},
        "quats": {"optimizer": adam(0.001), "scheduler": None},
        "camera_opt": {
            "optimizer": adam(1e-4),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=5e-7, max_steps=decay_steps, warmup_steps=1000, lr_pre_warmup=0),
        },
    }


def build_trainer_config(method_name: str) -> TrainerConfig:
    """The TrainerConfig of ``dualdiff3d`` or ``dualdiff3d-plain``."""
    if method_name not in ("dualdiff3d", "dualdiff3d-plain"):
        raise ValueError(f"unknown method {method_name!r}; expected 'dualdiff3d' or 'dualdiff3d-plain'")
    # cache_images="gpu" means "on the training device" (the CPU on CPU machines); nerfstudio's "cpu" option pins
    # memory, which needs a CUDA driver. Sparse-view scenes are a handful of images.
    datamanager = FullImageDatamanagerConfig(
        dataparser=LLFFDataParserConfig(), cache_images_type="uint8", cache_images="gpu"
    )
    if method_name == "dualdiff3d":
        datamanager = _rro_datamanager(datamanager)
    return TrainerConfig(
        method_name=method_name,
        steps_per_eval_image=500,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=5000,
        max_num_iterations=PAPER_ITERATIONS,
        mixed_precision=False,
        pipeline=VanillaPipelineConfig(datamanager=datamanager, model=DualDiff3DModelConfig()),
        optimizers=_optimizers(decay_steps=PAPER_ITERATIONS // 2),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
        machine=MachineConfig(device_type=_default_device()),
    )


def _rro_datamanager(base: FullImageDatamanagerConfig) -> FullImageDatamanagerConfig:
    """The RRO loop's datamanager (pseudo-view pool + refinement rounds) when the rro package provides it."""
    try:
        from dualdiff3d_ns.rro.datamanager import RRODatamanagerConfig
    except ModuleNotFoundError as err:  # the RRO loop is not in this build: dualdiff3d trains like dualdiff3d-plain
        if err.name != "dualdiff3d_ns.rro.datamanager":
            raise
        return base
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base) if f.init and f.name != "_target"}
    return RRODatamanagerConfig(**fields)


dualdiff3d = MethodSpecification(
    config=build_trainer_config("dualdiff3d"),
    description="DualDiff3D: sparse-view 3DGS refined by a dual-branch diffusion model in a render-refine-optimize loop.",
)
dualdiff3d_plain = MethodSpecification(
    config=build_trainer_config("dualdiff3d-plain"),
    description="Plain sparse-view 3DGS (DualDiff3D's model and schedule, refinement off): the baseline.",
)


# ---------------------------------------------------------------------- presets
def apply_overrides(config: Any, overrides: Dict[str, Any], source: str = "overrides") -> Any:
    """Set dotted fields (``pipeline.model.num_random: 5000``) on a nested config dataclass, in place."""
    for dotted, value in overrides.items():
        *parents, leaf = dotted.split(".")
        node = config
        for part in parents:
            if isinstance(node, dict) and part in node:  # e.g. optimizers.means.scheduler
                node = node[part]
                continue
            if not hasattr(node, part):
                raise PresetError(f"{source}: {dotted!r}: {type(node).__name__} has no field {part!r}")
            node = getattr(node, part)
        if isinstance(node, dict):
            node[leaf] = value
            continue
        if not dataclasses.is_dataclass(node) or leaf not in {f.name for f in dataclasses.fields(node)}:
            raise PresetError(f"{source}: {dotted!r}: {type(node).__name__} has no field {leaf!r}")
        current = getattr(node, leaf)
        if isinstance(current, Path) and isinstance(value, str):
            value = Path(value)
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        setattr(node, leaf, value)
    return config


def load_preset(name_or_path: Union[str, Path]) -> TrainerConfig:
    """A fresh TrainerConfig: the preset's base ``method`` with its ``overrides`` applied."""
    path = preset_path(name_or_path)
    spec = yaml.safe_load(path.read_text()) or {}
    if "method" not in spec:
        raise PresetError(f"{path}: missing 'method' (dualdiff3d or dualdiff3d-plain)")
    config = build_trainer_config(spec["method"])
    return apply_overrides(config, spec.get("overrides") or {}, source=str(path))
