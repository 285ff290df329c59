"""The stages' derived blobs on disk (stages/base.py `Derived`): an exported network graph kept
between runs, so a run does not export it again in every process.

The folder is MATLENS_CACHE, else $XDG_CACHE_HOME/matlens, else ~/.cache/matlens (derived data
only: deleting it costs one export). Each blob's file name carries the SHA-256 of its bytes, so
a damaged file is never handed to a stage; files are written whole or not at all, and the
least recently used beyond KEEP are deleted. A folder that cannot be written keeps nothing,
and the stage derives the blob again, as without a store.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from matlens.stages.base import Derived

from matlens.flows.errors import LogError
from matlens.flows.log.output import write_atomic

KEEP = 8  # blobs kept (a material graph is about 14 MB)


def cache_folder() -> Path:
    env = os.environ.get("MATLENS_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "matlens"


class DiskDerived(Derived):
    def __init__(self, folder: Path | None = None):
        self.folder = folder or cache_folder()

    def get(self, key: str) -> bytes | None:
        for path in self.folder.glob(f"{key}.*.blob"):
            try:
                blob = path.read_bytes()
            except OSError:
                continue
            if hashlib.sha256(blob).hexdigest()[:16] == path.name.split(".")[-2]:
                try:
                    os.utime(path)  # recently used
                except OSError:
                    pass
                return blob
        return None

    def put(self, key: str, blob: bytes) -> None:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            path = write_atomic(self.folder / f"{key}.{hashlib.sha256(blob).hexdigest()[:16]}.blob", blob)
            for stale in self.folder.glob(f"{key}.*.blob"):
                if stale != path:
                    stale.unlink(missing_ok=True)  # a damaged or unloadable one of the same key
            kept = sorted(self.folder.glob("*.blob"), key=lambda p: p.stat().st_mtime, reverse=True)
            for old in kept[KEEP:]:
                old.unlink(missing_ok=True)
        except (OSError, LogError):
            pass  # nothing kept: the next run derives it again
