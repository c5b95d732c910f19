"""The HIL on the DroneCAN profile (virtual bus): lockstep equals ``duav sim --wire`` on the same profile, every
DroneCAN frame of the run is what the ``dronecan`` package's own transport and DSDL code read, and bad input is
one line and exit 2."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import can
import pytest
from dronecan import transport as dt

from firmware_py.wire import dsdl, transfer
from hil.orchestrate import HilRun, run_hil
from hil.plant import plant_params
from hil.sim import sim_settings, simulate
from tests.unit.test_dsdl_codec import _as_dict, _same

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("reference", "law", "plant"),
    [("c", "tde-ismc", "paper"), ("d", "smc", "paper"), ("c", "tde-ismc-smooth", "realistic")],
)
def test_lockstep_on_dronecan_equals_sim_wire_on_dronecan(tmp_path: Path, reference: str, law: str, plant: str) -> None:
    result = run_hil(
        HilRun(
            interface="virtual",
            reference=reference,
            law=law,
            plant=plant,
            lockstep=True,
            duration_s=0.5,
            actuators="dronecan",
            attitude="dronecan",
            log=tmp_path / "run.log",
        )
    )
    report = result.report
    params = plant_params(plant)
    rec = simulate(
        law,
        [reference],
        params,
        sim_settings(params, actuators="dronecan", attitude="dronecan"),
        duration_s=0.5,
        wire=True,
    )[0]
    m = rec.metrics("measured")
    assert report.samples == len(rec.t_s) == 500
    assert report.rmse == pytest.approx(m.rmse, rel=1e-9)
    assert report.itae == pytest.approx(m.itae, rel=1e-9)
    assert report.control_tv == pytest.approx(m.control_tv, rel=1e-9)
    assert report.e2e_errors == {} and "TRACKING" in report.controller_states
    # the rudders and the feedback crossed the bus as DroneCAN transfers, not as DBC frames
    assert report.frames["ArrayCommand"] >= 500 and report.frames["Solution"] >= 500
    assert "RUDDER_CMD" not in report.frames and "YAW_FEEDBACK" not in report.frames
    # and float16 changes the figures (a little): the DBC profile's run is not this one
    dbc = simulate(law, [reference], params, sim_settings(params), duration_s=0.5, wire=True)[0].metrics("measured")
    assert dbc.rmse != m.rmse and dbc.rmse == pytest.approx(m.rmse, rel=1e-2)


def test_every_dronecan_frame_of_a_run_is_read_alike_by_the_dronecan_package(tmp_path: Path) -> None:
    """Over a recorded lockstep run: the package's TransferManager assembles the same transfers from the frames as
    this project's receiver, its Transfer.from_frames accepts each (CRC, toggle, transfer id) and its DSDL code
    decodes every payload to the values the generated codec decodes."""
    run_hil(
        HilRun(
            interface="virtual",
            reference="c",
            law="tde-ismc",
            lockstep=True,
            duration_s=0.3,
            actuators="dronecan",
            attitude="dronecan",
            log=tmp_path / "run.log",
        )
    )
    types = dsdl.profile()
    ours_rx = transfer.Reassembler({(t.data_type_id, t.is_service): t.crc_seed for t in types.values()})
    by_id = {(t.data_type_id, t.is_service): t for t in types.values()}
    theirs_rx = dt.TransferManager()
    kinds: dict[str, int] = {}
    with can.LogReader(str(tmp_path / "run.log")) as log:
        for frame in log:
            if not frame.is_extended_id:
                continue
            ours = ours_rx.feed(frame.arbitration_id, bytes(frame.data))
            theirs = theirs_rx.receive_frame(dt.Frame(frame.arbitration_id, bytes(frame.data)))
            assert (ours is None) == (theirs is None)
            if ours is None:
                continue
            assert isinstance(ours, transfer.Transfer)
            got = dt.Transfer()
            got.from_frames(theirs)
            t = by_id[(ours.header.data_type_id, ours.header.is_service)]
            assert (got.data_type_id, got.source_node_id, got.transfer_id) == (
                t.data_type_id,
                ours.header.source,
                ours.transfer_id,
            )
            fields = got.payload._type.fields
            assert _same(_as_dict(got.payload, fields)) == _same(t.message.decode(ours.payload))  # type: ignore
            kinds[t.name] = kinds.get(t.name, 0) + 1
    assert kinds["uavcan.equipment.actuator.ArrayCommand"] >= 300
    assert kinds["uavcan.equipment.ahrs.Solution"] >= 300
    assert kinds["uavcan.equipment.actuator.Status"] >= 4  # the four servos answer (every 100 steps)
    assert kinds["uavcan.protocol.NodeStatus"] >= 1  # the controller announces itself (1 Hz, the first at once)


def test_the_metrics_of_a_dronecan_recording_are_read_from_its_29_bit_frames(tmp_path: Path) -> None:
    run_hil(
        HilRun(
            interface="virtual",
            reference="c",
            law="tde-ismc",
            lockstep=True,
            duration_s=0.2,
            actuators="dronecan",
            attitude="dronecan",
            log=tmp_path / "run.asc",
        )
    )
    out = subprocess.run(
        [sys.executable, "-m", "duav", "metrics", str(tmp_path / "run.asc"), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    import json

    doc = json.loads(out.stdout)
    assert doc["samples"] == 200 and doc["rmse"] is not None and math.isfinite(doc["rmse"])


def _duav(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "duav", *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (("controller", "--actuators", "canopen"), ("actuators", "dbc, dronecan")),
        (("controller", "--attitude", "uavcan"), ("attitude", "dbc, dronecan")),
        (("controller", "--node-id", "0"), ("node_id", "[1, 127]")),
        (("controller", "--node-id", "128"), ("node_id", "[1, 127]")),
        (("plant", "--actuators", "x"), ("actuators",)),
        (("hil", "--attitude", "x"), ("attitude",)),
    ],
)
def test_bad_profile_input_is_one_line_and_exit_2(args: tuple[str, ...], names: tuple[str, ...]) -> None:
    proc = _duav(*args)
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for name in names:
        assert name in errors[0], (name, errors[0])


def test_two_actuators_with_one_id_are_refused(tmp_path: Path) -> None:
    toml = tmp_path / "c.toml"
    toml.write_text('[wire]\nactuators = "dronecan"\n[dronecan]\nactuator_id_1 = 5\nactuator_id_3 = 5\n')
    proc = _duav("controller", "--check-config", str(toml))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "actuator_id_1..4" in errors[0] and "[5, 2, 5, 4]" in errors[0], proc.stderr
