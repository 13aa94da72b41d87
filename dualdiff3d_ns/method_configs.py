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

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanagerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from dualdiff3d_ns.config_fields import ConfigFieldError, set_field
from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig
from dualdiff3d_ns.model import DualDiff3DModelConfig
from dualdiff3d_ns.paper import PLAIN_ITERATIONS, TOTAL_ITERATIONS
from dualdiff3d_ns.presets import PresetError, list_presets, read_preset
from dualdiff3d_ns.rro.datamanager import RRODatamanagerConfig
from dualdiff3d_ns.rro.pipeline import RROPipelineConfig
from dualdiff3d_ns.torch_utils import default_device
from dualdiff3d_ns.trainer import DualDiff3DTrainerConfig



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
    if method_name == "dualdiff3d":  # the RRO loop: its datamanager (pool, views), its pipeline (callbacks, surgery)
        pipeline = RROPipelineConfig(datamanager=_rro_datamanager(datamanager), model=DualDiff3DModelConfig())
    else:
        pipeline = VanillaPipelineConfig(datamanager=datamanager, model=DualDiff3DModelConfig())
    return DualDiff3DTrainerConfig(
        method_name=method_name,
        steps_per_eval_image=500,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=5000,
        max_num_iterations=TOTAL_ITERATIONS,
        mixed_precision=False,
        pipeline=pipeline,
        optimizers=_optimizers(decay_steps=PLAIN_ITERATIONS),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
        machine=MachineConfig(device_type=default_device().type),
    )


def _rro_datamanager(base: FullImageDatamanagerConfig) -> RRODatamanagerConfig:
    """The RRO loop's datamanager (pseudo-view pool + refinement rounds) with every field of `base`."""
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
    """Set dotted fields (``pipeline.model.num_random: 5000``) on a nested config dataclass, in place; a missing field
    or a value of the wrong kind is a PresetError naming `source` and the field (`config_fields.set_field`)."""
    for dotted, value in overrides.items():
        try:
            set_field(config, dotted, value)
        except ConfigFieldError as err:
            raise PresetError(f"{source}: {err}") from None
    return config


def load_preset(name_or_path: Union[str, Path]) -> TrainerConfig:
    """A fresh TrainerConfig: the preset's base ``method`` with its ``overrides`` (a base preset's first) applied."""
    preset = read_preset(name_or_path)
    if preset.method is None:
        raise PresetError(f"{preset.path}: the recipe of {preset.job} (a job preset), not a training preset; "
                          f"training presets: {', '.join(list_presets())}")
    return apply_overrides(build_trainer_config(preset.method), preset.overrides, source=str(preset.path))
