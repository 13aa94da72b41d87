"""Offline ImageNet backbones for LPIPS (eval metric, the RRO loss term η·LPIPS) and the VGG16 Gram loss.

torchvision downloads AlexNet / VGG16 weights from the network on first use; GPU nodes and CI here have none.
We ship nothing large: the converted backbone tensors (``lpips_{alexnet,vgg16}.npz``, torchvision names
``features.{i}.weight/bias``) are turned into the exact cache files torchvision looks for,
``$TORCH_HOME/hub/checkpoints/{alexnet-owt-7be5be79,vgg16-397923af}.pth``. torchvision loads those state dicts
strictly, so the classifier tensors must exist with the right shapes; lpips and torchmetrics only keep
``.features``, so the classifier is stored as a zero-stride placeholder (a few bytes on disk).

Usage: ``dualdiff3d-seed-weights [--weights-dir DIR]`` once, or ``ensure_backbone("alexnet")`` in code.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Dict, Iterable, Literal, Optional, Tuple

import numpy as np
import torch

from dualdiff3d_ns.errors import DualDiff3DError, first_line, report_error

Backbone = Literal["alexnet", "vgg16"]

WEIGHTS_ENV = "DUALDIFF3D_WEIGHTS_DIR"
"""Environment variable naming a folder that holds lpips_alexnet.npz / lpips_vgg16.npz."""

# torchvision's cache file name and the classifier shapes its strict load_state_dict expects.
_CACHE_FILES: Dict[str, str] = {"alexnet": "alexnet-owt-7be5be79.pth", "vgg16": "vgg16-397923af.pth"}
_NPZ_FILES: Dict[str, str] = {"alexnet": "lpips_alexnet.npz", "vgg16": "lpips_vgg16.npz"}
_CLASSIFIER_SHAPES: Dict[str, Dict[str, Tuple[int, ...]]] = {
    "alexnet": {
        "classifier.1.weight": (4096, 9216),
        "classifier.1.bias": (4096,),
        "classifier.4.weight": (4096, 4096),
        "classifier.4.bias": (4096,),
        "classifier.6.weight": (1000, 4096),
        "classifier.6.bias": (1000,),
    },
    "vgg16": {
        "classifier.0.weight": (4096, 25088),
        "classifier.0.bias": (4096,),
        "classifier.3.weight": (4096, 4096),
        "classifier.3.bias": (4096,),
        "classifier.6.weight": (1000, 4096),
        "classifier.6.bias": (1000,),
    },
}


class MissingWeightsError(DualDiff3DError, FileNotFoundError):
    """The ImageNet backbone is neither cached nor convertible from a local npz file."""


def hub_checkpoint_path(backbone: Backbone) -> Path:
    """Where torchvision looks for the backbone's cached state dict."""
    return Path(torch.hub.get_dir()) / "checkpoints" / _CACHE_FILES[backbone]


def _candidate_weight_dirs(weights_dir: Optional[Path]) -> Iterable[Path]:
    if weights_dir is not None:
        yield Path(weights_dir)
        return
    if os.environ.get(WEIGHTS_ENV):
        yield Path(os.environ[WEIGHTS_ENV])


def find_npz(backbone: Backbone, weights_dir: Optional[Path] = None) -> Optional[Path]:
    """``lpips_<backbone>.npz`` in the explicit dir, else in $DUALDIFF3D_WEIGHTS_DIR; None when neither holds it."""
    for folder in _candidate_weight_dirs(weights_dir):
        path = folder / _NPZ_FILES[backbone]
        if path.is_file():
            return path
    return None


def torchvision_state_dict(npz_path: Path, backbone: Backbone) -> Dict[str, torch.Tensor]:
    """A strict-loadable torchvision state dict: real ``features.*`` tensors + zero-stride classifier placeholders."""
    try:
        with np.load(npz_path) as data:
            state = {k: torch.from_numpy(np.array(v)) for k, v in data.items() if k.startswith("features.")}
    except Exception as err:  # noqa: BLE001 - numpy / zipfile raise many types on a damaged file
        raise MissingWeightsError(f"{npz_path}: unreadable npz ({type(err).__name__}: {first_line(err)}); copy it "
                                  "again") from None
    if not state:
        raise MissingWeightsError(f"{npz_path}: holds no 'features.*' tensors; expected torchvision-named backbone weights")
    for name, shape in _CLASSIFIER_SHAPES[backbone].items():
        state[name] = torch.zeros(1).expand(*shape)  # saved as one element; unused by lpips / torchmetrics
    return state


def ensure_backbone(backbone: Backbone, weights_dir: Optional[Path] = None) -> Path:
    """Make sure torchvision finds the ``backbone`` ImageNet weights offline; returns the cache file path.

    An existing cache file is kept (torchvision does not hash-check it). Otherwise it is built from the npz, or,
    when no npz is found, downloaded as torchvision would (online machines only).
    """
    target = hub_checkpoint_path(backbone)
    if target.is_file():
        _check_cached(target)
        return target
    npz = find_npz(backbone, weights_dir)
    if npz is None and _download(backbone, target):  # online machines: torchvision's own file
        return target
    if npz is None:
        searched = ", ".join(str(p) for p in _candidate_weight_dirs(weights_dir))
        raise MissingWeightsError(
            f"{backbone} ImageNet weights for LPIPS are missing: no {target} and no {_NPZ_FILES[backbone]} in "
            f"[{searched}]. Provide one of them: copy torchvision's {_CACHE_FILES[backbone]} to {target.parent}, "
            f"or set {WEIGHTS_ENV} to a folder holding {_NPZ_FILES[backbone]} (torchvision's features converted to npz)."
        )
    state = torchvision_state_dict(npz, backbone)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(f".tmp{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, target)  # atomic: a concurrent reader never sees half a file
    return target


def _check_cached(target: Path) -> None:
    """A cached backbone file that torch cannot open (a truncated copy or download) is one MissingWeightsError now,
    not a traceback at the first LPIPS evaluation. Reads the archive's index only (mmap), or, for torch's legacy
    format (which cannot be mapped), the whole file."""
    try:
        try:
            torch.load(target, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as err:
            if "mmap" not in str(err):
                raise
            torch.load(target, map_location="cpu", weights_only=True)  # torch's legacy format: read it all
    except Exception as err:  # noqa: BLE001 - torch raises RuntimeError / pickle / zip errors on damage
        raise MissingWeightsError(f"{target}: unreadable cached LPIPS backbone ({type(err).__name__}: "
                                  f"{first_line(err)}); delete it and run dualdiff3d-seed-weights, or copy "
                                  "torchvision's file again") from None


def _download(backbone: Backbone, target: Path) -> bool:
    """Fetch torchvision's ImageNet weights into the hub cache; False when offline (no traceback, one try)."""
    import torchvision

    weights = {"alexnet": torchvision.models.AlexNet_Weights, "vgg16": torchvision.models.VGG16_Weights}[backbone]
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        torch.hub.download_url_to_file(weights.IMAGENET1K_V1.url, str(target.with_suffix(".download")), progress=False)
    except Exception:  # noqa: BLE001 - any network failure means "offline": the caller explains what to provide
        target.with_suffix(".download").unlink(missing_ok=True)
        return False
    os.replace(target.with_suffix(".download"), target)
    return True


def ensure_lpips_backbones(weights_dir: Optional[Path] = None, backbones: Iterable[Backbone] = ("alexnet",)) -> None:
    for backbone in backbones:
        ensure_backbone(backbone, weights_dir)


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="dualdiff3d-seed-weights",
        description="Seed torchvision's hub cache with the AlexNet / VGG16 backbones LPIPS needs, from local npz files.",
    )
    parser.add_argument("--weights-dir", type=Path, default=None, help=f"folder with lpips_*.npz (default ${WEIGHTS_ENV})")
    parser.add_argument("--backbones", nargs="+", default=["alexnet", "vgg16"], choices=["alexnet", "vgg16"])
    args = parser.parse_args(argv)
    try:
        for backbone in args.backbones:
            print(f"{backbone}: {ensure_backbone(backbone, args.weights_dir)}")
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-seed-weights")
    return 0


if __name__ == "__main__":
    sys.exit(main())
