"""The teacher refiner: pseudo-views of known quality for proving the RRO loop (a benchmark instrument, never a default).

No refiner we can train here beats its input on an unseen scene, and the paper's weights cannot be had, so the loop
is measured with pseudo-views whose quality we control. The *teacher* is a plain 3DGS trained on every image of the
scene that the student is neither tested nor validated on (fern: 15 of 20; never a test or validation image, whose
content would otherwise reach the student through the pseudo-views and bias its validation) in the student's world
frame (``split.world_views`` = the student's training views), so a pose of the student is a pose of the teacher. Its
"refinement" of a PSF camera's render is the teacher's render from that camera, optionally corrupted at a strength
s in [0, 1] (0 = the teacher itself):

    blend    (1 − s)·teacher + s·I_low                      a partial fix
    colour   per-channel gain 1 ± 0.5·s and offset ± 0.2·s   a colour cast (drawn per view)
    noise    teacher + 0.2·s·N(0, 1)                        noise (drawn per view)
    patches  a fraction s of the image's cells replaced by cells from other places of the closest training view
    refiner  the output of a real refiner (rro.refiner_weights of the spec; the teacher only scores it)

The K samples differ the way a real refiner's do where it is unsure: sample_k = D + jitter·|D − teacher|·N_k (per
pixel and channel, D the corrupted image), so their spread is proportional to s and sits where the corruption is,
and C_var sees it; at s = 0 the K samples are the teacher's render exactly. Every draw comes from the generator the
loop passes, so a round is reproducible.

The teacher also scores what it hands back: one JSON line per view in the spec's ``quality_log`` with the PSNR of
I_refine (the mean of the K samples) and of I_low against the teacher's render, and the camera's position (the
loop's decision records carry it too, so the harness joins them).

Built by the loop through ``rro.refiner_plugin = dualdiff3d_ns.jobs.benchmarks.teacher:make_teacher_refiner`` with
``rro.refiner_weights`` = the spec's JSON file (`TeacherSpec`), which the harness writes (``--methods teacher...``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import torch
from torch import Tensor

from dualdiff3d_ns import checkpoints
from dualdiff3d_ns.errors import DualDiff3DError
from dualdiff3d_ns.rro.config import RROConfig
from dualdiff3d_ns.rro.refiner_factory import make_refiner
from dualdiff3d_ns.rro.refiner_protocol import Refiner
from dualdiff3d_ns.torch_utils import psnr

CORRUPTIONS = ("none", "blend", "colour", "noise", "patches", "refiner")
"""Corruption kinds of the teacher's output (module docstring); "none" is the teacher itself."""
COLOUR_GAIN = 0.5
"""colour: per-channel gain drawn in 1 ± COLOUR_GAIN·s."""
COLOUR_OFFSET = 0.2
"""colour: per-channel offset drawn in ± COLOUR_OFFSET·s."""
NOISE_STD = 0.2
"""noise: standard deviation of the per-view noise at s = 1 (about 50/255)."""
PATCH_CELLS = 8
"""patches: the image is cut into about PATCH_CELLS cells along its shorter side."""


class TeacherError(DualDiff3DError, ValueError):
    """A teacher spec or teacher run is unusable; the message names it."""


@dataclass
class TeacherSpec:
    """What one teacher-fed run uses (the JSON file given as rro.refiner_weights)."""

    teacher_config: Path
    """config.yml of the teacher run (plain 3DGS on every view neither tested nor validated on, in the student's
    world frame)."""
    corruption: str = "none"
    """One of CORRUPTIONS."""
    strength: float = 0.0
    """s in [0, 1]: 0 = the teacher's render itself."""
    jitter: float = 1.0
    """Per-sample spread relative to the corruption's size |D − teacher| (0: K identical samples)."""
    refiner_weights: Optional[str] = None
    """corruption "refiner": the real refiner's rro.refiner_weights (None: the embedded refiner)."""
    quality_log: Optional[Path] = None
    """JSON lines, one per refined view: PSNR of I_refine and I_low against the teacher (None: not written)."""

    def __post_init__(self) -> None:
        self.teacher_config = Path(self.teacher_config)
        self.quality_log = Path(self.quality_log) if self.quality_log is not None else None
        if self.corruption not in CORRUPTIONS:
            raise TeacherError(f"teacher spec: corruption {self.corruption!r} is not one of {CORRUPTIONS}")
        if not 0.0 <= float(self.strength) <= 1.0:
            raise TeacherError(f"teacher spec: strength must be in [0, 1], got {self.strength}")
        if self.jitter < 0:
            raise TeacherError(f"teacher spec: jitter must be >= 0, got {self.jitter}")

    def save(self, path: Path) -> Path:
        data = {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(self).items()}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, path: Union[str, Path]) -> "TeacherSpec":
        try:
            data = json.loads(Path(path).read_text())
            return cls(**data)
        except (OSError, json.JSONDecodeError, TypeError) as err:
            raise TeacherError(f"{path}: not a teacher spec ({type(err).__name__}: {err})") from None


# ------------------------------------------------------------------------------------------------------ corruptions
def _uniform(shape, generator: Optional[torch.Generator], device) -> Tensor:
    return torch.rand(shape, generator=generator, device=device) * 2.0 - 1.0


def corrupted(teacher: Tensor, low: Tensor, refs: Tensor, kind: str, strength: float,
              generator: Optional[torch.Generator] = None) -> Tensor:
    """D: the teacher's renders [B, 3, H, W] corrupted by `kind` at `strength` (module docstring), in [0, 1]."""
    s = float(strength)
    if kind == "none" or s == 0.0:
        return teacher.clone()
    b, _, h, w = teacher.shape
    device = teacher.device
    if kind == "blend":
        out = (1.0 - s) * teacher + s * low
    elif kind == "colour":
        gain = 1.0 + COLOUR_GAIN * s * _uniform((b, 3, 1, 1), generator, device)
        offset = COLOUR_OFFSET * s * _uniform((b, 3, 1, 1), generator, device)
        out = teacher * gain + offset
    elif kind == "noise":
        out = teacher + NOISE_STD * s * torch.randn(teacher.shape, generator=generator, device=device)
    elif kind == "patches":
        out = teacher.clone()
        cell = max(2, min(h, w) // PATCH_CELLS)
        rows, cols = h // cell, w // cell
        n_cells = rows * cols
        n_bad = int(round(s * n_cells))
        for i in range(b):
            chosen = torch.randperm(n_cells, generator=generator, device=device)[:n_bad].tolist()
            sources = torch.randperm(n_cells, generator=generator, device=device)[:n_bad].tolist()
            for c, src in zip(chosen, sources):
                if src == c:  # another place, never the same cell
                    src = (src + 1 + n_cells // 2) % n_cells
                r, q = divmod(c, cols)
                sr, sq = divmod(src, cols)
                out[i, :, r * cell:(r + 1) * cell, q * cell:(q + 1) * cell] = \
                    refs[i, :, sr * cell:(sr + 1) * cell, sq * cell:(sq + 1) * cell]
    else:
        raise TeacherError(f"unknown corruption {kind!r} (one of {CORRUPTIONS})")
    return out.clamp(0.0, 1.0)


def samples_around(teacher: Tensor, damaged: Tensor, num_samples: int, jitter: float,
                   generator: Optional[torch.Generator] = None) -> Tensor:
    """K samples [B, K, 3, H, W] of a corrupted view D: D + jitter·|D − teacher|·N_k, clamped to [0, 1]."""
    size = (damaged - teacher).abs()
    noise = torch.randn((damaged.shape[0], num_samples, *damaged.shape[1:]), generator=generator,
                        device=damaged.device)
    return (damaged[:, None] + jitter * size[:, None] * noise).clamp(0.0, 1.0)


# ---------------------------------------------------------------------------------------------------------- teacher
def load_teacher_model(config_path: Path, device: Union[torch.device, str]):
    """The trained model of a nerfstudio run (its newest checkpoint), in eval mode on `device`."""
    config_path = Path(config_path)
    if not config_path.is_file():
        raise TeacherError(f"{config_path}: teacher run config not found (train the teacher run first)")
    config = checkpoints.read_run_config(config_path)
    models = config_path.parent / "nerfstudio_models"
    steps = checkpoints.checkpoint_steps(models)
    if not steps:
        raise TeacherError(f"{models}: the teacher run has no checkpoint")
    state = checkpoints.read_checkpoint(models / checkpoints.checkpoint_file_name(steps[-1]))
    pipeline = config.pipeline.setup(device=device, test_mode="inference")
    pipeline.load_pipeline(state["pipeline"], steps[-1])
    pipeline.eval()
    return pipeline.model


class TeacherRefiner:
    """The teacher's render of each novel view, corrupted as its spec says (module docstring)."""

    wants_cameras = True

    def __init__(self, model, spec: TeacherSpec, inner: Optional[Refiner] = None):
        self.model = model
        self.spec = spec
        self.inner = inner
        self.calls = 0

    def eval(self) -> "TeacherRefiner":
        return self

    @torch.no_grad()
    def teacher_views(self, cameras, like: Tensor) -> Tensor:
        """The teacher's renders [B, 3, H, W] of `cameras`, on `like`'s device."""
        device = self.model.device
        views = []
        for i in range(len(cameras)):
            out = self.model.get_outputs_for_camera(cameras[i : i + 1].to(device))
            views.append(out["rgb"].permute(2, 0, 1).clamp(0, 1))
        return torch.stack(views).to(like.device, like.dtype)

    @torch.no_grad()
    def refine(self, rendered: Tensor, refs: Tensor, num_samples: int, generator: Optional[torch.Generator] = None,
               cameras=None) -> Tensor:
        if cameras is None:
            raise TeacherError("the teacher refiner needs the novel views' cameras (the loop passes cameras=)")
        teacher = self.teacher_views(cameras, rendered)
        spec = self.spec
        if spec.corruption == "refiner":
            samples = self.inner.refine(rendered, refs, num_samples=num_samples, generator=generator)
        elif spec.corruption == "none" or spec.strength == 0.0:
            samples = teacher[:, None].expand(-1, num_samples, -1, -1, -1).clone()
        else:
            damaged = corrupted(teacher, rendered, refs, spec.corruption, spec.strength, generator)
            samples = samples_around(teacher, damaged, num_samples, spec.jitter, generator)
        self._log_quality(samples.mean(1), rendered, teacher, cameras)
        return samples

    def _log_quality(self, refined: Tensor, low: Tensor, teacher: Tensor, cameras) -> None:
        if self.spec.quality_log is None:
            return
        self.spec.quality_log.parent.mkdir(parents=True, exist_ok=True)
        lines = []
        for i in range(len(refined)):
            lines.append(json.dumps({
                "call": self.calls,
                "position": [round(float(v), 5) for v in cameras.camera_to_worlds[i, :3, 3]],
                "refined_psnr": float(psnr(refined[i], teacher[i])),
                "low_psnr": float(psnr(low[i], teacher[i])),
            }))
        self.calls += 1
        with open(self.spec.quality_log, "a", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")


def make_teacher_refiner(config: RROConfig, device: Union[torch.device, str]) -> TeacherRefiner:
    """rro.refiner_plugin factory: the teacher refiner of the spec file rro.refiner_weights."""
    if config.refiner_weights is None:
        raise TeacherError("rro.refiner_plugin=...teacher:make_teacher_refiner needs rro.refiner_weights = a teacher spec")
    spec = TeacherSpec.load(config.refiner_weights)
    inner = None
    if spec.corruption == "refiner":
        inner_config = dataclasses.replace(config, refiner_plugin=None, refiner_weights=spec.refiner_weights)
        inner = make_refiner(inner_config, device)
    return TeacherRefiner(load_teacher_model(spec.teacher_config, device), spec, inner)


def read_quality(path: Path) -> List[Dict[str, Any]]:
    """The quality log's lines (none if it does not exist)."""
    if not Path(path).is_file():
        return []
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
