"""The package's one error root (bottom layer: imports nothing of the package).

Every error this package raises on purpose derives from `DualDiff3DError`; each room defines its own subclasses
where its configs and inputs are defined (`data.errors.DataError`, `refiner.config.RefinerConfigError`,
`rro.config.RROConfigError`, ...), most also deriving from the builtin a caller would expect (ValueError,
FileNotFoundError). Console scripts and `ns-train` runs of our methods print such an error as one line
(`report_error`, `one_line_errors`); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import os
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

DEBUG_ENV = "DUALDIFF3D_DEBUG"
"""Set to 1 to see the traceback of an error of ours instead of its one line."""
EXIT_CODE = 2
"""Exit status of a console script or ns-train run stopped by an error of ours (argparse's for a usage error)."""
LIBRARY_MODULES = (r"(torch|torchvision|torchmetrics|nerfstudio|diffusers|huggingface_hub|transformers|timm|tyro|"
                   r"gsplat|lpips|pycolmap|jaxtyping|xformers)(\.|$)")
"""Modules whose deprecation warnings (FutureWarning, DeprecationWarning) our entry points hide: they are about one
library's use of another (nerfstudio 1.1.5 on torch 2.x), nothing a user of this package can act on."""
ENTRY_POINTS = ("ns-", "dualdiff3d-")
"""Console scripts that count as our entry points: nerfstudio's (with our plugin loaded) and ours."""


class DualDiff3DError(Exception):
    """Root of every dualdiff3d-ns error: the message names the file, field or value and what to do."""


def first_line(err: BaseException, limit: int = 200) -> str:
    """An exception's first line (or its type's name), for one-line messages."""
    return (str(err).strip().splitlines() or [type(err).__name__])[0][:limit]


def debug_wanted() -> bool:
    """Whether DUALDIFF3D_DEBUG asks for tracebacks."""
    return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0", "false", "no")


def quiet_library_warnings(argv0: Optional[str] = None) -> bool:
    """In a process started by one of ENTRY_POINTS, hide LIBRARY_MODULES' deprecation warnings (so an error is one line
    on a clean stderr) unless DUALDIFF3D_DEBUG is set; a program that imports this package is left alone. Returns
    whether the filter was installed. nerfstudio's CLIs load our plugin after their own imports: the warnings those
    imports raise are printed before this can run."""
    name = Path(sys.argv[0] if argv0 is None else argv0).name
    if not name.startswith(ENTRY_POINTS):
        return False
    if debug_wanted():
        warnings.simplefilter("default")  # everything, DeprecationWarnings included (Python hides those by default)
        return False
    for category in (FutureWarning, DeprecationWarning):
        warnings.filterwarnings("ignore", category=category, module=LIBRARY_MODULES)
    # nerfstudio's writer logs a loss tensor that still requires grad (nerfstudio 1.1.5, every run).
    warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad=True to a scalar",
                            category=UserWarning, module=r"nerfstudio\.utils\.writer")
    return True


def report_error(err: DualDiff3DError, prog: Optional[str] = None) -> int:
    """Print `err` as `<prog>: error: <message>` on ONE line of stderr and return EXIT_CODE; with DUALDIFF3D_DEBUG
    set, re-raise it instead (call from an `except` block). `prog` defaults to the running script's name."""
    if debug_wanted():
        raise err
    prog = prog or Path(sys.argv[0]).name or "dualdiff3d"
    message = " ".join(str(err).split()) or type(err).__name__
    sys.stdout.flush()
    print(f"{prog}: error: {message} ({DEBUG_ENV}=1 shows the traceback)", file=sys.stderr, flush=True)
    return EXIT_CODE


@contextmanager
def one_line_errors(prog: Optional[str] = None) -> Iterator[None]:
    """Within the block an error of ours ends the process with its one line and EXIT_CODE (see `report_error`)."""
    try:
        yield
    except DualDiff3DError as err:
        raise SystemExit(report_error(err, prog)) from None
