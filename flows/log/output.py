"""The one way matlens writes a file: under a temporary name in the destination's folder,
fsynced, and renamed over the destination only when whole. Destinations that would destroy
data (an input of the same command, a recording, a device, fifo or directory) are refused
before anything is written."""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from matlens.flows.errors import LogError

SESSION_FILE = "session.mcap"
PARTIAL = ".partial"
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def is_recording(path: str | Path) -> bool:
    """A session's recording or a run's sidecar (also while being written, as `.partial`)."""
    p = Path(os.path.abspath(path))
    name = p.name[: -len(PARTIAL)] if p.name.endswith(PARTIAL) else p.name
    if name == SESSION_FILE:
        return True
    run_dir = p.parent
    return (name.endswith(".mcap") and run_dir.parent.name == "runs"
            and (run_dir.parent.parent / SESSION_FILE).is_file())


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_output(path: str | Path, inputs: Iterable[str | Path] = (), *, force: bool | None = None,
                 recording: bool = False) -> Path:
    """Refuse (one sentence) a destination that is an input, a recording or not a regular file.

    `force` None: an existing regular file is replaced (a derived output such as an .rrd);
    False: an existing file is refused unless the user gives --force. `recording`: the
    caller writes a recording itself (simulate, import, record, a run's sidecars)."""
    path = Path(path)
    for inp in inputs:
        if _same_file(path, Path(inp)):
            raise LogError(f"{path} is an input of this command; write the output to another file.")
    real = Path(os.path.realpath(path))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        return path  # a new file, even a new session.mcap (repair of a killed recorder's .partial)
    except OSError as exc:
        raise LogError(f"cannot write {path}: {exc.strerror}.") from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "a device, fifo or socket"
        raise LogError(f"{path} is {kind}, not a regular file; give a file path for the output.")
    if not recording and is_recording(real):
        raise LogError(f"{path} is a recording (a session.mcap or a run's sidecar) and matlens never replaces "
                       "one; write the output to another file.")
    if force is False:
        raise LogError(f"{path} already exists; give --force to replace it, or another output path.")
    return path


class AtomicFile:
    """A file that appears at `path` only when `commit()` says it is whole.

    `tmp` None: a fresh unique name in the destination's folder; otherwise that name,
    created exclusively (a leftover or another writer's file is never overwritten)."""

    def __init__(self, path: str | Path, tmp: str | Path | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if tmp is None:
            fd, name = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=PARTIAL)
            os.fchmod(fd, 0o666 & ~_UMASK)
            self.tmp, self.file = Path(name), os.fdopen(fd, "wb")
        else:
            self.tmp = Path(tmp)
            try:
                self.file = open(self.tmp, "xb")
            except FileExistsError:
                raise LogError(f"{self.tmp} already exists (left by a killed writer, or another one is running); "
                               f"recover it with `matlens repair {self.tmp} -o {self.path}` or move it away.") from None

    def commit(self) -> Path:
        """fsync, then rename over the destination (re-checked: never over a device or folder)."""
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        if self.path.exists() and not self.path.is_file():
            self.discard()
            raise LogError(f"{self.path} is not a regular file; give a file path for the output.")
        os.replace(self.tmp, self.path)
        _sync_dir(self.path.parent)
        return self.path

    def keep(self) -> Path:
        """Close without renaming: the temporary name says the file is not whole."""
        self.file.close()
        return self.tmp

    def discard(self) -> None:
        try:
            self.file.close()
        except OSError:
            pass  # the flush of a full disk fails again; the file goes anyway
        self.tmp.unlink(missing_ok=True)


def _sync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path for a library that writes a file itself (Rerun's `save`); renamed over
    `path` when the block ends without an error, removed otherwise."""
    out = AtomicFile(path)
    out.file.close()
    try:
        yield out.tmp
        with open(out.tmp, "rb+") as f:
            os.fsync(f.fileno())
        if out.path.exists() and not out.path.is_file():
            raise LogError(f"{out.path} is not a regular file; give a file path for the output.")
        os.replace(out.tmp, out.path)
        _sync_dir(out.path.parent)
    finally:
        out.tmp.unlink(missing_ok=True)


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write a small file whole or not at all."""
    out = AtomicFile(path)
    try:
        out.file.write(data.encode() if isinstance(data, str) else data)
        return out.commit()
    except BaseException:
        out.discard()
        raise
