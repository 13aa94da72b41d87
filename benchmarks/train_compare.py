"""Train methods on one scene with the same sparse split, seed and iterations, through the real ns-train / ns-eval,
and report step time, wall time, peak GPU memory and test metrics (the foundation issue's fern comparison).

    python benchmarks/train_compare.py --data .whl/data/llff/fern --views 3 --iters 10000 \
        --methods dualdiff3d-plain splatfacto --out $OUT/train_compare.json

Step time is nerfstudio's own profiler figure (``Trainer.train_iteration``, mean seconds per call); peak memory is
the trainer's "GPU Memory (MB)" tensorboard scalar (torch.cuda.max_memory_allocated).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    found = BIN / name
    return str(found) if found.exists() else name


def _peak_gpu_mb(run_dir: Path) -> Optional[float]:
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        return None
    peak = None
    for events in run_dir.glob("events.out.tfevents.*"):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            if "GPU Memory" in tag:
                value = max(e.value for e in acc.Scalars(tag))
                peak = value if peak is None else max(peak, value)
    return peak


def train_and_eval(method: str, data: Path, views: int, iters: int, seed: int, out_dir: Path, extra: List[str]) -> Dict:
    timestamp = f"{method}-{views}v-s{seed}"
    cmd = [_tool("ns-train"), method, "--data", str(data), "--output-dir", str(out_dir), "--experiment-name", data.name,
           "--timestamp", timestamp, "--vis", "tensorboard", "--max-num-iterations", str(iters),
           "--machine.seed", str(seed), "--steps-per-eval-all-images", str(10 * iters), "--steps-per-save", str(iters)]
    if method == "splatfacto":
        cmd += ["--pipeline.model.random-init", "True"]
    cmd += extra + ["llff-data", "--split.num-train-views", str(views)]
    print("+", " ".join(cmd), flush=True)
    start = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    wall = time.time() - start
    if proc.returncode != 0:
        print(proc.stdout[-3000:], proc.stderr[-3000:], flush=True)
        return {"method": method, "error": f"ns-train exited {proc.returncode}"}
    match = re.search(r"Trainer\.train_iteration:\s*([0-9.eE-]+)", proc.stdout + proc.stderr)
    run_dir = out_dir / data.name / method / timestamp
    metrics_path = run_dir / "eval.json"
    ev = subprocess.run([_tool("ns-eval"), "--load-config", str(run_dir / "config.yml"), "--output-path", str(metrics_path)],
                        capture_output=True, text=True, env=os.environ.copy())
    if ev.returncode != 0:
        print(ev.stdout[-3000:], ev.stderr[-3000:], flush=True)
    results = json.loads(metrics_path.read_text())["results"] if metrics_path.exists() else {}
    split_file = run_dir / "sparse_split.json"
    return {
        "method": method,
        "scene": data.name,
        "views": views,
        "iterations": iters,
        "seed": seed,
        "wall_s": round(wall, 1),
        "step_ms": round(float(match.group(1)) * 1000, 2) if match else None,
        "peak_gpu_mb": _peak_gpu_mb(run_dir),
        "psnr": results.get("psnr"),
        "psnr_std": results.get("psnr_std"),
        "ssim": results.get("ssim"),
        "lpips": results.get("lpips"),
        "split": json.loads(split_file.read_text()) if split_file.exists() else None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--iters", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--methods", nargs="+", default=["dualdiff3d-plain", "splatfacto"])
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/train_compare"))
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to every ns-train")
    args = parser.parse_args()
    rows = []
    for method in args.methods:
        rows.append(train_and_eval(method, args.data, args.views, args.iters, args.seed, args.output_dir, args.extra))
        print(json.dumps(rows[-1]), flush=True)
        if args.out:
            args.out.write_text(json.dumps(rows, indent=1))
    try:
        import torch

        card = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    except Exception:  # noqa: BLE001 - the card name is informative only
        card = "unknown"
    print(f"\n{args.data.name}, {args.views} views, {args.iters} iterations, seed {args.seed}, {card}\n")
    print("| method | wall s | step ms | peak GPU MB | PSNR | SSIM | LPIPS |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['method']} | {r['error']} | | | | | |")
            continue
        fmt = lambda v, f: (f % v) if v is not None else "-"  # noqa: E731
        print(f"| {r['method']} | {r['wall_s']} | {fmt(r['step_ms'], '%.2f')} | {fmt(r['peak_gpu_mb'], '%.0f')} | "
              f"{fmt(r['psnr'], '%.2f')} | {fmt(r['ssim'], '%.3f')} | {fmt(r['lpips'], '%.3f')} |")
    return 1 if any("error" in r for r in rows) else 0  # a failed run must not pass for a finished step


if __name__ == "__main__":
    sys.exit(main())
