"""The CAN contract's one reader: ids, scales, ranges, cycle times, choices and E2E DataIDs of ``dbc/duav.dbc``.

Every number of the contract is asked from here and never typed again. The file is found, in this order:
the environment variable ``DUAV_DBC`` (a path; read when the database is first loaded), the package resource
``firmware_py.dbc/duav.dbc`` (the installed wheel carries the repository's one ``dbc/duav.dbc``), and the
checkout's ``dbc/duav.dbc`` (running from a source tree).

Conventions the DBC follows (checked by the tests in ``tests/unit/test_dbc.py``):

* E2E (AUTOSAR Profile 2) protection is declared per message by the message attribute ``E2EDataIDs``: 16
  comma-separated integers 0..255, DataID[k] used when the alive counter is k, chosen by the rule
  ``DataID[k] = (frame_id + 17 k) mod 256`` (distinct within a list; no two messages share a DataID for the
  same counter value, so a frame received under the wrong identifier fails its CRC). The CRC and counter
  signals are called ``<MESSAGE>_CRC`` and ``<MESSAGE>_COUNTER``.
* Enumerations have a ``VAL_`` table; bit fields name their bits, bit 0 first, in the signal attribute
  ``BitNames``.
* ``GenMsgCycleTime`` is each message's nominal period.
"""

from __future__ import annotations

import functools
import os
from importlib import resources
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Signal

ENV_VARIABLE = "DUAV_DBC"
E2E_ATTRIBUTE = "E2EDataIDs"
BIT_NAMES_ATTRIBUTE = "BitNames"
_CHECKOUT_DBC = Path(__file__).resolve().parents[2] / "dbc" / "duav.dbc"


def dbc_path() -> Path:
    """Where the contract is read from (see the module docstring for the order)."""
    if os.environ.get(ENV_VARIABLE):
        return Path(os.environ[ENV_VARIABLE])
    try:
        packaged = resources.files("firmware_py.dbc") / "duav.dbc"
        if packaged.is_file():
            return Path(str(packaged))
    except ModuleNotFoundError:  # a source tree that is not installed
        pass
    return _CHECKOUT_DBC


@functools.cache
def database() -> Database:
    """The contract, loaded once per process with ``strict=True`` (overlaps and ranges checked)."""
    path = dbc_path()
    try:
        return cantools.database.load_file(str(path), strict=True)  # type: ignore[return-value]
    except FileNotFoundError:
        raise FileNotFoundError(f"the CAN contract {path} does not exist (set {ENV_VARIABLE} to its path)") from None


def message(name: str) -> Message:
    """The cantools message called ``name``."""
    return database().get_message_by_name(name)


def signal(message_name: str, signal_name: str) -> Signal:
    """The cantools signal ``signal_name`` of message ``message_name``."""
    return message(message_name).get_signal_by_name(signal_name)


def frame_id(message_name: str) -> int:
    """The 11-bit identifier of a message."""
    return int(message(message_name).frame_id)


def cycle_time_s(message_name: str) -> float:
    """The message's ``GenMsgCycleTime`` [s]."""
    cycle_ms = message(message_name).cycle_time
    if not cycle_ms:
        raise ValueError(f"{message_name} has no GenMsgCycleTime")
    return cycle_ms / 1000.0


def scale(message_name: str, signal_name: str) -> float:
    """Physical units per raw LSB of a signal."""
    return float(signal(message_name, signal_name).scale)


def signal_range(message_name: str, signal_name: str) -> tuple[float, float]:
    """The DBC ``[min|max]`` of a signal in physical units."""
    sig = signal(message_name, signal_name)
    if sig.minimum is None or sig.maximum is None:
        raise ValueError(f"{message_name}.{signal_name} has no [min|max]")
    return float(sig.minimum), float(sig.maximum)


def choices(message_name: str, signal_name: str) -> dict[str, int]:
    """An enumeration signal's ``VAL_`` table as ``{name: raw value}``."""
    table = signal(message_name, signal_name).choices
    if not table:
        raise ValueError(f"{message_name}.{signal_name} has no VAL_ table")
    return {str(name): int(value) for value, name in table.items()}


def bit_names(message_name: str, signal_name: str) -> dict[str, int]:
    """A bit field's bits as ``{name: 1 << bit}`` from its ``BitNames`` attribute (bit 0 first)."""
    sig = signal(message_name, signal_name)
    attrs = sig.dbc.attributes if sig.dbc else {}
    if BIT_NAMES_ATTRIBUTE not in attrs:
        raise ValueError(f"{message_name}.{signal_name} has no {BIT_NAMES_ATTRIBUTE} attribute")
    names = [n.strip() for n in str(attrs[BIT_NAMES_ATTRIBUTE].value).split(",")]
    return {name: 1 << bit for bit, name in enumerate(names)}


def sent_by(node: str) -> tuple[str, ...]:
    """The messages node ``node`` sends (the DBC's senders)."""
    return tuple(m.name for m in database().messages if node in m.senders)


def crc_signal(message_name: str) -> str:
    """Name of the E2E CRC signal of a protected message."""
    return f"{message_name}_CRC"


def counter_signal(message_name: str) -> str:
    """Name of the E2E alive-counter signal of a protected message."""
    return f"{message_name}_COUNTER"


def parse_data_ids(text: str) -> bytes:
    """An ``E2EDataIDs`` value: exactly 16 integers 0..255."""
    try:
        values = [int(part) for part in text.split(",")]
    except ValueError:
        raise ValueError(f"{E2E_ATTRIBUTE} must be 16 integers 0..255, got {text!r}") from None
    if len(values) != 16 or not all(0 <= v <= 255 for v in values):
        raise ValueError(f"{E2E_ATTRIBUTE} must be 16 integers 0..255, got {text!r}")
    return bytes(values)


def e2e_data_ids(message_name: str) -> bytes | None:
    """The 16-entry E2E Profile 2 DataID list of a protected message, or None for an unprotected one."""
    attrs = message(message_name).dbc.attributes  # type: ignore[union-attr]
    text = str(attrs[E2E_ATTRIBUTE].value).strip() if E2E_ATTRIBUTE in attrs else ""
    return parse_data_ids(text) if text else None
