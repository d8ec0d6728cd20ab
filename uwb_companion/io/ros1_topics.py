"""ros1 topics from one field specification each: schema text, struct formats, codecs.

Stage: pure helper of the topic modules in ``io/topics/`` (no I/O, clocks or threads). A
``Ros1Spec`` lists a topic's fields in wire order (ros1 primitive type, shape, variable length,
presence bit); from it ``Ros1Codec`` derives, once when it is built (at import of the topic's
module):

* the ``ros1msg`` schema text embedded in the recording (the comment, then one line a field:
  ``float64[9] covariance_m2``, ``uint8[] payload``);
* the ``struct`` formats (little-endian, no padding, as ros1 lays them out): the payload of a
  fixed-size topic, the fixed prefix, and per shape of the variable-length fields the payload
  and the whole MCAP Message record (``mcap_wire.MESSAGE_HEAD`` then the payload);
* the reference encoder ``encode(*fields)`` (parameters: the fields in wire order, by position
  or name; ``present`` is computed from which fields are ``None``) and the decoder
  ``decode(data) -> dict``, generated as Python source once per topic and compiled, so a
  message costs one ``struct`` call and one dict display, as hand-written code would.

Decoding gives the dicts the JSON format (format 1) of the same topic gives: non-finite floats
``None`` (JSON's ``null``), a ``(3, 3)`` matrix as 3 rows, ``uint8[]`` in hex, a field with a
presence bit ``None`` when the bit is clear (the bits are one ``uint8 present`` field, not in
the dict). A field ``since`` a later format may be missing at the end of older records (it
decodes as absent). The decoder raises only ``DecodeError``.

Wire layout of ros1: scalars little-endian; ``T[n]`` n items; ``T[]`` a ``uint32`` count then
the items; ``string`` a ``uint32`` byte length then UTF-8. Variable-length fields come last here
(the codecs of the hot topics read the fixed part with one ``struct`` call).
"""

from __future__ import annotations

import builtins
import dataclasses
import keyword
import math
import struct
from collections.abc import Callable
from typing import Any, Final

import numpy as np

from uwb_companion.errors import DecodeError
from uwb_companion.io.mcap_wire import MESSAGE_HEAD

__all__ = ["Ros1Codec", "Ros1Field", "Ros1Spec"]

_PRIMITIVES: Final = {
    "bool": "?",
    "int8": "b",
    "uint8": "B",
    "int16": "h",
    "uint16": "H",
    "int32": "i",
    "uint32": "I",
    "int64": "q",
    "uint64": "Q",
    "float32": "f",
    "float64": "d",
}
_FLOATS: Final = frozenset({"float32", "float64"})
_CACHE_LIMIT: Final = 1024  # struct shapes kept per topic (then: compiled each time)


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Ros1Field:
    """One field of a ros1 message, in wire order.

    ``shape``: ``()`` a scalar, ``(n,)`` a fixed array ``T[n]``, ``(r, c)`` a row-major matrix
    (``T[r*c]`` on the wire, rows when decoded). ``variable``: ``T[]`` (a count, then the
    items; ``uint8[]`` is bytes). ``present_bit``: the field is ``None`` (encoded as zeros or
    empty) unless this bit of the spec's ``present`` field is set. ``since_format``: records
    of older formats end before this field (only the last fields may have it)."""

    name: str
    type: str
    shape: tuple[int, ...] = ()
    variable: bool = False
    present_bit: int | None = None
    since_format: int | None = None

    def __post_init__(self) -> None:
        if (
            not self.name.isidentifier()
            or keyword.iskeyword(self.name)
            or self.name.startswith("_")
            or hasattr(builtins, self.name)
        ):
            raise ValueError(f"ros1 field {self.name!r}: not a plain identifier (nor a builtin)")
        if self.type not in _PRIMITIVES and self.type != "string":
            raise ValueError(f"ros1 field {self.name}: type {self.type!r} is not a primitive")
        if self.variable and self.shape:
            raise ValueError(f"ros1 field {self.name}: a variable array has no shape")
        if any(n < 1 for n in self.shape) or len(self.shape) > 2:
            raise ValueError(f"ros1 field {self.name}: shape {self.shape} (1 or 2 sizes >= 1)")
        if self.type == "string" and (self.shape or self.variable):
            raise ValueError(f"ros1 field {self.name}: arrays of strings are not supported")

    @property
    def count(self) -> int:
        """Items of a fixed field (1 for a scalar)."""
        return math.prod(self.shape)

    @property
    def sized(self) -> bool:
        """Whether the field's length is fixed (not ``T[]`` nor ``string``)."""
        return not self.variable and self.type != "string"

    def msg_line(self) -> str:
        """The field's line of the ``ros1msg`` text."""
        if self.variable:
            return f"{self.type}[] {self.name}"
        if self.shape:
            return f"{self.type}[{self.count}] {self.name}"
        return f"{self.type} {self.name}"


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Ros1Spec:
    """A ros1 topic: its schema name, the comment heading its ``ros1msg`` text (lines without
    ``#``), its fields in wire order, and the key order of the decoded dict (every field but
    ``present``; default: wire order)."""

    topic: str
    schema_name: str
    comment: tuple[str, ...]
    fields: tuple[Ros1Field, ...]
    keys: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"{self.topic}: duplicate field names {names}")
        seen_variable = False
        for f in self.fields:
            if not f.sized:
                seen_variable = True
            elif seen_variable:
                raise ValueError(f"{self.topic}: fixed field {f.name} after a variable one")
        tail = [f.since_format is not None for f in self.fields]
        if any(tail) and tail != sorted(tail):
            raise ValueError(f"{self.topic}: only the last fields may be 'since' a format")
        bits = [f for f in self.fields if f.present_bit is not None]
        if bits and "present" not in names:
            raise ValueError(f"{self.topic}: presence bits without a 'present' field")
        decoded = [n for n in names if not (n == "present" and bits)]
        if self.keys and sorted(self.keys) != sorted(decoded):
            raise ValueError(f"{self.topic}: keys {self.keys} are not the fields {decoded}")

    def msg_text(self) -> str:
        """The ``ros1msg`` schema text (UTF-8 in the file)."""
        head = "".join(f"# {line}\n" if line else "#\n" for line in self.comment)
        return head + "".join(f"{f.msg_line()}\n" for f in self.fields)

    def prefix_format(self, *, until_array: bool = False) -> str:
        """The ``struct`` format (no byte-order mark) of the leading fixed fields: every sized
        field, or with ``until_array`` the scalars before the first array."""
        out = []
        for f in self.fields:
            if not f.sized or (until_array and f.shape):
                break
            code = _PRIMITIVES[f.type]
            out.append(f"{f.count}{code}" if f.shape else code)
        return "".join(out)


def _decoded_expr(f: Ros1Field, ref: str, i: int, present: str) -> str:
    """Source of the decoded value of ``f``: read from ``h[i]`` (``h[i:j]``) for a sized field,
    from the local ``ref`` for a variable one."""
    if f.sized:
        if not f.shape:
            expr = f"_fin(h[{i}])" if f.type in _FLOATS else f"h[{i}]"
        elif len(f.shape) == 2 and f.type in _FLOATS:
            r, c = f.shape
            rows = ", ".join(f"_finite(h[{i + k * c}:{i + (k + 1) * c}])" for k in range(r))
            expr = f"[{rows}]"
        elif f.type in _FLOATS:
            expr = f"_finite(h[{i}:{i + f.count}])"
        else:
            expr = f"list(h[{i}:{i + f.count}])"
    elif f.type == "string":
        expr = ref
    elif f.type == "uint8":
        expr = f"bytes({ref}).hex()"
    elif f.type in _FLOATS:
        expr = f"_finite({ref})"
    else:
        expr = f"list({ref})"
    cond = []
    if f.since_format is not None:
        cond.append(f"{ref} is not None")
    if f.present_bit is not None:
        cond.append(f"{present} & {1 << f.present_bit}")
    if cond:
        expr = f"({expr} if {' and '.join(cond)} else None)"
    return expr


class Ros1Codec:
    """The formats and codecs derived from one ``Ros1Spec`` (built once; see the module
    docstring). ``payload`` is the payload ``struct`` of a fixed-size topic (``None`` with
    variable fields); ``structs(*counts)`` the ``(record, payload)`` structs of one shape of
    the variable fields (cached)."""

    def __init__(self, spec: Ros1Spec) -> None:
        self.spec = spec
        self.msg_text: Final = spec.msg_text()
        self.names: Final = tuple(f.name for f in spec.fields)
        has_bits = any(f.present_bit is not None for f in spec.fields)
        self.params: Final = tuple(n for n in self.names if not (has_bits and n == "present"))
        """The encoder's parameters: the fields in wire order (but a ``present`` field of
        presence bits, which it computes)."""
        self.head: Final = struct.Struct("<" + spec.prefix_format())
        self.variable: Final = tuple(f for f in spec.fields if not f.sized)
        self.payload: Final = None if self.variable else self.head
        self._structs: dict[tuple[int, ...], tuple[struct.Struct, struct.Struct]] = {}
        namespace: dict[str, Any] = {
            "_DecodeError": DecodeError,
            "_struct_error": struct.error,
            "_unpack_from": struct.unpack_from,
            "_u32": struct.Struct("<I"),
            "_head": self.head,
            "_structs": self.structs,
            "_fin": _fin,
            "_finite": _finite,
            "_asarray": np.asarray,
            "_f8": np.float64,
        }
        source = self._decoder_source() + "\n" + self._encoder_source()
        exec(compile(source, f"<ros1 codec {spec.topic}>", "exec"), namespace)
        self.decode: Callable[[bytes], dict[str, Any]] = namespace["decode"]
        self.encode: Callable[..., bytes] = namespace["encode"]
        self.source: Final = source  # what was compiled (for a reader of a traceback)

    def structs(self, *counts: int) -> tuple[struct.Struct, struct.Struct]:
        """``(record, payload)`` structs for these item counts of the variable fields (in
        order; a string's count is its UTF-8 length)."""
        s = self._structs.get(counts)
        if s is None:
            if len(counts) != len(self.variable):
                raise ValueError(f"{self.spec.topic}: {len(counts)} counts for {self.variable}")
            body = self.spec.prefix_format() + "".join(
                f"I{n}s" if f.type in ("uint8", "string") else f"I{n}{_PRIMITIVES[f.type]}"
                for f, n in zip(self.variable, counts, strict=True)
            )
            s = (struct.Struct(MESSAGE_HEAD.format + body), struct.Struct("<" + body))
            if len(self._structs) < _CACHE_LIMIT:
                self._structs[counts] = s
        return s

    def record_head(self, *, until_array: bool = True) -> struct.Struct:
        """The ``struct`` of an MCAP Message record's head followed by the payload's leading
        scalars (the batch encoders append the arrays themselves)."""
        return struct.Struct(MESSAGE_HEAD.format + self.spec.prefix_format(until_array=until_array))

    def _head_indices(self) -> dict[str, int]:
        out: dict[str, int] = {}
        i = 0
        for f in self.spec.fields:
            if not f.sized:
                break
            out[f.name] = i
            i += f.count
        return out

    def _decoder_source(self) -> str:
        spec = self.spec
        topic = spec.topic
        idx = self._head_indices()
        present = f"h[{idx['present']}]" if "present" in idx else "0"
        lines = ["def decode(data):", "    n = len(data)"]
        if not self.variable:
            lines += [
                f"    if n != {self.head.size}:",
                f"        raise _DecodeError(f'{topic} record of {{n}} bytes, expected "
                f"{self.head.size}')",
                "    h = _head.unpack(data)",
            ]
        else:
            lines += [
                "    try:",
                "        h = _head.unpack_from(data)",
                f"        o = {self.head.size}",
            ]
            for k, f in enumerate(self.variable):
                width = 1 if f.type in ("uint8", "string") else struct.calcsize(_PRIMITIVES[f.type])
                step = "" if width == 1 else f"{width} * "
                if f.type == "string":
                    read = f"bytes(data[o + 4 : o + 4 + c{k}]).decode('utf-8')"
                elif f.type == "uint8":
                    read = f"data[o + 4 : o + 4 + c{k}]"
                else:
                    read = f"_unpack_from(f'<{{c{k}}}{_PRIMITIVES[f.type]}', data, o + 4)"
                body = [
                    f"(c{k},) = _u32.unpack_from(data, o)",
                    f"v{k} = {read}",
                    f"o += 4 + {step}c{k}",
                ]
                if f.since_format is not None:
                    lines += [f"        v{k} = None", "        if o != n:"]
                    lines += [f"            {b}" for b in body]
                else:
                    lines += [f"        {b}" for b in body]
            errors = (
                "(_struct_error, UnicodeDecodeError)"
                if any(f.type == "string" for f in self.variable)
                else "_struct_error"
            )
            lines += [
                f"    except {errors} as exc:",
                f"        raise _DecodeError(f'{topic} record of {{n}} bytes is malformed: "
                "{exc}') from exc",
                "    if o != n:",
                f"        raise _DecodeError(f'{topic} record of {{n}} bytes, expected {{o}}')",
            ]
        var_ref = {f.name: f"v{k}" for k, f in enumerate(self.variable)}
        by_name = {f.name: f for f in spec.fields}
        has_bits = any(f.present_bit is not None for f in spec.fields)
        keys = spec.keys or tuple(n for n in self.names if not (has_bits and n == "present"))
        items = [
            f"        {k!r}: "
            f"{_decoded_expr(by_name[k], var_ref.get(k, ''), idx.get(k, 0), present)},"
            for k in keys
        ]
        lines += ["    return {", *items, "    }"]
        return "\n".join(lines) + "\n"

    def _encoder_source(self) -> str:
        spec = self.spec
        lines = [f"def encode({', '.join(self.params)}):"]
        args: list[str] = []
        has_bits = False
        for f in spec.fields:
            if f.name == "present" and any(g.present_bit is not None for g in spec.fields):
                args.append("present")
                continue
            x = f.name
            if f.present_bit is not None:
                has_bits = True
                lines.append(f"    if {x} is not None:")
                lines.append(f"        present |= {1 << f.present_bit}")
            if f.sized and not f.shape:
                conv = "bool" if f.type == "bool" else ("float" if f.type in _FLOATS else "")
                zero = "False" if f.type == "bool" else ("0.0" if f.type in _FLOATS else "0")
                val = f"{conv}({x})" if conv else x
                if f.present_bit is not None:
                    val = f"{zero} if {x} is None else {val}"
                if val != x:
                    lines.append(f"    {x} = {val}")
                args.append(x)
            elif f.sized:
                # C order, as the batch encoders' tobytes (inline: no helper call per field)
                args.append(
                    f"*_asarray({x}, dtype=_f8).reshape({f.count}).tolist()"
                    if f.type in _FLOATS
                    else f"*{x}"
                )
            elif f.type == "string":
                lines.append(f"    {x} = ({x} or '').encode('utf-8')")
                args += [f"len({x})", x]
            elif f.type == "uint8":
                lines.append(f"    {x} = b'' if {x} is None else bytes({x})")
                args += [f"len({x})", x]
            else:
                conv = "float" if f.type in _FLOATS else "int"
                lines.append(f"    {x} = () if {x} is None else tuple({conv}(v) for v in {x})")
                args += [f"len({x})", f"*{x}"]
        if has_bits:
            lines.insert(1, "    present = 0")
        if self.variable:
            ks = ", ".join(f"len({f.name})" for f in self.variable)
            lines.append(f"    return _structs({ks})[1].pack({', '.join(args)})")
        else:
            lines.append(f"    return _head.pack({', '.join(args)})")
        return "\n".join(lines) + "\n"


def _fin(v: float) -> float | None:
    return v if v - v == 0.0 else None


def _finite(values: Any) -> list[float | None]:
    """Non-finite -> ``None`` (JSON's ``null``; ``x - x`` is 0 only for finite ``x``)."""
    return [v if v - v == 0.0 else None for v in values]
