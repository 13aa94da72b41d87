"""Configuration of the reliability-enhanced RRO loop (paper §DualDiff3D and §Implementation Details).

Defaults are the paper's where it gives a value (30k plain + a round every 2k up to 60k, K = 3 refinements,
λ = 0.2/0.3/0.5, validation every 500 iterations, rollback after 3 non-improving checks). The values the paper
leaves open (α, β, γ, thresholds, η, the real-view ratio, candidate counts) are documented where they are defined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, make_dataclass
from pathlib import Path
from typing import Annotated, Any, Dict, Literal, Optional, get_args, get_type_hints

from typing_extensions import Doc

from dualdiff3d_ns.config_fields import field_docstrings

from dualdiff3d_ns.paper import (
    DIFIX_HUB_ID,
    NUM_REFINE_SAMPLES,
    PLAIN_ITERATIONS,
    REFINE_EVERY,
    REFINER_MODES,
    ROLLBACK_PATIENCE,
    VALIDATE_EVERY,
    RefinerMode,
)
from dualdiff3d_ns.refiner.config import RUNTIME_FIELDS, DualDiffConfig
from dualdiff3d_ns.rro.cdw import CDWConfig
from dualdiff3d_ns.rro.errors import RROConfigError
from dualdiff3d_ns.rro.psf import PSFConfig

ValidationViews = Literal["auto", "held-out", "train", "leave-one-out"]
Mixing = Literal["replace", "alongside"]


@dataclass
class RefinerLoadArguments:
    """The load_refiner arguments among the RRO loop's refiner options that are not DualDiffConfig fields."""

    base_model: Optional[Path] = None
    """Difix training .pkl weights only: the sd-turbo (or Difix) folder holding the VAE base weights and text encoder."""
    local_files_only: Optional[bool] = None
    """Hub-id weights: True uses the local hub cache only, False may download (None: as HF_HUB_OFFLINE says)."""


def _load_arguments(self: Any) -> Dict[str, Any]:
    """The keyword arguments for load_refiner: every field that is set (sequences as lists)."""
    arguments = {}
    for f in fields(self):
        value = getattr(self, f.name)
        if value is not None:
            arguments[f.name] = list(value) if isinstance(value, tuple) else value
    return arguments


def _refiner_options() -> type:
    # One field per DualDiffConfig runtime field, then the load arguments, each Optional (None: the checkpoint's value)
    # with its docstring carried as a PEP 727 Doc, which tyro shows as the flag's help.
    sources = [(DualDiffConfig, RUNTIME_FIELDS), (RefinerLoadArguments, [f.name for f in fields(RefinerLoadArguments)])]
    options = []
    for cls, names in sources:
        hints, docs = get_type_hints(cls), field_docstrings(cls)  # {} where the source is not shipped: no help text
        options += [(name, Annotated[Optional[hints[name]], Doc(docs.get(name, ""))], field(default=None)) for name in names]
    return make_dataclass("RefinerOptions", options, namespace={
        "__module__": __name__,  # pickles and saved config.yml files name it dualdiff3d_ns.rro.config.RefinerOptions
        "__doc__": """Refiner settings for the RRO loop, passed by name to `dualdiff3d_ns.refiner.load_refiner`; None
    keeps the checkpoint's value. The DualDiffConfig fields that may differ from what the weights were trained or saved
    with (refiner.config.RUNTIME_FIELDS, with DualDiffConfig's help), then the two RefinerLoadArguments. Layout fields
    (size, UNet / VAE configs, LoRA rank, prompt) must match the weights and are not here. K is rro.num_refine_samples,
    the mode rro.refiner_mode and the weights rro.refiner_weights.""",
        "load_arguments": _load_arguments,
    })


RefinerOptions = _refiner_options()
"""rro.refiner: DualDiffConfig's runtime fields, each Optional (see the class docstring)."""


@dataclass
class RROConfig:
    """Render-Refine-Optimize loop: schedule, refiner, pseudo-view pool, loss, validation and rollback."""

    enabled: bool = True
    """False: no refinement rounds (the model trains on the real views only)."""
    refine_start: int = PLAIN_ITERATIONS
    """Plain 3DGS iterations before the first refinement round (paper: 30k)."""
    refine_every: int = REFINE_EVERY
    """Iterations between refinement rounds (paper: 2k)."""
    refine_stop: Optional[int] = None
    """No round starts at or after this iteration; None = the trainer's last iteration (paper: 60k = max_num_iterations)."""
    num_refine_samples: int = NUM_REFINE_SAMPLES
    """K: refinements per novel view; their mean is I_refine and their variance gives C_var (paper: 3)."""
    refine_batch_size: int = 4
    """Novel views refined in one refiner call (each with its K samples); lower it if the refiner runs out of memory."""
    refiner_weights: Optional[str] = DIFIX_HUB_ID
    """The refiner's weights, given to dualdiff3d_ns.refiner.load_refiner: a Hugging Face hub id (default: the
    paper's initialisation, Difix weights in both branches, from huggingface_hub's cache or downloaded into it), a
    local Difix folder or .pkl, one of our checkpoint folders, or "embedded" (the small refiner shipped in the
    package, trained on procedural scenes only; None, in configs of earlier versions, means the same). A hub id
    that cannot be had stops the run at set-up. Referenced, never copied into scene checkpoints."""
    refiner_plugin: Optional[str] = None
    """"package.module:factory" of a refiner that is not a weights file, built as factory(rro_config, device) ->
    Refiner, with rro.refiner_weights as its argument file (e.g. the benchmark's teacher,
    dualdiff3d_ns.jobs.benchmarks.teacher:make_teacher_refiner). None: the refiner loaded from rro.refiner_weights."""
    check_refiner_at_setup: bool = True
    """Load the refiner once on the CPU at set-up and drop it, so that unreadable or mismatched weights stop the run
    before the first iteration instead of at the first round (costs one extra load: seconds for the default, up to a
    minute and a few GB of RAM for Difix weights)."""
    refiner_mode: RefinerMode = "dualdiff"
    """Refiner: the two-branch DualDiff, or Difix-mode (the ablation with Difix's single-branch reference use)."""
    refiner: RefinerOptions = field(default_factory=RefinerOptions)
    """Refiner settings over the checkpoint's (noise_strength, timestep, dtype, cuda_graph, ...); None = the
    checkpoint's value."""
    psf: PSFConfig = field(default_factory=PSFConfig)
    """Progressive Sampling and Filtering: where candidate novel cameras come from."""
    cdw: CDWConfig = field(default_factory=CDWConfig)
    """Confidence-Driven Weighting: the confidence_mask M and the pixel / image filters."""
    real_view_ratio: float = 0.6
    """Share of real views while the pool is in use. nerfstudio trains one image per iteration, so a "batch" is a
    block of d consecutive iterations (ratio = 1 - p/d, d = 5 for 0.6) holding exactly ratio·d real views, the p
    pseudo-views at seeded positions (with rro.mixing "alongside": d real views, and p pseudo-views beside them).
    Not given by the paper; 0.6 is Difix3D's nerfstudio pipeline's value (0.3 transferred more of a perfect teacher's
    pseudo-views at 504x378; docs/rro.md, "Training on the pool")."""
    mixing: Mixing = "replace"
    """How pseudo-views join training. "replace": a pseudo-view takes the iteration (one image per iteration, as
    nerfstudio trains; real_view_ratio of the iterations train real views). "alongside": every iteration trains its
    real view, exactly as the plain run would, and the 1 − real_view_ratio of iterations the schedule picks also
    train a pseudo-view, the two losses summed (a second render on those iterations): the paper's "each training
    batch always includes a certain ratio of original training views alongside novel views"; there the real view's
    render alone feeds densification's statistics (with "replace" a pseudo-view's iteration feeds them, as any
    iteration's render does)."""
    pseudo_view_loss_weight: float = 1.0
    """Weight of L_refine of a pseudo-view relative to the real-view loss (not in the paper: equal weight)."""
    lpips_weight: float = 0.1
    """η of L_refine = Σ M·|I_refine − I_rend|₁ / Σ M + η·LPIPS. Not given by the paper; 0.1 keeps η·LPIPS (typ.
    0.2-0.5 on sparse-view renders) of the order of the masked L1 (typ. 0.03-0.1)."""
    validate_every: int = VALIDATE_EVERY
    """Iterations between validations after a round starts (paper: 500)."""
    validation_views: ValidationViews = "auto"
    """Which views the rollback validates on (state it in results tables). held-out: real views that are neither
    train nor test (the dataparser's "val" split, checked disjoint from both); train: the training views; leave-one-out:
    one training view (leave_one_out_index) is withheld from training and validates; auto: held-out when the scene
    has such views, else train. The test split is never used."""
    leave_one_out_index: int = 0
    """validation_views=leave-one-out: index (in the training split) of the withheld view."""
    validation_lpips_db: float = 10.0
    """Validation (rollback and final guard) compares a score, PSNR − this · LPIPS-alex (dB per LPIPS unit), so a
    scene that keeps its PSNR but blurs counts as worse. Not in the paper (PSNR only: 0). 10 dB per unit makes the
    0.01 LPIPS and 0.1 dB a benchmark allows as "no worse" the same size, i.e. neither metric may be traded for a
    larger loss in the other."""
    rollback_patience: int = ROLLBACK_PATIENCE
    """Consecutive validations that fail to beat the round's best score before rolling back (paper: 3, on PSNR)."""
    rollback_min_delta: float = 0.0
    """A validation improves when its score beats the round's best by more than this (dB)."""
    rollback_storage: Literal["cpu", "device"] = "cpu"
    """Where the rollback_state copies live: cpu keeps GPU memory free for the refiner; device is faster."""
    final_guard: bool = True
    """After the last iteration, compare the validation score (PSNR − validation_lpips_db·LPIPS) of the final scene
    with the best validated scene of the run (the plain phase's end or any later validation) and keep the better one,
    exactly (not in the paper); a run that accepted no pseudo-view keeps its final scene (it is the plain run). It
    promises: final validation score >= the plain phase's, on the validation views only."""
    final_guard_plain_twin: bool = True
    """After the final guard, when any pseudo-view was accepted: train the plain continuation of the RRO phase's
    start as well (real views only, the same random stream and image order: exactly the dualdiff3d-plain run of this
    seed; with validation_views=leave-one-out, that run minus the withheld view), validate both, and keep the RRO
    result only if its score is higher and it passes the PSNR margin and the LPIPS bound below (else the twin). Needs
    final_guard. Without it the guard compares with scenes of this run only, and the
    plain phase's end is a weak stand-in for plain 3DGS trained to the end (measured on fern at the CPU scale:
    validation LPIPS 0.476 at the plain phase's end, 0.338 for plain 3DGS at the last iteration). Costs the RRO
    phase's iterations once more. Not in the paper."""
    final_guard_min_psnr_gain_db: float = 0.1
    """The plain twin's rule: the RRO result must validate at least this much above its twin in PSNR (dB), however
    much better its LPIPS (negative: the loss it may have where LPIPS is measured and pays for it). A margin, not a
    bound at 0, because a few validation views cannot resolve smaller differences: at the CPU scale (fern and flower,
    3 views, 2 validation views) runs that validated 0.01 to 0.08 dB above their twin ended 0.09 to 0.13 dB below it
    on the test views, and the issue-21 promise (never below plain by more than 0.1 dB) held only from this margin
    on; teacher-fed runs at 504x378 validated 0.68 to 2.33 dB above theirs
    (docs/experiments/2026-12-25-guard-margin.md, 2026-12-25-gpu-teacher-triangulated.md)."""
    final_guard_max_lpips_loss: float = 0.01
    """... and at most this much above it in LPIPS-alex, however much better its PSNR."""
    checkpoint_rollback_state: bool = True
    """Write the current rollback_state into checkpoints, so a run resumed mid-round can still roll back."""
    seed: int = 0
    """Seed of PSF sampling, the refiner's noise and the pseudo-view order (each a function of seed and step)."""
    num_logged_views: int = 2
    """Candidates per round whose images (I_low, I_refine, reference, M, each confidence term) go to tensorboard."""

    def __post_init__(self) -> None:
        # Schedule values are checked here, when the command line is parsed, not once the scene has loaded.
        for name, value, low in (("refine_start", self.refine_start, 0), ("refine_every", self.refine_every, 1),
                                 ("validate_every", self.validate_every, 1),
                                 ("rollback_patience", self.rollback_patience, 1)):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise RROConfigError(f"rro.{name} must be an integer >= {low}, got {value!r}")
        if self.refine_stop is not None and self.refine_stop < 0:
            raise RROConfigError(f"rro.refine_stop must be >= 0 or None, got {self.refine_stop}")
        if self.mixing not in get_args(Mixing):
            raise RROConfigError(f"rro.mixing must be 'replace' or 'alongside', got {self.mixing!r}")
        if not 0.0 < self.real_view_ratio <= 1.0:
            raise RROConfigError(f"rro.real_view_ratio must be in (0, 1], got {self.real_view_ratio}")
        if self.num_refine_samples < 1:
            raise RROConfigError(f"rro.num_refine_samples must be >= 1, got {self.num_refine_samples}")
        if self.refine_batch_size < 1:
            raise RROConfigError(f"rro.refine_batch_size must be >= 1, got {self.refine_batch_size}")
        for name, low in (("final_guard_min_psnr_gain_db", -math.inf), ("final_guard_max_lpips_loss", 0.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                     and value >= low):
                raise RROConfigError(f"rro.{name} must be a finite number{' >= 0' if low == 0 else ''}, got {value!r}")
        if self.validation_lpips_db < 0:
            raise RROConfigError(f"rro.validation_lpips_db must be >= 0, got {self.validation_lpips_db}")
        if self.lpips_weight < 0 or self.pseudo_view_loss_weight < 0:
            raise RROConfigError("rro.lpips_weight and rro.pseudo_view_loss_weight must be >= 0")
        if self.validation_views not in get_args(ValidationViews):
            raise RROConfigError(
                f"rro.validation_views must be auto, held-out, train or leave-one-out, got {self.validation_views!r}"
            )
        if self.refiner_plugin is not None and (self.refiner_plugin.count(":") != 1 or
                                                 not all(self.refiner_plugin.split(":"))):
            raise RROConfigError(f"rro.refiner_plugin must be 'package.module:factory', got {self.refiner_plugin!r}")
        if self.refiner_mode not in REFINER_MODES:
            raise RROConfigError(f"rro.refiner_mode must be one of {REFINER_MODES}, got {self.refiner_mode!r}")
