"""logdecode: a log written with python-can, decoded with per-frame E2E verdicts."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from duav import main
from firmware_py.wire.codec import Encoder
from firmware_py.wire.logdecode import decode_log, format_rows
from firmware_py.wire.messages import FeedbackStatus, PlantFault, PlantStatus, RudderCmd, YawFeedback

EXPECTED_VERDICTS = [
    "ok",
    "ok",
    "ok (1 lost)",
    "STALE_COUNTER",
    "CRC_MISMATCH",
    "ok",
    "UNKNOWN_ID",
    "WRONG_LENGTH",
    "ok",
    "EXTENDED_ID",
    "ERROR_FRAME",
]


def _frames() -> list[can.Message]:
    enc = Encoder()

    def fb(i: int) -> can.Message:
        return enc.encode_can(YawFeedback(0.5 * i, -1.25, FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID))

    f0, f1, _dropped, f3, f4 = fb(0), fb(1), fb(2), fb(3), fb(4)
    corrupted = can.Message(
        arbitration_id=f4.arbitration_id,
        data=bytes([f4.data[0] ^ 1]) + bytes(f4.data[1:]),
        is_extended_id=False,
    )
    frames = [
        f0,
        f1,
        f3,
        f3,
        corrupted,
        f4,
        can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x101, data=bytes(4), is_extended_id=False),
        enc.encode_can(PlantStatus(2.5, PlantFault.DROP, True, 2500)),
        can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True),
        can.Message(arbitration_id=0, is_error_frame=True),
    ]
    for i, frame in enumerate(frames):
        frame.timestamp = 100.0 + 0.001 * i
        frame.channel = "vcan0"
    return frames


def _write(path: Path) -> Path:
    with can.Logger(str(path)) as logger:
        for frame in _frames():
            logger.on_message_received(frame)
    return path


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_decode_log_verdicts(tmp_path: Path, suffix: str) -> None:
    rows, _ = decode_log(_write(tmp_path / f"capture{suffix}"))
    assert [r.verdict for r in rows] == EXPECTED_VERDICTS
    assert [r.name for r in rows[:6]] == ["YAW_FEEDBACK"] * 6
    assert rows[0].fields == {"yaw_deg": 0.0, "yaw_rate_deg_s": -1.25, "status": "YAW_VALID|YAW_RATE_VALID"}
    assert rows[2].fields["yaw_deg"] == 1.5
    assert rows[6].name is None and rows[6].frame_id == 0x123 and rows[6].fields == {}
    assert rows[8].fields == {
        "sim_time_s": 2.5,
        "active_faults": "DROP",
        "lockstep": True,
        "plant_step": 2500,
    }
    assert rows[8].timestamp - rows[0].timestamp == pytest.approx(0.008)  # .asc stores relative times
    if suffix == ".log":
        assert rows[0].timestamp == pytest.approx(100.0)


def test_logger_with_canutils_writer(tmp_path: Path) -> None:
    path = tmp_path / "direct.log"
    with can.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for frame in _frames()[:3]:
            writer.on_message_received(frame)
    assert [r.verdict for r in decode_log(path)[0]] == ["ok", "ok", "ok (1 lost)"]


def test_format_rows(tmp_path: Path) -> None:
    text = format_rows(decode_log(_write(tmp_path / "c.log"))[0])
    lines = text.splitlines()
    assert len(lines) == len(EXPECTED_VERDICTS) + 1
    assert "YAW_FEEDBACK" in lines[0] and "yaw_deg=0 yaw_rate_deg_s=-1.25" in lines[0]
    assert "ok (1 lost)" in lines[2] and "STALE_COUNTER" in lines[3]
    assert (
        lines[-1] == "11 frames (CRC_MISMATCH: 1, ERROR_FRAME: 1, EXTENDED_ID: 1, STALE_COUNTER: 1, "
        "UNKNOWN_ID: 1, WRONG_LENGTH: 1, ok: 5)"
    )


def test_duav_decode_ok_and_unreadable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["decode", str(_write(tmp_path / "c.log"))]) == 0
    out, err = capsys.readouterr()
    assert "ok (1 lost)" in out and err == ""
    for bad in (tmp_path / "missing.log", tmp_path / "x.unknownformat"):
        if bad.suffix != ".log":
            bad.write_text("hello")
        assert main(["decode", str(bad)]) == 2
        out, err = capsys.readouterr()
        assert ("cannot read" in err or "does not exist" in err) and str(bad) in err and out == ""
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_rejected_known_frames_show_raw_fields(tmp_path: Path) -> None:
    rows, _ = decode_log(_write(tmp_path / "c.log"))
    assert rows[4].verdict == "CRC_MISMATCH" and rows[4].fields["YAW"] == pytest.approx(2.0)


def test_rudder_frames(tmp_path: Path) -> None:
    enc = Encoder()
    path = tmp_path / "r.log"
    with can.Logger(str(path)) as logger:
        for i in range(3):
            logger.on_message_received(enc.encode_can(RudderCmd((i, -i, 0.5, 40.95)), timestamp=float(i)))
    rows, _ = decode_log(path)
    assert [r.verdict for r in rows] == ["ok"] * 3
    assert rows[2].fields == {"rudder_deg": (2.0, -2.0, 0.5, 40.95)}


def test_one_bad_line_is_skipped_counted_and_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 10 item 5: a bad line does not make the whole log unreadable, for decode and for metrics."""
    good = _write(tmp_path / "c.log").read_text().splitlines()
    bad = tmp_path / "bad.log"
    bad.write_bytes(
        ("\n".join([good[0], "(0.1) vcan0 100#ZZ", good[1], "not a frame at all", *good[2:]]) + "\n").encode()
        + b"\xff\xfe binary\n"
    )
    rows, log = decode_log(bad)
    assert len(rows) == len(good)  # every good line decoded, in order
    assert [n for n, _ in log.skipped] == [2, 4, len(good) + 3]
    assert "line 2" in log.problems() and "'ZZ'" in log.problems() and str(bad) in log.problems()
    assert main(["decode", str(bad)]) == 0
    out, err = capsys.readouterr()
    assert f"{len(good)} frames" in out and "3 unreadable line(s)" in err and "line 4" in err
    assert main(["metrics", str(bad)]) == 0
    out, err = capsys.readouterr()
    assert "3 unreadable line(s)" in out and "line 2" in out


def test_garbage_blf_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 10 item 3: a garbage BLF gave a traceback in duav metrics (while duav decode handled it)."""
    junk = tmp_path / "junk.blf"
    junk.write_bytes(bytes(range(256)) * 3)
    for command in ("decode", "metrics"):
        assert main([command, str(junk)]) == 2
        out, err = capsys.readouterr()
        assert out == "" and f"cannot read {junk}" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("content", [b"garbage line\n(12.0) vcan0 100#ZZZ\n", b"", b"\xff\xfe\n\n"])
def test_a_log_with_no_readable_frame_is_an_error_naming_the_file(
    tmp_path: Path, content: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 18: an empty report is not a score. Two malformed lines (or nothing at all) gave "samples 0", exit 0."""
    log = tmp_path / "nothing.log"
    log.write_bytes(content)
    for command in ("metrics", "decode"):
        assert main([command, str(log)]) == 2
        out, err = capsys.readouterr()
        assert out == "" and len(err.strip().splitlines()) == 1 and str(log) in err
        assert ("line 1:" in err) if content.strip() else ("empty" in err)
