"""The CAN contract: ``dbc/duav.dbc`` is the single source of truth.

Everything else (resolutions, ranges, E2E data-ID lists, the layout table in
``docs/can-contract.md``) is *read* from the DBC here, never typed twice.

* ``DBC_PATH`` defaults to ``<repo>/dbc/duav.dbc``; the environment variable
  ``DUAV_DBC`` overrides it (read once, at import).
* E2E (AUTOSAR Profile 2) protection is declared per message by the DBC message
  attribute ``E2EDataIDs``: 16 comma-separated integers 0..255, DataID[k] used
  when the alive counter is k.  Rule used to choose them:
  ``DataID[k] = (frame_id + 17*k) mod 256``: the 16 entries of one list are
  distinct (17 is odd and 17*15 < 256) and, because the low bytes of the
  protected frame ids differ, two messages never share a DataID for the same
  counter value, so a frame received under the wrong identifier fails its CRC.
  Messages without the attribute (the two status messages) are unprotected.
* ``quantise(value, scale, offset)`` reproduces exactly what a cantools
  encode + decode does to a float (``LinearConversion``): raw =
  round((value - offset) / scale) with round-half-even, decoded = raw * scale +
  offset.  ``np.round`` is also half-even, so the function is vectorisable and
  bit-identical (tested).  The control core uses it to simulate the bus
  quantisation without packing frames.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from pathlib import Path

import cantools
import numpy as np
import numpy.typing as npt
from cantools.database.can import Database, Message, Signal

from firmware_py.quantise import quantise  # re-exported: the codec's rounding, shared with the simulator

_DEFAULT_DBC = Path(__file__).resolve().parent.parent / "dbc" / "duav.dbc"
DBC_PATH: Path = Path(os.environ.get("DUAV_DBC", str(_DEFAULT_DBC)))
E2E_ATTRIBUTE = "E2EDataIDs"
E2E_LENGTH_BYTES = 8
#: Largest accepted alive-counter step (AUTOSAR Profile 2 MaxDeltaCounter); see codec.
MAX_DELTA_COUNTER = 3


@functools.cache
def load_database(path: Path | None = None) -> Database:
    """Load (once per path) the DBC with ``strict=True`` (overlaps, ranges checked)."""
    return cantools.database.load_file(str(path or DBC_PATH), strict=True)  # type: ignore[return-value]


def message(name: str) -> Message:
    """The cantools message called ``name``."""
    return load_database().get_message_by_name(name)


def signal(message_name: str, signal_name: str) -> Signal:
    """The cantools signal ``signal_name`` of message ``message_name``."""
    return message(message_name).get_signal_by_name(signal_name)


def crc_signal(message_name: str) -> str:
    """Name of the E2E CRC signal of a protected message (``<MESSAGE>_CRC``)."""
    return f"{message_name}_CRC"


def counter_signal(message_name: str) -> str:
    """Name of the E2E alive counter signal of a protected message (``<MESSAGE>_COUNTER``)."""
    return f"{message_name}_COUNTER"


@functools.cache  # the DBC is read once per process; the codec asks on every frame
def _e2e_attribute(message_name: str) -> str:
    attrs = message(message_name).dbc.attributes  # type: ignore[union-attr]
    return str(attrs[E2E_ATTRIBUTE].value) if E2E_ATTRIBUTE in attrs else ""


def is_e2e_protected(message_name: str) -> bool:
    """True if the DBC gives the message an ``E2EDataIDs`` list."""
    return _e2e_attribute(message_name).strip() != ""


def parse_data_ids(text: str) -> bytes:
    """Parse an ``E2EDataIDs`` attribute value: exactly 16 integers 0..255."""
    values = [int(part) for part in text.split(",")]
    if len(values) != 16 or not all(0 <= v <= 255 for v in values):
        raise ValueError(f"E2EDataIDs must be 16 integers 0..255, got {text!r}")
    return bytes(values)


@functools.cache
def e2e_data_ids(message_name: str) -> bytes:
    """The 16-entry E2E Profile 2 DataID list of a protected message (``ValueError`` if none)."""
    text = _e2e_attribute(message_name)
    if not text.strip():
        raise ValueError(f"message {message_name} is not E2E protected (no {E2E_ATTRIBUTE})")
    return parse_data_ids(text)


def signal_resolution(message_name: str, signal_name: str) -> float:
    """The DBC scale (physical units per raw LSB) of a signal."""
    return float(signal(message_name, signal_name).scale)


def signal_limits(message_name: str, signal_name: str) -> tuple[float, float]:
    """The DBC ``[min|max]`` of a signal in physical units."""
    sig = signal(message_name, signal_name)
    assert sig.minimum is not None and sig.maximum is not None, f"{signal_name} lacks min/max"
    return float(sig.minimum), float(sig.maximum)


def saturate_signal(message_name: str, signal_name: str, value: float) -> float:
    """Clip ``value`` to the DBC ``[min, max]`` of a signal (for senders that must saturate)."""
    lo, hi = signal_limits(message_name, signal_name)
    return min(max(value, lo), hi)


def quantise_signal(
    message_name: str, signal_name: str, value: npt.ArrayLike
) -> npt.NDArray[np.float64] | float:
    """``quantise`` with the scale and offset of a DBC signal."""
    sig = signal(message_name, signal_name)
    return quantise(value, float(sig.scale), float(sig.offset))


def _bytes_of(sig: Signal) -> str:
    first, last = sig.start // 8, (sig.start + sig.length - 1) // 8
    return str(first) if first == last else f"{first}..{last}"


def _fmt(x: float | None) -> str:
    return "" if x is None else f"{x:g}"


def markdown_layout() -> str:
    """Markdown tables (overview + per-message bit layout) generated from the DBC."""
    db = load_database()
    lines = [
        "| id | message | sender | receivers | DLC | cycle (ms) | E2E DataIDs (counter 0..15) |",
        "|---|---|---|---|---|---|---|",
    ]
    for msg in db.messages:
        receivers = sorted({r for s in msg.signals for r in s.receivers})
        ids = ",".join(str(b) for b in e2e_data_ids(msg.name)) if is_e2e_protected(msg.name) else "none"
        lines.append(
            f"| 0x{msg.frame_id:03X} | `{msg.name}` | {', '.join(msg.senders)} | {', '.join(receivers)} "
            f"| {msg.length} | {msg.cycle_time} | {ids} |"
        )
    for msg in db.messages:
        lines += [
            "",
            f"### 0x{msg.frame_id:03X} `{msg.name}`",
            "",
            str(msg.comment or ""),
            "",
            "| signal | start bit | length | bits | bytes | signed | scale | unit | min | max "
            "| values / comment |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for sig in sorted(msg.signals, key=lambda s: s.start):
            note = (
                ", ".join(f"{k}={v}" for k, v in sig.choices.items())
                if sig.choices
                else str(sig.comment or "")
            )
            lines.append(
                f"| `{sig.name}` | {sig.start} | {sig.length} | {sig.start}..{sig.start + sig.length - 1} "
                f"| {_bytes_of(sig)} | {'yes' if sig.is_signed else 'no'} | {sig.scale:g} | {sig.unit or ''} "
                f"| {_fmt(sig.minimum)} | {_fmt(sig.maximum)} | {note} |"
            )
    return "\n".join(lines) + "\n"


_INTRO = """\
# duav CAN contract

<!-- Generated by `python -m firmware_py.contract --markdown > docs/can-contract.md`
     from dbc/duav.dbc. Do not edit by hand. -->

Source of truth: [`dbc/duav.dbc`](../dbc/duav.dbc). Classical CAN 2.0A, 11-bit identifiers,
DLC 8 for every message, Intel (little-endian) signals, bit numbering = DBC start bit of the
least significant bit (bit 0 = LSB of byte 0), 1 Mbit/s. Lower identifier = higher priority:
command (0x050) > feedback (0x100) > rudder command (0x101) > setpoint (0x110) > status (0x3xx).

## Rationale

* **E2E.** Every message except the two status messages carries AUTOSAR E2E Profile 2:
  CRC-8H2F in byte 0 over bytes 1..7 and `DataID[counter]`, alive counter in the low nibble
  of byte 1, leaving 52 data bits. The DataID list is the DBC message attribute `E2EDataIDs`
  so any tool can check a frame from the DBC alone; rule `DataID[k] = (frame_id + 17*k) mod 256`
  (distinct within a list; no two messages share a DataID for the same counter value).
* **Counter policy (receiver, `firmware_py.codec.Decoder`).** delta = (counter - last) mod 16:
  0 = repeated -> rejected `STALE_COUNTER`; 1 = ok; 2..{mdc} = ok, delta-1 frames counted as lost;
  {mdc1}..15 = rejected `COUNTER_JUMP` and the frame's counter becomes the new reference (resync);
  the first frame after start or `resync()` is accepted as the reference.
* **Resolutions.** The TDE law differentiates the measured yaw rate at 1 kHz, so the `YAW_RATE`
  quantum divided by 1 ms is acceleration noise: 0.0001 deg/s gives 0.1 deg/s^2, hence 24-bit
  `YAW`/`YAW_RATE` at 0.0001. Setpoints: 0.001 deg, 0.01 deg/s, 0.1 deg/s^2 (the acceleration
  reference matches the estimator's noise floor). Rudders: 13-bit signed 0.01 deg, valid raw
  -4095..4095 = +-40.95 deg (symmetric so saturation is symmetric); raw -4096 is out of range.
* **Status counters.** `CTRL_STATUS` has 64 data bits only: STATE 4 + FAULTS 8 + LAW 2 +
  YAW_ERROR 16 (0.01 deg) leaves 34 bits, so OVERRUNS and REJECTED_FRAMES are 12-bit (saturating
  at 4095) and MAX_LATENESS_US is 10-bit (saturating at 1023 us; a step more than one 1 ms period
  late is an overrun anyway). Saturation is the sender's job; the encoder raises on overflow.
* **Ranges.** DBC min/max are the representable range of the raw field (except the rudders, see
  above, and enumerations/bit fields, whose max is the last defined value/bit); the decoder
  rejects raw values outside `[min, max]` and enumeration values without a `VAL_` entry.

## Layout

"""


def markdown_document() -> str:
    """The whole ``docs/can-contract.md``: rationale followed by ``markdown_layout()``."""
    return _INTRO.format(mdc=MAX_DELTA_COUNTER, mdc1=MAX_DELTA_COUNTER + 1) + markdown_layout()


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m firmware_py.contract --markdown`` prints the contract document."""
    parser = argparse.ArgumentParser(
        prog="python -m firmware_py.contract", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--markdown", action="store_true", help="print docs/can-contract.md to stdout")
    args = parser.parse_args(argv)
    if not args.markdown:
        parser.print_help()
        return 0
    sys.stdout.write(markdown_document())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
