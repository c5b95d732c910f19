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

from firmware_py.wire import dbc

STANDARD_ID_STUFFABLE_OVERHEAD_BITS = 34
EXTENDED_ID_STUFFABLE_OVERHEAD_BITS = 54  # 29-bit id: + SRR, IDE and 18 id bits, r1 for IDE's old place
FIXED_TAIL_BITS = 13  # CRC delim + ACK slot + ACK delim + EOF(7) + IFS(3)
DEFAULT_BITRATE_BPS = int(dbc.database().dbc.attributes["Baudrate"].value)  # type: ignore[union-attr]
LOAD_GOAL = 0.40


def frame_bits_worst_case(dlc: int, stuffing: bool = True, extended: bool = False) -> int:
    """Bits on the wire of one 11-bit (``extended``: 29-bit) data frame with ``dlc`` bytes, incl. 3-bit IFS."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classical CAN DLC is 0..8, got {dlc}")
    overhead = EXTENDED_ID_STUFFABLE_OVERHEAD_BITS if extended else STANDARD_ID_STUFFABLE_OVERHEAD_BITS
    stuffable = overhead + 8 * dlc
    stuff = (stuffable - 1) // 4 if stuffing else 0
    return stuffable + FIXED_TAIL_BITS + stuff


def bus_load(
    messages_per_second: dict[str, float], bitrate_bps: float = DEFAULT_BITRATE_BPS, stuffing: bool = True
) -> float:
    """Fraction of bus time (0..1+) used by the given DBC messages at the given rates (frames/s)."""
    bits_per_s = sum(
        rate * frame_bits_worst_case(dbc.message(name).length, stuffing) for name, rate in messages_per_second.items()
    )
    return bits_per_s / bitrate_bps


def nominal_rates(
    rate_hz: float | None = None, setpoint_rate_hz: float | None = None, plant_status_hz: float | None = None
) -> dict[str, float]:
    """Frames/s of the nominal HIL schedule: each message at its DBC cycle time unless a rate is given.

    ``rate_hz`` is the control rate (``YAW_FEEDBACK`` and ``RUDDER_CMD``); ``setpoint_rate_hz`` defaults to it.
    """

    def hz(name: str) -> float:
        return 1.0 / dbc.cycle_time_s(name)

    control = hz("RUDDER_CMD") if rate_hz is None else rate_hz
    return {
        "YAW_FEEDBACK": control,
        "RUDDER_CMD": control,
        "YAW_SETPOINT": control if setpoint_rate_hz is None else setpoint_rate_hz,
        "CTRL_STATUS": hz("CTRL_STATUS"),
        "PLANT_STATUS": hz("PLANT_STATUS") if plant_status_hz is None else plant_status_hz,
        "CTRL_CMD": hz("CTRL_CMD"),
    }


def nominal_load(
    rate_hz: float | None = None,
    setpoint_rate_hz: float | None = None,
    plant_status_hz: float | None = None,
    bitrate_bps: float = DEFAULT_BITRATE_BPS,
    stuffing: bool = True,
) -> float:
    """Bus load of ``nominal_rates`` (default: worst-case stuffing, every message at its DBC cycle time)."""
    return bus_load(nominal_rates(rate_hz, setpoint_rate_hz, plant_status_hz), bitrate_bps, stuffing)


def format_table(rates: dict[str, float], bitrate_bps: float = DEFAULT_BITRATE_BPS) -> str:
    """Text table: per message rate, bits/frame and load share (worst case and without stuffing)."""
    rows = [f"{'message':<14}{'rate Hz':>9}{'bits':>6}{'load %':>9}{'no-stuff %':>12}"]
    for name, rate in rates.items():
        dlc = dbc.message(name).length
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


# --- the DroneCAN profile: 29-bit frames, multi-frame transfers ------------------------------------------------


def transfer_bits(frame_lengths: list[int], stuffing: bool = True) -> int:
    """Bits on the wire of one DroneCAN transfer whose frames carry ``frame_lengths`` bytes (tail bytes included)."""
    return sum(frame_bits_worst_case(n, stuffing, extended=True) for n in frame_lengths)


def dronecan_transfers() -> dict[str, list[int]]:
    """The frame lengths of each DroneCAN transfer of the profile, as the nodes send it (from the DSDL codec and the
    transport: an ArrayCommand of four, a yaw-only Solution without covariances, one servo's Status)."""
    from firmware_py.wire import profile
    from firmware_py.wire.messages import RudderCmd

    array = profile.ActuatorCommander(10).frames(RudderCmd((0.0, 0.0, 0.0, 0.0)))
    _, solution = profile.ahrs_solution(30, 0.0, 0.0, 0)
    _, status = profile.servo_status(40, 1, 0.0, 0)
    return {
        "ArrayCommand": [len(f) for f in array],
        "ahrs.Solution": [len(f) for f in solution],
        "actuator.Status": [len(f) for f in status],
    }


def dronecan_table(
    dbc_rates: dict[str, float],
    transfers_per_s: dict[str, float],
    bitrate_bps: float = DEFAULT_BITRATE_BPS,
    goal: float = 0.5,
) -> str:
    """Text table of a bus shared by the DBC's frames (the flight computer's link) and the DroneCAN transfers."""
    shapes = dronecan_transfers()
    rows = [f"{'message':<16}{'rate Hz':>9}{'frames':>7}{'bits':>6}{'load %':>9}{'no-stuff %':>12}"]
    worst = best = 0.0
    for name, rate in dbc_rates.items():
        dlc = dbc.message(name).length
        w, b = rate * frame_bits_worst_case(dlc) / bitrate_bps, rate * frame_bits_worst_case(dlc, False) / bitrate_bps
        worst, best = worst + w, best + b
        rows.append(f"{name:<16}{rate:>9g}{1:>7}{frame_bits_worst_case(dlc):>6}{100 * w:>9.2f}{100 * b:>12.2f}")
    for name, rate in transfers_per_s.items():
        lengths = shapes[name]
        bits = transfer_bits(lengths)
        w, b = rate * bits / bitrate_bps, rate * transfer_bits(lengths, False) / bitrate_bps
        worst, best = worst + w, best + b
        rows.append(f"{name:<16}{rate:>9g}{len(lengths):>7}{bits:>6}{100 * w:>9.2f}{100 * b:>12.2f}")
    verdict = "OK" if worst <= goal else f"ABOVE the {goal:.0%} goal"
    rows.append(f"{'total':<16}{'':>9}{'':>7}{'':>6}{100 * worst:>9.2f}{100 * best:>12.2f}")
    rows.append(f"bitrate {bitrate_bps:g} bit/s; worst case {verdict}")
    return "\n".join(rows)


def dronecan_load(
    dbc_rates: dict[str, float],
    transfers_per_s: dict[str, float],
    bitrate_bps: float = DEFAULT_BITRATE_BPS,
    stuffing: bool = True,
) -> float:
    """The bus load of ``dronecan_table``."""
    shapes = dronecan_transfers()
    bits = sum(rate * transfer_bits(shapes[name], stuffing) for name, rate in transfers_per_s.items())
    return bus_load(dbc_rates, bitrate_bps, stuffing) + bits / bitrate_bps
