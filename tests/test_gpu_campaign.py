"""CPU dry run of the GPU campaign (issue 15): every step runs at tiny sizes, packs its folder into <step>.tar with a
status file, the tars unpack into the state folder, and a second call skips every committed step."""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from benchmarks import gpu_campaign as gc
from tests.conftest import HANG_S, constant_image_psnr

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TRAINED_MARGIN_DB = 2.0
"""What step b's 40-iteration dualdiff3d run must gain over the training views' mean colour on the test views
(measured: 18.63 dB against 15.21 dB)."""


def campaign(root: Path, out: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "benchmarks/gpu_campaign.py", "--tiny", "--data-root", str(root / "scenes"),
           "--out", str(root / out), "--state-dir", str(root / "state"), "--work-dir", str(root / f"work-{out}"),
           "--runs-dir", str(root / "runs"), "--deadline-minutes", str(HANG_S / 60)]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=HANG_S + 600)


def test_tiny_campaign_runs_every_step_packs_it_and_skips_it_once_committed(tmp_path, lpips_weights_dir):
    subprocess.run([str(BIN / "dualdiff3d-sample"), str(tmp_path / "scenes" / "sample"), "--width", "80", "--height",
                    "60", "--num-views", "16"], check=True, capture_output=True, timeout=HANG_S)
    first = campaign(tmp_path, "out1")
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-3000:]
    status = json.loads((tmp_path / "out1" / "campaign.json").read_text())["steps"]
    assert {k: v["status"] for k, v in status.items()} == {s: "done" for s in "asbcde"}
    assert status["b"]["shared_gpu"] and not status["a"]["shared_gpu"]
    with tarfile.open(tmp_path / "out1" / "a.tar") as tar:
        names = set(tar.getnames())
    assert {"a/refiner_latency.json", "a/DONE", "a/step.json"} <= names
    with tarfile.open(tmp_path / "out1" / "b.tar") as tar:
        lines = tar.extractfile("b/fern-dualdiff3d.jsonl").read().decode().splitlines()
    record = json.loads(lines[-1])
    assert record["status"] == "ok" and record["method"] == "dualdiff3d"
    images = sorted((Path(record["data"]) / "images").iterdir())  # llff-data's views, in file order
    baseline = constant_image_psnr(*([images[i] for i in record["split"][part]] for part in ("train", "test")))
    print(f"tiny campaign, sample scene: the training views' mean colour {baseline:.2f} dB -> dualdiff3d "
          f"{record['metrics']['psnr']:.2f} dB")
    assert record["metrics"]["psnr"] >= baseline + TRAINED_MARGIN_DB

    assert gc.unpack(tmp_path / "out1", tmp_path / "state") == sorted("asbcde")
    assert (tmp_path / "state" / "d" / "DONE").is_file()
    second = campaign(tmp_path, "out2")
    assert second.returncode == 0, second.stdout[-3000:]
    status = json.loads((tmp_path / "out2" / "campaign.json").read_text())["steps"]
    assert all(v["status"] == "done earlier (committed)" for v in status.values())
    assert sorted(p.name for p in (tmp_path / "out2").iterdir()) == ["campaign.json"]
