"""The package's one error root (bottom layer: imports nothing of the package).

Every error this package raises on purpose derives from `DualDiff3DError`; each room defines its own subclasses
where its configs and inputs are defined (`data.errors.DataError`, `refiner.config.RefinerConfigError`,
`rro.config.RROConfigError`, ...), most also deriving from the builtin a caller would expect (ValueError,
FileNotFoundError). Console scripts and `ns-train` runs of our methods print such an error as one line; anything
else is a bug and keeps its traceback.
"""


class DualDiff3DError(Exception):
    """Root of every dualdiff3d-ns error: the message names the file, field or value and what to do."""
