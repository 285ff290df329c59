"""Sessions on disk: `<session>/session.mcap` and `<session>/runs/<run>/<stage>.mcap` sidecars."""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import os
import subprocess
from importlib import metadata, resources
from pathlib import Path
from typing import Iterator

from matlens.flows.errors import LogError
from matlens.flows.log.output import PARTIAL, SESSION_FILE, check_output, write_atomic  # noqa: F401 (re-exported)

REPORT = "report.json"
LOCK = ".lock"


class Session:
    """Knows where a session's recording and its runs live; opening one checks it exists."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    @classmethod
    def open(cls, path: str | Path) -> "Session":
        path = Path(path)
        if path.is_file() and path.name == SESSION_FILE:
            path = path.parent
        if path.is_file():
            raise LogError(f"{path} is a file; give a session folder (one holding {SESSION_FILE}).")
        if not path.exists():
            raise LogError(f"{path} does not exist; give a session folder (one holding {SESSION_FILE}).")
        if not (path / SESSION_FILE).is_file():
            raise LogError(f"{path} is not a session: it has no {SESSION_FILE} (create one with `matlens simulate` or `matlens import`).")
        return cls(path)

    @property
    def name(self) -> str:
        return self.root.resolve().name  # `matlens run .` names the folder, not ""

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
        """The sidecars of a finished run: one whose report.json names exactly these files, with
        these contents, over this session (a run killed midway or copied from elsewhere is refused)."""
        d = self.run_dir(run)
        if not d.is_dir():
            known = ", ".join(self.runs()) or "none yet"
            raise LogError(f"session {self.name} has no run {run!r} (runs: {known}).")
        problem = run_problem(self, run)
        if problem:
            raise LogError(f"run {run} of session {self.name} is not a finished run ({problem}); "
                           f"run it again with `matlens run {self.root} --run {run}`.")
        return sorted(d.glob("*.mcap"))

    def log(self, run: str | None = None) -> list[Path]:
        """session.mcap plus the sidecars of `run`: the files that read as one log."""
        return [self.mcap] + (self.sidecars(run) if run else [])


def content_digest(path: Path) -> str:
    """The identity of a log file in keys and reports (summary section and chunk CRCs)."""
    from matlens.flows.log.reader import log_digest

    return log_digest(path)


def run_problem(session: Session, run: str) -> str:
    """'' when the run's report matches its folder: same session, every sidecar it names
    present with the digest it records, and no other sidecar; else what is wrong."""
    d = session.run_dir(run)
    try:
        report = json.loads((d / REPORT).read_text())
    except FileNotFoundError:
        return f"it has no {REPORT}: it is running or was stopped"
    except (OSError, ValueError):
        return f"its {REPORT} is unreadable"
    files = report.get("sidecars") if isinstance(report, dict) else None
    if not isinstance(files, dict):
        return f"its {REPORT} names no sidecars (written by an older matlens)"
    if report.get("session_digest") != content_digest(session.mcap):
        return "it was made from another session or an older recording"
    present = {p.stem for p in d.glob("*.mcap")}
    if present != set(files):
        return f"its sidecars ({', '.join(sorted(present)) or 'none'}) differ from its report's"
    for name, digest in files.items():
        if content_digest(d / f"{name}.mcap") != digest:
            return f"{name}.mcap changed after the run"
    return ""


def seal_run(session: Session, run: str, report: dict | None = None) -> dict:
    """Mark a run finished: report.json, written last and atomically, names the session's digest
    and the digest of every sidecar in the folder (what `run_problem` checks)."""
    d = session.run_dir(run)
    report = dict(report or {})
    report["session_digest"] = content_digest(session.mcap)
    report["sidecars"] = {p.stem: content_digest(p) for p in sorted(d.glob("*.mcap"))}
    write_atomic(d / REPORT, json.dumps(report, indent=2) + "\n")
    return report


@contextlib.contextmanager
def locked(folder: Path, what: str) -> Iterator[None]:
    """An exclusive lock (flock on `.<folder>.lock` beside the folder, which keeps the folder's
    layout) held while a run or a recording writes there; a second writer is refused at once
    instead of interleaving with the first."""
    folder = Path(os.path.abspath(folder))
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder.parent / f".{folder.name}{LOCK}", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise LogError(f"{what} is being written by another matlens process; wait for it to finish.") from None
    try:
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def new_session(out: Path) -> Iterator[Path]:
    """The session.mcap a writer (simulate, import, record) may create: the session is locked,
    and neither a recording nor a leftover `.partial` of a killed writer is there."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise LogError(f"{out} is a file; give a folder for the new session.")
    path = out / SESSION_FILE
    with locked(out, f"session {out}"):
        if path.exists():
            raise LogError(f"{path} already exists; choose another folder (a recorded session is never overwritten).")
        partial = path.with_name(path.name + PARTIAL)
        if partial.exists():
            raise LogError(f"{partial} is left from a writer that was stopped hard; recover it with `matlens repair "
                           f"{partial} -o {path}` or move it away before writing into {out}.")
        yield path


def writes_session(fn):
    """Decorate a session writer (an `out` argument, the new session's folder) so that it runs
    holding the session's lock, after `new_session`'s checks."""
    import inspect

    sig = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        bound = sig.bind(*args, **kwargs)
        out = Path(bound.arguments["out"])
        existed = out.exists()
        try:
            with new_session(out):
                return fn(*bound.args, **bound.kwargs)
        except BaseException:
            if not existed and out.is_dir() and not any(out.iterdir()):
                out.rmdir()  # a writer that failed before writing leaves no empty session folder
            raise
    return wrapper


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


def file_digest(path: str | Path) -> str:
    """blake2b of a file's bytes: the identity of an input in provenance and cache keys."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "blake2b:" + h.hexdigest()
