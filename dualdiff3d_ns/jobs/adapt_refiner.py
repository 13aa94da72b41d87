"""`dualdiff3d-adapt-refiner`: fine-tune a refiner on one scene's own training views (scene-adaptive refinement).

For each of the scene's N training views, a short plain 3DGS is trained on the other N - 1 views and renders it
(`dualdiff3d-make-triplets --leave-one-out`): the real image is the ground truth, the closest remaining training
view the reference. The refiner is then fine-tuned on these N triplets (random crops and flips) for
`train.max_steps` steps. Only training views are read: no test or validation image is touched, so the adapted
refiner may be used by that scene's run:

    dualdiff3d-adapt-refiner --scene data/fern --out-dir outputs/fern-refiner
    ns-train dualdiff3d --data data/fern --pipeline.datamanager.rro.refiner-weights outputs/fern-refiner/refiner/final

The split must be the run's (same `--num-train-views`, same test_every), which the LLFF / Blender dataparsers give
for the same scene folder. The defaults are the adapt-refiner preset (dualdiff3d_ns/configs/adapt-refiner.yaml);
design: docs/refiner.md ("Scene-adaptive fine-tuning"); measured effect and cost:
docs/experiments/2026-12-17-scene-adaptation.md.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import tyro

from dualdiff3d_ns.config_fields import set_field
from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.jobs.make_triplets import TripletsConfig, make_triplets
from dualdiff3d_ns.presets import PresetError, preset_overrides
from dualdiff3d_ns.refiner.loading import EMBEDDED_WEIGHTS_DIR
from dualdiff3d_ns.refiner.train.trainer import RefinerTrainConfig, RefinerTrainer, TrainConfigError

RECIPE = "adapt-refiner"
"""The job preset that holds this job's defaults (dualdiff3d_ns/configs/adapt-refiner.yaml)."""


RECIPE_FIELDS = ("iterations", "model_preset")
"""The fields of AdaptRefinerConfig whose defaults the preset gives, besides `train.*`."""


def _recipe(name: str) -> Any:
    recipe = preset_overrides(RECIPE)
    unread = sorted(k for k in recipe if k not in RECIPE_FIELDS and not k.startswith("train."))
    if unread:  # a value in the preset that nothing reads would be a silent no-op
        raise PresetError(f"{RECIPE} preset: {', '.join(unread)} not read by dualdiff3d-adapt-refiner (it reads "
                          f"{', '.join(RECIPE_FIELDS)} and train.*)")
    return recipe[name]


def _recipe_train() -> RefinerTrainConfig:
    config = RefinerTrainConfig()
    for dotted, value in preset_overrides(RECIPE, under="train").items():
        set_field(config, dotted.partition(".")[2], value)
    return config


@dataclass
class AdaptRefinerConfig:
    """Scene-adaptive fine-tuning of a refiner on leave-one-out renders of the scene's training views."""

    scene: Path = Path("scene")
    """Scene folder (LLFF: poses_bounds.npy + images*/; Blender: transforms_*.json), as given to ns-train --data."""
    out_dir: Path = Path("outputs/adapted-refiner")
    """Where triplets/ (the leave-one-out renders) and refiner/ (checkpoints, final/) go."""
    num_train_views: int = 3
    """Training views of the run the refiner is adapted for (its split: the sparse-view protocol's)."""
    base_weights: Optional[Path] = None
    """Refiner to start from (our checkpoint, a Difix folder / .pkl); None = the package's shipped default."""
    iterations: int = field(default_factory=lambda: _recipe("iterations"))
    """Iterations of each leave-one-out 3DGS (short: the renders only need the sparse-view artefacts)."""
    downscale_factor: Optional[int] = None
    """LLFF: read images_{d}/ (None: images_8/ if present, else images/)."""
    rasterizer_backend: str = "auto"
    """Backend of the leave-one-out runs: auto (gsplat on CUDA), gsplat or torch."""
    model_preset: Optional[str] = field(default_factory=lambda: _recipe("model_preset"))
    """Preset of the leave-one-out runs' 3DGS, as for make-triplets (refiner-triplets: the CPU recipe the adaptation
    was measured with); None: dualdiff3d-plain's defaults."""
    model_overrides: Dict[str, str] = field(default_factory=dict)
    """Dotted TrainerConfig overrides of the leave-one-out runs after model_preset's (values in YAML), as for
    make-triplets."""
    train: RefinerTrainConfig = field(default_factory=_recipe_train)
    """Fine-tuning settings (its triplets, output_dir and init_weights are set by this job)."""
    seed: int = 0
    """Seed of the 3DGS runs and of the fine-tuning."""


def adapt_refiner(config: AdaptRefinerConfig) -> Path:
    """Make the leave-one-out triplets (reusing finished runs), fine-tune; returns the adapted weights' folder."""
    if config.num_train_views < 2:
        raise TrainConfigError(f"num_train_views must be >= 2 for leave-one-out renders, got {config.num_train_views}")
    out_dir = Path(config.out_dir)
    triplets = TripletsConfig(scenes=[Path(config.scene)], out_dir=out_dir / "triplets",
                              view_counts=[config.num_train_views], iterations=config.iterations,
                              downscale_factor=config.downscale_factor, rasterizer_backend=config.rasterizer_backend,
                              model_preset=config.model_preset, model_overrides=dict(config.model_overrides),
                              seed=config.seed, leave_one_out=True)
    manifest = make_triplets(triplets)
    train = dataclasses.replace(config.train, triplets=manifest, output_dir=out_dir / "refiner", seed=config.seed,
                                init_weights=config.base_weights or EMBEDDED_WEIGHTS_DIR)
    RefinerTrainer(train).train()
    return Path(train.output_dir) / "final"


def main(argv: Optional[List[str]] = None) -> int:
    """Console script `dualdiff3d-adapt-refiner`."""
    config = tyro.cli(AdaptRefinerConfig, args=argv)
    try:
        final = adapt_refiner(config)
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-adapt-refiner")
    print(f"dualdiff3d-adapt-refiner: adapted refiner in {final}; train with "
          f"--pipeline.datamanager.rro.refiner-weights {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
