"""The reliability-enhanced Render-Refine-Optimize loop of DualDiff3D (paper §DualDiff3D).

Small objects with explicit state, called in order by the RRO training callbacks:
``PSFSampler`` (psf_cameras) -> refiner -> ``ConfidenceWeighting`` (confidence_mask M, PSF filtering) ->
``PseudoViewPool`` (the augmented training set) -> ``ValidationMonitor`` + ``RollbackCache`` (rollback_state),
on the ``RROSchedule``; ``RROConfig`` holds every setting.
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
