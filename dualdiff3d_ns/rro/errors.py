"""The RRO loop's config error (bottom of rro/: every config dataclass of the loop raises it where it is defined)."""

from dualdiff3d_ns.errors import DualDiff3DError


class RROConfigError(DualDiff3DError, ValueError):
    """An RRO setting cannot work with this scene or refiner (the message names the rro.* field)."""
