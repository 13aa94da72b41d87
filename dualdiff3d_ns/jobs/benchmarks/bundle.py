"""The one tar that brings a benchmark's results back from the GPU machine: the results file and its PNGs, in the
layout ``dualdiff3d-report`` reads."""

from __future__ import annotations

import tarfile
from pathlib import Path


def write_bundle(out: Path, tar_path: Path) -> Path:
    """One tar with the results file and its images (what comes back from the GPU machine)."""
    tar_path.parent.mkdir(parents=True, exist_ok=True)
    images = out.parent / f"{out.stem}-images"
    with tarfile.open(tar_path, "w") as tar:
        if out.exists():
            tar.add(out, arcname=out.name)
        if images.is_dir():
            for png in sorted(images.glob("*.png")):
                tar.add(png, arcname=f"{images.name}/{png.name}")
    size = tar_path.stat().st_size
    if size > 15 * 2**20:
        print(f"[sparse-view] warning: {tar_path} is {size / 2**20:.1f} MiB (the GPU channel takes 16 MiB a file): "
              "lower --image-width", flush=True)
    return tar_path
