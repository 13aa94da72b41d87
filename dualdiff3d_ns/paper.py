"""The paper's numbers and names (DualDiff3D §Implementation Details), defined once; configs and the harness take
their defaults from here. Values the paper leaves open are documented where they are chosen, not here."""

from typing import Literal, get_args

RefinerMode = Literal["dualdiff", "difix"]
"""The refiner's two modes: the two-branch DualDiff (SAA), and Difix-mode (one branch; the paper's ablation)."""
REFINER_MODES = get_args(RefinerMode)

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
