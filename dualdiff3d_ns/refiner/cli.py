"""`dualdiff3d-refine`: refine one rendered novel view with its reference view (paper §DualDiff) from the shell.

    dualdiff3d-refine --input render.png --ref ref.png --out out.png [--weights PATH] [--mode dualdiff|difix]
                      [--num-samples K] [--seed S] [--device cpu|cuda]

With K > 1 the K samples are written as <out stem>_k<i><suffix> and --out holds their per-pixel mean.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from .config import MODES
from .loading import load_refiner


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dualdiff3d-refine", description=__doc__.split("\n\n")[0])
    p.add_argument("--input", required=True, type=Path, help="rendered novel view (PNG/JPEG)")
    p.add_argument("--ref", type=Path, default=None, help="closest real view (needed in dualdiff mode)")
    p.add_argument("--out", required=True, type=Path, help="output image path")
    p.add_argument("--weights", default=None,
                   help="our checkpoint, a Difix folder/.pkl or hub id (default: the package weights)")
    p.add_argument("--base-model", default=None, help="sd-turbo folder for a Difix .pkl (VAE base + text encoder)")
    p.add_argument("--mode", choices=MODES, default=None, help="dualdiff (default of the weights) or difix")
    p.add_argument("--num-samples", type=int, default=1, help="K refinements (one batch)")
    p.add_argument("--seed", type=int, default=0, help="seed of the posterior sample / noise")
    p.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    return p


def _read_image(path: Path, flag: str):
    import numpy as np
    import torch
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise FileNotFoundError(f"{flag} file not found: {path}")
    try:
        with Image.open(path) as img:
            array = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"{flag} is not a readable image: {path} ({err})") from None
    return torch.from_numpy(array).permute(2, 0, 1)[None].contiguous()


def _write_image(tensor, path: Path) -> None:
    import numpy as np
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    array = (tensor.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255.0).round().astype(np.uint8)
    Image.fromarray(array).save(path)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        import torch  # here, not at the top: `--help` answers without loading torch

        if args.num_samples < 1:
            raise ValueError(f"--num-samples must be >= 1, got {args.num_samples}")
        rendered = _read_image(args.input, "--input")
        refs = _read_image(args.ref, "--ref") if args.ref is not None else None
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            refiner = load_refiner(args.weights, device=args.device, mode=args.mode, base_model=args.base_model)
        if refiner.config.mode == "dualdiff" and refs is None:
            raise ValueError("--ref is required in dualdiff mode (or pass --mode difix)")
        generator = torch.Generator().manual_seed(args.seed)
        refined = refiner.refine(rendered, refs, num_samples=args.num_samples, generator=generator)[0]
        if args.num_samples == 1:
            _write_image(refined[0], args.out)
        else:
            for k, sample in enumerate(refined):
                _write_image(sample, args.out.with_name(f"{args.out.stem}_k{k}{args.out.suffix}"))
            _write_image(refined.mean(dim=0), args.out)
    except (FileNotFoundError, ValueError, RuntimeError) as err:
        print(f"dualdiff3d-refine: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
