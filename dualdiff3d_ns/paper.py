"""The paper's numbers and names (DualDiff3D §Implementation Details), defined once; configs and the harness take
their defaults from here, and the benchmark report prints the paper's reported results (§Experiments) beside ours.
Values the paper leaves open are documented where they are chosen, not here."""

from typing import Dict, Literal, Tuple, get_args

RefinerMode = Literal["dualdiff", "difix"]
"""The refiner's two modes: the two-branch DualDiff (SAA), and Difix-mode (one branch; the paper's ablation)."""
REFINER_MODES = get_args(RefinerMode)
DIFIX_HUB_ID = "nvidia/difix_ref"
"""The refiner's initialisation: the public Difix weights (with reference view) in both branches (§DualDiff; §1: the
"free lunch" of Difix weights in both branches before any training)."""

PLAIN_ITERATIONS = 30_000
"""Plain 3DGS iterations before the first refinement round."""
TOTAL_ITERATIONS = 60_000
"""Whole run: the plain phase + 30k iterations with refinement rounds."""
REFINE_EVERY = 2_000
"""Iterations between refinement rounds."""
VALIDATE_EVERY = 500
"""Iterations between validations once a round has started."""
ROLLBACK_PATIENCE = 3
"""Consecutive non-improving validations before a rollback."""
NUM_REFINE_SAMPLES = 3
"""K: refinements per novel view (their mean is I_refine, their variance gives C_var)."""
CONFIDENCE_WEIGHTS = {"c_var": 0.2, "c_diff": 0.3, "c_proj": 0.5}
"""λ of M = 0.2·C_var + 0.3·C_diff + 0.5·C_proj."""
TRIPLET_VIEW_COUNTS = (3, 6, 9, 24)
"""Training-view counts of the 3DGS runs that make the refiner's training triplets."""
TRIPLET_ITERATIONS = 30_000
"""3DGS iterations of each of those runs."""
REFINER_TRAIN_STEPS = 10_000
"""Refiner optimizer steps (Adam, lr 2e-5, batch 8)."""

# The paper's reported results (not reproduced here): the report prints them beside ours, in italics.
LLFF_RESULTS: Dict[str, Dict[int, Tuple[float, float, float]]] = {
    "3DGS": {3: (14.11, 0.3819, 0.4666), 6: (18.69, 0.5687, 0.3237), 9: (20.50, 0.6508, 0.2726)},
    "DIFIX3D": {3: (15.21, 0.4645, 0.4119), 6: (19.85, 0.6159, 0.2821), 9: (21.53, 0.6807, 0.2410)},
    "DualDiff3D": {3: (16.34, 0.4981, 0.3835), 6: (20.35, 0.6709, 0.2611), 9: (21.89, 0.7106, 0.2154)},
}
"""Table "Objective reconstruction results", LLFF, (PSNR, SSIM, LPIPS) by training-view count, averaged over 8 scenes."""
ABLATION_RESULTS: Dict[Tuple[str, RefinerMode], Tuple[float, float, float]] = {
    ("a", "dualdiff"): (15.43, 0.4649, 0.4031), ("a", "difix"): (15.21, 0.4645, 0.4119),
    ("b", "dualdiff"): (15.71, 0.4733, 0.3910), ("b", "difix"): (15.44, 0.4699, 0.4100),
    ("c", "dualdiff"): (16.04, 0.4877, 0.3881), ("c", "difix"): (15.79, 0.4764, 0.4012),
    ("d", "dualdiff"): (16.34, 0.4981, 0.3835), ("d", "difix"): (15.96, 0.4811, 0.3903),
}
"""Table "Ablation results for key components" (LLFF, 3 views), (PSNR, SSIM, LPIPS) by (variant, refiner mode):
(a) neither PSF nor CDW, (b) PSF, (c) CDW, (d) both. Its FID column is left out (the harness computes no FID)."""
RECONSTRUCTION_TIME_S = {"3DGS": 6 * 60 + 29, "DIFIX3D": 8 * 60 + 52, "DualDiff3D": 10 * 60 + 40}
"""Table "Runtime parameters": reconstruction time in seconds, one RTX 4090."""
RUNTIME_CARD = "RTX 4090"
"""The card of RECONSTRUCTION_TIME_S."""
