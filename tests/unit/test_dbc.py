"""The DBC itself: strict load, tooling, comments, VAL_ tables, layout, E2E attributes, docs."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from firmware_py.commands import contract as contract_doc
from firmware_py.wire import dbc
from firmware_py.wire.codec import specs
from firmware_py.wire.messages import (
    CtrlFault,
    CtrlState,
    FeedbackStatus,
    Law,
    ModeReq,
    PlantFault,
    Reference,
    SysidSignal,
)

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "duav.dbc"
CAPTURED = ROOT / "tests" / "data" / "captured.log"
PROTECTED = ("CTRL_CMD", "SYSID_CMD", "YAW_FEEDBACK", "RUDDER_CMD", "YAW_SETPOINT")
STATUS = ("CTRL_STATUS", "PLANT_STATUS")

# (message, signal): (start bit, length, signed, scale, min, max)
LAYOUT = {
    ("CTRL_CMD", "CTRL_CMD_CRC"): (0, 8, False, 1, 0, 255),
    ("CTRL_CMD", "CTRL_CMD_COUNTER"): (8, 4, False, 1, 0, 15),
    ("CTRL_CMD", "MODE_REQ"): (16, 2, False, 1, 0, 2),
    ("CTRL_CMD", "LAW"): (18, 3, False, 1, 0, 4),
    ("CTRL_CMD", "REFERENCE"): (21, 3, False, 1, 0, 4),
    ("SYSID_CMD", "SYSID_CMD_CRC"): (0, 8, False, 1, 0, 255),
    ("SYSID_CMD", "SYSID_CMD_COUNTER"): (8, 4, False, 1, 0, 15),
    ("SYSID_CMD", "SYSID_REQUEST_ID"): (12, 4, False, 1, 0, 15),
    ("SYSID_CMD", "SYSID_SIGNAL"): (16, 2, False, 1, 0, 3),
    ("SYSID_CMD", "SYSID_AMPLITUDE"): (18, 10, False, 0.01, 0, 10.23),
    ("SYSID_CMD", "SYSID_F_START"): (28, 12, False, 0.01, 0, 40.95),
    ("SYSID_CMD", "SYSID_F_END"): (40, 12, False, 0.01, 0, 40.95),
    ("SYSID_CMD", "SYSID_DURATION"): (52, 12, False, 0.1, 0, 409.5),
    ("YAW_FEEDBACK", "YAW_FEEDBACK_CRC"): (0, 8, False, 1, 0, 255),
    ("YAW_FEEDBACK", "YAW_FEEDBACK_COUNTER"): (8, 4, False, 1, 0, 15),
    ("YAW_FEEDBACK", "YAW_FEEDBACK_STATUS"): (12, 4, False, 1, 0, 3),
    ("YAW_FEEDBACK", "YAW"): (16, 24, True, 0.0001, -838.8608, 838.8607),
    ("YAW_FEEDBACK", "YAW_RATE"): (40, 24, True, 0.0001, -838.8608, 838.8607),
    ("RUDDER_CMD", "RUDDER_CMD_CRC"): (0, 8, False, 1, 0, 255),
    ("RUDDER_CMD", "RUDDER_CMD_COUNTER"): (8, 4, False, 1, 0, 15),
    ("RUDDER_CMD", "RUDDER_1"): (12, 13, True, 0.01, -40.95, 40.95),
    ("RUDDER_CMD", "RUDDER_2"): (25, 13, True, 0.01, -40.95, 40.95),
    ("RUDDER_CMD", "RUDDER_3"): (38, 13, True, 0.01, -40.95, 40.95),
    ("RUDDER_CMD", "RUDDER_4"): (51, 13, True, 0.01, -40.95, 40.95),
    ("YAW_SETPOINT", "YAW_SETPOINT_CRC"): (0, 8, False, 1, 0, 255),
    ("YAW_SETPOINT", "YAW_SETPOINT_COUNTER"): (8, 4, False, 1, 0, 15),
    ("YAW_SETPOINT", "YAW_REF"): (12, 20, True, 0.001, -524.288, 524.287),
    ("YAW_SETPOINT", "YAW_RATE_REF"): (32, 16, True, 0.01, -327.68, 327.67),
    ("YAW_SETPOINT", "YAW_ACC_REF"): (48, 16, True, 0.1, -3276.8, 3276.7),
    ("CTRL_STATUS", "STATE"): (0, 3, False, 1, 0, 4),
    ("CTRL_STATUS", "FAULTS"): (3, 8, False, 1, 0, 63),
    ("CTRL_STATUS", "LAW"): (11, 3, False, 1, 0, 4),
    ("CTRL_STATUS", "SYSID_ACTIVE"): (14, 1, False, 1, 0, 1),
    ("CTRL_STATUS", "MAX_LATENESS_US"): (15, 10, False, 1, 0, 1023),
    ("CTRL_STATUS", "OVERRUNS"): (25, 11, False, 1, 0, 2047),
    ("CTRL_STATUS", "REJECTED_FRAMES"): (36, 12, False, 1, 0, 4095),
    ("CTRL_STATUS", "YAW_ERROR"): (48, 16, True, 0.01, -327.68, 327.67),
    ("PLANT_STATUS", "SIM_TIME"): (0, 32, False, 0.001, 0, 4294967.295),
    ("PLANT_STATUS", "ACTIVE_FAULTS"): (32, 8, False, 1, 0, 63),
    ("PLANT_STATUS", "LOCKSTEP"): (40, 1, False, 1, 0, 1),
    ("PLANT_STATUS", "PLANT_STEP"): (48, 16, False, 1, 0, 65535),
}


def test_strict_load_and_frame_format() -> None:
    db = cantools.database.load_file(str(DBC), strict=True)
    assert {m.name for m in db.messages} == {s.name for s in specs().values()}
    for spec in specs().values():
        msg = db.get_message_by_name(spec.name)
        assert msg.frame_id == spec.frame_id == dbc.frame_id(spec.name)
        assert not msg.is_extended_frame and msg.frame_id <= 0x7FF
        assert msg.length == 8
        assert all(s.byte_order == "little_endian" and s.offset == 0 for s in msg.signals)


def test_nodes_and_senders() -> None:
    db = dbc.database()
    assert {n.name for n in db.nodes} == {"FLIGHT_COMPUTER", "CONTROLLER", "IMU", "RUDDER_SERVOS", "PLANT"}
    senders = {m.name: m.senders for m in db.messages}
    assert senders == {
        "CTRL_CMD": ["FLIGHT_COMPUTER"],
        "SYSID_CMD": ["FLIGHT_COMPUTER"],
        "YAW_FEEDBACK": ["IMU"],
        "RUDDER_CMD": ["CONTROLLER"],
        "YAW_SETPOINT": ["FLIGHT_COMPUTER"],
        "CTRL_STATUS": ["CONTROLLER"],
        "PLANT_STATUS": ["PLANT"],
    }


def test_cantools_dump_is_clean() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DBC)], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0
    assert proc.stderr == ""
    for spec in specs().values():
        assert spec.name in proc.stdout


def test_layout_exactly_as_specified() -> None:
    db = dbc.database()
    actual = {
        (m.name, s.name): (s.start, s.length, s.is_signed, s.scale, s.minimum, s.maximum)
        for m in db.messages
        for s in m.signals
    }
    assert actual == LAYOUT


def test_signals_fill_their_frames_without_overlap() -> None:
    db = dbc.database()
    for msg in db.messages:
        bits = [b for s in msg.signals for b in range(s.start, s.start + s.length)]
        assert len(bits) == len(set(bits)) and max(bits) <= 63
        data_bits = sum(s.length for s in msg.signals if not s.name.endswith(("_CRC", "_COUNTER")))
        assert data_bits <= (52 if msg.name in PROTECTED else 64)


def test_signed_ranges_are_the_representable_range() -> None:
    for (msg, sig), (_, length, signed, scale, lo, hi) in LAYOUT.items():
        if signed and not sig.startswith("RUDDER_"):
            assert lo == pytest.approx(-(2 ** (length - 1)) * scale, abs=scale / 10), (msg, sig)
            assert hi == pytest.approx((2 ** (length - 1) - 1) * scale, abs=scale / 10), (msg, sig)
    # rudders: raw -4095..4095 is valid, raw -4096 (the 13-bit minimum) is not
    assert dbc.signal_range("RUDDER_CMD", "RUDDER_1") == (-40.95, 40.95)
    assert -(2**12) * 0.01 < -40.95


def test_every_message_and_signal_has_a_comment() -> None:
    for msg in dbc.database().messages:
        assert msg.comment and len(msg.comment) > 20, msg.name
        for sig in msg.signals:
            assert sig.comment and len(sig.comment) > 10, (msg.name, sig.name)


def test_units() -> None:
    units = {(m, s): dbc.signal(m, s).unit for (m, s) in LAYOUT}
    assert units[("YAW_FEEDBACK", "YAW")] == "deg"
    assert units[("YAW_FEEDBACK", "YAW_RATE")] == "deg/s"
    assert units[("YAW_SETPOINT", "YAW_ACC_REF")] == "deg/s^2"
    assert units[("PLANT_STATUS", "SIM_TIME")] == "s"
    assert units[("CTRL_STATUS", "MAX_LATENESS_US")] == "us"
    assert all(units[("RUDDER_CMD", f"RUDDER_{i}")] == "deg" for i in range(1, 5))


@pytest.mark.parametrize(
    ("message", "signal", "enum"),
    [
        ("CTRL_CMD", "MODE_REQ", ModeReq),
        ("CTRL_CMD", "LAW", Law),
        ("CTRL_CMD", "REFERENCE", Reference),
        ("SYSID_CMD", "SYSID_SIGNAL", SysidSignal),
        ("CTRL_STATUS", "STATE", CtrlState),
        ("CTRL_STATUS", "LAW", Law),
    ],
)
def test_enum_signals_have_val_tables_matching_the_python_enums(message: str, signal: str, enum: type) -> None:
    choices = dbc.signal(message, signal).choices
    assert choices is not None
    assert {k: str(v) for k, v in choices.items()} == {e.value: e.name for e in enum}  # type: ignore[attr-defined]
    assert dbc.signal(message, signal).maximum == max(e.value for e in enum)  # type: ignore[attr-defined]


def test_only_enumerations_have_val_tables() -> None:
    with_choices = {(m.name, s.name) for m in dbc.database().messages for s in m.signals if s.choices}
    assert with_choices == {
        ("CTRL_CMD", "MODE_REQ"),
        ("CTRL_CMD", "LAW"),
        ("CTRL_CMD", "REFERENCE"),
        ("SYSID_CMD", "SYSID_SIGNAL"),
        ("CTRL_STATUS", "STATE"),
        ("CTRL_STATUS", "LAW"),
        ("CTRL_STATUS", "SYSID_ACTIVE"),
        ("PLANT_STATUS", "LOCKSTEP"),
    }


@pytest.mark.parametrize(
    ("message", "signal", "flags"),
    [
        ("CTRL_STATUS", "FAULTS", CtrlFault),
        ("PLANT_STATUS", "ACTIVE_FAULTS", PlantFault),
        ("YAW_FEEDBACK", "YAW_FEEDBACK_STATUS", FeedbackStatus),
    ],
)
def test_bit_fields_documented_bit_by_bit(message: str, signal: str, flags: type) -> None:
    sig = dbc.signal(message, signal)
    assert list(flags) == sorted(flags, key=lambda f: f.value)  # type: ignore[call-overload]
    for flag in flags:  # type: ignore[attr-defined]
        bit = flag.value.bit_length() - 1
        assert re.search(rf"bit{bit} {flag.name}\b", sig.comment), flag  # the comment names the same bits
    assert sig.maximum == sum(f.value for f in flags)  # type: ignore[attr-defined]


def test_cycle_times() -> None:
    cycles = {m.name: m.cycle_time for m in dbc.database().messages}
    assert cycles == {
        "CTRL_CMD": 100,
        "SYSID_CMD": 100,
        "YAW_FEEDBACK": 1,
        "RUDDER_CMD": 1,
        "YAW_SETPOINT": 1,
        "CTRL_STATUS": 20,
        "PLANT_STATUS": 20,
    }


def test_e2e_attribute_definition_and_lists() -> None:
    db = dbc.database()
    definition = db.dbc.attribute_definitions["E2EDataIDs"]  # type: ignore[union-attr]
    assert definition.type_name == "STRING" and definition.kind == "BO_"
    for name in STATUS:
        assert dbc.e2e_data_ids(name) is None
    lists = {}
    for name in PROTECTED:
        frame_id = db.get_message_by_name(name).frame_id
        ids = dbc.e2e_data_ids(name)
        assert ids is not None and len(ids) == 16 and len(set(ids)) == 16
        assert list(ids) == [(frame_id + 17 * k) % 256 for k in range(16)]  # the documented rule
        crc, counter = (dbc.signal(name, s) for s in (dbc.crc_signal(name), dbc.counter_signal(name)))
        assert (crc.start, crc.length, counter.start, counter.length) == (0, 8, 8, 4)
        lists[name] = ids
    for k in range(16):  # no two messages share a DataID for the same counter value
        assert len({ids[k] for ids in lists.values()}) == len(PROTECTED)


@pytest.mark.parametrize("bad", ["1,2,3", ",".join(["256"] * 16), ",".join(["1"] * 17), "a,b"])
def test_parse_data_ids_rejects_bad_lists(bad: str) -> None:
    with pytest.raises(ValueError, match="16 integers"):
        dbc.parse_data_ids(bad)


def test_dbc_path_env_override(tmp_path: Path) -> None:
    copy = tmp_path / "other.dbc"
    copy.write_text(DBC.read_text())
    code = "from firmware_py.wire import dbc; print(dbc.dbc_path()); print(len(dbc.database().messages))"
    env = {**os.environ, "DUAV_DBC": str(copy)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    assert proc.stdout.split() == [str(copy), "7"]


def test_captured_frames_decode_with_cantools_cli() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
        input=CAPTURED.read_text(),
        capture_output=True,
        text=True,
        check=True,
    )
    lines = proc.stdout.splitlines()
    assert len(lines) == 6
    assert "YAW: 12.345600000000001 deg, YAW_RATE: -0.5 deg/s" in lines[0]
    assert "RUDDER_1: 1.0 deg, RUDDER_2: -2.5 deg, RUDDER_3: 40.95 deg, RUDDER_4: -40.95 deg" in lines[1]
    assert "YAW_REF: 90.0 deg, YAW_RATE_REF: -10.25 deg/s, YAW_ACC_REF: 300.5 deg/s^2" in lines[2]
    assert "STATE: TRACKING, FAULTS: 8, LAW: TDE_ISMC, SYSID_ACTIVE: OFF, MAX_LATENESS_US: 123 us" in lines[3]
    assert "SIM_TIME: 12.345 s, ACTIVE_FAULTS: 1, LOCKSTEP: LOCKSTEP, PLANT_STEP: 4242" in lines[4]
    assert "MODE_REQ: TRACK, LAW: SMC, REFERENCE: B" in lines[5]


def test_docs_are_generated_from_the_dbc() -> None:
    layout = contract_doc.markdown_layout()
    for (msg, sig), (start, length, *_rest) in LAYOUT.items():
        assert f"| `{sig}` | {start} | {length} | {start}..{start + length - 1} |" in layout, (msg, sig)
    assert (ROOT / "docs" / "can-contract.md").read_text() == contract_doc.markdown_document()
    proc = subprocess.run(
        [sys.executable, "-m", "duav", "contract", "--markdown"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    assert proc.stdout == contract_doc.markdown_document()


def test_bit_names_and_choices_are_read_from_the_dbc() -> None:
    assert dbc.bit_names("CTRL_STATUS", "FAULTS") == {
        "FEEDBACK_TIMEOUT": 1,
        "E2E_ERROR": 2,
        "OVERRUN": 4,
        "SATURATED": 8,
        "BUS_ERROR": 16,
        "ID_CONFLICT": 32,
    }
    assert dbc.choices("CTRL_CMD", "REFERENCE") == {"SETPOINT": 0, "A": 1, "B": 2, "C": 3, "D": 4}
    with pytest.raises(ValueError, match="no VAL_ table"):
        dbc.choices("CTRL_STATUS", "FAULTS")
    with pytest.raises(ValueError, match="no BitNames"):
        dbc.bit_names("CTRL_STATUS", "STATE")
    assert dbc.cycle_time_s("CTRL_CMD") == 0.1 and dbc.scale("YAW_FEEDBACK", "YAW") == 0.0001


def test_a_missing_contract_is_named(tmp_path: Path) -> None:
    env = {**os.environ, "DUAV_DBC": str(tmp_path / "nowhere.dbc")}
    proc = subprocess.run(
        [sys.executable, "-c", "from firmware_py.wire import dbc; dbc.database()"],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    assert proc.returncode != 0 and "nowhere.dbc does not exist" in proc.stderr
