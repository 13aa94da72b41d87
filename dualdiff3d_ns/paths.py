"""Whether a file or folder can be written where a run or a script will write it, asked before any work."""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional


def absent_ancestors(target: Path) -> List[Path]:
    """The folders above `target` that do not exist, innermost first (what writing `target` would create)."""
    missing = []
    parent = Path(target).parent
    while not parent.exists() and parent != parent.parent:
        missing.append(parent)
        parent = parent.parent
    return missing


def cannot_write(target: Path, folder: bool = False) -> Optional[str]:
    """Why `target` (a file, or with `folder` a folder, that may not exist yet) cannot be written by this user, in a
    few words naming the path at fault; None when it can."""
    target = Path(target)
    if target.exists():
        if folder and not target.is_dir():
            return f"{target} is a file, not a folder"
        if not folder and target.is_dir():
            return f"{target} is a folder"
        if not os.access(target, os.W_OK | (os.X_OK if folder else 0)):
            return f"no permission to write {target}"
        return None
    missing = absent_ancestors(target)
    parent = missing[-1].parent if missing else target.parent  # the first folder above that exists
    if not parent.is_dir():
        return f"{parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"no permission to write in {parent}"
    return None
