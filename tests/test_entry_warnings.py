"""Our entry points hide the libraries' deprecation warnings (issue 24); a program importing the package and
DUALDIFF3D_DEBUG=1 see them."""

from __future__ import annotations

import warnings

from dualdiff3d_ns.errors import DEBUG_ENV, quiet_library_warnings


def _shown_after(argv0: str, warned: list) -> tuple:
    """(whether the filter was installed, which of `warned` [(module, category)] were still shown)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        installed = quiet_library_warnings(argv0)  # inserted in front of "always"
        for module, category in warned:
            warnings.warn_explicit(f"{module} is deprecated", category, "lib.py", 1, module=module)
    return installed, [str(w.message).split()[0] for w in caught]


WARNED = [("nerfstudio.engine.trainer", FutureWarning), ("torch.jit._script", DeprecationWarning),
          ("dualdiff3d_ns.model", FutureWarning), ("my_program", FutureWarning), ("torch.nn.modules", UserWarning)]


def test_an_entry_point_hides_library_deprecations_only(monkeypatch):
    monkeypatch.setenv(DEBUG_ENV, "")
    installed, shown = _shown_after("/venv/bin/ns-train", WARNED)
    assert installed
    assert shown == ["dualdiff3d_ns.model", "my_program", "torch.nn.modules"]


def test_a_program_importing_the_package_and_debug_keep_every_warning(monkeypatch):
    monkeypatch.setenv(DEBUG_ENV, "")
    assert _shown_after("/home/me/my_script.py", WARNED) == (False, [m for m, _ in WARNED])
    monkeypatch.setenv(DEBUG_ENV, "1")
    assert _shown_after("/venv/bin/dualdiff3d-train", WARNED) == (False, [m for m, _ in WARNED])
