"""Pack (here) and unpack (on the GPU machine) what a device call needs besides the wheels, inside the 64 MiB that
travel: the LPIPS backbones in 8 or 16 bits (STORAGE; the VGG16 npz is 59 MB in float32), the LLFF scenes
downscaled the way `llff-data` does it (Lanczos, RGB PNG in images_{d}/, so that `--downscale-factor d` reads them
as they are), and the TAEF2 files.

    python benchmarks/device_pack.py pack --shared ../shared --out .whl --scenes fern flower --factors 16 32
    python3 benchmarks/device_pack.py unpack --src .whl --weights-dir /tmp/weights     # on the device
    python benchmarks/device_pack.py check --shared ../shared                           # LPIPS packed vs float32

The packed backbones are an experiment's transport, not a release format: `check` measures what they change.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

BACKBONES = ("alexnet", "vgg16")
STORAGE = {"alexnet": "float16", "vgg16": "int8"}
"""AlexNet (10 MB; it scores the evaluations' LPIPS) travels in float16: int8 moved LPIPS-alex by up to 0.006 on the
lpips examples. VGG16 (59 MB; only the refiner's training loss uses it) travels in int8 (LPIPS-vgg moved <= 0.001)."""


def quantize(npz: Path, out: Path, storage: str = "int8") -> None:
    """Weights (ndim >= 2) as int8 with one float32 scale per output channel (or all in float16); biases float32."""
    packed = {}
    with np.load(npz) as data:
        for name in data.files:
            w = data[name].astype(np.float32)
            if storage == "float16":
                packed[name] = w.astype(np.float16)
            elif w.ndim >= 2:
                scale = np.abs(w.reshape(w.shape[0], -1)).max(axis=1) / 127.0
                scale[scale == 0] = 1.0
                q = np.round(w / scale.reshape((-1,) + (1,) * (w.ndim - 1)))
                packed[name + ".q"] = q.astype(np.int8)
                packed[name + ".scale"] = scale.astype(np.float32)
            else:
                packed[name] = w
    np.savez(out, **packed)


def dequantize(packed_path: Path, out: Path) -> None:
    arrays = {}
    with np.load(packed_path) as data:
        for name in data.files:
            if name.endswith(".scale"):
                continue
            if name.endswith(".q"):
                base = name[:-2]
                q = data[name].astype(np.float32)
                arrays[base] = q * data[base + ".scale"].reshape((-1,) + (1,) * (q.ndim - 1))
            else:
                arrays[name] = data[name].astype(np.float32)
    np.savez(out, **arrays)


def downscale_llff(scene: Path, out: Path, factors) -> None:
    """poses_bounds.npy + images_{f}/ made from images_8/ (f a multiple of 8), as llff-data's _downscaled_copy."""
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    shutil.copy2(scene / "poses_bounds.npy", out / "poses_bounds.npy")
    source = scene / "images_8"
    names = sorted(p.name for p in source.iterdir() if p.is_file())
    for factor in factors:
        k = factor // 8
        target = out / f"images_{factor}"
        target.mkdir(exist_ok=True)
        for name in names:
            with Image.open(source / name) as image:
                width, height = max(1, round(image.size[0] / k)), max(1, round(image.size[1] / k))
                image.convert("RGB").resize((width, height), Image.LANCZOS).save(target / (Path(name).stem + ".png"))


def downscale_blender(scene: Path, out: Path, size: int) -> None:
    """transforms_*.json + their images resized to size x size (RGBA kept; blender-sparse composites alpha). The
    intrinsics follow, as nerfstudio derives the focal length from camera_angle_x and the first image's width."""
    import json

    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    for transforms in sorted(scene.glob("transforms_*.json")):
        shutil.copy2(transforms, out / transforms.name)
        for frame in json.loads(transforms.read_text())["frames"]:
            rel = Path(frame["file_path"])
            rel = rel if rel.suffix else rel.with_suffix(".png")
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            with Image.open(scene / rel) as image:
                image.resize((size, size), Image.LANCZOS).save(out / rel)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pack")
    p.add_argument("--shared", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--scenes", nargs="*", default=["fern", "flower"])
    p.add_argument("--factors", nargs="*", type=int, default=[32])
    p.add_argument("--blender-scenes", nargs="*", default=[])
    p.add_argument("--blender-size", type=int, default=100)
    u = sub.add_parser("unpack")
    u.add_argument("--src", type=Path, required=True)
    u.add_argument("--weights-dir", type=Path, required=True)
    c = sub.add_parser("check")
    c.add_argument("--shared", type=Path, required=True)
    args = parser.parse_args()

    if args.command == "pack":
        (args.out / "backbones").mkdir(parents=True, exist_ok=True)
        for name in BACKBONES:
            quantize(args.shared / "weights" / f"lpips_{name}.npz", args.out / "backbones" / f"lpips_{name}.npz", STORAGE[name])
        shutil.copytree(args.shared / "weights" / "taef2", args.out / "taef2", dirs_exist_ok=True)
        for scene in args.scenes:
            if any(f % 8 for f in args.factors):
                raise SystemExit(f"--factors must be multiples of 8 (made from images_8/), got {args.factors}")
            downscale_llff(args.shared / "data" / "llff" / scene, args.out / "data" / "llff" / scene, args.factors)
        for scene in args.blender_scenes:
            downscale_blender(args.shared / "data" / "nerf_synthetic" / scene,
                              args.out / "data" / "nerf_synthetic" / scene, args.blender_size)
    elif args.command == "unpack":
        args.weights_dir.mkdir(parents=True, exist_ok=True)
        for name in BACKBONES:
            dequantize(args.src / "backbones" / f"lpips_{name}.npz", args.weights_dir / f"lpips_{name}.npz")
    else:
        check(args.shared)


def check(shared: Path) -> None:
    """LPIPS (alex, vgg) on the lpips example pairs with the float32 and the packed (STORAGE) round-tripped backbones."""
    import os
    import tempfile

    import lpips
    import torch
    from PIL import Image

    from dualdiff3d_ns.perceptual import ensure_backbone

    examples = sorted((shared / "data" / "lpips_examples").glob("*.png"))
    images = [torch.from_numpy(np.asarray(Image.open(p).convert("RGB"), dtype=np.float32) / 127.5 - 1)
              .permute(2, 0, 1)[None] for p in examples]
    results = {}
    for label in ("float32", "packed"):
        with tempfile.TemporaryDirectory() as tmp:
            weights = Path(tmp) / "w"
            weights.mkdir()
            for name in BACKBONES:
                src = shared / "weights" / f"lpips_{name}.npz"
                if label == "packed":
                    quantize(src, Path(tmp) / f"{name}.q.npz", STORAGE[name])
                    dequantize(Path(tmp) / f"{name}.q.npz", weights / f"lpips_{name}.npz")
                else:
                    shutil.copy2(src, weights / f"lpips_{name}.npz")
            os.environ["DUALDIFF3D_WEIGHTS_DIR"] = str(weights)
            torch.hub.set_dir(str(Path(tmp) / "hub"))
            for net, backbone in (("alex", "alexnet"), ("vgg", "vgg16")):
                ensure_backbone(backbone)
                model = lpips.LPIPS(net=net, verbose=False).eval()
                with torch.no_grad():
                    results[(label, net)] = [float(model(images[0], im)) for im in images[1:]]
    for net in ("alex", "vgg"):
        print(net, "float32", [f"{v:.4f}" for v in results[("float32", net)]],
              STORAGE["alexnet" if net == "alex" else "vgg16"], [f"{v:.4f}" for v in results[("packed", net)]])


if __name__ == "__main__":
    main()
