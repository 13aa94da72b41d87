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

from ..errors import DualDiff3DError, report_error
from ..paths import cannot_write
from .config import MODES
from .loading import load_refiner

PROG = "dualdiff3d-refine"
OUTPUT_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
"""Names --out may have: formats PIL writes from an 8-bit RGB array."""


class RefineArgumentError(DualDiff3DError, ValueError):
    """A dualdiff3d-refine argument is unusable (e.g. --out would overwrite an input)."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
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

    if path.is_dir():
        raise RefineArgumentError(f"{flag} {path} is a folder; give one image file")
    if not path.is_file():
        raise FileNotFoundError(f"{flag} file not found: {path}")
    try:
        with Image.open(path) as img:
            array = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"{flag} is not a readable image: {path} ({err})") from None
    return torch.from_numpy(array).permute(2, 0, 1)[None].contiguous()


def _output_paths(out: Path, num_samples: int) -> list[Path]:
    """Every file the run writes: --out and, for K > 1, its K samples."""
    samples = [out.with_name(f"{out.stem}_k{k}{out.suffix}") for k in range(num_samples)] if num_samples > 1 else []
    return [out] + samples


def _check_no_overwrite(inputs: dict[str, Path | None], outputs: list[Path]) -> None:
    """Refuse an output that is one of the inputs (same file after resolving links and relative parts)."""
    for flag, source in inputs.items():
        if source is None or not source.exists():
            continue
        for target in outputs:
            if target.resolve() == source.resolve() or (target.exists() and target.samefile(source)):
                raise RefineArgumentError(
                    f"--out {target} is the {flag} file {source}: it would be overwritten; give another --out path"
                )


def _check_writable(outputs: list[Path]) -> None:
    """Refuse, before any work, an output that cannot be written: not an image name PIL writes, a folder, a parent
    that is a file, or a place this user may not write to."""
    for target in outputs:
        if target.is_dir():
            raise RefineArgumentError(f"--out {target} is a folder; give an image file name")
        if target.suffix.lower() not in OUTPUT_SUFFIXES:
            raise RefineArgumentError(f"--out {target}: the name must end in an image extension "
                                      f"({', '.join(OUTPUT_SUFFIXES)})")
        problem = cannot_write(target)
        if problem is not None:
            raise RefineArgumentError(f"--out {target}: {problem}")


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
            raise RefineArgumentError(f"--num-samples must be >= 1, got {args.num_samples}")
        _check_no_overwrite({"--input": args.input, "--ref": args.ref}, _output_paths(args.out, args.num_samples))
        _check_writable(_output_paths(args.out, args.num_samples))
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
            for sample, path in zip(refined, _output_paths(args.out, args.num_samples)[1:]):
                _write_image(sample, path)
            _write_image(refined.mean(dim=0), args.out)
    except DualDiff3DError as err:
        return report_error(err, PROG)
    except (FileNotFoundError, ValueError, RuntimeError) as err:  # torch / PIL refusing the given files or device
        print(f"{PROG}: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
