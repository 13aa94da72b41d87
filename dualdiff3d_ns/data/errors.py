"""The one error type of the data layer (dataparsers, sparse split, sample scene), light enough for any CLI."""

from dualdiff3d_ns.errors import DualDiff3DError


class DataError(DualDiff3DError, ValueError):
    """A dataset on disk (or a split asked of it) is unusable; the message names the file or field."""
