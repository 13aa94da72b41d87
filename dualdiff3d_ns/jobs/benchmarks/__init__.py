"""The sparse-view benchmark (paper §Experiments): the harness (``sparse_view``, ``dualdiff3d-sparse-view``) and its
report (``report``, ``dualdiff3d-report``). GPU-only helpers and committed results stay in the checkout's
top-level ``benchmarks/``."""
