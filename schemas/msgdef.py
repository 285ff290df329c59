"""Parse ROS 2 `.msg` definitions and the concatenated `ros2msg` schema text of MCAP files.

A definition is a list of fields and constants. Type names are normalised to the ROS 2
form `pkg/msg/Type`; primitives keep their IDL names (`uint8`, `float64`, `string`, ...).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

PRIMITIVES = {
    # name: (struct format, size)
    "bool": ("?", 1), "byte": ("B", 1), "char": ("B", 1),
    "int8": ("b", 1), "uint8": ("B", 1),
    "int16": ("h", 2), "uint16": ("H", 2),
    "int32": ("i", 4), "uint32": ("I", 4),
    "int64": ("q", 8), "uint64": ("Q", 8),
    "float32": ("f", 4), "float64": ("d", 8),
}
STRINGS = ("string", "wstring")
SEPARATOR = "=" * 80

_TYPE_RE = re.compile(r"^([A-Za-z0-9_/]+?)(?:<=(\d+))?(?:\[(<=)?(\d*)\])?$")


@dataclass(frozen=True)
class Field:
    name: str
    type: str               # primitive, string or a full message type `pkg/msg/Type`
    array: int | None       # None: scalar, -1: sequence, N: fixed-size array
    bound: int | None = None  # upper bound of a bounded sequence (informational)
    default: str | None = None

    @property
    def is_primitive(self) -> bool:
        return self.type in PRIMITIVES

    @property
    def is_string(self) -> bool:
        return self.type in STRINGS


@dataclass
class MsgDef:
    name: str
    fields: list[Field] = field(default_factory=list)
    constants: dict[str, object] = field(default_factory=dict)


def normalize_type(name: str) -> str:
    """`pkg/Type` or `pkg/msg/Type` -> `pkg/msg/Type`."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3:
        return name.strip()
    raise ValueError(f"not a full message type name: {name!r}")


def short_type(name: str) -> str:
    """`pkg/msg/Type` -> `pkg/Type`, the form used in `MSG:` lines of schema text."""
    pkg, _, typ = normalize_type(name).split("/")
    return f"{pkg}/{typ}"


def _resolve(raw: str, package: str) -> str:
    if raw in PRIMITIVES or raw in STRINGS:
        return raw
    if raw == "time" or raw == "duration":  # ROS 1 builtins as ROS 2 types
        return "builtin_interfaces/msg/" + raw.capitalize()
    if "/" in raw:
        return normalize_type(raw)
    if raw == "Header":
        return "std_msgs/msg/Header"
    return f"{package}/msg/{raw}"


def _strip_comment(line: str) -> str:
    quote = None
    for i, ch in enumerate(line):
        if ch in "\"'":
            quote = None if quote == ch else (ch if quote is None else quote)
        elif ch == "#" and quote is None:
            return line[:i]
    return line


def _constant_value(type_name: str, text: str) -> object:
    text = text.strip()
    if type_name in STRINGS:
        return text[1:-1] if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'" else text
    if type_name == "bool":
        return text.lower() in ("true", "1")
    if type_name.startswith("float"):
        return float(text)
    return int(text, 0)


def parse_msg(full_name: str, text: str) -> MsgDef:
    """Parse one `.msg` body (no `MSG:` separators) for the type `full_name`."""
    full_name = normalize_type(full_name)
    package = full_name.split("/")[0]
    msg = MsgDef(full_name)
    for lineno, raw_line in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw_line).strip()
        if not line:
            continue
        parts = line.split(None, 1)
        if len(parts) != 2:
            raise ValueError(f"{full_name} line {lineno}: cannot parse {raw_line.strip()!r}")
        type_text, rest = parts
        m = _TYPE_RE.match(type_text)
        if not m:
            raise ValueError(f"{full_name} line {lineno}: bad type {type_text!r}")
        base, _strbound, bounded, size = m.groups()
        base = _resolve(base, package)
        if "[" in type_text:
            array = -1 if (bounded or not size) else int(size)
            bound = int(size) if bounded and size else None
        else:
            array, bound = None, None
        const = re.match(r"^([A-Za-z][A-Za-z0-9_]*)\s*=\s*(.*)$", rest)
        if const:
            msg.constants[const.group(1)] = _constant_value(base, const.group(2))
            continue
        name_default = rest.split(None, 1)
        msg.fields.append(
            Field(name_default[0], base, array, bound, name_default[1] if len(name_default) > 1 else None)
        )
    return msg


def split_schema_text(root_name: str, text: str) -> dict[str, str]:
    """Split concatenated `ros2msg` schema text into {full type name: definition body}."""
    bodies: dict[str, str] = {}
    current, lines = normalize_type(root_name), []
    for line in text.splitlines():
        if line.startswith("=" * 10) and set(line.strip()) == {"="}:
            bodies[current] = "\n".join(lines)
            current, lines = None, []
            continue
        if current is None:
            if line.startswith("MSG:"):
                current = normalize_type(line[4:].strip())
            continue
        lines.append(line)
    if current is not None:
        bodies[current] = "\n".join(lines)
    return bodies
