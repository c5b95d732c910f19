"""Worst-case bus load of the duav contract on classical CAN 2.0A.

Frame length with worst-case bit stuffing, 11-bit identifier, ``s`` data bytes
(Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability
analysis: refuted, revisited and revised", Real-Time Systems 35(3), 2007, eq. 2)::

    bits(s) = g + 8s + 13 + floor((g + 8s - 1) / 4),   g = 34

``g + 8s`` = the stuffable part (SOF, 11-bit id, RTR, IDE, r0, DLC, data,
15-bit CRC); 13 = CRC delimiter, ACK slot, ACK delimiter, 7-bit EOF and the
3-bit interframe space, so the 3 IFS bits are already included in
``47 + 8s`` (adding them again would double-count).  ``floor((g + 8s - 1)/4)``
is the worst-case number of stuff bits.  DLC 8 -> 135 bits = 135 us at 1 Mbit/s.

``stuffing=False`` gives the frame without stuff bits (47 + 8s = 111 bits), the
best case, for comparison.
"""

from __future__ import annotations

import sys
from typing import TextIO

from firmware_py import contract

STANDARD_ID_STUFFABLE_OVERHEAD_BITS = 34
FIXED_TAIL_BITS = 13  # CRC delim + ACK slot + ACK delim + EOF(7) + IFS(3)
DEFAULT_BITRATE_BPS = 1_000_000
LOAD_GOAL = 0.40


def frame_bits_worst_case(dlc: int, stuffing: bool = True) -> int:
    """Bits on the wire of one 11-bit data frame with ``dlc`` bytes, incl. 3-bit IFS."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classical CAN DLC is 0..8, got {dlc}")
    stuffable = STANDARD_ID_STUFFABLE_OVERHEAD_BITS + 8 * dlc
    stuff = (stuffable - 1) // 4 if stuffing else 0
    return stuffable + FIXED_TAIL_BITS + stuff


def bus_load(
    messages_per_second: dict[str, float], bitrate_bps: float = DEFAULT_BITRATE_BPS, stuffing: bool = True
) -> float:
    """Fraction of bus time (0..1+) used by the given DBC messages at the given rates (frames/s)."""
    db = contract.load_database()
    bits_per_s = sum(
        rate * frame_bits_worst_case(db.get_message_by_name(name).length, stuffing)
        for name, rate in messages_per_second.items()
    )
    return bits_per_s / bitrate_bps


def nominal_rates(
    rate_hz: float = 1000, setpoint_rate_hz: float = 1000, plant_status_hz: float = 50
) -> dict[str, float]:
    """Frames/s of the nominal HIL schedule: feedback and rudder command at the control rate."""
    return {
        "YAW_FEEDBACK": rate_hz,
        "RUDDER_CMD": rate_hz,
        "YAW_SETPOINT": setpoint_rate_hz,
        "CTRL_STATUS": 50.0,
        "PLANT_STATUS": plant_status_hz,
        "CTRL_CMD": 10.0,
    }


def nominal_load(
    rate_hz: float = 1000,
    setpoint_rate_hz: float = 1000,
    plant_status_hz: float = 50,
    bitrate_bps: float = DEFAULT_BITRATE_BPS,
    stuffing: bool = True,
) -> float:
    """Bus load of ``nominal_rates`` (default: worst-case stuffing, PLANT_STATUS at 50 Hz)."""
    return bus_load(nominal_rates(rate_hz, setpoint_rate_hz, plant_status_hz), bitrate_bps, stuffing)


def format_table(rates: dict[str, float], bitrate_bps: float = DEFAULT_BITRATE_BPS) -> str:
    """Text table: per message rate, bits/frame and load share (worst case and without stuffing)."""
    db = contract.load_database()
    rows = [f"{'message':<14}{'rate Hz':>9}{'bits':>6}{'load %':>9}{'no-stuff %':>12}"]
    for name, rate in rates.items():
        dlc = db.get_message_by_name(name).length
        rows.append(
            f"{name:<14}{rate:>9g}{frame_bits_worst_case(dlc):>6}"
            f"{100 * bus_load({name: rate}, bitrate_bps):>9.2f}"
            f"{100 * bus_load({name: rate}, bitrate_bps, stuffing=False):>12.2f}"
        )
    worst, best = bus_load(rates, bitrate_bps), bus_load(rates, bitrate_bps, stuffing=False)
    verdict = "OK" if worst <= LOAD_GOAL else f"ABOVE the {LOAD_GOAL:.0%} goal"
    rows.append(f"{'total':<14}{sum(rates.values()):>9g}{'':>6}{100 * worst:>9.2f}{100 * best:>12.2f}")
    rows.append(f"bitrate {bitrate_bps:g} bit/s; worst case {verdict}")
    return "\n".join(rows)


def main(argv: list[str] | None = None, out: TextIO | None = None) -> int:
    """CLI: ``python -m firmware_py.busload [BITRATE_BPS]`` prints the nominal and reduced schedules."""
    args = sys.argv[1:] if argv is None else argv
    bitrate = float(args[0]) if args else DEFAULT_BITRATE_BPS
    out = out or sys.stdout
    for title, rates in (
        ("nominal: 1 kHz control, setpoint 1 kHz, PLANT_STATUS 50 Hz", nominal_rates()),
        ("setpoint at 500 Hz, PLANT_STATUS 10 Hz", nominal_rates(1000, 500, 10)),
    ):
        out.write(f"{title}\n{format_table(rates, bitrate)}\n\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
