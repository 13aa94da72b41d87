"""Whether a file or folder can be written where a run or a script will write it, asked before any work."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional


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
    parent = target.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"no permission to write in {parent}"
    return None
