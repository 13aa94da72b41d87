"""Checkpoints of any nerfstudio run hold numpy float64 learning rates (nerfstudio 1.1.5's schedulers); with this
package imported, torch's default weights-only loader reads them, as ns-eval / ns-viewer / --load-dir need."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import torch

from tests.conftest import HANG_S

LOAD = "import torch, sys; {imp}d = torch.load(sys.argv[1], map_location='cpu'); print(type(d['lr']).__name__)"


def _load_in_fresh_process(path, imp: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"}
    return subprocess.run([sys.executable, "-c", LOAD.format(imp=imp), str(path)], capture_output=True, text=True,
                          env=env, timeout=HANG_S)


def test_numpy_learning_rates_load_weights_only_once_the_package_is_imported(tmp_path):
    path = tmp_path / "step.ckpt"
    torch.save({"lr": np.float64(1.6e-4), "means": torch.zeros(3)}, path)
    plain = _load_in_fresh_process(path, "")
    assert plain.returncode != 0 and "Weights only load failed" in plain.stderr  # torch's default refuses them
    ours = _load_in_fresh_process(path, "import dualdiff3d_ns; ")
    assert ours.returncode == 0, ours.stderr[-2000:]
    assert ours.stdout.strip() == "float64"
