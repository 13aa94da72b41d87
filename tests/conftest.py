"""Shared test set-up: ../shared beside the checkout, and a private torch hub cache for the offline backbones."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

# A private TORCH_HOME so tests prove the offline seeding works from nothing, and never touch the user's cache.
# Set at import time: subprocesses (ns-train, ns-eval) inherit it.
os.environ.setdefault("DUALDIFF3D_TEST_TORCH_HOME", tempfile.mkdtemp(prefix="dualdiff3d-torch-home-"))
os.environ["TORCH_HOME"] = os.environ["DUALDIFF3D_TEST_TORCH_HOME"]
os.environ.setdefault("PYTHONUNBUFFERED", "1")
# torch >= 2.6 refuses nerfstudio checkpoints without this (ns-eval, ns-viewer, --load-dir).
os.environ.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test with the reason when it is absent (e.g. outside CI)."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the read-only ../shared folder beside the checkout)")
    return path


@pytest.fixture(scope="session")
def lpips_weights_dir() -> Path:
    return shared_path("weights")
