"""The sparse-view benchmark (paper §Experiments): the harness (``sparse_view``, ``dualdiff3d-sparse-view``: its
command line over ``plan``, ``scales``, ``triage``, ``supervise``, ``events``, ``records`` and ``bundle``) and its
report (``report``, ``dualdiff3d-report``), which share ``schema``. GPU-only helpers and committed results stay in the
checkout's top-level ``benchmarks/``."""
