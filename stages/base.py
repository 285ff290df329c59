"""The stage contract: what a stage declares and how the runner calls it.

A stage is a class with a name, a version, typed parameters, the topics it reads (`inputs`)
and the topics it writes with their types (`outputs`). The runner joins its inputs per frame
(every message with the trigger topic's log time, plus the latest message of latched topics
such as camera info) and calls `process(frame)` in log-time order, then `finish()` once at the
end. Both return `Output`s; an output without a log time takes the frame's, so every channel
lines up on one timeline. A stage never opens a file: it sees decoded messages and returns
message objects. `stateless = True` lets the runner batch frames over worker processes.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import math
import sys
from dataclasses import dataclass, field
from typing import Any, ClassVar

from matlens.schemas.errors import MatlensError


class StageError(MatlensError, ValueError):
    """A stage was configured wrongly (unknown parameter, value out of range, unknown stage)."""


class ModelError(MatlensError, ValueError):
    """A model file a stage cannot use: not a model, a corrupt or oversized one, unknown outputs."""


SANE = 1e8  # the bound of a number parameter that declares none: no stage needs more, allocations stay sane


@dataclass(frozen=True)
class Param:
    name: str
    type: type
    default: Any
    help: str = ""
    choices: tuple | None = None
    min: float | None = None
    max: float | None = None
    file: bool = False  # names a file (a model): the runner reads it into `stage.files[name]`

    def coerce(self, stage: str, value: Any) -> Any:
        """Check and convert a value (from TOML or `--set` text) to this parameter's type."""
        try:
            if isinstance(value, str) and self.type is not str:
                if self.type is bool:
                    if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                        raise ValueError(value)
                    value = value.lower() in ("true", "1", "yes")
                else:
                    value = self.type(value)
            elif self.type is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, self.type) or (self.type is int and isinstance(value, bool)):
                raise ValueError(value)
        except (TypeError, ValueError):
            raise StageError(f"{stage}.{self.name} must be a {self.type.__name__}, not {value!r}") from None
        if self.type is float and not math.isfinite(value):
            raise StageError(f"{stage}.{self.name} must be a finite number, not {value!r}")
        if self.choices is not None and value not in self.choices:
            raise StageError(f"{stage}.{self.name} must be one of {', '.join(map(str, self.choices))}, not {value!r}")
        if self.type in (int, float):
            lo = self.min if self.min is not None else -SANE
            hi = self.max if self.max is not None else SANE
            if not lo <= value <= hi:
                raise StageError(f"{stage}.{self.name} must be within [{lo:g}, {hi:g}], not {value!r}")
        return value


@dataclass(frozen=True)
class Input:
    topic: str
    required: bool = True
    latched: bool = False   # the latest message at or before the frame (camera info, static tf)
    trigger: bool = False   # a frame happens at each message of this topic


@dataclass
class Output:
    topic: str
    msg: Any
    log_time: int | None = None  # None: the log time of the frame being processed


@dataclass
class Frame:
    log_time: int
    messages: dict[str, Any] = field(default_factory=dict)
    index: int = 0  # the frame's place among the stage's frames in the log (0 for the first)

    def get(self, topic: str, default=None):
        return self.messages.get(topic, default)


class Derived:
    """Where a stage keeps what it derives from its files and would derive again in every run
    and worker otherwise (an exported network graph): `get` and `put` by a key the stage makes
    of everything the blob is made from. This one keeps nothing; the runner gives each stage a
    store on disk (flows/pipeline/derived.py), so the stages themselves open no files."""

    def get(self, key: str) -> bytes | None:
        return None

    def put(self, key: str, blob: bytes) -> None:
        pass


class Stage:
    name: ClassVar[str] = ""
    version: ClassVar[str] = "1"
    params: ClassVar[tuple[Param, ...]] = ()
    stateless: ClassVar[bool] = False

    def __init__(self, **values):
        known = {p.name: p for p in self.params}
        unknown = sorted(set(values) - set(known))
        if unknown:
            valid = ", ".join(known) or "none"
            raise StageError(f"stage {self.name} has no parameter {unknown[0]!r} (its parameters: {valid})")
        self.config = {p.name: p.coerce(self.name, values.get(p.name, p.default)) for p in self.params}
        self.warnings: list[str] = []
        self.files: dict[str, bytes] = {}  # contents of file parameters, given by the runner
        self.derived = Derived()  # blobs kept between runs: the runner's store on disk

    def file_params(self) -> list[str]:
        """Names of the file parameters that are set (their files must exist)."""
        return [p.name for p in self.params if p.file and self.config[p.name]]

    def setup(self) -> None:
        """Build models and state from `self.config`; the runner calls it once before the first
        frame, in every worker process (constructing a stage stays cheap, for planning)."""

    def inputs(self) -> list[Input]:
        raise NotImplementedError

    def outputs(self) -> dict[str, str]:
        """{topic: message type} of everything `process` and `finish` may return."""
        raise NotImplementedError

    def process(self, frame: Frame) -> list[Output]:
        raise NotImplementedError

    def process_batch(self, frames: list[Frame]) -> list[list[Output]]:
        """Several frames at once (the runner batches by the `batch` parameter where there is one)."""
        return [self.process(f) for f in frames]

    def finish(self) -> list[Output]:
        return []

    def final_topics(self) -> set[str]:
        """Topics whose messages may come from `finish` (after the last frame): a stage that reads
        one runs after this one has finished, not beside it in one pass over the log. The
        default, every output, is always right; a stage that writes only per frame says so."""
        return set(self.outputs())

    def warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)


# Built-in stages by name; a flow can also name any importable `package.module:Class`.
BUILTIN = {
    "relay": "matlens.stages.relay:Relay",
    "detect": "matlens.stages.detect:Detect",
    "oracle": "matlens.stages.oracle:Oracle",
    "material": "matlens.stages.material:Material",
    "slam": "matlens.stages.slam:Slam",
    "map": "matlens.stages.map:Map",
}


def stage_class(ref: str) -> type[Stage]:
    """The class of a built-in stage name or a `module:Class` reference.

    A plugin's module is code the flow file runs: before importing it, its source must define
    a class of that name deriving from a Stage, so that a flow cannot import an arbitrary
    module (`this:x`) for its side effects; after importing, the class must be a Stage."""
    path = BUILTIN.get(ref, ref)
    if ":" not in path:
        raise StageError(f"unknown stage {ref!r}; built-in stages: {', '.join(sorted(BUILTIN))} "
                         "(or name your own as package.module:Class)")
    module, _, qual = path.partition(":")
    if path not in BUILTIN.values():
        _check_plugin_source(ref, module, qual)
    try:
        cls = getattr(importlib.import_module(module), qual)
    except (ImportError, AttributeError) as exc:
        raise StageError(f"cannot load stage {ref!r}: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, Stage)):
        raise StageError(f"{ref!r} is not a matlens stage class")
    return cls


def _check_plugin_source(ref: str, module: str, qual: str) -> None:
    if not module or not all(part.isidentifier() for part in module.split(".")) or not qual.isidentifier():
        raise StageError(f"stage {ref!r} must be written package.module:Class")
    if module.split(".")[0] in sys.stdlib_module_names:
        raise StageError(f"stage {ref!r} names a standard-library module; a plugin stage is a Stage subclass in your own module")
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        raise StageError(f"cannot load stage {ref!r}: no Python source file for module {module!r} is importable")
    try:
        tree = ast.parse(open(spec.origin, "rb").read())
    except (OSError, SyntaxError, ValueError) as exc:
        raise StageError(f"cannot load stage {ref!r}: {spec.origin} does not parse ({exc})") from None
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == qual and node.bases:
            return
    raise StageError(f"{ref!r} is not a matlens stage class: {spec.origin} defines no class {qual} deriving from Stage")
