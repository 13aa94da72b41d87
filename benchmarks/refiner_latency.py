"""Latency of the DualDiff refiner (paper §DualDiff; issue 3): Difix-mode vs DualDiff, K = 1 / 3, 512² and 504×378.

Random SD-Turbo-size weights (configs embedded in dualdiff3d_ns, no download), bf16 weights + autocast on CUDA,
CUDA events with a synchronize before each call (latency as the RRO loop sees it), warm-up, peak VRAM.
"ms/view": one call refines one view with its K samples as one batch (the appearance pass cached unless stated).

Sections (each measurement is guarded: a failing variant is reported, not fatal; JSON is rewritten after every
measurement so a killed run keeps what it measured; a time budget skips what would not fit):
  A  LoRA unmerged vs merged (eager)
  B  single variants at 512²: no autocast, SDPA flash / efficient / cuDNN, channels_last, cudnn.benchmark,
     CUDA graph of the structure UNet; plus a stage breakdown (encode / appearance / UNet / decode)
  C  "combined": every variant that helped by > 3 % (best SDPA backend only)
  E  main table at both sizes for "eager" and "combined"
  D  torch.compile (structure UNet + VAE decoder, default mode) on top of "combined", 512² first, budget permitting

    python benchmarks/refiner_latency.py --out refiner_latency.json            # GPU machine, ~5 min on an H100
    python benchmarks/refiner_latency.py --tiny --out /tmp/tiny.json           # CPU dry run of the whole script
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import platform
import statistics
import sys
import time
import traceback
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from dualdiff3d_ns.refiner import DualDiffConfig, build_refiner  # noqa: E402

TARGETS = {"dualdiff_k3_ms_per_view_512": 40.0, "dualdiff_over_difix_k3": 1.3, "peak_gib": 8.0}


def parse_size(text: str) -> tuple[int, int]:
    """'504x378' (width x height, as LLFF's 504×378) -> (H, W)."""
    w, h = (int(v) for v in text.lower().replace("×", "x").split("x"))
    return h, w


class Bench:
    def __init__(self, args) -> None:
        self.args = args
        self.t0 = time.perf_counter()
        self.cuda = torch.cuda.is_available() and not args.cpu
        self.device = torch.device("cuda" if self.cuda else "cpu")
        self.rows: list[dict] = []
        self.notes: list[str] = []
        self.meta = {
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "device": torch.cuda.get_device_name(0) if self.cuda else platform.processor() or "cpu",
            "torch": torch.__version__,
            "python": platform.python_version(),
            "size": "tiny" if args.tiny else "sd-turbo",
            "warmup": args.warmup,
            "iters": args.iters,
        }
        try:
            import diffusers

            self.meta["diffusers"] = diffusers.__version__
        except Exception:  # noqa: BLE001 - metadata only
            pass

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def fits(self, seconds: float) -> bool:
        return self.elapsed() + seconds <= self.args.budget_s

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    def time_fn(self, fn) -> dict:
        """Median/mean/min ms per call (CUDA events on GPU, perf_counter on CPU) and peak allocated GiB."""
        for _ in range(self.args.warmup):
            fn()
        self.sync()
        if self.cuda:
            torch.cuda.empty_cache()  # the reserved peak then reflects this workload (graph pools stay: they are live)
            torch.cuda.reset_peak_memory_stats()
        times = []
        for _ in range(self.args.iters):
            self.sync()
            if self.cuda:
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                fn()
                end.record()
                end.synchronize()
                times.append(start.elapsed_time(end))
            else:
                t = time.perf_counter()
                fn()
                times.append((time.perf_counter() - t) * 1e3)
        peak = torch.cuda.max_memory_allocated() / 2**30 if self.cuda else None
        # CUDA-graph pools are reserved, not allocated, between replays: report both.
        reserved = torch.cuda.max_memory_reserved() / 2**30 if self.cuda else None
        return {
            "ms_median": statistics.median(times),
            "ms_mean": statistics.fmean(times),
            "ms_min": min(times),
            "ms_std": statistics.pstdev(times),
            "peak_gib": peak,
            "peak_reserved_gib": reserved,
        }

    def record(self, row: dict) -> dict:
        row = {"t_s": round(self.elapsed(), 1), **row}
        self.rows.append(row)
        status = row.get("status", "ok")
        if status == "ok":
            per_view = row.get("ms_per_view")
            peak = row.get("peak_gib")
            msg = f"{row['ms_median']:8.2f} ms/call" + (f", {per_view:7.2f} ms/view" if per_view else "")
            msg += f", peak {peak:.2f} GiB" if peak is not None else ""
        else:
            msg = status
        print(f"[{self.elapsed():6.1f}s] {row['section']:2s} {row['variant']:<34s} {row.get('label', ''):<34s} {msg}",
              flush=True)
        self.dump()
        return row

    def dump(self) -> None:
        if self.args.out:
            Path(self.args.out).write_text(json.dumps({"meta": self.meta, "notes": self.notes, "rows": self.rows},
                                                      indent=1, default=str))


# ------------------------------------------------------------------------------------------------ variants
@contextlib.contextmanager
def applied(refiner, variant: dict):
    """Apply a variant (dict of options) to the refiner, undo it afterwards (except compile/merge)."""
    cfg = refiner.config
    saved = dict(autocast=cfg.autocast, sdpa_backends=cfg.sdpa_backends, channels_last=cfg.channels_last,
                 cuda_graph=cfg.cuda_graph)
    saved_bench = torch.backends.cudnn.benchmark
    try:
        if "autocast" in variant:
            cfg.autocast = variant["autocast"]
        if "sdpa" in variant:
            cfg.sdpa_backends = [variant["sdpa"]]
        if variant.get("channels_last"):
            cfg.channels_last = True
            refiner.to(memory_format=torch.channels_last)
        if variant.get("cudnn_benchmark"):
            torch.backends.cudnn.benchmark = True
        if variant.get("cuda_graph"):
            cfg.cuda_graph = True
            refiner.reset_cuda_graphs()
        yield
    finally:
        for k, v in saved.items():
            setattr(cfg, k, v)
        if variant.get("channels_last"):
            refiner.to(memory_format=torch.contiguous_format)
        torch.backends.cudnn.benchmark = saved_bench
        refiner.reset_cuda_graphs()


SINGLE_VARIANTS = {
    "eager": {},
    "no autocast (bf16 weights only)": {"autocast": False},
    "SDPA flash": {"sdpa": "FLASH_ATTENTION"},
    "SDPA mem-efficient": {"sdpa": "EFFICIENT_ATTENTION"},
    "SDPA cuDNN": {"sdpa": "CUDNN_ATTENTION"},
    "channels_last": {"channels_last": True},
    "cudnn.benchmark": {"cudnn_benchmark": True},
    "CUDA graph (structure UNet)": {"cuda_graph": True},
}
NEEDS_CUDA = {"sdpa", "cudnn_benchmark", "cuda_graph"}


# ------------------------------------------------------------------------------------------------ workloads
class Workload:
    def __init__(self, bench: Bench, refiner, size: tuple[int, int]) -> None:
        self.bench, self.refiner, self.size = bench, refiner, size
        g = torch.Generator(device="cpu").manual_seed(0)
        h, w = size
        self.view = torch.rand(1, 3, h, w, generator=g).to(bench.device)
        self.views4 = torch.rand(4, 3, h, w, generator=g).to(bench.device)
        self.ref = torch.rand(1, 3, h, w, generator=g).to(bench.device)
        self._features = None
        # A generator on the model's device: noise is drawn there (a CPU generator adds a host->device copy).
        self.gen = torch.Generator(device=bench.device).manual_seed(0)

    def features(self):
        if self._features is None:
            self._features = self.refiner.cache_appearance(self.ref)
        return self._features

    def call(self, mode: str, k: int, views: int = 1, cached: bool = True):
        x = self.view if views == 1 else self.views4
        if mode == "difix":
            return lambda: self.refiner.refine(x, None, num_samples=k, generator=self.gen, mode="difix")
        if cached:
            feats = self.features()
            return lambda: self.refiner.refine(x, num_samples=k, generator=self.gen, appearance=feats)
        return lambda: self.refiner.refine(x, self.ref, num_samples=k, generator=self.gen)


def measure(bench: Bench, wl: Workload, section: str, variant: str, mode: str, k: int, views: int = 1,
            cached: bool = True, est_s: float = 4.0) -> dict:
    h, w = wl.size
    label = f"{mode} K={k}" + (f" x{views} views" if views > 1 else "")
    label += "" if cached or mode == "difix" else " +app pass"
    base = {"section": section, "variant": variant, "label": label, "mode": mode, "K": k, "views": views,
            "appearance_cached": cached if mode == "dualdiff" else None, "size_wxh": f"{w}x{h}"}
    if not bench.fits(est_s * views):
        return bench.record({**base, "status": "skipped (time budget)"})
    try:
        fn = wl.call(mode, k, views, cached)
        out = fn()
        finite = bool(torch.isfinite(out).all())
        stats = bench.time_fn(fn)
        return bench.record({**base, **stats, "ms_per_view": stats["ms_median"] / views, "output_finite": finite,
                             "status": "ok"})
    except Exception as err:  # noqa: BLE001 - a failing variant is reported, not fatal
        traceback.print_exc(limit=3)
        return bench.record({**base, "status": f"failed: {type(err).__name__}: {str(err).splitlines()[0][:160]}"})


def stage_breakdown(bench: Bench, wl: Workload, variant: str, k: int = 3) -> None:
    """ms of encode (1 view), appearance pass (1 ref), structure UNet (K samples, SAA), decode (K samples)."""
    r = wl.refiner
    if not bench.fits(15):
        bench.record({"section": "B", "variant": variant, "label": "stages", "status": "skipped (time budget)"})
        return
    try:
        with torch.no_grad(), r._autocast():
            x = r._to_model_input(wl.view, wl.size)
            posterior, skips = r.encode(x)
            latents = r.add_noise(r.sample_latents(posterior, k, wl.gen), wl.gen)
            feats = wl.features()
            z0 = latents.to(r.dtype)
            stages = {
                "vae_encode": lambda: r.encode(x),
                "appearance_pass": lambda: r.cache_appearance(wl.ref),
                "structure_unet_saa": lambda: r._structure_eps(latents, "saa", feats.tokens),
                "structure_unet_plain": lambda: r._structure_eps(latents, "self"),
                "vae_decode": lambda: r.vae.decode(z0, skips),
            }
            for name, fn in stages.items():
                stats = bench.time_fn(fn)
                bench.record({"section": "B", "variant": variant, "label": f"stage {name} (K={k})",
                              "size_wxh": f"{wl.size[1]}x{wl.size[0]}", **stats, "status": "ok"})
    except Exception as err:  # noqa: BLE001
        traceback.print_exc(limit=3)
        bench.record({"section": "B", "variant": variant, "label": "stages", "status": f"failed: {err!r}"[:200]})


def check_against_eager(bench: Bench, wl: Workload, name: str, eager_out):
    """Same seed, same inputs: how far a variant's refinement is from eager's (graphs should give ~0)."""
    try:
        gen = torch.Generator(device=bench.device).manual_seed(123)
        out = wl.refiner.refine(wl.view, num_samples=3, generator=gen, appearance=wl.features()).float()
        if eager_out is None:
            bench.notes.append(f"eager output finite: {bool(torch.isfinite(out).all())}, mean {out.mean():.4f}")
            return out
        diff = (out - eager_out).abs()
        bench.notes.append(f"{name}: max |refined - eager refined| = {diff.max():.3e} (mean {diff.mean():.2e})")
    except Exception as err:  # noqa: BLE001
        bench.notes.append(f"{name}: output check failed: {err!r}"[:200])
    return eager_out


def ok_ms(row: dict | None) -> float | None:
    return row["ms_median"] if row and row.get("status") == "ok" else None


@contextlib.contextmanager
def appearance_offloaded(refiner, enabled: bool):
    """Difix-mode peak VRAM without the (unused) appearance UNet resident."""
    if not enabled or refiner.appearance_unet is None:
        yield
        return
    device = refiner.device
    refiner.appearance_unet.to("cpu")
    torch.cuda.empty_cache()
    try:
        yield
    finally:
        refiner.appearance_unet.to(device)


def main_table(bench: Bench, wls: dict, section: str, variant: str, refiner) -> None:
    for size, wl in wls.items():
        with appearance_offloaded(refiner, bench.cuda):
            measure(bench, wl, section, variant, "difix", 1)
            measure(bench, wl, section, variant, "difix", 3)
        measure(bench, wl, section, variant, "dualdiff", 1)
        measure(bench, wl, section, variant, "dualdiff", 3)
        measure(bench, wl, section, variant, "dualdiff", 3, cached=False)
        if size == bench.args.sizes[0]:
            measure(bench, wl, section, variant, "dualdiff", 3, views=4)


# ------------------------------------------------------------------------------------------------ report
def markdown(bench: Bench) -> str:
    lines = [f"Refiner latency — {bench.meta['device']}, torch {bench.meta['torch']}, diffusers "
             f"{bench.meta.get('diffusers', '?')}, {bench.meta['size']} random weights, {bench.meta['date']}",
             "", "| section | variant | size (WxH) | workload | ms/call (median) | ms/view | peak GiB alloc / reserved "
             "| status |", "|---|---|---|---|---|---|---|---|"]
    for r in bench.rows:
        if r.get("label", "").startswith("stage"):
            continue
        ms = f"{r['ms_median']:.1f}" if r.get("status") == "ok" else ""
        pv = f"{r['ms_per_view']:.1f}" if r.get("ms_per_view") is not None else ""
        peak = (f"{r['peak_gib']:.2f} / {r['peak_reserved_gib']:.2f}" if r.get("peak_gib") is not None
                and r.get("peak_reserved_gib") is not None else "")
        lines.append(f"| {r['section']} | {r['variant']} | {r.get('size_wxh', '')} | {r.get('label', '')} | {ms} | "
                     f"{pv} | {peak} | {r.get('status', 'ok')} |")
    stages = [r for r in bench.rows if r.get("label", "").startswith("stage") and r.get("status") == "ok"]
    if stages:
        lines += ["", "| stage breakdown | variant | ms (median) |", "|---|---|---|"]
        lines += [f"| {r['label']} | {r['variant']} | {r['ms_median']:.1f} |" for r in stages]
    if bench.notes:
        lines += [""] + [f"- {n}" for n in bench.notes]
    return "\n".join(lines)


def summarize_targets(bench: Bench, variant: str) -> None:
    def find(mode, k, views=1, cached=True):
        for r in bench.rows:
            if (r.get("variant") == variant and r.get("mode") == mode and r.get("K") == k and r.get("views") == views
                    and r.get("size_wxh") == "x".join(map(str, bench.args.sizes[0][::-1]))
                    and (mode == "difix" or r.get("appearance_cached") == cached) and r.get("status") == "ok"):
                return r
        return None

    dual, difix = find("dualdiff", 3), find("difix", 3)
    if dual and difix:
        ratio = dual["ms_median"] / difix["ms_median"]
        bench.notes.append(
            f"targets ({variant}, {bench.meta['size']}): DualDiff K=3 {dual['ms_per_view']:.1f} ms/view (target "
            f"<= {TARGETS['dualdiff_k3_ms_per_view_512']:.0f}), DualDiff/Difix K=3 = {ratio:.2f} (target <= "
            f"{TARGETS['dualdiff_over_difix_k3']}), peak {dual['peak_gib'] or 0:.2f} GiB "
            f"(target <= {TARGETS['peak_gib']:.0f})")


# ------------------------------------------------------------------------------------------------ main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=None, help="JSON results (rewritten after each measurement)")
    p.add_argument("--md", default=None, help="also write the markdown table here")
    p.add_argument("--tiny", action="store_true", help="tiny layout (CPU dry run of the whole script)")
    p.add_argument("--cpu", action="store_true", help="run on the CPU even if CUDA is available")
    p.add_argument("--sizes", default=None, help="comma list of WxH (default 512x512,504x378; tiny: 64x64,63x47)")
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--iters", type=int, default=None)
    p.add_argument("--budget-s", type=float, default=340.0, help="skip what would not fit (compile needs ~150 s)")
    p.add_argument("--compile-s", type=float, default=150.0, help="time to reserve for one torch.compile round")
    p.add_argument("--skip-compile", action="store_true")
    p.add_argument("--sections", default="ABCED",
                   help="which sections to run, in the fixed order A B C E D (e.g. 'E' for the main eager table only; "
                        "'SE' adds the eager stage breakdown): a short GPU window measures what matters first")
    args = p.parse_args(argv)
    args.sizes = [parse_size(s) for s in (args.sizes or ("64x64,63x47" if args.tiny else "512x512,504x378")).split(",")]
    args.warmup = args.warmup if args.warmup is not None else (1 if args.tiny else 3)
    args.iters = args.iters if args.iters is not None else (2 if args.tiny else 15)

    if args.tiny:
        torch.set_num_threads(1)  # tiny model on a shared CPU: extra intra-op threads only spin
    bench = Bench(args)
    print(json.dumps(bench.meta), flush=True)
    config = DualDiffConfig(size="tiny" if args.tiny else "sd-turbo", merge_lora=False, noise_strength=0.1)
    t = time.perf_counter()
    refiner = build_refiner(config, device=bench.device, seed=0)
    bench.notes.append(f"random {config.size} refiner built on {bench.device} in {time.perf_counter() - t:.1f} s; "
                       f"weights {refiner.dtype}; params {sum(p.numel() for p in refiner.parameters()) / 1e6:.1f} M "
                       f"(two UNets + VAE)")
    if bench.cuda:
        bench.notes.append(f"resident after build: {torch.cuda.memory_allocated() / 2**30:.2f} GiB")
    wls = {size: Workload(bench, refiner, size) for size in args.sizes}
    first = wls[args.sizes[0]]

    sections = set(args.sections.upper())
    # A: LoRA unmerged (peft layers in the decoder) vs merged.
    if "A" in sections:
        measure(bench, first, "A", "eager, LoRA unmerged", "dualdiff", 3)
        measure(bench, first, "A", "eager, LoRA unmerged", "difix", 3)
    refiner.merge_lora()  # the refiner's default (DualDiffConfig.merge_lora) for everything below
    refiner.reset_cuda_graphs()

    # B: single variants (S alone: only the eager stage breakdown).
    results: dict[str, float | None] = {}
    eager_out = None
    if "S" in sections and "B" not in sections:
        stage_breakdown(bench, first, "eager")
    for name, variant in (SINGLE_VARIANTS.items() if "B" in sections else ()):
        if not bench.cuda and NEEDS_CUDA & set(variant):
            bench.record({"section": "B", "variant": name, "label": "", "status": "skipped (needs CUDA)"})
            continue
        try:
            with applied(refiner, variant):
                results[name] = ok_ms(measure(bench, first, "B", name, "dualdiff", 3))
                eager_out = check_against_eager(bench, first, name, eager_out)
                measure(bench, first, "B", name, "difix", 3)
                if name == "eager":
                    stage_breakdown(bench, first, name)
        except Exception as err:  # noqa: BLE001 - applying the variant itself failed
            bench.record({"section": "B", "variant": name, "label": "", "status": f"failed to apply: {err!r}"[:200]})
    eager = results.get("eager")

    # C: combine what helped.
    combined: dict = {}
    if eager and "C" in sections:
        helped = {n: ms for n, ms in results.items() if ms is not None and n != "eager" and ms < 0.97 * eager}
        sdpa = [n for n in helped if "sdpa" in SINGLE_VARIANTS[n]]
        for n in helped:
            if n in sdpa and n != min(sdpa, key=helped.get):
                continue
            combined.update(SINGLE_VARIANTS[n])
        bench.notes.append(f"combined = {[n for n in helped if not (n in sdpa and n != min(sdpa, key=helped.get))]}"
                           f" (each > 3 % faster than eager alone)")
    bench.meta["combined"] = combined
    if combined:
        with applied(refiner, combined):
            measure(bench, first, "C", "combined", "dualdiff", 3)
            measure(bench, first, "C", "combined", "difix", 3)
            stage_breakdown(bench, first, "combined")

    # E: main table for eager and combined.
    if "E" in sections:
        main_table(bench, wls, "E", "eager", refiner)
        summarize_targets(bench, "eager")
    if combined and "E" in sections:
        with applied(refiner, combined):
            main_table(bench, wls, "E", "combined", refiner)
        summarize_targets(bench, "combined")

    # D: torch.compile on top of combined (irreversible, so last).
    # On the CPU dry run dynamo still traces everything (backend "eager"), which checks for graph breaks.
    compile_kwargs = {} if bench.cuda else {"backend": "eager"}
    if "D" not in sections:
        pass
    elif args.skip_compile or not (bench.cuda or args.tiny):
        bench.record({"section": "D", "variant": "torch.compile", "label": "",
                      "status": "skipped (--skip-compile)" if args.skip_compile else "skipped (needs CUDA)"})
    elif not bench.fits(args.compile_s):
        bench.record({"section": "D", "variant": "torch.compile", "label": "", "status": "skipped (time budget)"})
    else:
        name = "combined + compile(UNet, decoder)"
        try:
            with applied(refiner, combined):
                refiner.structure_unet.compile(**compile_kwargs)
                refiner.vae.decoder.compile(**compile_kwargs)
                t = time.perf_counter()
                first.call("dualdiff", 3)()
                bench.sync()
                bench.notes.append(f"{name}: first call (compilation) {time.perf_counter() - t:.1f} s")
                measure(bench, first, "D", name, "dualdiff", 3, est_s=10)
                if bench.fits(args.compile_s * 0.7):
                    t = time.perf_counter()
                    first.call("difix", 3)()  # other attention mode -> dynamo recompiles the UNet
                    bench.sync()
                    bench.notes.append(f"{name}: difix-mode recompilation {time.perf_counter() - t:.1f} s")
                    measure(bench, first, "D", name, "difix", 3, est_s=10)
                    summarize_targets(bench, name)
                for size in args.sizes[1:]:
                    if bench.fits(args.compile_s * 0.7):
                        measure(bench, wls[size], "D", name, "dualdiff", 3, est_s=args.compile_s * 0.6)
        except Exception as err:  # noqa: BLE001
            traceback.print_exc(limit=3)
            bench.record({"section": "D", "variant": name, "label": "", "status": f"failed: {err!r}"[:200]})

    bench.meta["total_s"] = round(bench.elapsed(), 1)
    bench.dump()
    table = markdown(bench)
    print("\n" + table)
    if args.md:
        Path(args.md).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
