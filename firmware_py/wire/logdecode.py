"""Decode a CAN log (anything ``can.LogReader`` reads: candump .log, .asc, .blf, ...).

Every frame goes through one fresh ``codec.Decoder``, in log order, so the E2E
verdict of a frame depends on the frames before it exactly as on the live bus.
Verdict strings: ``"ok"``, ``"ok (n lost)"`` or the ``RejectReason`` name.
For rejected frames of a known id, ``fields`` holds a best-effort raw cantools
decode (physical values, no validation) to help debugging; otherwise ``{}``.

29-bit data frames are read as DroneCAN (the profile's types, ``firmware_py.wire.dsdl``): the frame that ends a
transfer carries its DSDL name, its decoded fields and ``"ok"`` (or the transport's fault: ``TOGGLE``,
``CRC_MISMATCH``, ...); the frames before it in the transfer say ``"in transfer"``; a 29-bit frame of no type of
the profile stays ``EXTENDED_ID``, as the DBC decoder calls it (a multi-frame transfer of an unknown type cannot
even be checked: its signature is unknown).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import can

from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Decoder, DecodeResult, specs_by_id
from firmware_py.wire.logread import CanLog


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One log row: time (s, as logged), arbitration id, DBC name or None, fields, verdict."""

    timestamp: float
    frame_id: int
    name: str | None
    fields: dict[str, Any]
    verdict: str
    data: bytes


def _field_value(value: Any) -> Any:
    if isinstance(value, Enum):
        return value.name if value.name is not None else int(value.value)
    return value


def _fields(result: DecodeResult, frame: can.Message) -> dict[str, Any]:
    if isinstance(result, Accepted):
        return {f.name: _field_value(getattr(result.message, f.name)) for f in dataclasses.fields(result.message)}
    if frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame:
        return {}
    try:
        return dict(dbc.database().decode_message(frame.arbitration_id, bytes(frame.data)))
    except Exception:
        return {}


def _verdict(result: DecodeResult) -> str:
    if isinstance(result, Accepted):
        return "ok" if result.lost_frames == 0 else f"ok ({result.lost_frames} lost)"
    return result.reason.name


class _DroneCan:
    """The DroneCAN side of ``decode_frames``: transfers reassembled per identifier, payloads decoded."""

    def __init__(self) -> None:
        from firmware_py.wire import dsdl, transfer

        self.transfer = transfer
        self.types = {(t.data_type_id, t.is_service): t for t in dsdl.profile().values()}
        self.rx = transfer.Reassembler({k: t.crc_seed for k, t in self.types.items()})

    def row(self, frame: can.Message) -> DecodedFrame:
        transfer = self.transfer
        header = transfer.Header.of(frame.arbitration_id)
        t = self.types.get((header.data_type_id, header.is_service))
        if t is None:
            return DecodedFrame(
                float(frame.timestamp), frame.arbitration_id, None, {}, "EXTENDED_ID", bytes(frame.data)
            )
        name = t.name.rpartition(".")[2] + (
            "" if not header.is_service else ".Request" if header.request else ".Response"
        )
        got = self.rx.feed(frame.arbitration_id, bytes(frame.data))
        fields: dict[str, Any] = {}
        if got is None:
            verdict = "in transfer"
        elif isinstance(got, transfer.Dropped):
            verdict = got.fault.name
        else:
            codec = t.message if not header.is_service else t.request if header.request else t.response
            try:
                fields = {"source": header.source, "transfer_id": got.transfer_id, **codec.decode(got.payload)}  # type: ignore[union-attr]
                verdict = "ok"
            except ValueError:
                verdict = "MALFORMED"
        return DecodedFrame(float(frame.timestamp), frame.arbitration_id, name, fields, verdict, bytes(frame.data))


def decode_frames(frames: Iterable[can.Message]) -> list[DecodedFrame]:
    """Run ``frames`` through a fresh ``Decoder`` (29-bit data frames: DroneCAN); one row per frame."""
    decoder = Decoder()
    dronecan: _DroneCan | None = None
    rows = []
    for frame in frames:
        if frame.is_extended_id and not frame.is_error_frame and not frame.is_remote_frame:
            dronecan = dronecan or _DroneCan()
            rows.append(dronecan.row(frame))
            continue
        result = decoder.decode_can(frame)
        spec = None if frame.is_extended_id else specs_by_id().get(frame.arbitration_id)
        rows.append(
            DecodedFrame(
                timestamp=float(frame.timestamp),
                frame_id=frame.arbitration_id,
                name=spec.name if spec else None,
                fields=_fields(result, frame),
                verdict=_verdict(result),
                data=bytes(frame.data),
            )
        )
    return rows


def decode_log(path: str | Path) -> tuple[list[DecodedFrame], CanLog]:
    """Decode every readable frame of a log; the ``CanLog`` says what was skipped (``ValueError``: unreadable)."""
    log = CanLog(Path(path))
    return decode_frames(log), log


def _fmt_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, tuple):
        return "(" + ", ".join(_fmt_value(v) for v in value) + ")"
    return str(value)


def format_rows(rows: list[DecodedFrame]) -> str:
    """Human-readable text, one line per frame, plus a verdict summary."""
    lines = []
    for r in rows:
        fields = " ".join(f"{k}={_fmt_value(v)}" for k, v in r.fields.items())
        lines.append(f"{r.timestamp:17.6f}  {r.frame_id:03X}  {r.name or '?':<13} {r.verdict:<14} {fields}".rstrip())
    counts: dict[str, int] = {}
    for r in rows:
        key = "ok" if r.verdict.startswith("ok") else r.verdict
        counts[key] = counts.get(key, 0) + 1
    summary = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))
    lines.append(f"{len(rows)} frames" + (f" ({summary})" if summary else ""))
    return "\n".join(lines) + "\n"
