"""One registry for every message type matlens reads or writes.

It maps type names to their definitions and `ros2msg` schema text, builds a plain Python class
per type (`registry.new("sensor_msgs/msg/Image", width=640, ...)`), and encodes and decodes CDR
for standard and custom types alike. Types found in foreign files (an imported bag's schema
text) can be registered at run time, so any ros2msg channel decodes the same way.
"""

from __future__ import annotations

from collections import ChainMap
from pathlib import Path

import numpy as np

from . import cdr
from .msgdef import PRIMITIVES, SEPARATOR, MsgDef, normalize_type, parse_msg, short_type, split_schema_text

MSG_DIR = Path(__file__).parent / "msg"


class UnknownType(KeyError):
    def __str__(self) -> str:
        return f"unknown message type {self.args[0]!r}"


class Message:
    """Base of the generated message classes: fields by keyword, equality field by field."""

    __slots__ = ()
    _type: str = ""
    _fields: tuple[str, ...] = ()
    _registry: "Registry"

    def __init__(self, **values):
        unknown = set(values) - set(self._fields)
        if unknown:
            raise TypeError(f"{self._type} has no field(s) {sorted(unknown)}; fields: {list(self._fields)}")
        for name in self._fields:
            value = values[name] if name in values else self._registry._default(self._type, name)
            object.__setattr__(self, name, value)

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_equal(getattr(self, n), getattr(other, n)) for n in self._fields)

    def __repr__(self) -> str:
        inner = ", ".join(f"{n}={_short_repr(getattr(self, n))}" for n in self._fields)
        return f"{self._type.split('/')[-1]}({inner})"

    def to_dict(self) -> dict:
        """Plain JSON-able form (numpy arrays become lists)."""
        return {n: _plain(getattr(self, n)) for n in self._fields}


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


def _short_repr(v) -> str:
    if isinstance(v, np.ndarray) and v.size > 8:
        return f"array({v.dtype}, n={v.size})"
    if isinstance(v, list) and len(v) > 4:
        return f"[{len(v)} items]"
    return repr(v)


def _plain(v):
    if isinstance(v, Message):
        return v.to_dict()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


class Registry:
    """Message definitions, their generated classes and the CDR codec.

    `Registry(base=REGISTRY)` is a layer over another registry: it sees the base's types (and
    makes the same classes, so messages compare equal) but keeps the types it learns itself, so a
    reader that registers a foreign file's schemas never changes what other readers see.
    """

    def __init__(self, msg_dir: Path | None = MSG_DIR, base: "Registry | None" = None):
        layer = (lambda attr: ChainMap({}, getattr(base, attr))) if base is not None else (lambda attr: {})
        self._defs: dict[str, MsgDef] = layer("_defs")
        self._bodies: dict[str, str] = layer("_bodies")
        self._classes: dict[str, type] = layer("_classes")
        self._field_index: dict[str, dict] = layer("_field_index")
        self._codec = cdr.Codec(self._defs, self._classes)
        if base is None and msg_dir is not None:
            for path in sorted(msg_dir.glob("*/*.msg")):
                self.add(f"{path.parent.name}/msg/{path.stem}", path.read_text())

    def layer(self) -> "Registry":
        """A registry that reads like this one and keeps what is added to it to itself."""
        return Registry(base=self)

    # ---- definitions ----------------------------------------------------------------
    def add(self, type_name: str, body: str) -> None:
        """Register one definition; re-registering identical text is a no-op."""
        type_name = normalize_type(type_name)
        if type_name in self._defs:
            if parse_msg(type_name, body).fields != self._defs[type_name].fields:
                raise ValueError(f"conflicting definitions for {type_name}")
            return
        msgdef = parse_msg(type_name, body)
        self._defs[type_name] = msgdef
        self._field_index[type_name] = {f.name: f for f in msgdef.fields}
        self._bodies[type_name] = body.strip() + "\n"
        attrs = {"__slots__": tuple(f.name for f in msgdef.fields), "_type": type_name,
                 "_fields": tuple(f.name for f in msgdef.fields), "_registry": self}
        attrs.update(msgdef.constants)
        self._classes[type_name] = type(type_name.split("/")[-1], (Message,), attrs)

    def add_schema_text(self, type_name: str, text: str) -> None:
        """Register every definition inside a concatenated ros2msg schema (an MCAP Schema record)."""
        for name, body in split_schema_text(type_name, text).items():
            if name not in self._defs:
                self.add(name, body)

    def __contains__(self, type_name: str) -> bool:
        try:
            return normalize_type(type_name) in self._defs
        except ValueError:
            return False

    def types(self) -> list[str]:
        return sorted(self._defs)

    def definition(self, type_name: str) -> MsgDef:
        return self._defs[self._name(type_name)]

    def _name(self, type_name: str) -> str:
        name = normalize_type(type_name)
        if name not in self._defs:
            raise UnknownType(type_name)
        return name

    def dependencies(self, type_name: str) -> list[str]:
        """All nested types, depth first, each once, as they follow the root in schema text."""
        seen: list[str] = []

        def visit(name: str) -> None:
            for f in self._defs[self._name(name)].fields:
                if f.type not in PRIMITIVES and not f.is_string and f.type not in seen:
                    seen.append(f.type)
                    visit(f.type)

        visit(type_name)
        return seen

    def schema_text(self, type_name: str) -> str:
        """The ros2msg schema: the root definition, then `MSG:` sections for its dependencies."""
        name = self._name(type_name)
        parts = [self._bodies[name]]
        for dep in self.dependencies(name):
            parts.append(f"{SEPARATOR}\nMSG: {short_type(dep)}\n{self._bodies[dep]}")
        return "\n".join(parts)

    # ---- messages -------------------------------------------------------------------
    def cls(self, type_name: str) -> type:
        return self._classes[self._name(type_name)]

    def new(self, type_name: str, **values) -> Message:
        return self.cls(type_name)(**values)

    def encode(self, type_name: str, msg: Message) -> bytes:
        return self._codec.encode(self._name(type_name), msg)

    def decode(self, type_name: str, data: bytes | memoryview) -> Message:
        return self._codec.decode(self._name(type_name), data)

    def _default(self, type_name: str, field_name: str):
        f = self._field_index[type_name][field_name]
        if f.array is not None:
            if f.is_primitive:
                return np.zeros(max(f.array, 0), dtype=cdr._DTYPES[f.type])
            if f.array > 0:
                return [self._scalar_default(f) for _ in range(f.array)]
            return []
        return self._scalar_default(f)

    def _scalar_default(self, f):
        if f.is_string:
            return (f.default or "").strip("\"'")
        if f.is_primitive:
            if f.type == "bool":
                return (f.default or "false").lower() == "true"
            if f.type.startswith("float"):
                return float(f.default) if f.default else 0.0
            return int(f.default, 0) if f.default else 0
        return self.new(f.type)


REGISTRY = Registry()
