"""CDR (XCDR1, little endian) encoding and decoding compiled from message definitions.

ROS 2 serialises messages as a 4-byte encapsulation header followed by the fields in order,
each primitive aligned to its own size relative to the end of the header. Numeric arrays
decode to read-only numpy views of the message bytes, so a 640x480 image decodes without a
copy; strings decode to `str`, nested messages to instances of the generated classes.
"""

from __future__ import annotations

import struct
from typing import Callable

import numpy as np

from .errors import WireError
from .msgdef import PRIMITIVES, Field, MsgDef

HEADER_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_DTYPES = {name: np.dtype("<" + fmt if fmt not in "?bB" else fmt) for name, (fmt, _) in PRIMITIVES.items()}
_DTYPES["bool"] = np.dtype(np.bool_)

Decoder = Callable[[memoryview, int], tuple[object, int]]
Encoder = Callable[["_Out", object], None]


class CdrError(WireError):
    """A message does not match its definition (truncated, wrong field types, bad header)."""


class _Out:
    """Encoder output as a list of byte strings and views, joined once at the end (one copy)."""

    __slots__ = ("parts", "pos")

    def __init__(self) -> None:
        self.parts: list = []
        self.pos = 0  # bytes after the encapsulation header: CDR aligns relative to it

    def add(self, data) -> None:
        self.parts.append(data)
        self.pos += len(data)

    def pad(self, size: int) -> None:
        rem = self.pos % size
        if rem:
            self.add(b"\0" * (size - rem))


class Codec:
    """Compiles and caches one encoder and one decoder per message type."""

    def __init__(self, definitions: dict[str, MsgDef], classes: dict[str, type]):
        self._defs = definitions
        self._classes = classes
        self._decoders: dict[str, Decoder] = {}
        self._encoders: dict[str, Encoder] = {}

    # ---- decoding -------------------------------------------------------------------
    def decode(self, type_name: str, data: bytes | memoryview) -> object:
        mv = memoryview(data)
        if len(mv) < 4:
            raise CdrError(f"{type_name}: message of {len(mv)} bytes has no CDR header")
        if mv[1] != 1 or mv[0] != 0:
            raise CdrError(f"{type_name}: unsupported CDR encapsulation {bytes(mv[:2]).hex()} (only little-endian CDR)")
        try:
            value, _ = self.decoder(type_name)(mv[4:], 0)
        except (struct.error, IndexError, UnicodeDecodeError, ValueError) as exc:
            raise CdrError(f"{type_name}: malformed message ({exc})") from None
        return value

    def decoder(self, type_name: str) -> Decoder:
        dec = self._decoders.get(type_name)
        if dec is None:
            msgdef = self._defs[type_name]
            cls = self._classes[type_name]
            self._decoders[type_name] = lambda buf, pos: self._decoders[type_name](buf, pos)  # recursion guard
            field_decs = [(f.name, self._field_decoder(f)) for f in msgdef.fields]

            def dec(buf, pos, cls=cls, field_decs=field_decs):
                obj = cls.__new__(cls)
                for name, fdec in field_decs:
                    value, pos = fdec(buf, pos)
                    object.__setattr__(obj, name, value)
                return obj, pos

            self._decoders[type_name] = dec
        return dec

    def _field_decoder(self, f: Field) -> Decoder:
        elem = self._element_decoder(f)
        if f.array is None:
            return elem
        if f.is_primitive:
            return _numeric_array_decoder(_DTYPES[f.type], f.array)
        fixed = f.array

        def dec_list(buf, pos):
            if fixed >= 0:
                n = fixed
            else:
                pos = (pos + 3) & -4
                (n,) = _U32.unpack_from(buf, pos)
                pos += 4
                if n > len(buf):
                    raise CdrError(f"sequence length {n} exceeds the message")
            out = []
            for _ in range(n):
                value, pos = elem(buf, pos)
                out.append(value)
            return out, pos

        return dec_list

    def _element_decoder(self, f: Field) -> Decoder:
        if f.is_string:
            return _decode_string
        if f.is_primitive:
            fmt, size = PRIMITIVES[f.type]
            unpack = struct.Struct("<" + fmt).unpack_from
            mask = -size

            def dec_scalar(buf, pos):
                pos = (pos + size - 1) & mask
                return unpack(buf, pos)[0], pos + size

            return dec_scalar
        nested = f.type
        return lambda buf, pos: self.decoder(nested)(buf, pos)

    # ---- encoding -------------------------------------------------------------------
    def encode(self, type_name: str, msg: object) -> bytes:
        out = _Out()
        try:
            self.encoder(type_name)(out, msg)
        except (struct.error, TypeError, AttributeError, ValueError, OverflowError) as exc:
            raise CdrError(f"{type_name}: cannot encode ({exc})") from None
        return b"".join([HEADER_LE, *out.parts])

    def encoder(self, type_name: str) -> Encoder:
        enc = self._encoders.get(type_name)
        if enc is None:
            msgdef = self._defs[type_name]
            self._encoders[type_name] = lambda out, msg: self._encoders[type_name](out, msg)
            field_encs = [(f.name, self._field_encoder(f)) for f in msgdef.fields]

            def enc(out, msg, field_encs=field_encs):
                for name, fenc in field_encs:
                    fenc(out, getattr(msg, name))

            self._encoders[type_name] = enc
        return enc

    def _field_encoder(self, f: Field) -> Encoder:
        elem = self._element_encoder(f)
        if f.array is None:
            return elem
        fixed, name = f.array, f.name
        if f.is_primitive:
            dtype, size = _DTYPES[f.type], PRIMITIVES[f.type][1]

            def enc_numeric(out, value):
                if isinstance(value, (bytes, bytearray, memoryview)) and size == 1:
                    raw = value
                    n = len(raw)
                else:
                    arr = np.ascontiguousarray(value, dtype=dtype).reshape(-1)
                    n = arr.size
                    raw = memoryview(arr).cast("B") if n else b""
                if fixed >= 0:
                    if n != fixed:
                        raise ValueError(f"field {name} needs {fixed} values, got {n}")
                else:
                    out.pad(4)
                    out.add(_U32.pack(n))
                if n:
                    out.pad(size)
                    out.add(raw)

            return enc_numeric

        flat = None if f.is_string else self._flat_struct(f.type)

        def enc_list(out, value):
            n = len(value)
            if fixed >= 0:
                if n != fixed:
                    raise ValueError(f"field {name} needs {fixed} values, got {n}")
            else:
                out.pad(4)
                out.add(_U32.pack(n))
            if flat is not None and isinstance(value, np.ndarray):
                dtype, k = flat  # N x k numbers laid out as N messages of k fields: one copy, no objects
                arr = np.ascontiguousarray(value, dtype=dtype)
                if arr.shape != (n, k):
                    raise ValueError(f"field {name} needs an N x {k} array of {f.type}, got shape {arr.shape}")
                if n:
                    out.pad(dtype.itemsize)
                    out.add(memoryview(arr.reshape(-1)).cast("B"))
                return
            for item in value:
                elem(out, item)

        return enc_list

    def _flat_struct(self, type_name: str):
        """(dtype, k) when `type_name` is k scalars of one numeric type and nothing else
        (geometry_msgs/Point, std_msgs/ColorRGBA): a sequence of it is then one block of numbers,
        encoded from an N x k array without an object per element. None otherwise."""
        fields = self._defs[type_name].fields
        kinds = {f.type for f in fields}
        if (not fields or len(kinds) != 1 or any(f.array is not None or f.is_string or not f.is_primitive
                                                  for f in fields)):
            return None
        (kind,) = kinds
        return (_DTYPES[kind], len(fields)) if kind != "bool" else None

    def _element_encoder(self, f: Field) -> Encoder:
        if f.is_string:
            return _encode_string
        if f.is_primitive:
            fmt, size = PRIMITIVES[f.type]
            pack = struct.Struct("<" + fmt).pack

            def enc_scalar(out, value):
                if size > 1:
                    out.pad(size)
                out.add(pack(value))

            return enc_scalar
        nested = f.type
        return lambda out, value: self.encoder(nested)(out, value)


def _numeric_array_decoder(dtype: np.dtype, fixed: int) -> Decoder:
    size = dtype.itemsize

    def dec(buf, pos):
        if fixed >= 0:
            n = fixed
        else:
            pos = (pos + 3) & -4
            (n,) = _U32.unpack_from(buf, pos)
            pos += 4
        if n:
            pos = (pos + size - 1) & -size
            end = pos + n * size
            if end > len(buf):
                raise CdrError(f"array of {n} x {dtype} runs past the end of the message")
            arr = np.frombuffer(buf, dtype=dtype, count=n, offset=pos)
            return arr, end
        return np.empty(0, dtype=dtype), pos

    return dec


def _decode_string(buf, pos):
    pos = (pos + 3) & -4
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if n <= 1:
        return "", pos + n
    end = pos + n
    if end > len(buf):
        raise CdrError(f"string of {n} bytes runs past the end of the message")
    return str(buf[pos:end - 1], "utf-8"), end


def _encode_string(out, value):
    raw = value.encode("utf-8")
    out.pad(4)
    out.add(_U32.pack(len(raw) + 1))
    out.add(raw + b"\0")
