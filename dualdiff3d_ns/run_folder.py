"""A start that fails leaves the run folder as it found it: byte for byte, new files and folders removed.

A *start* is everything up to the end of a run's first training iteration: nerfstudio's config print, the data read,
the model and refiner built, the first iteration (forward, backward, callbacks). nerfstudio writes into the run folder
during a start (config.yml, dataparser_transforms.json, sparse_split.json, the event files), so a start that fails
in an existing run folder (same experiment name, method and ``--timestamp``) would leave an earlier run's
checkpoints beside files that describe another run, and one in a new folder would leave a folder with no run in
it. `RunFolderGuard.take` records the folder before the start writes anything; `restore` puts it back.

Checkpoints are never written by a start (nerfstudio's first save is after its first iteration), so they, files
larger than `KEEP_BYTES` and anything past `KEEP_TOTAL_BYTES` are only checked (size and time), not copied into
memory; `restore` reports such a file if the start changed it. Symbolic links and special files are left alone. One
start per run folder at a time, as nerfstudio assumes (two runs of one experiment, method and timestamp would write
over each other's files anyway). A stop signal during `restore` waits until it is done.
"""

from __future__ import annotations

import os
import shutil
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Set

from dualdiff3d_ns.paths import absent_ancestors

KEEP_BYTES = 32 * 2**20
"""Files up to this size are kept in memory while a start runs and written back if it changed them."""
KEEP_TOTAL_BYTES = 128 * 2**20
"""At most this much of a folder is kept in memory (the files a start may write are a few kilobytes)."""
CHECKPOINT_SUFFIX = ".ckpt"
"""nerfstudio's checkpoints: never written by a start, only checked."""


@contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT / SIGTERM wait until the block is done (a restore must not stop half way)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = (signal.SIGINT, signal.SIGTERM)
    signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, held)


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
    others: Set[Path] = field(default_factory=set)
    """Symbolic links and special files: left as they are."""
    lost: List[str] = field(default_factory=list)
    """After `restore`: files the start changed that could not be put back (not kept in memory)."""

    @classmethod
    def take(cls, folder: Path) -> "RunFolderGuard":
        folder = Path(folder).absolute()
        guard = cls(folder=folder, existed=folder.is_dir(), absent_ancestors=absent_ancestors(folder))
        if guard.existed:
            kept = 0
            for path in sorted(folder.rglob("*")):
                if path.is_symlink() or not (path.is_file() or path.is_dir()):
                    guard.others.add(path)
                    continue
                if path.is_dir():
                    guard.dirs.append(path)
                    continue
                stat = path.stat()
                keep = (path.suffix != CHECKPOINT_SUFFIX and stat.st_size <= KEEP_BYTES
                        and kept + stat.st_size <= KEEP_TOTAL_BYTES)
                kept += stat.st_size if keep else 0
                guard.files[path] = _File(stat.st_mtime_ns, stat.st_size, path.read_bytes() if keep else None)
        return guard

    def restore(self) -> str:
        """Put the folder back as `take` found it; returns a one-line account of what was undone ("" if nothing)."""
        with _signals_held():
            return self._restore()

    def _restore(self) -> str:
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
            if path in self.files or path in self.dirs or path in self.others:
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
            partial = path.with_name(f".{path.name}.restore")
            partial.write_bytes(before.content)
            os.utime(partial, ns=(before.mtime_ns, before.mtime_ns))
            os.replace(partial, path)  # atomic: never a half-written file of the earlier run
            restored.append(path.name)
        parts = []
        if removed:
            parts.append(f"removed {removed} new file(s)")
        if restored:
            parts.append(f"restored {', '.join(sorted(restored))}")
        if lost:
            self.lost = sorted(lost)
            parts.append(f"could not restore {', '.join(sorted(lost))} (not kept in memory: a checkpoint or a large "
                         "file)")
        return f"{self.folder}: {'; '.join(parts)}" if parts else ""
