"""Data-parallel refiner training (paper §Implementation Details, batch 8 over GPUs): 2 gloo ranks on the CPU, each
on half of every global batch, average their gradients and end at the weights one process reaches on the whole batch.

The ranks are real `RefinerTrainer`s started the way torchrun starts them (RANK / WORLD_SIZE / MASTER_* in the
environment, so `init_distributed` opens the gloo group and DDP wraps the refiner). Only L2 is used: LPIPS and Gram
need ../shared's VGG weights and add nothing here (every loss term is a mean over the batch, like L2).

Why weights are compared in float64: the all-reduce sums the two half-batch gradients in another order than one
backward does, a rounding difference of ~1e-9 on float32 gradients. Adam's first steps move a weight by about
lr · g / (|g| + eps), which for the many entries with |g| near eps = 1e-8 turns that rounding into weight differences
up to half a step (measured: 5.6e-4 at lr 1e-3, ~0.5 % of the weights off 1e-5/1e-6 after 3 steps) although the
gradients agree to 1e-6. In float64 the same rounding is ~1e-9 times smaller, so there the checkpoint must match the
single-process one tightly; float32 is checked for what holds in it: the same averaged gradient on both ranks,
equal to the whole-batch one, and bit-identical weights on both ranks.
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file

from dualdiff3d_ns.refiner.train import RefinerLossConfig, RefinerTrainConfig, RefinerTrainer
from dualdiff3d_ns.refiner.train.trainer import DistInfo, checkpoint_folder
from dualdiff3d_ns.refiner.train.triplets import write_manifest, write_triplets_file
from tests.conftest import HANG_S

pytestmark = pytest.mark.timeout(HANG_S)

WORLD = 2
STEPS = 3
NUM_TRIPLETS = 7  # not a multiple of the batch: step 1's batch runs over into the second epoch
TOLERANCE = dict(rtol=1e-5, atol=1e-6)


def _write_triplets(root: Path) -> Path:
    """Random uint8 triplets, 20x24 px: larger than the 16 px crop, so where each sample is cropped matters."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    m, h, w = NUM_TRIPLETS, 20, 24
    images = {k: rng.integers(0, 256, (m, h, w, 3), dtype=np.uint8) for k in ("rendered", "target", "reference")}
    arrays = {
        **images,
        "camera_to_worlds": np.tile(np.eye(4)[:3], (m, 1, 1)).astype(np.float32),
        "intrinsics": np.tile([30.0, 30.0, w / 2, h / 2], (m, 1)).astype(np.float32),
        "reference_camera_to_worlds": np.tile(np.eye(4)[:3], (m, 1, 1)).astype(np.float32),
        "view_indices": np.arange(m), "reference_indices": np.zeros(m, dtype=np.int64),
    }
    entry = write_triplets_file(root, "scene", 3, arrays, ["train"] * m, [0])
    write_manifest(root, [entry], [], iterations=0)
    return root


class Float64Trainer(RefinerTrainer):
    """The trainer with float64 weights (the refiner's own float32 casts stay: they are per-sample, not reductions)."""

    def _load_refiner(self, resume):
        return super()._load_refiner(resume).to(torch.float64)


def _config(triplets: Path, out: Path, steps: int) -> RefinerTrainConfig:
    """Global batch 4, no gradient clipping (which would hide a sum-instead-of-mean), 16 px crops."""
    return RefinerTrainConfig(triplets=triplets, output_dir=out, size="tiny", lr=1e-3, batch_size=4, crop_size=16,
                              max_steps=steps, grad_clip=0.0, train_vae_base=True, steps_per_image=0,
                              steps_per_log=1000, steps_per_save=1000, seed=3,
                              loss=RefinerLossConfig(lambda_lpips=0.0, lambda_gram=0.0))


def _run(trainer: RefinerTrainer, dump: Path) -> None:
    """One step, then save this rank's gradients and weights; then train on to max_steps (rank 0 checkpoints)."""
    trainer.train_step()
    torch.save({"grads": {n: p.grad.detach().clone() for n, p in trainer.params.items() if p.grad is not None},
                "params": {n: p.detach().clone() for n, p in trainer.params.items()}}, dump)
    trainer.train()


def _train_both(triplets: Path, root: Path, dist_info=None, dump: str = "rank0.pt"):
    """A float32 run of one step (root/fp32) and a float64 run of STEPS steps (root/fp64); returns the trainers."""
    runs = []
    for cls, name, steps in ((RefinerTrainer, "fp32", 1), (Float64Trainer, "fp64", STEPS)):
        trainer = cls(_config(triplets, root / name, steps), dist_info)
        _run(trainer, root / name / dump)
        runs.append(trainer)
    return runs


def _rank(rank: int, port: int, triplets: str, root: str) -> None:
    """One torchrun-like rank (the entry point of torch.multiprocessing)."""
    torch.set_num_threads(1)
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    try:
        for trainer in _train_both(Path(triplets), Path(root), dump=f"rank{rank}.pt"):
            assert trainer.dist.world_size == WORLD and trainer.model is not trainer.module  # DDP wraps the refiner
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(triplets: Path, root: Path, timeout: float = HANG_S) -> None:
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the spawned ranks before torch starts its thread pool
    ctx = mp.start_processes(_rank, args=(_free_port(), str(triplets), str(root)), nprocs=WORLD,
                             join=False, daemon=True, start_method="spawn")
    deadline = time.monotonic() + timeout
    while not ctx.join(timeout=1):  # a failing rank raises here (with its traceback) and the other is stopped
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.terminate()
            pytest.fail(f"the {WORLD} DDP ranks did not finish within {timeout:.0f} s")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same trainings (seed, global batch 4) on 2 gloo ranks (root/ddp) and in one process (root/single)."""
    root = tmp_path_factory.mktemp("ddp")
    triplets = _write_triplets(root / "triplets")
    _launch(triplets, root / "ddp")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single32, single64 = _train_both(triplets, root / "single", DistInfo())
    finally:
        torch.set_num_threads(threads)
    return root, single32, single64


def _as_rank(trainer: RefinerTrainer, rank: int) -> RefinerTrainer:
    """A shallow copy of a single-process trainer that believes it is `rank` of WORLD (for its `batch` alone)."""
    clone = object.__new__(RefinerTrainer)
    clone.__dict__.update(trainer.__dict__, dist=DistInfo(rank, WORLD, rank))
    return clone


def _dumps(root: Path, dtype: str):
    load = lambda path: torch.load(path, weights_only=False)  # noqa: E731
    ranks = [load(root / "ddp" / dtype / f"rank{r}.pt") for r in range(WORLD)]
    return ranks, load(root / "single" / dtype / "rank0.pt")


def _assert_all_close(actual: dict, expected: dict, what: str) -> None:
    """Every tensor of `actual` close to `expected`'s (one flat comparison; per tensor only to name a mismatch)."""
    assert actual.keys() == expected.keys() and expected, what
    flat = lambda d: torch.cat([d[k].detach().flatten().double() for k in expected])  # noqa: E731
    if not torch.allclose(flat(actual), flat(expected), **TOLERANCE):
        for key in expected:
            torch.testing.assert_close(actual[key], expected[key], **TOLERANCE, msg=lambda m: f"{what} {key}: {m}")


def _assert_all_equal(actual: dict, expected: dict, what: str) -> None:
    assert actual.keys() == expected.keys() and expected, what
    for key in expected:
        assert torch.equal(actual[key], expected[key]), f"{what} {key}"


def test_ranks_draw_disjoint_halves_of_the_global_batch_with_the_single_process_crops(runs):
    _, single, _ = runs
    for step in range(STEPS):  # step 1 runs over the end of the first epoch (7 triplets)
        whole = single.batch(step)
        halves = [_as_rank(single, r).batch(step) for r in range(WORLD)]
        for key in ("rendered", "target", "reference"):
            assert whole[key].shape == (4, 3, 16, 16)
            assert torch.equal(torch.cat([h[key] for h in halves]), whole[key]), (step, key)
    assert sorted(single.global_indices(0) + single.global_indices(1)[:3]) == list(range(NUM_TRIPLETS))


@pytest.mark.parametrize("dtype", ["fp32", "fp64"])
def test_one_ddp_step_averages_the_ranks_gradients(runs, dtype):
    root = runs[0]
    ranks, single = _dumps(root, dtype)
    # Both ranks hold the same all-reduced gradient: the mean (not the sum) of their half-batch gradients, i.e. the
    # gradient of the whole-batch loss (no clipping here, so a sum would show as a factor 2).
    _assert_all_equal(ranks[0]["grads"], ranks[1]["grads"], "gradient of rank 0 vs rank 1")
    _assert_all_close(ranks[0]["grads"], single["grads"], "gradient of the ranks vs one process")
    # ... so after the step both ranks hold the same weights; in float64, those of the whole-batch step.
    _assert_all_equal(ranks[0]["params"], ranks[1]["params"], "weights of rank 0 vs rank 1")
    if dtype == "fp64":
        _assert_all_close(ranks[0]["params"], single["params"], "weights of the ranks vs one process")


def test_rank0_checkpoint_after_n_steps_equals_the_single_process_one(runs):
    root, _, single = runs
    ckpt = checkpoint_folder(root / "ddp" / "fp64", STEPS)
    state = torch.load(ckpt / "trainer_state.pt", weights_only=False)
    assert state["step"] == single.step == STEPS and state["param_names"] == list(single.params)
    saved = load_file(ckpt / "refiner" / "model.safetensors")
    ours = {k: v for k, v in single.refiner.state_dict().items() if k in saved}
    assert any(k.startswith("appearance_unet.") for k in saved)
    assert all(v.dtype == torch.float64 for v in saved.values())
    _assert_all_close(saved, ours, "checkpoint weights")
    # The Adam moments agree too, so a resumed run continues the same way.
    moments = single.optimizer.state_dict()["state"]
    for k in ("exp_avg", "exp_avg_sq"):
        _assert_all_close({i: m[k] for i, m in state["optimizer"]["state"].items()},
                          {i: m[k] for i, m in moments.items()}, f"Adam {k} of parameter")
    # Steps 2 and 3 moved the weights: the comparison is not between two copies of the first step.
    first = torch.load(root / "single" / "fp64" / "rank0.pt", weights_only=False)["params"]
    assert any(not torch.allclose(first[n], p.detach()) for n, p in single.params.items())
