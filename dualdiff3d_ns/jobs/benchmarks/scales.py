"""Named sizes of the sparse-view benchmark (``--scale``): the paper's, and a 2-core CPU's with its 3DGS recipe. A
scale only gives defaults; an explicit command-line flag always wins over them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

from dualdiff3d_ns.paper import TOTAL_ITERATIONS
from dualdiff3d_ns.presets import preset_overrides
from dualdiff3d_ns.refiner.config import EMBEDDED

from .schema import MAIN_METHODS, PAPER_VIEWS


# ----------------------------------------------------------------------------------------------------------- scales
CPU_MODEL = preset_overrides("cpu-benchmark")
"""3DGS settings of the CPU scale: the cpu-benchmark preset (dualdiff3d_ns/configs/cpu-benchmark.yaml, the refiner
triplets' recipe with densification stopped earlier)."""


@dataclass(frozen=True)
class Scale:
    """Defaults of one benchmark size; an explicit command-line flag always wins over them."""

    description: str
    scene_names: Optional[Tuple[str, ...]] = None
    """Scenes of --data-root to run (None: every LLFF scene there)."""
    views: Tuple[int, ...] = PAPER_VIEWS
    methods: Tuple[str, ...] = MAIN_METHODS
    seeds_of: Mapping[str, Tuple[int, ...]] = field(default_factory=dict)
    """Per-method seeds (the others: seed 0)."""
    iterations: int = TOTAL_ITERATIONS
    downscale_factor: Optional[int] = None
    common: Mapping[str, Any] = field(default_factory=dict)
    """--set fields of the scale (a --set of the same field wins)."""
    jobs: int = 1
    refiner_weights: Optional[str] = None
    """rro.refiner_weights of the RRO methods (None: the methods' default, Difix weights by hub id)."""


CPU_TABLE = ("dualdiff3d-plain", "dualdiff3d-difix", "dualdiff3d", "dualdiff3d-trainval", "dropgaussian",
             "dropgaussian-dualdiff3d")
"""Rows of the CPU benchmark (issue 12): plain, Difix-mode, DualDiff3D validated on held-out and on training views,
DropGaussian and DualDiff3D on DropGaussian."""
CPU_ITERATIONS = 600
"""The CPU table's run length: the whole table (16 runs, two at a time) must fit 60 min on a 2-core machine. At 1,000
iterations it took 65 min (2026-12-17, ac86f09), and the same runs went up to 1.7x slower on another day of this VM."""
SCALES: Dict[str, Scale] = {
    "paper": Scale("the paper's: every scene, 3/6/9 views, 60k iterations, images_8 (504x378), the CUDA rasterizer"),
    "cpu": Scale(
        "a 2-core CPU: fern and flower, 3 views, 600 iterations (the paper's shape: half plain, 15 rounds, 4 "
        "validations a round), images_8 read at a quarter (126x94), the torch rasterizer, two runs at once",
        scene_names=("fern", "flower"),
        views=(3,),
        methods=CPU_TABLE,
        seeds_of={"dualdiff3d-plain": (0, 1), "dualdiff3d": (0, 1)},
        iterations=CPU_ITERATIONS,
        downscale_factor=32,
        # DropGaussian's ramp r_t = 0.2 t / T over the whole run (its presets carry the paper's T = 10k).
        common={**CPU_MODEL, "pipeline.model.drop_rate_ramp": CPU_ITERATIONS},
        jobs=2,
        # A 2-core machine cannot run Difix weights in 60 minutes (nor download them here): the package's own.
        refiner_weights=EMBEDDED,
    ),
}
"""Named benchmark sizes (--scale)."""
