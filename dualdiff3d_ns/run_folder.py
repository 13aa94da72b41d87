"""A start that fails leaves the run folder as it found it: byte for byte, new files and folders removed.

A *start* is everything up to the end of a run's first training iteration: nerfstudio's config print, the data read,
the model and refiner built, the first iteration (forward, backward, callbacks). nerfstudio writes into the run folder
during a start (config.yml, dataparser_transforms.json, sparse_split.json, the event files), so a start that fails
in an existing run folder (same experiment name, method and ``--timestamp``) would leave an earlier run's
checkpoints beside files that describe another run, and one in a new folder would leave a folder with no run in
it. `RunFolderGuard.take` records the folder before the start writes anything; `restore` puts it back.

Checkpoints are never written by a start (nerfstudio's first save is after its first iteration), so files larger
than `KEEP_BYTES` are only checked, not copied into memory.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

KEEP_BYTES = 32 * 2**20
"""Files up to this size are kept in memory while a start runs and written back if it changed them."""


@dataclass
class _File:
    mtime_ns: int
    size: int
    content: Optional[bytes]
    """None for files above KEEP_BYTES (checked, not kept)."""


@dataclass
class RunFolderGuard:
    """What a run folder held before a start (see the module docstring)."""

    folder: Path
    existed: bool
    files: Dict[Path, _File] = field(default_factory=dict)
    dirs: List[Path] = field(default_factory=list)
    absent_ancestors: List[Path] = field(default_factory=list)
    """The folder's ancestors that did not exist either (removed again if the start leaves them empty)."""

    @classmethod
    def take(cls, folder: Path) -> "RunFolderGuard":
        folder = Path(folder).absolute()
        guard = cls(folder=folder, existed=folder.is_dir())
        parent = folder.parent
        while not parent.exists() and parent != parent.parent:
            guard.absent_ancestors.append(parent)
            parent = parent.parent
        if guard.existed:
            for path in sorted(folder.rglob("*")):
                if path.is_symlink() or not (path.is_file() or path.is_dir()):
                    continue
                if path.is_dir():
                    guard.dirs.append(path)
                    continue
                stat = path.stat()
                content = path.read_bytes() if stat.st_size <= KEEP_BYTES else None
                guard.files[path] = _File(stat.st_mtime_ns, stat.st_size, content)
        return guard

    def restore(self) -> str:
        """Put the folder back as `take` found it; returns a one-line account of what was undone ("" if nothing)."""
        if not self.folder.exists():
            return ""
        if not self.existed:
            shutil.rmtree(self.folder, ignore_errors=True)
            for ancestor in self.absent_ancestors:  # innermost first; only if nothing else was made there meanwhile
                try:
                    ancestor.rmdir()
                except OSError:
                    break
            return f"removed {self.folder} (made by this start)"
        removed, restored, lost = 0, [], []
        for path in sorted(self.folder.rglob("*"), reverse=True):  # children before their folders
            if path in self.files or path in self.dirs:
                continue
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed += 1
        for path in self.dirs:
            path.mkdir(parents=True, exist_ok=True)
        for path, before in self.files.items():
            try:
                stat = path.stat()
                if before.content is not None:
                    same = path.read_bytes() == before.content
                else:
                    same = stat.st_size == before.size and stat.st_mtime_ns == before.mtime_ns
            except FileNotFoundError:
                same = False
            if same:
                continue
            if before.content is None:
                lost.append(path.name)
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(before.content)
            os.utime(path, ns=(before.mtime_ns, before.mtime_ns))
            restored.append(path.name)
        parts = []
        if removed:
            parts.append(f"removed {removed} new file(s)")
        if restored:
            parts.append(f"restored {', '.join(sorted(restored))}")
        if lost:
            parts.append(f"could not restore {', '.join(sorted(lost))} (larger than {KEEP_BYTES >> 20} MiB)")
        return f"{self.folder}: {'; '.join(parts)}" if parts else ""
