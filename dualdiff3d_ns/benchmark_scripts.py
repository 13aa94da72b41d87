"""Console scripts for the checkout's benchmark harness (issue 5): `dualdiff3d-sparse-view`, `dualdiff3d-report`.

The harness lives in the repository's top-level `benchmarks/` (beside `configs/`, whose presets it trains), not in
the package: like the presets it needs the checkout the package is installed from in editable mode (README).
"""

from __future__ import annotations

import importlib
import sys
from typing import List, Optional

from dualdiff3d_ns.method_configs import PRESET_DIR

CHECKOUT = PRESET_DIR.parent


def _run(module: str, argv: Optional[List[str]]) -> int:
    if not (CHECKOUT / "benchmarks" / f"{module}.py").is_file():
        print(f"dualdiff3d-{module.replace('_', '-')}: error: {CHECKOUT / 'benchmarks'} not found; the benchmark "
              "scripts need the repository checkout (pip install -e <checkout>)", file=sys.stderr)
        return 2
    if str(CHECKOUT) not in sys.path:
        sys.path.insert(0, str(CHECKOUT))
    return importlib.import_module(f"benchmarks.{module}").main(argv)


def sparse_view(argv: Optional[List[str]] = None) -> int:
    """`dualdiff3d-sparse-view`: benchmarks/sparse_view.py (train + evaluate the method matrix, JSON lines)."""
    return _run("sparse_view", argv)


def report(argv: Optional[List[str]] = None) -> int:
    """`dualdiff3d-report`: benchmarks/report.py (JSON lines -> docs/results.md, plot, grids)."""
    return _run("report", argv)
