"""The one error type of the data layer (dataparsers, sparse split, sample scene), light enough for any CLI."""


class DataError(ValueError):
    """A dataset on disk (or a split asked of it) is unusable; the message names the file or field."""
