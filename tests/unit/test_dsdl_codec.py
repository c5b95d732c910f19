"""The generated DroneCAN codec equals the ``dronecan`` package's own serialisation and transport.

Values are drawn from the DSDL itself (every primitive over its whole range and beyond it, where the cast
saturates or truncates; floats with NaN, infinities, subnormals and float16 rounding ties; every array length;
every union field), serialised by both, and the bytes compared; the bytes are decoded by both and the values
compared. Transfers are compared frame by frame (identifier, CRC, tail bytes over a transfer-id sequence), and a
corrupted multi-frame transfer is refused by both receivers.
"""

from __future__ import annotations

import math
from typing import Any

import dronecan
import pytest
from dronecan import dsdl as dronecan_dsdl
from dronecan import transport as dt
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.wire import dsdl, transfer

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PK = dronecan_dsdl.PrimitiveType


def _sides(name: str) -> list[tuple[str, dsdl.Codec, list[Any], bool, str | None]]:
    t = dronecan.TYPENAMES[name]
    dt_ = dsdl.data_type(name)
    if dt_.is_service:
        return [
            (name + ".Request", dt_.request, t.request_fields, t.request_union, "request"),  # type: ignore
            (name + ".Response", dt_.response, t.response_fields, t.response_union, "response"),
        ]
    return [(name, dt_.message, t.fields, t.union, None)]  # type: ignore[list-item]


SIDES = [side for name in dsdl.PROFILE_TYPES for side in _sides(name)]


# --- values drawn from the DSDL ---------------------------------------------------------------------------


def _float(bits: int) -> st.SearchStrategy[float]:
    if bits == 16:
        # float16 rounding ties and subnormals: exact float16 values and their midpoints, plus anything
        halves = st.integers(0, 0x7BFF).map(lambda b: dsdl.f16_value(b))
        ties = st.integers(0, 0x7BFE).map(lambda b: (dsdl.f16_value(b) + dsdl.f16_value(b + 1)) / 2)
        return st.one_of(
            st.floats(),
            halves,
            ties,
            ties.map(lambda v: -v),
            st.floats(-1e-4, 1e-4),
            st.floats(-70000.0, 70000.0),
            st.floats(width=32),
        )
    return st.floats()


def _primitive(t: Any) -> st.SearchStrategy[Any]:
    if t.kind == PK.KIND_BOOLEAN:
        return st.booleans()
    if t.kind == PK.KIND_FLOAT:
        return _float(t.bitlen)
    lo, hi = t.value_range
    span = 1 << t.bitlen
    return st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0]), st.integers(lo - span, hi + span))


def _strategy(t: Any) -> st.SearchStrategy[Any]:
    if t.category == dronecan_dsdl.Type.CATEGORY_PRIMITIVE:
        return _primitive(t)
    if t.category == dronecan_dsdl.Type.CATEGORY_ARRAY:
        item = t.value_type
        if t.mode == dronecan_dsdl.ArrayType.MODE_STATIC:
            return st.lists(_strategy(item), min_size=t.max_size, max_size=t.max_size)
        if (
            item.category == dronecan_dsdl.Type.CATEGORY_PRIMITIVE
            and item.bitlen == 8
            and item.kind == PK.KIND_UNSIGNED_INT
        ):
            return st.binary(max_size=t.max_size)
        return st.lists(_strategy(item), max_size=t.max_size)
    return _compound(t.fields, t.union)


def _compound(fields: list[Any], union: bool) -> st.SearchStrategy[dict[str, Any]]:
    named = [f for f in fields if f.type.category != dronecan_dsdl.Type.CATEGORY_VOID]
    if union:
        return st.one_of(*[st.fixed_dictionaries({f.name: _strategy(f.type)}) for f in named])
    return st.fixed_dictionaries({f.name: _strategy(f.type) for f in named})


# --- the dronecan package's side --------------------------------------------------------------------------


def _fill(obj: Any, fields: list[Any], value: dict[str, Any]) -> Any:
    for f in fields:
        if f.name not in value:
            continue
        v = value[f.name]
        cat = f.type.category
        if cat == dronecan_dsdl.Type.CATEGORY_PRIMITIVE:
            setattr(obj, f.name, v)
        elif cat == dronecan_dsdl.Type.CATEGORY_COMPOUND:
            if dt.is_union(obj):
                dt.switch_union_field(obj, f.name)
            _fill(dt.get_fields(obj)[f.name], f.type.fields, v)
        else:
            arr = getattr(obj, f.name)
            item = f.type.value_type
            if f.type.mode == dronecan_dsdl.ArrayType.MODE_STATIC:
                for k, x in enumerate(v):
                    if item.category == dronecan_dsdl.Type.CATEGORY_COMPOUND:
                        _fill(arr[k], item.fields, x)
                    else:
                        arr[k] = x
            else:
                if dt.is_union(obj):
                    dt.switch_union_field(obj, f.name)
                for x in v:
                    if item.category == dronecan_dsdl.Type.CATEGORY_COMPOUND:
                        arr.append(_fill(arr.new_item(), item.fields, x))
                    else:
                        arr.append(x)
    return obj


def _theirs(name: str, mode: str | None, fields: list[Any], value: dict[str, Any]) -> Any:
    t = dronecan.TYPENAMES[name.removesuffix(".Request").removesuffix(".Response")]
    obj = t.Request() if mode == "request" else t.Response() if mode == "response" else t()
    return _fill(obj, fields, value)


def _as_dict(obj: Any, fields: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    names = [f for f in fields if f.type.category != dronecan_dsdl.Type.CATEGORY_VOID]
    if dt.is_union(obj):
        names = [f for f in names if f.name == (dt.get_active_union_field(obj) or names[0].name)]
    for f in names:
        cat = f.type.category
        if cat == dronecan_dsdl.Type.CATEGORY_PRIMITIVE:
            out[f.name] = getattr(obj, f.name)
        elif cat == dronecan_dsdl.Type.CATEGORY_COMPOUND:
            out[f.name] = _as_dict(dt.get_fields(obj)[f.name], f.type.fields)
        else:
            item = f.type.value_type
            arr = dt.get_fields(obj)[f.name]
            if item.category == dronecan_dsdl.Type.CATEGORY_COMPOUND:
                out[f.name] = [_as_dict(x, item.fields) for x in arr]
            elif item.bitlen == 8 and item.kind == PK.KIND_UNSIGNED_INT:
                out[f.name] = bytes(arr)
            else:
                out[f.name] = list(arr)
    return out


def _same(a: Any) -> Any:
    """NaN made comparable."""
    if isinstance(a, float) and math.isnan(a):
        return "NaN"
    if isinstance(a, dict):
        return {k: _same(v) for k, v in a.items()}
    if isinstance(a, list):
        return [_same(v) for v in a]
    return a


def _payload_of(obj: Any) -> bytes:
    bits = obj._pack(tao=True)
    return bytes(dt.bytes_from_bits(bits + "0" * (-len(bits) % 8)))


# --- serialisation ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "codec", "fields", "union", "mode"), SIDES, ids=[s[0] for s in SIDES])
def test_serialisation_equals_dronecan(
    name: str, codec: dsdl.Codec, fields: list[Any], union: bool, mode: str | None
) -> None:
    @SETTINGS
    @given(_compound(fields, union))
    def check(value: dict[str, Any]) -> None:
        theirs = _theirs(name, mode, fields, value)
        payload = codec.encode(value)
        assert payload == _payload_of(theirs)
        ours = codec.decode(payload)
        back = _theirs(name, mode, fields, {})
        back._unpack(dt.bits_from_bytes(bytearray(payload)), True)
        assert _same(ours) == _same(_as_dict(back, fields))
        assert codec.encode(ours) == payload  # decoded values serialise to the same bytes

    check()


def test_float16_conversion_equals_libuavcan_on_every_float16_and_every_midpoint() -> None:
    for bits in range(0x7C00):  # every finite non-negative float16, and the point half way to the next
        v = dsdl.f16_value(bits)
        assert dsdl.f16_bits(v) == dt.f16_from_f32(v) == bits
        assert dsdl.f16_bits(-v) == dt.f16_from_f32(-v)
        mid = (v + dsdl.f16_value(bits + 1)) / 2
        assert dsdl.f16_bits(mid) == dt.f16_from_f32(mid)
        assert dsdl.f16_value(bits) == dt.f32_from_f16(bits)
    assert dsdl.f16_bits(math.nan) == dt.f16_from_f32(math.nan) == 0x7FFF
    assert dsdl.f16_bits(math.inf) == 0x7C00


def test_the_data_types_come_from_the_dsdl() -> None:
    for name in dsdl.PROFILE_TYPES:
        t = dronecan.TYPENAMES[name]
        ours = dsdl.data_type(name)
        assert (ours.data_type_id, ours.signature, ours.crc_seed) == (
            t.default_dtid,
            t.get_data_type_signature(),
            t.base_crc,
        )
    assert dsdl.data_type("uavcan.equipment.actuator.ArrayCommand").constants == {}
    assert dsdl.data_type("uavcan.protocol.param.ExecuteOpcode").constants["OPCODE_ERASE"] == 1


def test_a_truncated_payload_is_refused() -> None:
    codec = dsdl.data_type("uavcan.equipment.ahrs.Solution").message
    payload = codec.encode({"orientation_xyzw": [0.0, 0.0, 0.1, 0.99], "angular_velocity": [0.0, 0.0, 0.5]})
    with pytest.raises(ValueError, match="Solution"):
        codec.decode(payload[:10])


# --- transport --------------------------------------------------------------------------------------------


@SETTINGS
@given(
    st.sampled_from([n for n in dsdl.PROFILE_TYPES if not dsdl.data_type(n).is_service]),
    st.data(),
    st.integers(0, 31),
    st.integers(1, 127),
    st.integers(0, 31),
    st.integers(1, 6),
)
def test_message_transfers_equal_dronecan(
    name: str, data: st.DataObject, priority: int, source: int, first_tid: int, count: int
) -> None:
    """A sequence of transfers (transfer ids counting modulo 32 from ``first_tid``): identical frames, and each
    transfer is decoded by dronecan's transport and DSDL code to the values it was made of."""
    t = dronecan.TYPENAMES[name]
    ours = dsdl.data_type(name)
    rx = transfer.Reassembler({(ours.data_type_id, False): ours.crc_seed})
    for k in range(count):
        value = data.draw(_compound(t.fields, t.union))
        tid = (first_tid + k) % 32
        payload = ours.message.encode(value)  # type: ignore[union-attr]
        can_id = transfer.message_id(priority, ours.data_type_id, source)
        frames = transfer.frames(payload, tid, ours.crc_seed)
        theirs = dt.Transfer(
            transfer_id=tid,
            source_node_id=source,
            transfer_priority=priority,
            payload=_theirs(name, None, t.fields, value),
        ).to_frames()
        assert [(f.message_id, bytes(f.bytes)) for f in theirs] == [(can_id, f) for f in frames]
        got = dt.Transfer()
        got.from_frames([dt.Frame(can_id, f) for f in frames])
        assert (got.data_type_id, got.source_node_id, got.transfer_id) == (ours.data_type_id, source, tid)
        assert _same(_as_dict(got.payload, t.fields)) == _same(ours.message.decode(payload))  # type: ignore
        results = [rx.feed(can_id, f) for f in frames]
        assert results[:-1] == [None] * (len(frames) - 1)
        done = results[-1]
        assert isinstance(done, transfer.Transfer) and done.payload == payload and done.transfer_id == tid
        assert done.frames == len(frames) and done.header.source == source


@SETTINGS
@given(st.integers(1, 127), st.integers(1, 127), st.booleans(), st.integers(0, 31), st.data())
def test_service_transfers_equal_dronecan(source: int, dest: int, request: bool, tid: int, data: st.DataObject) -> None:
    name = data.draw(st.sampled_from([n for n in dsdl.PROFILE_TYPES if dsdl.data_type(n).is_service]))
    t = dronecan.TYPENAMES[name]
    ours = dsdl.data_type(name)
    fields, union = (t.request_fields, t.request_union) if request else (t.response_fields, t.response_union)
    value = data.draw(_compound(fields, union))
    codec = ours.request if request else ours.response
    payload = codec.encode(value)  # type: ignore[union-attr]
    can_id = transfer.service_id(transfer.PRIORITY_MEDIUM, ours.data_type_id, request, dest, source)
    theirs = dt.Transfer(
        transfer_id=tid,
        source_node_id=source,
        dest_node_id=dest,
        transfer_priority=transfer.PRIORITY_MEDIUM,
        service_not_message=True,
        request_not_response=request,
        payload=_theirs(name, "request" if request else "response", fields, value),
    ).to_frames()
    frames = transfer.frames(payload, tid, ours.crc_seed)
    assert [(f.message_id, bytes(f.bytes)) for f in theirs] == [(can_id, f) for f in frames]
    header = transfer.Header.of(can_id)
    assert (header.is_service, header.request, header.dest, header.source, header.data_type_id) == (
        True,
        request,
        dest,
        source,
        ours.data_type_id,
    )


def _array_command_frames(tid: int) -> tuple[int, list[bytes]]:
    ac = dsdl.data_type("uavcan.equipment.actuator.ArrayCommand")
    payload = ac.message.encode(
        {
            "commands": [  # type: ignore[union-attr]
                {"actuator_id": k, "command_type": 1, "command_value": 0.1 * k - 0.15} for k in range(4)
            ]
        }
    )
    return transfer.message_id(transfer.PRIORITY_HIGH, ac.data_type_id, 20), transfer.frames(payload, tid, ac.crc_seed)


def _receiver() -> transfer.Reassembler:
    return transfer.Reassembler({(t.data_type_id, t.is_service): t.crc_seed for t in dsdl.profile().values()})


@SETTINGS
@given(st.integers(0, 31), st.data())
def test_a_corrupted_multi_frame_transfer_is_refused_by_both(tid: int, data: st.DataObject) -> None:
    """Any one to sixteen payload bits flipped (the tail bytes left intact): both receivers refuse the transfer
    on its CRC (CRC-16-CCITT detects every burst of up to 16 bits)."""
    can_id, frames = _array_command_frames(tid)
    assert len(frames) == 3
    k = data.draw(st.integers(0, len(frames) - 1))
    pos = data.draw(st.integers(0, len(frames[k]) - 2))
    burst = data.draw(st.integers(1, 0xFFFF))
    corrupted = [bytearray(f) for f in frames]
    word = int.from_bytes(corrupted[k][:-1], "big") ^ (burst << max(0, 8 * (len(frames[k]) - 1 - pos) - 16))
    corrupted[k][:-1] = (word & ((1 << 8 * (len(frames[k]) - 1)) - 1)).to_bytes(len(frames[k]) - 1, "big")
    if corrupted[k] == bytearray(frames[k]):
        return
    with pytest.raises(dt.TransferError, match="CRC"):
        dt.Transfer().from_frames([dt.Frame(can_id, f) for f in corrupted])
    rx = _receiver()
    results = [rx.feed(can_id, f) for f in corrupted]
    assert results[-1] == transfer.Dropped(can_id, transfer.TransferFault.CRC_MISMATCH)


def test_toggle_transfer_id_and_start_faults_are_refused_by_both() -> None:
    can_id, frames = _array_command_frames(7)
    bad_toggle = [frames[0], frames[1][:-1] + bytes((frames[1][-1] ^ transfer.TOGGLE,)), frames[2]]
    bad_tid = [frames[0], frames[1][:-1] + bytes(((frames[1][-1] & ~0x1F) | 8,)), frames[2]]
    for broken, fault in ((bad_toggle, transfer.TransferFault.TOGGLE), (bad_tid, transfer.TransferFault.TRANSFER_ID)):
        with pytest.raises(dt.TransferError):
            dt.Transfer().from_frames([dt.Frame(can_id, f) for f in broken])
        rx = _receiver()
        assert [rx.feed(can_id, f) for f in broken][1] == transfer.Dropped(can_id, fault)
    rx = _receiver()
    assert rx.feed(can_id, frames[1]) == transfer.Dropped(can_id, transfer.TransferFault.NO_START)
    # a lost middle frame: the end frame's toggle gives it away
    assert rx.feed(can_id, frames[0]) is None
    assert rx.feed(can_id, frames[2]) == transfer.Dropped(can_id, transfer.TransferFault.TOGGLE)
    # and the receiver recovers on the next transfer
    _, again = _array_command_frames(8)
    assert [type(rx.feed(can_id, f)).__name__ for f in again] == ["NoneType", "NoneType", "Transfer"]
