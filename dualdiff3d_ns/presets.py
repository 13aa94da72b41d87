"""Where presets are found and what they hold: the shipped ``dualdiff3d_ns/configs/*.yaml`` by name, any other preset
file by path.

A preset is a base method plus dotted overrides of its TrainerConfig (``dualdiff3d_ns/configs/README.md``); its base may
itself be a preset, whose overrides come first. A job preset (``job:`` instead of ``method:``) is the recipe of a job
(dualdiff3d-adapt-refiner), dotted overrides of that job's config. Building a training preset is
:func:`dualdiff3d_ns.method_configs.load_preset`; the harness, the jobs and the tests read the overrides themselves
(:func:`preset_overrides`, as ns-train flags :func:`cli_flags`). Kept apart from nerfstudio's import, so the benchmark
harness can resolve method names cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Literal, Mapping, Optional, Tuple, Union

import yaml

from dualdiff3d_ns.errors import DualDiff3DError

PRESET_DIR = Path(__file__).resolve().parent / "configs"
"""The shipped presets: package data of ``dualdiff3d_ns`` (pyproject.toml), so a plain ``pip install`` has them, no
checkout needed."""


class PresetError(DualDiff3DError, ValueError):
    """A preset file is missing or names a field the config does not have."""


@dataclass(frozen=True)
class Preset:
    """One preset file as read: a training preset (``method``) or a job's recipe (``job``), and its overrides."""

    path: Path
    method: Optional[str]
    """The nerfstudio method it trains (dualdiff3d, dualdiff3d-plain; a base preset's, resolved); None for a job."""
    job: Optional[str]
    """The console script whose config the overrides set (dualdiff3d-adapt-refiner); None for a training preset."""
    overrides: Dict[str, Any]
    """Dotted fields and their values in file order, a base preset's first (a field set again keeps its place)."""


def read_preset(name_or_path: Union[str, Path], _seen: Tuple[Path, ...] = ()) -> Preset:
    """The preset :func:`preset_path` finds, with its base preset (a ``method`` naming a preset) folded in."""
    path = preset_path(name_or_path)
    if path in _seen:
        raise PresetError(f"{path}: its base presets name it again ({' -> '.join(p.stem for p in (*_seen, path))})")
    try:
        spec = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as err:
        raise PresetError(f"{path}: not a YAML preset ({str(err).splitlines()[0]})") from None
    overrides = (spec.get("overrides") or {}) if isinstance(spec, dict) else None
    if not isinstance(overrides, dict):
        raise PresetError(f"{path}: a preset maps 'method' (or 'job') and 'overrides' (dotted field: value)")
    if "job" in spec:
        return Preset(path, None, str(spec["job"]), dict(overrides))
    if "method" not in spec:
        raise PresetError(f"{path}: missing 'method' (dualdiff3d or dualdiff3d-plain)")
    method = str(spec["method"])
    if method.endswith((".yaml", ".yml")) and not Path(method).is_absolute():
        method = str(path.parent / method)  # a base preset's path is relative to the preset's folder
    if find_preset(method) is None:
        return Preset(path, method, None, dict(overrides))
    base = read_preset(method, (*_seen, path))
    if base.method is None:
        raise PresetError(f"{path}: its base {method!r} is a job preset (of {base.job}), not a training preset")
    return Preset(path, base.method, None, {**base.overrides, **overrides})


def preset_overrides(name_or_path: Union[str, Path], under: str = "") -> Dict[str, Any]:
    """The preset's dotted overrides (:attr:`Preset.overrides`); with `under` (a dotted prefix such as
    ``pipeline.model``) only the fields below it, still named in full."""
    overrides = read_preset(name_or_path).overrides
    if not under:
        return dict(overrides)
    return {k: v for k, v in overrides.items() if k.startswith(under.rstrip(".") + ".")}


def cli_flags(overrides: Mapping[str, Any], under: str = "") -> List[str]:
    """tyro / ns-train flags that set these dotted fields: ``{"pipeline.model.num_random": 4000}`` gives
    ``["--pipeline.model.num-random", "4000"]``. With `under`, only the fields below that prefix, named relative to it:
    ns-train reads a dataparser's fields after its subcommand (``llff-data --split.num-train-views 6``), so
    ``under="pipeline.datamanager.dataparser"`` gives those. Lists become one argument per item."""
    prefix = under.rstrip(".") + "." if under else ""
    flags: List[str] = []
    for dotted, value in overrides.items():
        if not dotted.startswith(prefix):
            continue
        flags.append("--" + ".".join(part.replace("_", "-") for part in dotted[len(prefix):].split(".")))
        flags += [str(v) for v in value] if isinstance(value, (list, tuple)) else [str(value)]
    return flags


def list_presets(kind: Literal["train", "job", "all"] = "train") -> List[str]:
    """Names of the shipped presets: the training presets (dualdiff3d-train's), the jobs' recipes, or all."""
    names = sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))
    if kind == "all":
        return names
    return [n for n in names if (read_preset(n).job is None) == (kind == "train")]


def find_preset(name_or_path: Union[str, Path]) -> Optional[Path]:
    """The preset file: an existing ``.yaml``/``.yml`` path, else a shipped preset of that name; None if neither."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        return path if path.is_file() else None
    candidate = PRESET_DIR / f"{name_or_path}.yaml"
    return candidate if candidate.is_file() else None


def preset_path(name_or_path: Union[str, Path]) -> Path:
    """:func:`find_preset`, raising PresetError (naming the shipped presets) when there is none."""
    path = find_preset(name_or_path)
    if path is None:
        raise PresetError(f"preset {str(name_or_path)!r} not found: give a .yaml path or one of {list_presets()}")
    return path
