"""The reliability-enhanced Render-Refine-Optimize loop of DualDiff3D (paper §DualDiff3D).

Small objects with explicit state (gsplat's strategy shape), called in order by the RRO pipeline's callback
through ``RROLoop`` (rro/loop.py): on the ``RROSchedule``, ``RollbackGuard`` validates, rolls back to the round's
``RollbackCache`` (rollback_state) and keeps the final guard's best scene; ``RefinementRound`` renders the
``PSFSampler``'s psf_cameras, refines them and weighs them with ``ConfidenceWeighting`` (confidence_mask M) into the
``PseudoViewPool``; ``MixingSchedule`` serves the pool at the real-view ratio; ``Telemetry`` is where all of them
report. ``SceneSurgery`` (rro/pipeline.py, bound by ``RROPipeline``) is the only thing that changes the model's
Gaussians and their optimizers. ``RROConfig`` holds every setting.
"""

from dualdiff3d_ns.rro.cdw import CDWConfig, CDWDecision, ConfidenceWeighting
from dualdiff3d_ns.rro.config import RROConfig
from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.psf import PSFCandidates, PSFConfig, PSFSampler, RandomPoseSampler, make_sampler
from dualdiff3d_ns.gaussian_optimizers import rebind_optimizers
from dualdiff3d_ns.rro.rollback import RollbackCache
from dualdiff3d_ns.rro.schedule import RROSchedule, ValidationMonitor

__all__ = [
    "CDWConfig",
    "CDWDecision",
    "ConfidenceWeighting",
    "PSFCandidates",
    "PSFConfig",
    "PSFSampler",
    "PseudoViewPool",
    "RROConfig",
    "RROSchedule",
    "RandomPoseSampler",
    "RollbackCache",
    "ValidationMonitor",
    "make_sampler",
    "rebind_optimizers",
]
