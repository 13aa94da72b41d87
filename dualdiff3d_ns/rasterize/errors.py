"""Errors of the rasterizer package (bottom of it: both backends and the public `rasterization` raise these)."""

from dualdiff3d_ns.errors import DualDiff3DError


class RasterizeInputError(DualDiff3DError, ValueError):
    """A rasterization() argument has the wrong shape or value (any backend)."""


class RasterizeBackendError(DualDiff3DError, ValueError):
    """The requested rasterizer backend cannot run on these tensors / this machine."""
