"""DroneCAN (UAVCAN v0) serialisation generated at start-up from the DSDL shipped in the ``dronecan`` package.

The DSDL is the one source of the DroneCAN profile, as the DBC is of the other: every data type id, data type
signature and field layout below is read from the definitions the ``dronecan`` package parses at import
(``dronecan.TYPENAMES``); nothing is copied by hand. The package itself is a test oracle, not a codec: building and
serialising one message through it costs hundreds of µs. ``Codec`` compiles, once per type, a pair of Python
functions that serialise a value to the payload bytes and back, with the DSDL's rules written out:

* the bit stream is filled most significant bit first; a primitive of ``n`` bits enters it as its little-endian
  bytes, the last one holding only the ``n mod 8`` most significant bits (DSDL "bit layout");
* ``saturated`` integers and floats are clamped to the type's range, ``truncated`` integers keep their low bits,
  ``truncated`` floats overflow to ±inf; float16 is rounded from float32 by libuavcan's conversion (the one the
  ``dronecan`` package uses) so both produce the same bits;
* a dynamic array carries a length prefix of ``ceil(log2(max + 1))`` bits, except the last field of the
  top-level type whose item is at least 8 bits long (tail array optimisation: its length is what is left);
  a union carries a tag of ``ceil(log2(fields))`` bits.

Values are plain Python: a compound is a ``dict`` of its fields (a missing field serialises as zero or empty, as
the ``dronecan`` package does), an array a ``list`` (a ``uint8`` array: ``bytes``), a union a ``dict`` of one
field. ``decode`` raises ``ValueError`` on a payload too short for its type or an array longer than its maximum;
it never looks at what follows the last field.

The equality with the ``dronecan`` package's own serialisation is proven on a corpus in
``tests/unit/test_dsdl_codec.py``.
"""

from __future__ import annotations

import binascii
import functools
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import dronecan
from dronecan import dsdl

#: The types the duav DroneCAN profile speaks (DSDL full names).
PROFILE_TYPES = (
    "uavcan.equipment.actuator.ArrayCommand",
    "uavcan.equipment.actuator.Status",
    "uavcan.equipment.ahrs.Solution",
    "uavcan.protocol.NodeStatus",
    "uavcan.protocol.GetNodeInfo",
    "uavcan.protocol.param.GetSet",
    "uavcan.protocol.param.ExecuteOpcode",
)

_F16_MAX = 65504.0
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")
_F64 = struct.Struct("<d")
_U64 = struct.Struct("<Q")
_E16 = struct.Struct("<e")
_U16 = struct.Struct("<H")
_MAGIC_F16 = _F32.unpack(_U32.pack(15 << 23))[0]  # 2**-112: float32 exponent to float16 exponent


def f16_bits(value: float) -> int:
    """The float16 bits of ``value``: rounded to float32 first, then libuavcan's float32 -> float16 conversion
    (round-half-up on the magnitude, overflow to infinity, NaN to 0x7FFF), the one the ``dronecan`` package and the
    autopilots use; the value must fit float32 (the saturated cast has clamped it)."""
    u = _U32.unpack(_F32.pack(value))[0]
    sign = u & 0x80000000
    u ^= sign
    if u >= 0x7F800000:  # inf or NaN
        out = 0x7FFF if u > 0x7F800000 else 0x7C00
    else:
        u &= 0xFFFFF000
        if u >= 113 << 23:  # the product stays a normal float32: scaling by 2**-112 is exact on the exponent
            u = u - (112 << 23) + 0x1000
        else:  # a float16 subnormal: float32 rounds the product
            u = _U32.unpack(_F32.pack(_F32.unpack(_U32.pack(u))[0] * _MAGIC_F16))[0] + 0x1000
        out = (min(u, 31 << 23) >> 13) & 0xFFFF
    return out | (sign >> 16)


def f16_value(bits: int) -> float:
    """The value of float16 ``bits`` (exact: every float16 is a float64)."""
    return float(_E16.unpack(_U16.pack(bits))[0])


def _f32_bits(value: float) -> int:
    return int(_U32.unpack(_F32.pack(value))[0])


def _f32_value(bits: int) -> float:
    return float(_F32.unpack(_U32.pack(bits))[0])


def _f64_bits(value: float) -> int:
    return int(_U64.unpack(_F64.pack(value))[0])


def _f64_value(bits: int) -> float:
    return float(_F64.unpack(_U64.pack(bits))[0])


def _le_terms(bitlen: int) -> list[tuple[int, int, int]]:
    """How the ``bitlen`` bits of a value sit in the stream (DSDL: its little-endian bytes, MSB first, the last
    byte partial): (shift in the value, width, shift in the stream field) per byte."""
    terms, k = [], 0
    while k * 8 < bitlen:
        width = min(8, bitlen - 8 * k)
        terms.append((8 * k, width, bitlen - 8 * k - width))
        k += 1
    return terms


def _to_stream(expr: str, bitlen: int) -> str:
    terms = _le_terms(bitlen)
    if len(terms) == 1:
        return expr
    return " | ".join(f"((({expr}) >> {a}) & {(1 << w) - 1}) << {b}" for a, w, b in terms)


def _from_stream(expr: str, bitlen: int) -> str:
    terms = _le_terms(bitlen)
    if len(terms) == 1:
        return expr
    return " | ".join(f"((({expr}) >> {b}) & {(1 << w) - 1}) << {a}" for a, w, b in terms)


def _length_bits(max_size: int) -> int:
    return math.ceil(math.log2(max_size + 1))


def _tag_bits(fields: int) -> int:
    return math.ceil(math.log2(fields))


class _Emitter:
    """Writes the Python source of one type's serialiser and deserialiser."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.n = 0

    def var(self, stem: str) -> str:
        self.n += 1
        return f"{stem}{self.n}"

    def put(self, depth: int, line: str) -> None:
        self.lines.append("    " * depth + line)

    # --- encode: ``x`` holds ``n`` stream bits so far ---------------------------------------------------------
    def enc(self, t: Any, expr: str, tao: bool, d: int) -> None:
        cat = t.category
        if cat == dsdl.Type.CATEGORY_VOID:
            self.put(d, f"x <<= {t.bitlen}; n += {t.bitlen}")
        elif cat == dsdl.Type.CATEGORY_PRIMITIVE:
            self._enc_primitive(t, expr, d)
        elif cat == dsdl.Type.CATEGORY_ARRAY:
            self._enc_array(t, expr, tao, d)
        else:
            self._enc_compound(t.fields, t.union, expr, tao, d)

    def _enc_primitive(self, t: Any, expr: str, d: int) -> None:
        b, (lo, hi) = t.bitlen, t.value_range
        r = self.var("r")
        self.put(d, f"{r} = {expr}")
        if t.kind == dsdl.PrimitiveType.KIND_BOOLEAN:
            self.put(d, f"{r} = 1 if {r} else 0")
        elif t.cast_mode == dsdl.PrimitiveType.CAST_MODE_SATURATED:  # NaN passes both comparisons
            self.put(d, f"if {r} > {hi!r}: {r} = {hi!r}")
            self.put(d, f"elif {r} < {lo!r}: {r} = {lo!r}")
        elif t.kind == dsdl.PrimitiveType.KIND_FLOAT:  # truncated float: overflow to infinity
            self.put(d, f"if {r} > {hi!r}: {r} = math.inf")
            self.put(d, f"elif {r} < {lo!r}: {r} = -math.inf")
        if t.kind == dsdl.PrimitiveType.KIND_FLOAT:
            self.put(d, f"{r} = { ({16: 'f16_bits', 32: '_f32_bits', 64: '_f64_bits'}[b]) }({r})")
        elif t.kind != dsdl.PrimitiveType.KIND_BOOLEAN:
            self.put(d, f"{r} &= {(1 << b) - 1}")  # two's complement of a negative; truncation
        self.put(d, f"x = (x << {b}) | {_to_stream(r, b)}; n += {b}")

    def _enc_array(self, t: Any, expr: str, tao: bool, d: int) -> None:
        item = t.value_type
        a, i = self.var("a"), self.var("i")
        self.put(d, f"{a} = {expr}")
        if t.mode == dsdl.ArrayType.MODE_STATIC:
            self.put(d, f"if len({a}) != {t.max_size}: raise ValueError('array needs {t.max_size} items')")
            for k in range(t.max_size):
                self.enc(item, f"{a}[{k}]", tao and k == t.max_size - 1, d)
            return
        self.put(d, f"if len({a}) > {t.max_size}: raise ValueError('array longer than {t.max_size}')")
        tail = tao and item.get_min_bitlen() >= 8
        if not tail:
            bits = _length_bits(t.max_size)
            self.put(d, f"x = (x << {bits}) | len({a}); n += {bits}")  # <= 8 bits: no byte order
        if tao and not tail:  # the last item keeps the tail optimisation
            self.put(d, f"for {i} in {a}[:-1]:")
            self.enc(item, i, False, d + 1)
            self.put(d, f"for {i} in {a}[-1:]:")
            self.enc(item, i, True, d + 1)
        else:
            self.put(d, f"for {i} in {a}:")
            self.enc(item, i, False, d + 1)

    def _enc_compound(self, fields: list[Any], union: bool, expr: str, tao: bool, d: int) -> None:
        v = self.var("v")
        self.put(d, f"{v} = {expr}")
        if union:
            (name_var, val_var) = self.var("k"), self.var("u")
            self.put(d, f"(({name_var}, {val_var}),) = {v}.items()")
            bits = _tag_bits(len(fields))
            for k, f in enumerate(fields):
                self.put(d, f"{'if' if k == 0 else 'elif'} {name_var} == {f.name!r}:")
                self.put(d + 1, f"x = (x << {bits}) | {k}; n += {bits}")
                self.enc(f.type, val_var, tao, d + 1)
            self.put(d, f"else: raise ValueError('no union field ' + repr({name_var}))")
            return
        last = len(fields) - 1
        for k, f in enumerate(fields):
            if f.type.category == dsdl.Type.CATEGORY_VOID:
                self.enc(f.type, "", False, d)
                continue
            default = (
                "b''"
                if f.type.category == dsdl.Type.CATEGORY_ARRAY and f.type.mode
                else (
                    "()"
                    if f.type.category == dsdl.Type.CATEGORY_ARRAY
                    else ("{}" if f.type.category == dsdl.Type.CATEGORY_COMPOUND else "0")
                )
            )
            if f.type.category == dsdl.Type.CATEGORY_ARRAY and not f.type.mode:  # static: zeros
                default = (
                    repr([0] * f.type.max_size)
                    if f.type.value_type.category == dsdl.Type.CATEGORY_PRIMITIVE
                    else repr([{}] * f.type.max_size)
                )
            self.enc(f.type, f"{v}.get({f.name!r}, {default})", tao and k == last, d)

    # --- decode: ``x`` is the payload as one integer of ``L`` bits, ``p`` bits consumed ------------------------
    def dec(self, t: Any, target: str, tao: bool, d: int) -> None:
        cat = t.category
        if cat == dsdl.Type.CATEGORY_VOID:
            self.put(d, f"p += {t.bitlen}")
        elif cat == dsdl.Type.CATEGORY_PRIMITIVE:
            r = self.var("r")
            self.put(d, f"p += {t.bitlen}; {r} = (x >> (L - p)) & {(1 << t.bitlen) - 1}")
            if t.bitlen > 8:
                self.put(d, f"{r} = {_from_stream(r, t.bitlen)}")
            self.put(d, f"{target} = {self._value(t, r)}")
        elif cat == dsdl.Type.CATEGORY_ARRAY:
            self._dec_array(t, target, tao, d)
        else:
            self._dec_compound(t.fields, t.union, target, tao, d)

    @staticmethod
    def _value(t: Any, r: str) -> str:
        b = t.bitlen
        if t.kind == dsdl.PrimitiveType.KIND_BOOLEAN:
            return f"bool({r})"
        if t.kind == dsdl.PrimitiveType.KIND_FLOAT:
            return f"{ {16: '_f16_of', 32: '_f32_of', 64: '_f64_of'}[b] }(_u{b}({r}))[0]"  # struct: the bits as IEEE
        if t.kind == dsdl.PrimitiveType.KIND_SIGNED_INT:
            return f"{r} - {1 << b} if {r} >> {b - 1} else {r}"
        return r

    def _dec_array(self, t: Any, target: str, tao: bool, d: int) -> None:
        item = t.value_type
        a, e = self.var("a"), self.var("e")
        is_bytes = (
            item.category == dsdl.Type.CATEGORY_PRIMITIVE
            and item.bitlen == 8
            and item.kind == dsdl.PrimitiveType.KIND_UNSIGNED_INT
        )
        self.put(d, f"{a} = []")
        if t.mode == dsdl.ArrayType.MODE_STATIC:
            for k in range(t.max_size):
                self.dec(item, e, tao and k == t.max_size - 1, d)
                self.put(d, f"{a}.append({e})")
        elif tao and item.get_min_bitlen() >= 8:
            self.put(d, "while L - p >= 8:")
            self.dec(item, e, False, d + 1)
            self.put(d + 1, f"{a}.append({e})")
            self.put(d, f"if len({a}) > {t.max_size}: raise ValueError('array longer than {t.max_size}')")
        else:
            bits, c, i = _length_bits(t.max_size), self.var("c"), self.var("i")
            self.put(d, f"p += {bits}; {c} = (x >> (L - p)) & {(1 << bits) - 1}")  # <= 8 bits: no byte order
            self.put(d, f"if {c} > {t.max_size}: raise ValueError('array longer than {t.max_size}')")
            self.put(d, f"for {i} in range({c} - 1 if {c} else 0):" if tao else f"for {i} in range({c}):")
            self.dec(item, e, False, d + 1)
            self.put(d + 1, f"{a}.append({e})")
            if tao:  # the last item keeps the tail optimisation
                self.put(d, f"if {c}:")
                self.dec(item, e, True, d + 1)
                self.put(d + 1, f"{a}.append({e})")
        self.put(d, f"{target} = bytes({a})" if is_bytes else f"{target} = {a}")

    def _dec_compound(self, fields: list[Any], union: bool, target: str, tao: bool, d: int) -> None:
        v = self.var("v")
        self.put(d, f"{v} = {{}}")
        if union:
            bits, tag = _tag_bits(len(fields)), self.var("t")
            self.put(d, f"p += {bits}; {tag} = (x >> (L - p)) & {(1 << bits) - 1}")
            for k, f in enumerate(fields):
                self.put(d, f"{'if' if k == 0 else 'elif'} {tag} == {k}:")
                e = self.var("e")
                self.dec(f.type, e, tao, d + 1)
                self.put(d + 1, f"{v}[{f.name!r}] = {e}")
            self.put(d, f"else: raise ValueError('union tag ' + str({tag}) + ' out of range')")
        else:
            last = len(fields) - 1
            for k, f in enumerate(fields):
                if f.type.category == dsdl.Type.CATEGORY_VOID:
                    self.dec(f.type, "", False, d)
                    continue
                e = self.var("e")
                self.dec(f.type, e, tao and k == last, d)
                self.put(d, f"{v}[{f.name!r}] = {e}")
        self.put(d, f"{target} = {v}")


_NAMESPACE = {
    "f16_bits": f16_bits,
    "f16_value": f16_value,
    "_f32_bits": _f32_bits,
    "_f32_value": _f32_value,
    "_f64_bits": _f64_bits,
    "_f64_value": _f64_value,
    "math": math,
    "_f16_of": _E16.unpack,
    "_u16": _U16.pack,
    "_f32_of": _F32.unpack,
    "_u32": _U32.pack,
    "_f64_of": _F64.unpack,
    "_u64": _U64.pack,
}


def _compile(
    fields: list[Any], union: bool, name: str
) -> tuple[Callable[[dict[str, Any]], bytes], Callable[[bytes | bytearray], dict[str, Any]], str]:
    enc = _Emitter()
    enc.put(0, "def encode(value):")
    enc.put(1, "x = 0; n = 0")
    enc._enc_compound(fields, union, "value", True, 1)
    enc.put(1, "pad = -n % 8")
    enc.put(1, "return (x << pad).to_bytes((n + pad) // 8, 'big')")
    dec = _Emitter()
    dec.put(0, "def decode(payload):")
    dec.put(1, "x = int.from_bytes(payload, 'big'); L = len(payload) * 8; p = 0")
    dec.put(1, "try:")
    dec._dec_compound(fields, union, "out", True, 2)
    dec.put(1, "except ValueError as exc:  # a negative shift: the payload ended inside a field")
    dec.put(2, f"raise ValueError({name + ': '!r} + str(exc)) from None")
    dec.put(1, "return out")
    source = "\n".join(enc.lines) + "\n\n\n" + "\n".join(dec.lines) + "\n"
    scope = dict(_NAMESPACE)
    exec(compile(source, f"<dsdl {name}>", "exec"), scope)  # the generated codec: source kept in Codec.source
    return scope["encode"], scope["decode"], source


@dataclass(frozen=True)
class Codec:
    """One DSDL struct (a message, or one side of a service): ``encode(dict) -> bytes``, ``decode(bytes) -> dict``
    (generated Python, ``source``)."""

    name: str
    encode: Callable[[dict[str, Any]], bytes]
    decode: Callable[[bytes | bytearray], dict[str, Any]]
    source: str


@dataclass(frozen=True)
class DataType:
    """A DroneCAN data type of the profile: its DSDL name, data type id, 64-bit signature, the transfer CRC's
    start value (CRC-16-CCITT of the signature, little-endian) and its codecs (a message has ``message``, a
    service ``request`` and ``response``)."""

    name: str
    data_type_id: int
    signature: int
    crc_seed: int
    is_service: bool
    message: Codec | None
    request: Codec | None
    response: Codec | None
    constants: dict[str, int | float]
    max_payload: int  # bytes (for a service: the longer side)


def _constants(t: Any) -> dict[str, int | float]:
    consts = t.request_constants + t.response_constants if t.kind == t.KIND_SERVICE else t.constants
    return {c.name: c.value for c in consts}


@functools.cache
def data_type(name: str) -> DataType:
    """The DataType of a DSDL full name, generated from the ``dronecan`` package's parsed definitions."""
    try:
        t = dronecan.TYPENAMES[name]
    except KeyError:
        raise KeyError(f"no DroneCAN data type {name!r} in the DSDL of the dronecan package") from None
    signature = t.get_data_type_signature()
    seed = binascii.crc_hqx(signature.to_bytes(8, "little"), 0xFFFF)
    short = name.rpartition(".")[2]
    if t.kind == t.KIND_SERVICE:
        req = Codec(name + ".Request", *_compile(t.request_fields, t.request_union, short + ".Request"))
        resp = Codec(name + ".Response", *_compile(t.response_fields, t.response_union, short + ".Response"))
        size = (max(t.get_max_bitlen_request(), t.get_max_bitlen_response()) + 7) // 8
        return DataType(name, t.default_dtid, signature, seed, True, None, req, resp, _constants(t), size)
    msg = Codec(name, *_compile(t.fields, t.union, short))
    return DataType(
        name, t.default_dtid, signature, seed, False, msg, None, None, _constants(t), (t.get_max_bitlen() + 7) // 8
    )


def constants(name: str) -> dict[str, int | float]:
    """The constants a DSDL type declares (also a type with no data type id, e.g. actuator.Command)."""
    try:
        return _constants(dronecan.TYPENAMES[name])
    except KeyError:
        raise KeyError(f"no DroneCAN data type {name!r} in the DSDL of the dronecan package") from None


@functools.cache
def profile() -> dict[str, DataType]:
    """Every data type of the profile by DSDL full name (generated once per process)."""
    return {name: data_type(name) for name in PROFILE_TYPES}


@functools.cache
def by_id() -> dict[tuple[int, bool], DataType]:
    """The profile's data types by (data type id, is a service)."""
    return {(t.data_type_id, t.is_service): t for t in profile().values()}
