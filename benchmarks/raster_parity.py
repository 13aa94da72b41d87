"""Rasterizer benchmark: pure-torch backend vs gsplat 1.4.0 (parity + speed on CUDA), and CPU speed / peak RSS.

CUDA (the GPU machine):   python benchmarks/raster_parity.py --out parity.json
    Seeded random scene (10k Gaussians, SH degree 3, 504x378, fp32, 2 cameras), rendered with backend="gsplat"
    and backend="torch" on the same CUDA tensors. Reports image / alpha max abs diff, per-parameter gradient
    relative error ||g_torch - g_gsplat|| / ||g_gsplat|| of a fixed random loss, and forward / backward ms.
CPU:                      python benchmarks/raster_parity.py --device cpu --out cpu.json
    Forward+backward time of the torch backend and the process's peak RSS (100k Gaussians at 504x378 by default;
    --n 10000 --width 160 --height 120 gives the end-to-end-test size).
Prints a markdown table and writes JSON to --out.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dualdiff3d_ns.rasterize import TorchRasterConfig, gsplat_available, rasterization  # noqa: E402

PARAM_NAMES = ("means", "quats", "scales", "opacities", "colors", "viewmats")


def make_scene(n: int, width: int, height: int, n_cameras: int, sh_degree: int, seed: int, device: str):
    """Gaussians in the view frustum of camera 0 at depth 2..6, ~2 px median screen sigma, SH colours."""
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    z = 2 + 4 * torch.rand(n, generator=g)
    x = (torch.rand(n, generator=g) - 0.5) * 1.1 * width / f * z
    y = (torch.rand(n, generator=g) - 0.5) * 1.1 * height / f * z
    means = torch.stack([x, y, z], -1)
    quats = torch.randn(n, 4, generator=g)
    scales = 0.02 * torch.exp(0.5 * torch.randn(n, 3, generator=g))
    opacities = 0.05 + 0.9 * torch.rand(n, generator=g)
    K = (sh_degree + 1) ** 2
    sh = 0.1 * torch.randn(n, K, 3, generator=g)
    sh[:, 0] = 0.5 * torch.randn(n, 3, generator=g)
    viewmats = torch.eye(4).repeat(n_cameras, 1, 1)
    for c in range(1, n_cameras):  # small sideways / forward offsets: overlapping views
        viewmats[c, :3, 3] = torch.tensor([0.15 * c, -0.05 * c, 0.1 * c])
    Ks = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]).repeat(n_cameras, 1, 1)
    params = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=sh, viewmats=viewmats)
    params = {k: v.to(device).requires_grad_() for k, v in params.items()}
    return params, Ks.to(device)


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def run_once(params, Ks, width, height, sh_degree, backend, weights, device, cfg, absgrad):
    for p in params.values():
        p.grad = None
    sync(device)
    t0 = time.perf_counter()
    img, alpha, info = rasterization(
        params["means"], params["quats"], params["scales"], params["opacities"], params["colors"],
        params["viewmats"], Ks, width, height, sh_degree=sh_degree, backend=backend, packed=False,
        absgrad=absgrad, torch_config=cfg,
    )
    info["means2d"].retain_grad()
    sync(device)
    t1 = time.perf_counter()
    loss = (img * weights[0]).sum() + (alpha * weights[1]).sum()
    loss.backward()
    sync(device)
    t2 = time.perf_counter()
    grads = {k: p.grad.detach().clone() for k, p in params.items()}
    grads["means2d"] = info["means2d"].grad.detach().clone()
    if absgrad:
        grads["means2d_absgrad"] = info["means2d"].absgrad.detach().clone()
    return img.detach(), alpha.detach(), grads, info, (t1 - t0) * 1e3, (t2 - t1) * 1e3


def timed(fn, repeats, warmup):
    for _ in range(warmup):
        out = fn()
    fwd, bwd = [], []
    for _ in range(repeats):
        out = fn()
        fwd.append(out[4])
        bwd.append(out[5])
    return out, {"fwd_ms_median": statistics.median(fwd), "bwd_ms_median": statistics.median(bwd),
                 "fwd_ms_min": min(fwd), "bwd_ms_min": min(bwd),
                 "fwd_bwd_ms_median": statistics.median([f + b for f, b in zip(fwd, bwd)])}


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="JSON result file")
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    ap.add_argument("--n", type=int, default=None, help="Gaussians (default: 10k on cuda, 100k on cpu)")
    ap.add_argument("--width", type=int, default=504)
    ap.add_argument("--height", type=int, default=378)
    ap.add_argument("--cameras", type=int, default=None, help="cameras per call (default: 2 on cuda, 1 on cpu)")
    ap.add_argument("--sh-degree", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats (default: 20 cuda, 3 cpu)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--absgrad", action="store_true", help="also compare/measure absgrad (splatfacto's default)")
    ap.add_argument("--memory-budget-mb", type=float, default=TorchRasterConfig.memory_budget_mb)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    device = args.device
    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("raster_parity.py: --device cuda needs a CUDA machine (use --device cpu here)")
    n = args.n or (10_000 if device == "cuda" else 100_000)
    C = args.cameras or (2 if device == "cuda" else 1)
    repeats = args.repeats or (20 if device == "cuda" else 3)
    W, H = args.width, args.height
    cfg = TorchRasterConfig(memory_budget_mb=args.memory_budget_mb)
    params, Ks = make_scene(n, W, H, C, args.sh_degree, args.seed, device)
    g = torch.Generator().manual_seed(args.seed + 1)
    weights = (torch.randn(C, H, W, 3, generator=g).to(device), torch.randn(C, H, W, 1, generator=g).to(device))
    result = {
        "date": time.strftime("%Y-%m-%d"), "device": device, "n_gaussians": n, "width": W, "height": H,
        "cameras": C, "sh_degree": args.sh_degree, "torch": torch.__version__, "threads": torch.get_num_threads(),
        "machine": torch.cuda.get_device_name() if device == "cuda" else platform.processor() or platform.machine(),
        "absgrad": args.absgrad, "repeats": repeats,
    }
    if device == "cpu":
        with open("/proc/loadavg") as f:  # the dev machine is shared: record how busy it was
            result["loadavg_1min_before"] = float(f.read().split()[0])

    def torch_run():
        return run_once(params, Ks, W, H, args.sh_degree, "torch", weights, device, cfg, args.absgrad)

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    (img_t, alpha_t, grads_t, info_t, _, _), times_t = timed(torch_run, repeats, warmup=1)
    result["torch_backend"] = times_t
    result["pairs_evaluated"] = info_t["n_pairs"]
    result["checkpointed"] = info_t["checkpointed"]
    result["visible_fraction"] = float((info_t["radii"] > 0).float().mean())
    result["mean_alpha"] = float(alpha_t.mean())

    rows = [("torch fwd ms (median)", f"{times_t['fwd_ms_median']:.1f}"),
            ("torch bwd ms (median)", f"{times_t['bwd_ms_median']:.1f}"),
            ("torch fwd+bwd ms (median)", f"{times_t['fwd_bwd_ms_median']:.1f}")]
    if device == "cpu":
        result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        result["rss_before_render_mb"] = rss_before
        with open("/proc/loadavg") as f:
            result["loadavg_1min_after"] = float(f.read().split()[0])
        rows += [("peak RSS MB (process)", f"{result['peak_rss_mb']:.0f}"),
                 ("RSS before rendering MB", f"{rss_before:.0f}")]
    else:
        result["torch_peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
        if not gsplat_available():
            raise SystemExit("raster_parity.py: gsplat's CUDA extension is not available on this machine")

        def gsplat_run():
            return run_once(params, Ks, W, H, args.sh_degree, "gsplat", weights, device, cfg, args.absgrad)

        (img_g, alpha_g, grads_g, info_g, _, _), times_g = timed(gsplat_run, repeats, warmup=2)
        result["gsplat_backend"] = times_g
        diff = (img_t - img_g).abs()
        result["image_max_abs_diff"] = float(diff.max())
        result["image_pixels_over_1e-4"] = int((diff.amax(-1) > 1e-4).sum())
        result["alpha_max_abs_diff"] = float((alpha_t - alpha_g).abs().max())
        result["radii_mismatch"] = int((info_t["radii"] != info_g["radii"]).sum())
        result["grad_rel_err"] = {k: rel_err(grads_t[k], grads_g[k]) for k in grads_g}
        rows = [("image max abs diff (target <= 1e-4)", f"{result['image_max_abs_diff']:.2e}"),
                ("pixels with diff > 1e-4", str(result["image_pixels_over_1e-4"])),
                ("alpha max abs diff", f"{result['alpha_max_abs_diff']:.2e}"),
                ("radii mismatches", str(result["radii_mismatch"]))]
        rows += [(f"grad rel err {k} (target <= 1e-3)", f"{v:.2e}") for k, v in result["grad_rel_err"].items()]
        rows += [("gsplat fwd / bwd ms (median)", f"{times_g['fwd_ms_median']:.2f} / {times_g['bwd_ms_median']:.2f}"),
                 ("torch fwd / bwd ms (median)", f"{times_t['fwd_ms_median']:.2f} / {times_t['bwd_ms_median']:.2f}")]
    rows += [("(pixel, Gaussian) pairs evaluated", f"{result['pairs_evaluated'] / 1e6:.1f} M"),
             ("chunks recomputed in backward", str(result["checkpointed"]))]

    print(f"## Rasterizer benchmark ({device}, {n} Gaussians, {C} camera(s), {W}x{H}, SH {args.sh_degree})\n")
    print("| metric | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
