"""Where presets are found: the shipped ``dualdiff3d_ns/configs/*.yaml`` by name, any other preset file by path.

A preset is a base method plus dotted overrides of its TrainerConfig (``dualdiff3d_ns/configs/README.md``); building it is
:func:`dualdiff3d_ns.method_configs.load_preset`. The lookup is kept apart from nerfstudio's import, so the benchmark
harness can resolve method names cheaply.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Union

from dualdiff3d_ns.errors import DualDiff3DError

PRESET_DIR = Path(__file__).resolve().parent / "configs"
"""The shipped presets: package data of ``dualdiff3d_ns`` (pyproject.toml), so a plain ``pip install`` has them, no
checkout needed."""


class PresetError(DualDiff3DError, ValueError):
    """A preset file is missing or names a field the config does not have."""


def list_presets() -> List[str]:
    """Names of the shipped presets."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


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
