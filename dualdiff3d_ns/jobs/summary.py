"""``dualdiff3d-summary``: one picture of a finished run that a person can open.

    dualdiff3d-summary RUN_DIR --eval eval.json --renders RENDERS_DIR --out summary.png

Top row: a test view, ground truth | render (ns-eval's --render-output-path), with that view's PSNR. Bottom row (runs
with RRO rounds): one pseudo-view as the loop saw it at its last logged round, I_low (the render) | I_refine (the
refiner's mean of K samples) | the CDW mask M. The title holds ns-eval's mean PSNR / SSIM / LPIPS over the test views
and the loop's totals (rounds, accepted / rejected pseudo-views, rollbacks, what the final guard kept).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import textwrap
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np

from dualdiff3d_ns.errors import report_error
from dualdiff3d_ns.jobs.figures import pyplot, save_figure
from dualdiff3d_ns.jobs.run_files import RunFilesError, latest_pseudo_view, pseudo_view_images, test_view_pair

PROG = "dualdiff3d-summary"


def _psnr(a, b) -> float:
    x = np.asarray(a, dtype=np.float64) / 255
    y = np.asarray(b, dtype=np.float64) / 255
    mse = float(np.mean((x - y) ** 2))
    return float("inf") if mse == 0 else -10 * math.log10(mse)


def _read_json(path: Path, what: str) -> Dict[str, Any]:
    if not path.is_file():
        raise RunFilesError(f"{path}: no {what}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise RunFilesError(f"{path}: not a JSON {what} ({err.msg}, line {err.lineno})") from err


def summary_lines(metrics: Dict[str, Any], rro: Optional[Dict[str, Any]]) -> str:
    """The title: ns-eval's means and the RRO loop's totals."""
    text = (f"test views (ns-eval mean): PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.3f}, "
            f"LPIPS {metrics['lpips']:.3f}")
    if rro:
        guard = rro.get("final_guard")
        kept = "" if not guard else (
            f"; final guard kept the {'last scene' if guard['kept'] == 'final' else 'scene of step ' + str(guard['best_step'])}"
            f" ({guard.get('final_score', guard.get('final_psnr')):.2f} vs best "
            f"{guard.get('best_score', guard.get('best_psnr')):.2f} (validation score) on {guard['views']} views)")
        twin = (guard or {}).get("plain_twin") or {}
        if twin.get("kept") == "plain twin":  # the run ends as its plain twin: say so, the loop's scene was dropped
            if twin.get("twin_psnr") is not None and twin.get("rro_psnr") is not None:  # logged since 2026-12-25
                def lpips(who: str) -> str:
                    value = twin.get(f"{who}_lpips")
                    return "" if value is None else f" / LPIPS {value:.3f}"

                seen = (f"validation PSNR {twin['twin_psnr']:.2f}{lpips('twin')} vs the loop's "
                        f"{twin['rro_psnr']:.2f}{lpips('rro')}")
            else:
                seen = f"validation score {twin['twin_score']:.2f} vs the loop's {twin['rro_score']:.2f}"
            kept = f"; final guard kept the plain twin ({seen} on {guard['views']} views): this run ends as plain 3DGS"
        text += (f"\nRRO: {rro['rounds']} rounds, {rro['accepted_views']} pseudo-views accepted / "
                 f"{rro['rejected_views']} rejected, {rro['rollbacks']} rollbacks{kept}")
    return text


TITLE_CHARS_PER_INCH = 16
"""Title characters per inch of figure width at its 8 pt font: longer lines are wrapped, not cut at the edges."""


def wrapped_title(text: str, width_inches: float) -> str:
    """`text` with every line wrapped to fit a figure `width_inches` wide."""
    chars = max(20, int(TITLE_CHARS_PER_INCH * width_inches))
    return "\n".join(textwrap.fill(line, width=chars) for line in text.splitlines())


def write_summary(run_dir: Path, eval_json: Path, renders: Path, out: Path, test_view: int = 0) -> Path:
    plt = pyplot()
    from PIL import Image

    metrics = _read_json(eval_json, "ns-eval output")["results"]
    summary_path = run_dir / "rro_summary.json"
    rro = _read_json(summary_path, "RRO summary") if summary_path.is_file() else None
    gt, render = test_view_pair(renders, test_view)
    logged = pseudo_view_images(run_dir) if rro else {}
    pseudo = latest_pseudo_view(logged) if logged else None

    cells = [[(gt, f"test view {test_view}: ground truth"), (render, f"render, PSNR {_psnr(gt, render):.2f} dB")]]
    if pseudo is not None:
        view, step, images = pseudo
        decode = lambda key: Image.open(io.BytesIO(images[key])).convert("RGB") if key in images else None  # noqa: E731
        cells.append([(decode("low_quality_render"), f"pseudo-view {view}, step {step}: I_low (render)"),
                      (decode("refined"), "I_refine (refiner, mean of K)"),
                      (decode("M"), "CDW mask M (white = trusted)")])
    columns = max(len(row) for row in cells)
    fig, axes = plt.subplots(len(cells), columns, figsize=(3.2 * columns, 2.7 * len(cells) + 0.8), dpi=110,
                             squeeze=False)
    for i, row in enumerate(cells):
        for j in range(columns):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(row):
                ax.axis("off")
                continue
            image, caption = row[j]
            if image is not None:
                ax.imshow(image)
            ax.set_xlabel(caption, fontsize=8)
    fig.suptitle(wrapped_title(f"{run_dir}\n{summary_lines(metrics, rro)}", fig.get_figwidth()), fontsize=8)
    return save_figure(fig, out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="the run folder (holds config.yml, rro_summary.json, the events)")
    parser.add_argument("--eval", type=Path, required=True, help="ns-eval's --output-path JSON of this run")
    parser.add_argument("--renders", type=Path, required=True, help="ns-eval's --render-output-path folder")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--test-view", type=int, default=0, help="which test view (position in the test split)")
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if not (args.run_dir / "config.yml").is_file():
            raise RunFilesError(f"{args.run_dir}: not a run folder (no config.yml)")
        if args.out.suffix.lower() != ".png":
            raise RunFilesError(f"--out {args.out}: must be a .png file")
        if args.out.resolve() == args.eval.resolve():
            raise RunFilesError(f"--out {args.out} is the --eval file: it would be overwritten")
        path = write_summary(args.run_dir, args.eval, args.renders, args.out, args.test_view)
    except RunFilesError as err:
        return report_error(err, PROG)
    print(f"[{PROG}] wrote {path} (test view ground truth | render, a pseudo-view I_low | I_refine | M, the numbers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
