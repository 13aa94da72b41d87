"""`dualdiff3d-refine`: refines a PNG with its reference from the shell; bad input gives one clear line."""

import numpy as np
import pytest
from PIL import Image

from dualdiff3d_ns.refiner import save_refiner
from dualdiff3d_ns.refiner.cli import main
from dualdiff3d_ns.refiner.testing import tiny_refiner


pytestmark = pytest.mark.usefixtures("one_cpu_thread")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(0)
    for name, size in (("render.png", (30, 21)), ("ref.png", (24, 24))):
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(root / name)
    save_refiner(tiny_refiner(seed=0), root / "weights")
    return root


def test_cli_writes_the_refined_view_at_the_input_size(files, capsys):
    out = files / "out" / "refined.png"
    args = ["--input", str(files / "render.png"), "--ref", str(files / "ref.png"), "--out", str(out),
            "--weights", str(files / "weights"), "--device", "cpu", "--seed", "1"]
    assert main(args) == 0
    assert Image.open(out).size == (30, 21)
    assert main(args + ["--num-samples", "2", "--mode", "difix"]) == 0
    samples = [np.asarray(Image.open(out.with_name(f"refined_k{k}.png"))) for k in range(2)]
    assert samples[0].shape == (21, 30, 3) and not np.array_equal(samples[0], samples[1])


def test_cli_missing_file_is_one_clear_error_line(files, capsys):
    code = main(["--input", str(files / "missing.png"), "--ref", str(files / "ref.png"),
                 "--out", str(files / "x.png"), "--weights", str(files / "weights"), "--device", "cpu"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0] == f"dualdiff3d-refine: error: --input file not found: {files / 'missing.png'}"
    code = main(["--input", str(files / "render.png"), "--out", str(files / "x.png"),
                 "--weights", str(files / "no_weights"), "--device", "cpu"])
    assert code == 2 and "refiner weights not found" in capsys.readouterr().err
