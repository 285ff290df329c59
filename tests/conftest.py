"""Shared helpers: message instances filled with random values for any registered type."""

from __future__ import annotations

import os
import string
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from matlens.schemas import REGISTRY
from matlens.schemas.cdr import _DTYPES
from matlens.schemas.msgdef import PRIMITIVES

ROOT = Path(__file__).resolve().parent.parent
# The stages' derived blobs (an exported network graph, flows/pipeline/derived.py) go to a folder
# of this test session, never the user's cache: the tests and the CLIs they start share it.
os.environ["MATLENS_CACHE"] = tempfile.mkdtemp(prefix="matlens-test-cache-")
SHARED_DATA = ROOT.parent / "shared" / "data"  # the larger originals, for the few tests that need more
DATA = ROOT / "tests" / "data"  # small real fixtures shipped with the code (tests/data/README.md)
TUM_SAMPLE = DATA / "tum_fr1_rpy_10"  # 10 TUM fr1/rpy frames with ground truth
REAL_BAG = DATA / "realsense" / "single_depth_color_640x480.bag"  # the real one-frame D435 SDK bag
_INT_RANGES = {"int8": (-128, 127), "uint8": (0, 255), "byte": (0, 255), "char": (0, 255),
               "int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-2**31, 2**31 - 1),
               "uint32": (0, 2**32 - 1), "int64": (-2**63, 2**63 - 1), "uint64": (0, 2**64 - 1)}


def _value(ftype: str, rng: np.random.Generator):
    if ftype == "bool":
        return bool(rng.integers(2))
    if ftype.startswith("float"):
        v = float(rng.normal() * 100)
        return float(np.float32(v)) if ftype == "float32" else v
    if ftype in ("string", "wstring"):
        n = int(rng.integers(0, 12))
        return "".join(rng.choice(list(string.ascii_letters + " /_-é"), n))
    lo, hi = _INT_RANGES[ftype]
    return int(rng.integers(lo, hi, endpoint=True, dtype=np.int64 if hi < 2**63 else np.uint64))


def fill(type_name: str, rng: np.random.Generator, registry=REGISTRY):
    """An instance of `type_name` with every field set to a random, non-default value."""
    values = {}
    for f in registry.definition(type_name).fields:
        n = f.array if f.array is not None and f.array >= 0 else int(rng.integers(1, 5))
        if f.array is None:
            values[f.name] = _value(f.type, rng) if f.type in PRIMITIVES or f.is_string else fill(f.type, rng, registry)
        elif f.type in PRIMITIVES:
            values[f.name] = np.array([_value(f.type, rng) for _ in range(n)], dtype=_DTYPES[f.type])
        elif f.is_string:
            values[f.name] = [_value(f.type, rng) for _ in range(n)]
        else:
            values[f.name] = [fill(f.type, rng, registry) for _ in range(n)]
    return registry.new(type_name, **values)


def run_cli(*args: str, check: bool = False) -> subprocess.CompletedProcess:
    """Run `matlens ARGS` in a subprocess, as a user would."""
    proc = subprocess.run([sys.executable, "-m", "matlens.flows.cli", *args], capture_output=True, text=True, cwd=ROOT)
    if check and proc.returncode != 0:
        raise AssertionError(f"matlens {' '.join(args)} failed ({proc.returncode}): {proc.stderr}")
    return proc


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def wait_for_bytes(path: Path, proc: subprocess.Popen, nbytes: int) -> None:
    """Until a recorder's output holds at least `nbytes` (it must still be running, within 60 s)."""
    deadline = time.monotonic() + 60
    while not (path.exists() and path.stat().st_size >= nbytes):
        assert proc.poll() is None and time.monotonic() < deadline, "the recorder ended before writing"
        time.sleep(0.01)
