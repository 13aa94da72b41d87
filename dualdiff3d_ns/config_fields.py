"""Dotted fields of nested config dataclasses (``pipeline.model.num_random``), walked in one place: presets,
`--model-overrides` of make-triplets and the benchmark harness all read and set fields through these."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
from pathlib import Path
from typing import Any, Dict

from dualdiff3d_ns.errors import DualDiff3DError


RRO = "pipeline.datamanager.rro"
"""Where the RRO loop's config (dualdiff3d_ns.rro.config.RROConfig) sits in a method's TrainerConfig."""


class ConfigFieldError(DualDiff3DError, ValueError):
    """A dotted field does not exist on the config, or the value given for it has the wrong type."""


_MISSING = object()


def _child(node: Any, part: str, dotted: str) -> Any:
    if isinstance(node, dict) and part in node:  # e.g. optimizers.means.scheduler
        return node[part]
    if dataclasses.is_dataclass(node) and part in {f.name for f in dataclasses.fields(node)}:
        return getattr(node, part)
    raise ConfigFieldError(f"{dotted!r}: {type(node).__name__} has no field {part!r}")


def get_field(config: Any, dotted: str, default: Any = _MISSING) -> Any:
    """The value of a dotted field (dataclass attributes and dict keys); `default` instead of an error if absent."""
    node = config
    try:
        for part in dotted.split("."):
            node = _child(node, part, dotted)
    except ConfigFieldError:
        if default is _MISSING:
            raise
        return default
    return node


def has_field(config: Any, dotted: str) -> bool:
    absent = object()
    return get_field(config, dotted, default=absent) is not absent


def _coerce(current: Any, value: Any, dotted: str) -> Any:
    """`value` in the type of the field's current value (Path from str, tuple from list); a clear error when a
    number, flag or text is given where another kind is expected (e.g. max_num_iterations: "20x")."""
    if current is None or value is None:
        return value
    if isinstance(current, Path) and isinstance(value, str):
        return Path(value)
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(current, bool) or isinstance(value, bool):
        if isinstance(current, bool) != isinstance(value, bool):
            raise ConfigFieldError(f"{dotted!r}: expected {type(current).__name__}, got {value!r}")
        return value
    if isinstance(current, (int, float)):
        if not isinstance(value, (int, float)):
            raise ConfigFieldError(f"{dotted!r}: expected a number ({type(current).__name__}), got {value!r}")
        return float(value) if isinstance(current, float) else value
    if isinstance(current, str) and not isinstance(value, str):
        raise ConfigFieldError(f"{dotted!r}: expected text, got {value!r}")
    return value


def set_field(config: Any, dotted: str, value: Any) -> None:
    """Set a dotted field in place (dict keys are set as given; dataclass fields type-checked, see `_coerce`)."""
    *parents, leaf = dotted.split(".")
    node = config
    for part in parents:
        node = _child(node, part, dotted)
    if isinstance(node, dict):
        node[leaf] = value
        return
    current = _child(node, leaf, dotted)
    setattr(node, leaf, _coerce(current, value, dotted))


def field_docstrings(cls: type) -> Dict[str, str]:
    """The docstring written under each field of a dataclass (``name: T = default`` followed by a string literal), read
    from the source of the class and its bases, a subclass's winning: the help text tyro shows for the field."""
    docs: Dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        except (OSError, TypeError):  # a class made at run time has no source
            continue
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
                docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs
