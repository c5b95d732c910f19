"""The DroneCAN profile's links (firmware_py.wire.profile), checked against the ``dronecan`` package's own
transport and DSDL code: what the controller sends is what a dronecan node reads, what a dronecan node sends is
what the controller reads, and the receiver refuses what the DBC path refuses (stale, jumping, corrupted,
implausible)."""

from __future__ import annotations

import math

import dronecan
import pytest
from dronecan import transport as dt
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.wire import dsdl, profile, transfer
from firmware_py.wire.codec import Accepted, Rejected, RejectReason
from firmware_py.wire.messages import RudderCmd, YawFeedback

RUDDER = st.floats(-35.0, 35.0)


def _their_transfer(can_id: int, frames: list[bytes]) -> dt.Transfer:
    got = dt.Transfer()
    got.from_frames([dt.Frame(can_id, f) for f in frames])
    return got


def test_the_command_types_are_the_dsdl_constants() -> None:
    command = dronecan.TYPENAMES["uavcan.equipment.actuator.Command"]
    consts = {c.name: c.value for c in command.constants}
    want = {"unitless": consts["COMMAND_TYPE_UNITLESS"], "position": consts["COMMAND_TYPE_POSITION"]}
    assert want == profile.COMMAND_TYPES


@settings(max_examples=100, deadline=None)
@given(
    st.tuples(RUDDER, RUDDER, RUDDER, RUDDER),
    st.sampled_from(["unitless", "position"]),
    st.permutations([7, 8, 9, 10]),
    st.integers(1, 127),
    st.integers(0, 31),
)
def test_an_array_command_is_read_by_dronecan_as_the_rudders(
    rudders: tuple[float, float, float, float], command_type: str, ids: list[int], node: int, tid: int
) -> None:
    commander = profile.ActuatorCommander(node, tuple(ids), command_type, transfer_id=tid)  # type: ignore[arg-type]
    frames = commander.frames(RudderCmd(rudders))
    assert len(frames) == 3 and commander.transfer_id == (tid + 1) % 32
    got = _their_transfer(commander.can_id, frames)
    assert (got.source_node_id, got.data_type_id, got.transfer_id) == (node, 1010, tid)
    commands = got.payload.commands
    assert [c.actuator_id for c in commands] == ids
    assert {c.command_type for c in commands} == {profile.COMMAND_TYPES[command_type]}
    scale = 35.0 if command_type == "unitless" else 180.0 / math.pi
    for c, want in zip(commands, rudders, strict=True):  # float16: a relative step of 2**-11 (half of it rounding)
        assert c.command_value * scale == pytest.approx(want, rel=2**-10, abs=1e-6 * scale)
    back = commander.rudder_deg([{"actuator_id": c.actuator_id, "command_value": c.command_value} for c in commands])
    assert back == pytest.approx(rudders, rel=2**-10, abs=1e-6 * scale)


@pytest.mark.parametrize(
    "bad",
    [
        dict(node_id=0),
        dict(node_id=128),
        dict(actuator_ids=(1, 2, 2, 4)),
        dict(actuator_ids=(1, 2, 3)),
        dict(actuator_ids=(1, 2, 3, 256)),
        dict(command_type="pwm"),
        dict(full_deflection_deg=0.0),
    ],
)
def test_a_bad_actuator_configuration_is_refused(bad: dict[str, object]) -> None:
    kwargs: dict[str, object] = {"node_id": 20, **bad}
    with pytest.raises(ValueError):
        profile.ActuatorCommander(**kwargs)  # type: ignore[arg-type]


def _solution_by_dronecan(node: int, tid: int, q: list[float], rate_rad_s: float) -> tuple[int, list[bytes]]:
    """A Solution made by the dronecan package alone, as a third-party AHRS would send it."""
    msg = dronecan.uavcan.equipment.ahrs.Solution(orientation_xyzw=q, angular_velocity=[0.0, 0.0, rate_rad_s])
    frames = dt.Transfer(
        transfer_id=tid, source_node_id=node, transfer_priority=transfer.PRIORITY_HIGH, payload=msg
    ).to_frames()
    return frames[0].message_id, [bytes(f.bytes) for f in frames]


def _feed(rx: profile.AttitudeReceiver, can_id: int, frames: list[bytes]) -> Accepted | Rejected | None:
    results = [rx.feed(can_id, f) for f in frames]
    assert results[:-1] == [None] * (len(frames) - 1)
    return results[-1]


@settings(max_examples=100, deadline=None)
@given(st.floats(-179.0, 179.0), st.floats(-200.0, 200.0), st.integers(0, 31))
def test_a_solution_from_a_dronecan_ahrs_is_the_yaw_feedback(yaw_deg: float, rate_deg_s: float, tid: int) -> None:
    half = math.radians(yaw_deg) / 2
    can_id, frames = _solution_by_dronecan(
        30, tid, [0.0, 0.0, math.sin(half), math.cos(half)], math.radians(rate_deg_s)
    )
    assert len(frames) == 5
    got = _feed(profile.AttitudeReceiver(30), can_id, frames)
    assert isinstance(got, Accepted)
    # float16 quaternion: the yaw within 0.1 deg; the rate to float16's relative step
    assert got.message.yaw_deg == pytest.approx(yaw_deg, abs=0.1)
    assert got.message.yaw_rate_deg_s == pytest.approx(rate_deg_s, rel=2**-10, abs=1e-3)
    # and the plant's own encoder gives dronecan's bytes
    assert profile.ahrs_solution(30, yaw_deg, rate_deg_s, tid) == (can_id, frames)


def test_the_yaw_is_unwrapped_across_the_half_turn() -> None:
    rx = profile.AttitudeReceiver(30)
    yaws = []
    for tid, yaw in enumerate([170.0, 179.0, -179.0, -170.0, -100.0, 100.0]):
        got = _feed(rx, *profile.ahrs_solution(30, yaw, 0.0, tid))
        assert isinstance(got, Accepted)
        yaws.append(got.message.yaw_deg)
    assert yaws == pytest.approx([170.0, 179.0, 181.0, 190.0, 260.0, 100.0], abs=0.1)


def test_a_replayed_old_solution_never_costs_the_genuine_one_after_it() -> None:
    """The transfer id as alive counter, as on the DBC path: an old transfer again is a jump that keeps the
    reference, so the next genuine transfer is accepted with nothing lost."""
    rx = profile.AttitudeReceiver(30)
    for tid in range(10):
        assert isinstance(_feed(rx, *profile.ahrs_solution(30, float(tid), 0.0, tid)), Accepted)
    replay = _feed(rx, *profile.ahrs_solution(30, 2.0, 0.0, 2))
    assert isinstance(replay, Rejected) and replay.reason is RejectReason.COUNTER_JUMP
    genuine = _feed(rx, *profile.ahrs_solution(30, 10.0, 0.0, 10))
    assert isinstance(genuine, Accepted) and genuine.lost_frames == 0
    assert genuine.message.yaw_deg == pytest.approx(10.0, abs=0.1)


def test_stale_jumping_corrupted_and_implausible_solutions_are_refused() -> None:
    rx = profile.AttitudeReceiver(30)
    assert isinstance(_feed(rx, *profile.ahrs_solution(30, 10.0, 1.0, 5)), Accepted)
    stale = _feed(rx, *profile.ahrs_solution(30, 10.0, 1.0, 5))
    assert isinstance(stale, Rejected) and stale.reason is RejectReason.STALE_COUNTER
    two_lost = _feed(rx, *profile.ahrs_solution(30, 10.0, 1.0, 8))
    assert isinstance(two_lost, Accepted) and two_lost.lost_frames == 2
    jump = _feed(rx, *profile.ahrs_solution(30, 10.0, 1.0, 20))
    assert isinstance(jump, Rejected) and jump.reason is RejectReason.COUNTER_JUMP
    assert isinstance(_feed(rx, *profile.ahrs_solution(30, 10.0, 1.0, 21)), Accepted)  # resynchronised
    can_id, frames = profile.ahrs_solution(30, 10.0, 1.0, 22)
    frames[2] = bytes((frames[2][0] ^ 0x10,)) + frames[2][1:]
    corrupted = _feed(rx, can_id, frames)
    assert isinstance(corrupted, Rejected) and corrupted.reason is RejectReason.CRC_MISMATCH
    with pytest.raises(dt.TransferError, match="CRC"):
        _their_transfer(can_id, frames)
    not_unit = _feed(rx, *_solution_by_dronecan(30, 23, [0.0, 0.0, 0.0, 0.5], 0.0))
    assert isinstance(not_unit, Rejected) and not_unit.reason is RejectReason.OUT_OF_RANGE
    nan = _feed(rx, *_solution_by_dronecan(30, 24, [0.0, 0.0, 0.0, 1.0], math.nan))
    assert isinstance(nan, Rejected) and nan.reason is RejectReason.NOT_FINITE
    assert rx.rejected == 5 and rx.transfers == 3 and rx.lost == 2
    # another node's Solution and other data types are not this receiver's business
    assert all(rx.feed(cid, f) is None for cid, fs in [profile.ahrs_solution(31, 0.0, 0.0, 0)] for f in fs)
    sid, sframes = profile.servo_status(40, 1, 3.0, 0)
    assert all(rx.feed(sid, f) is None for f in sframes)


def test_servo_status_is_read_by_dronecan_and_counted() -> None:
    rx = profile.ServoStatusReceiver((1, 2, 3, 4))
    for k, position_deg in enumerate([3.0, -4.5, 10.0, -35.0]):
        can_id, frames = profile.servo_status(40 + k, k + 1, position_deg, 0)
        assert len(frames) == 2
        theirs = _their_transfer(can_id, frames).payload
        assert theirs.actuator_id == k + 1 and math.degrees(theirs.position) == pytest.approx(position_deg, rel=1e-3)
        assert math.isnan(theirs.force) and theirs.power_rating_pct == 127
        assert [rx.feed(can_id, f) for f in frames][-1] is not None
    assert rx.received == 4
    assert [math.degrees(rx.positions_rad[a]) for a in (1, 2, 3, 4)] == pytest.approx(
        [3.0, -4.5, 10.0, -35.0], rel=1e-3
    )


def test_the_codec_is_generated_from_the_dsdl_not_the_package_objects() -> None:
    # the generated source names no dronecan object: the package is read at start-up, then out of the path
    source = dsdl.data_type(profile.AHRS_SOLUTION).message.source  # type: ignore[union-attr]
    assert "dronecan" not in source and "def encode" in source and "def decode" in source


# --- a node's link: the actuator send rate, neutral at once; the bus load of the profile -----------------


def _controller_link(every: float) -> profile.DroneCanLink:
    return profile.DroneCanLink(
        profile.CONTROLLER, profile.LinkSettings(actuators=True, attitude=True, actuator_every=every)
    )


def test_the_array_command_goes_out_at_its_own_rate_and_neutral_at_once() -> None:
    link = _controller_link(0.4)  # 400 Hz of a 1 kHz task
    sent = [bool(link.frames(RudderCmd((1.0, 1.0, 1.0, 1.0)))) for _ in range(10)]
    assert sent == [True, False, False, True, False, True, False, False, True, False]  # the first at once, 4 in 10
    assert link.frames(RudderCmd((2.0, 2.0, 2.0, 2.0)))  # due
    assert link.frames(RudderCmd((0.0, 0.0, 0.0, 0.0)))  # not due, but neutral after a non-neutral command: now
    assert not link.frames(RudderCmd((0.0, 0.0, 0.0, 0.0)))  # and then at the rate again
    assert link.commands_sent == 6 and link.commands_held == 7
    assert link.frames(YawFeedback(0.0, 0.0, profile._VALID)) is None  # the controller's side sends no feedback


def test_the_plant_link_reads_the_controller_link() -> None:
    ctrl = _controller_link(1.0)
    plant = profile.DroneCanLink(
        profile.PLANT, profile.LinkSettings(actuators=True, attitude=True, ahrs_node_id=30, status_every=2)
    )
    got = [plant.take(can_id, data) for can_id, data in ctrl.frames(RudderCmd((3.5, -3.5, 10.0, 0.0)))]
    assert isinstance(got[-1], Accepted)
    assert got[-1].message.rudder_deg == pytest.approx((3.5, -3.5, 10.0, 0.0), abs=35 * 2**-11)
    fb = [ctrl.take(can_id, data) for can_id, data in plant.frames(YawFeedback(12.0, -3.0, profile._VALID))]
    assert isinstance(fb[-1], Accepted) and fb[-1].message.yaw_deg == pytest.approx(12.0, abs=0.01)
    assert plant.servo_statuses() == [] and len(plant.servo_statuses()) == 8  # 4 servos x 2 frames, every 2nd
    with pytest.raises(ValueError, match="AHRS node id"):
        profile.DroneCanLink(profile.PLANT, profile.LinkSettings(attitude=True, ahrs_node_id=0))


def test_the_dronecan_profile_fits_half_the_bus_at_its_default_rates() -> None:
    from firmware_py.config import ControllerSettings
    from firmware_py.wire import busload

    shapes = busload.dronecan_transfers()
    assert shapes == {"ArrayCommand": [8, 8, 5], "ahrs.Solution": [8, 8, 8, 8, 4], "actuator.Status": [8, 4]}
    assert busload.transfer_bits([8, 8, 5], stuffing=False) == 369 and busload.transfer_bits([8, 8, 5]) == 450
    rates = busload.nominal_rates()
    del rates["RUDDER_CMD"], rates["YAW_FEEDBACK"]
    default = {"ArrayCommand": ControllerSettings().actuator_rate_hz, "actuator.Status": 40.0, "ahrs.Solution": 200.0}
    assert busload.dronecan_load(rates, default) <= 0.50
    at_1khz = {**default, "ArrayCommand": 1000.0, "ahrs.Solution": 1000.0}
    assert busload.dronecan_load(rates, at_1khz) > 1.0  # why the profile has its own rates


# --- the controller as a DroneCAN node ---------------------------------------------------------------------


def test_node_status_at_1_hz_with_the_state_mapped_and_get_node_info_answered_to_a_dronecan_client() -> None:
    from firmware_py import config
    from firmware_py.wire.messages import CtrlFault, CtrlState, CtrlStatus, Law

    settings = config.build(actuators="dronecan", attitude="dronecan", node_id=42)
    link = profile.link_for(profile.CONTROLLER, settings)

    def status(state: CtrlState, faults: int = 0) -> CtrlStatus:
        return CtrlStatus(state, CtrlFault(faults), Law.TDE_ISMC, False, 0, 0, 0, 0.0)

    sent = [link.after(status(CtrlState.BOOT))] + [link.after(status(CtrlState.TRACKING)) for _ in range(49)]
    sent += [link.after(status(CtrlState.FAILSAFE, 1))] + [link.after(status(CtrlState.ARMED, 8)) for _ in range(50)]
    due = [k for k, frames in enumerate(sent) if frames]
    assert due == [0, 50, 100]  # one NodeStatus per 50 CTRL_STATUS (20 ms): 1 Hz
    node_status = dronecan.uavcan.protocol.NodeStatus
    seen = []
    for k in due:
        ((can_id, data),) = sent[k]
        got = _their_transfer(can_id, [data])
        assert got.source_node_id == 42 and got.data_type_id == 341
        p = got.payload
        seen.append((p.uptime_sec, p.health, p.mode, p.sub_mode, p.vendor_specific_status_code))
    assert seen == [
        (0, node_status().HEALTH_OK, node_status().MODE_INITIALIZATION, 0, 0),
        (1, node_status().HEALTH_ERROR, node_status().MODE_OPERATIONAL, 4, 1),
        (2, node_status().HEALTH_WARNING, node_status().MODE_OPERATIONAL, 2, 8),
    ]
    # a GetNodeInfo request from a dronecan client (node 100) to node 42
    request = dt.Transfer(
        transfer_id=9,
        source_node_id=100,
        dest_node_id=42,
        service_not_message=True,
        request_not_response=True,
        transfer_priority=transfer.PRIORITY_MEDIUM,
        payload=dronecan.uavcan.protocol.GetNodeInfo.Request(),
    ).to_frames()
    for f in request:
        assert link.take(f.message_id, bytes(f.bytes)) is None
    reply = link.after(status(CtrlState.TRACKING))
    assert reply and {can_id for can_id, _ in reply} == {
        transfer.service_id(transfer.PRIORITY_MEDIUM, 1, False, 100, 42)
    }
    got = _their_transfer(reply[0][0], [d for _, d in reply])
    assert got.transfer_id == 9 and not got.request_not_response and got.dest_node_id == 100
    info = got.payload
    assert bytes(info.name).decode() == profile.NODE_NAME
    assert (info.software_version.major, info.software_version.minor) == (0, 1)
    assert bytes(info.hardware_version.unique_id) == profile.unique_id(42) != profile.unique_id(43)
    assert info.status.sub_mode == 2  # the status when the request came: ARMED
    assert link.after(status(CtrlState.TRACKING)) == []  # answered once


def test_duav_decode_reads_dronecan_transfers_and_names_their_faults() -> None:
    import can

    from firmware_py.wire.logdecode import decode_frames, format_rows

    can_id, frames = profile.ahrs_solution(30, 20.0, 1.5, 3)
    bad_id, bad = profile.ahrs_solution(30, 20.0, 1.5, 4)
    bad[1] = bytes((bad[1][0] ^ 1,)) + bad[1][1:]
    log = [
        can.Message(arbitration_id=i, data=d, is_extended_id=True, timestamp=k * 1e-4)
        for k, (i, d) in enumerate([(can_id, f) for f in frames] + [(bad_id, f) for f in bad])
    ]
    rows = decode_frames(log)
    assert [r.verdict for r in rows] == ["in transfer"] * 4 + ["ok"] + ["in transfer"] * 4 + ["CRC_MISMATCH"]
    assert {r.name for r in rows} == {"Solution"}
    done = rows[4].fields
    assert done["source"] == 30 and done["transfer_id"] == 3
    assert done["angular_velocity"][2] == pytest.approx(math.radians(1.5), rel=1e-3)
    assert format_rows(rows).endswith("10 frames (CRC_MISMATCH: 1, in transfer: 8, ok: 1)\n")
