"""The GPU campaign (issue 15): every GPU figure of the project from whatever device calls can be had, resumable.

One device call runs `python3 benchmarks/gpu_campaign.py --out $OUT --deadline-minutes 8.5`; the steps run in a fixed
order, most valuable first, each skipped when its result is already committed under --state-dir (default
benchmarks/gpu_results/, which travels with the working tree). After every step the step's folder is packed into
$OUT/<step>.tar (plus $OUT/campaign.json, the status of all steps), so a call cut short still brings back what it
finished. Back on the dev machine `--unpack DIR` extracts the tars into the state dir; commit it at once.

    a  refiner latency: SD-Turbo size, random weights, bf16; DualDiff vs Difix-mode, K = 1 / 3, 512² and 504x378,
       peak VRAM, eager / CUDA graph / torch.compile (benchmarks/refiner_latency.py)
    s  3DGS step time, each run alone on the GPU: dualdiff3d-plain vs splatfacto (benchmarks/train_compare.py)
    b  fern, 3 views: dualdiff3d-plain (triangulated init) / the same from random points / Difix-mode / DualDiff3D /
       splatfacto at a 10k-iteration schedule, the runs sharing the GPU at once (their step times are marked shared)
    c  the same on flower
    d  DropGaussian and DualDiff3D + DropGaussian on fern and flower
    e  fern at the paper's 60k schedule (resumes from the checkpoint the harness keeps, when one comes back)

Harness steps (b-e) are resumable within a call through the harness's own results file and deadline; a run not
finished when the call ends starts again in the next call (the machine starts bare). `--tiny` is the CPU dry run of
the whole script (tests/test_gpu_campaign.py): the sample scene, tiny refiner, a few iterations.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

REPO = Path(__file__).resolve().parents[1]
DEFAULT_STATE_DIR = REPO / "benchmarks" / "gpu_results"
HARNESS = "dualdiff3d_ns.jobs.benchmarks.sparse_view"
"""The harness (dualdiff3d-sparse-view), run as ``python -m`` from the checkout: the package's code, found without
PATH (the GPU machine's --target install has no console scripts on it)."""
TINY_HARNESS = ["--downscale-factor", "1", "--refine-every", "20", "--validate-every", "10",
                "--set", "pipeline.model.rasterizer_backend=torch", "--set", "pipeline.model.num_downscales=0",
                "--set", "pipeline.model.num_random=500", "--set", "pipeline.model.warmup_length=5",
                "--set", "pipeline.model.refine_every=5"]
"""--tiny: the harness on the 80x60 sample scene with one refinement round (as tests/test_benchmarks_e2e)."""
DONE = "DONE"
"""Marker file of a finished step (written only when every command of the step exited 0 within the deadline)."""


@dataclass
class Step:
    """One campaign step: commands run side by side (each a list of argv), their results in the step folder."""

    name: str
    what: str
    commands: List[List[str]] = field(default_factory=list)
    est_s: float = 60.0
    """Rough wall time on an H100 (a step is started only when this fits the time left)."""
    shared_gpu: bool = False
    """The commands share the GPU: their step times are not those of a run alone."""


def _py() -> str:
    return sys.executable


def _harness(out: Path, scene: str, methods: List[str], iters: int, args: argparse.Namespace) -> List[str]:
    cmd = [_py(), "-m", HARNESS, "--out", str(out), "--data-root", str(args.data_root),
           "--scene-names", scene, "--views", "3", "--methods", *methods, "--iters", str(iters),
           "--runs-dir", str(args.runs_dir / out.stem), "--deadline-minutes", "0"]  # set when the step starts
    if args.tiny:
        cmd += TINY_HARNESS
    return cmd


def plan(args: argparse.Namespace, work: Path) -> List[Step]:
    """The campaign's steps; commands write into work/<step>/."""
    tiny = args.tiny
    iters = 40 if tiny else 10_000
    latency = [_py(), str(REPO / "benchmarks" / "refiner_latency.py"), "--out", str(work / "a" / "refiner_latency.json"),
               "--md", str(work / "a" / "refiner_latency.md"), "--budget-s", "60" if tiny else str(args.latency_budget_s)]
    if tiny:
        latency += ["--tiny", "--cpu", "--sections", "E"]
    # dualdiff3d-plain starts from triangulated points (the default init); -init-random is the paper's setting.
    main = ["dualdiff3d-plain", "dualdiff3d-plain-init-random", "dualdiff3d-difix", "dualdiff3d", "splatfacto"]
    drop = [(scene, m) for scene in ("fern", "flower") for m in ("dropgaussian", "dropgaussian-dualdiff3d")]
    scenes = {"b": "fern", "c": "flower"}
    if tiny:  # the CPU dry run: every step, one or two runs each (splatfacto calls .cuda(): GPU only)
        main, drop = ["dualdiff3d-plain", "dualdiff3d"], [("fern", "dropgaussian-dualdiff3d")]
    scene_of = (lambda s: args.tiny_scene) if tiny else (lambda s: s)  # noqa: E731
    compare = [_py(), str(REPO / "benchmarks" / "train_compare.py"), "--data", str(args.data_root / scene_of("fern")),
               "--views", "3", "--iters", "20" if tiny else "3000", "--output-dir", str(args.runs_dir / "s"),
               "--out", str(work / "s" / "train_compare.json"),
               "--methods", *(["dualdiff3d-plain"] if tiny else ["dualdiff3d-plain", "splatfacto"])]
    steps = [Step("a", "refiner latency table", [latency], est_s=30 if tiny else 360),
             Step("s", "3DGS step time alone on the GPU: dualdiff3d-plain vs splatfacto, fern 3 views, 3k iterations",
                  [compare], est_s=30 if tiny else 150)]
    for name, scene in scenes.items():
        methods = main if name == "b" or not tiny else main[:1]
        cmds = [_harness(work / name / f"{scene}-{m}.jsonl", scene_of(scene), [m], iters, args) for m in methods]
        steps.append(Step(name, f"{scene}: {', '.join(methods)} at {iters} iterations", cmds,
                          est_s=30 if tiny else 420, shared_gpu=True))
    cmds = [_harness(work / "d" / f"{scene}-{m}.jsonl", scene_of(scene), [m], iters, args) for scene, m in drop]
    steps.append(Step("d", "DropGaussian and DualDiff3D + DropGaussian, fern and flower", cmds,
                      est_s=30 if tiny else 450, shared_gpu=True))
    steps.append(Step("e", "fern at the paper's 60k schedule", [_harness(
        work / "e" / "fern-dualdiff3d-60k.jsonl", scene_of("fern"), ["dualdiff3d"], 80 if tiny else 60_000, args)],
        est_s=30 if tiny else 600))
    if args.methods:  # keep only the named methods' runs (harness steps); a step left with none is dropped
        for step in steps:
            step.commands = [c for c in step.commands if HARNESS not in c or c[c.index("--methods") + 1] in args.methods]
        steps = [s for s in steps if s.commands]
    if args.only:  # the named steps, in the order named (most valuable first for this call)
        return sorted((s for s in steps if s.name in args.only), key=lambda s: args.only.index(s.name))
    return steps


def _pack(step_dir: Path, out: Path) -> None:
    """<step>.tar of the step folder, written next to its final name and renamed (a cut call leaves no half tar)."""
    tmp = out / f".{step_dir.name}.tar.tmp"
    with tarfile.open(tmp, "w") as tar:
        tar.add(step_dir, arcname=step_dir.name)
    tmp.replace(out / f"{step_dir.name}.tar")


def run(args: argparse.Namespace) -> Dict[str, Dict]:
    start = time.time()
    deadline = start + 60 * args.deadline_minutes
    work = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    status: Dict[str, Dict] = {}
    steps = plan(args, work)
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "tiny": args.tiny,
            "card": _card(), "commit": _commit()}
    for step in steps:
        committed = args.state_dir / step.name
        step_dir = work / step.name
        if (committed / DONE).is_file():
            status[step.name] = {"what": step.what, "status": "done earlier (committed)"}
            print(f"[campaign] {step.name}: done earlier, skipped", flush=True)
            continue
        if committed.is_dir() and not step_dir.exists():  # a partial earlier result: the harness resumes from it
            shutil.copytree(committed, step_dir)
        step_dir.mkdir(parents=True, exist_ok=True)
        left = deadline - time.time()
        if left < min(step.est_s, 120.0):
            status[step.name] = {"what": step.what, "status": f"not started ({left:.0f} s left)"}
            print(f"[campaign] {step.name}: {left:.0f} s left, not started", flush=True)
            continue
        print(f"[campaign] {step.name}: {step.what} ({len(step.commands)} command(s), ~{step.est_s:.0f} s)", flush=True)
        t0 = time.time()
        procs = []
        for i, cmd in enumerate(step.commands):
            if "--deadline-minutes" in cmd:  # the harness stops cleanly before the call's end
                cmd[cmd.index("--deadline-minutes") + 1] = f"{max(left / 60 - 2.0, 0.5):.2f}"  # eval + pack after
            log = open(step_dir / f"cmd{i}.log", "w")
            env = _env()
            if "splatfacto" in cmd:  # its device-side assert (issue 26 item 5): synchronous launches name the kernel
                env.update(CUDA_LAUNCH_BLOCKING="1", TORCH_SHOW_CPP_STACKTRACES="1")
            procs.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=env), log))
        codes = []
        for proc, log in procs:
            try:
                codes.append(proc.wait(timeout=max(deadline - time.time(), 1)))
            except subprocess.TimeoutExpired:
                proc.kill()
                codes.append("killed at the deadline")
            log.close()
        finished = all(c == 0 for c in codes) and not any(_stopped_at_deadline(step_dir / f"cmd{i}.log")
                                                         for i in range(len(procs)))
        record = {"what": step.what, "seconds": round(time.time() - t0, 1), "exit_codes": codes,
                  "shared_gpu": step.shared_gpu, **meta}
        if finished and not args.methods:  # a filtered step is not the whole step: no DONE, the next call resumes it
            (step_dir / DONE).write_text(json.dumps(record, indent=1) + "\n")
        record["status"] = "done" if finished else "partial"
        (step_dir / "step.json").write_text(json.dumps(record, indent=1) + "\n")
        status[step.name] = record
        _pack(step_dir, args.out)
        (args.out / "campaign.json").write_text(json.dumps({"meta": meta, "steps": status}, indent=1) + "\n")
        print(f"[campaign] {step.name}: {record['status']} in {record['seconds']:.0f} s (exit {codes})", flush=True)
    (args.out / "campaign.json").write_text(json.dumps({"meta": meta, "steps": status}, indent=1) + "\n")
    return status


def _stopped_at_deadline(log: Path) -> bool:
    return log.is_file() and "stopped at the deadline" in log.read_text(errors="replace")


def _env() -> Dict[str, str]:
    env = os.environ.copy()
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    return env


def _card() -> str:
    try:
        import torch

        return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    except Exception:  # noqa: BLE001 - informative only
        return "unknown"


def _commit() -> str:
    proc = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    return proc.stdout.strip() or "unknown"


def unpack(tars: Path, state_dir: Path) -> List[str]:
    """Extract every <step>.tar of `tars` (what a device call brought back) into the state dir; returns the steps."""
    state_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for tar_path in sorted(Path(tars).glob("*.tar")):
        with tarfile.open(tar_path) as tar:
            members = [m for m in tar.getmembers() if m.isfile() or m.isdir()]
            if any(Path(m.name).is_absolute() or ".." in Path(m.name).parts for m in members):
                raise SystemExit(f"{tar_path}: unsafe member paths")
            target = state_dir / tar_path.stem
            if target.exists():
                shutil.rmtree(target)
            tar.extractall(state_dir, members=members)
        names.append(tar_path.stem)
    return names


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, help="where each step's tar and campaign.json go ($OUT on the device)")
    p.add_argument("--state-dir", type=Path, default=DEFAULT_STATE_DIR, help="committed results: finished steps skip")
    p.add_argument("--work-dir", type=Path, default=Path("/tmp/gpu_campaign"), help="scratch folder of the steps")
    p.add_argument("--runs-dir", type=Path, default=Path("/tmp/gpu_campaign_runs"), help="nerfstudio run folders")
    p.add_argument("--data-root", type=Path, default=REPO / ".whl" / "data" / "llff", help="LLFF scenes (fern, flower)")
    p.add_argument("--deadline-minutes", type=float, default=8.5, help="stop starting work after this long")
    p.add_argument("--latency-budget-s", type=int, default=330, help="time budget of step a (refiner_latency.py)")
    p.add_argument("--only", nargs="+", default=None, help="run only these steps (a s b c d e), in this order")
    p.add_argument("--methods", nargs="+", default=None, help="harness steps: run only these methods' rows")
    p.add_argument("--tiny", action="store_true", help="CPU dry run: tiny sizes, the sample scene")
    p.add_argument("--tiny-scene", default="sample", help="--tiny: scene folder name under --data-root")
    p.add_argument("--unpack", type=Path, default=None, help="extract the tars of this folder into --state-dir")
    args = p.parse_args(argv)
    if args.unpack is not None:
        print("unpacked:", ", ".join(unpack(args.unpack, args.state_dir)) or "nothing")
        return 0
    if args.out is None:
        p.error("--out is required")
    status = run(args)
    return 0 if all(s["status"] in ("done", "done earlier (committed)") or s["status"].startswith("not started")
                    for s in status.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
