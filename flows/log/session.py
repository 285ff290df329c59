"""Sessions on disk: `<session>/session.mcap` and `<session>/runs/<run>/<stage>.mcap` sidecars."""

from __future__ import annotations

import functools
import hashlib
import subprocess
from importlib import metadata, resources
from pathlib import Path

from matlens.flows.errors import LogError

SESSION_FILE = "session.mcap"


class Session:
    """Knows where a session's recording and its runs live; opening one checks it exists."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    @classmethod
    def open(cls, path: str | Path) -> "Session":
        path = Path(path)
        if path.is_file() and path.name == SESSION_FILE:
            path = path.parent
        if not path.exists():
            raise LogError(f"{path} does not exist; give a session folder (one holding {SESSION_FILE}).")
        if not (path / SESSION_FILE).is_file():
            raise LogError(f"{path} is not a session: it has no {SESSION_FILE} (create one with `matlens simulate` or `matlens import`).")
        return cls(path)

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def mcap(self) -> Path:
        return self.root / SESSION_FILE

    @property
    def runs_dir(self) -> Path:
        return self.root / "runs"

    def run_dir(self, run: str) -> Path:
        return self.runs_dir / run

    def runs(self) -> list[str]:
        return sorted(p.name for p in self.runs_dir.iterdir() if p.is_dir()) if self.runs_dir.is_dir() else []

    def sidecars(self, run: str) -> list[Path]:
        """The finished sidecars of a run (never `.partial` ones)."""
        d = self.run_dir(run)
        if not d.is_dir():
            known = ", ".join(self.runs()) or "none yet"
            raise LogError(f"session {self.name} has no run {run!r} (runs: {known}).")
        return sorted(d.glob("*.mcap"))

    def log(self, run: str | None = None) -> list[Path]:
        """session.mcap plus the sidecars of `run`: the files that read as one log."""
        return [self.mcap] + (self.sidecars(run) if run else [])


@functools.lru_cache(maxsize=None)
def code_version() -> str:
    """The package version, plus the git commit (and `-dirty`) when running from a checkout."""
    try:
        version = metadata.version("matlens")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    checkout = Path(__file__).resolve().parents[2]
    if not (checkout / ".git").exists() or not (checkout / "pyproject.toml").is_file():
        return version
    try:
        commit = subprocess.run(["git", "-C", str(checkout), "describe", "--always", "--dirty", "--abbrev=12"],
                                capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"{version}+{commit}" if commit else version


def shipped_file(relative: str | Path) -> Path:
    """A file that ships inside the package (`models/material.npz`, `default.toml`), installed or not."""
    return Path(str(resources.files("matlens.flows").joinpath(str(relative))))


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write `<path>.partial`, then rename it over `path`: an interrupted write never leaves a
    half file where a whole one (or the previous version) was."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    tmp.replace(path)


def file_digest(path: str | Path) -> str:
    """blake2b of a file's bytes: the identity of an input in provenance and cache keys."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "blake2b:" + h.hexdigest()
