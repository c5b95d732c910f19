"""The plant core (issue 14): servo watchdog to the sample, each ``--fault`` kind, the flight computer's frames.

The sample period is 1/1024 s (and the watchdog a whole number of samples), so ``k * dt`` and its differences
are exact: the watchdog test tells ``>`` from ``>=``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_py.control.references import ReferenceSpec, evaluate, get_reference
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Rejected, RejectReason
from firmware_py.wire.messages import (
    CtrlCmd,
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    ModeReq,
    PlantFault,
    PlantStatus,
    Reference,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
)
from hil.faults import Faults, parse
from hil.plant import YawPlant, plant_params
from hil.plant_core import PLANT_STEP_MODULO, PlantCore, _saturate

DT = 2**-10
VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
YAW_HI = dbc.signal_range("YAW_FEEDBACK", "YAW")[1]
RATE_LO = dbc.signal_range("YAW_FEEDBACK", "YAW_RATE")[0]


def make(faults: Faults = Faults(), *, dt_s: float = DT, reference: str = "c", **kwargs: object) -> PlantCore:
    params = kwargs.pop("params", plant_params("paper"))
    return PlantCore(params, reference, Law.SMC, dt_s=dt_s, faults=faults, **kwargs)  # type: ignore[arg-type]


def rudder(deg: float = 1.0) -> Accepted:
    return Accepted(RudderCmd((deg, deg, deg, deg)), 0, dbc.frame_id("RUDDER_CMD"))


def status(state: CtrlState) -> Accepted:
    return Accepted(CtrlStatus(state, CtrlFault(0), Law.SMC, False, 0, 0, 0, 0.0), 0, dbc.frame_id("CTRL_STATUS"))


# --- the servo watchdog -------------------------------------------------------------------------------------------


def test_servos_hold_a_command_for_exactly_the_watchdog_time_then_go_neutral() -> None:
    core = make(params=plant_params("paper", servo_watchdog_s=64 * DT))
    assert core.watchdog_s == 64 * DT
    k0 = 10
    assert core.on_frame(rudder(2.5), k0 * DT) is True
    for k in range(k0, k0 + 65):  # age 0..64 samples: the command
        np.testing.assert_array_equal(core.servo_command(k * DT), [2.5] * 4)
    assert core.summary.watchdog_neutral_steps == 0
    np.testing.assert_array_equal(core.servo_command((k0 + 65) * DT), [0.0] * 4)
    np.testing.assert_array_equal(core.servo_command((k0 + 66) * DT), [0.0] * 4)
    assert core.summary.watchdog_neutral_steps == 2
    assert core.on_frame(rudder(-1.0), (k0 + 66) * DT)  # a fresh command restarts it
    np.testing.assert_array_equal(core.servo_command((k0 + 130) * DT), [-1.0] * 4)
    assert core.summary.commands_received == 2


def test_the_servos_hold_the_command_as_degrees_in_floats() -> None:
    core = make()
    core.on_frame(Accepted(RudderCmd((1, 2, 3, 4)), 0, dbc.frame_id("RUDDER_CMD")), 0.0)  # type: ignore[arg-type]
    held = core.servo_command(0.0)
    assert held.dtype == np.float64 and held.tolist() == [1.0, 2.0, 3.0, 4.0]


def test_the_watchdog_is_at_least_five_samples() -> None:
    core = make(params=plant_params("paper", servo_watchdog_s=DT))
    assert core.watchdog_s == 5 * DT
    core.on_frame(rudder(3.0), 0.0)
    assert core.servo_command(5 * DT)[0] == 3.0 and core.servo_command(6 * DT)[0] == 0.0


def test_servos_are_neutral_before_any_command_and_the_vehicle_moves_with_what_they_hold() -> None:
    core = make(params=plant_params("paper", servo_watchdog_s=8 * DT))
    np.testing.assert_array_equal(core.servo_command(0.0), [0.0] * 4)
    assert core.summary.watchdog_neutral_steps == 1
    core.on_frame(rudder(4.0), 0.0)
    reference = YawPlant(plant_params("paper", servo_watchdog_s=8 * DT), DT)
    for k in range(20):  # the command for 9 samples (age 0..8), then neutral
        core.advance(k)
        reference.step(np.full(4, 4.0 if k <= 8 else 0.0))
        np.testing.assert_array_equal(core.plant.applied_deg, reference.applied_deg)
    assert core.summary.steps == 20 and float(core.plant.yaw_deg) == float(reference.yaw_deg) != 0.0


def test_only_a_valid_rudder_command_moves_the_servos() -> None:
    core = make()
    assert core.on_frame(Rejected(RejectReason.CRC_MISMATCH, dbc.frame_id("RUDDER_CMD"), "x"), 0.0) is False
    assert core.on_frame(Accepted(YawSetpoint(1.0, 0.0, 0.0), 0, dbc.frame_id("YAW_SETPOINT")), 0.0) is False
    assert core.last_command_s == -math.inf and core.summary.commands_received == 0
    np.testing.assert_array_equal(core.command, [0.0] * 4)


def test_the_controller_state_is_followed_from_ctrl_status() -> None:
    core = make()
    assert core.controller_state is None and not core.armed()
    for state, armed in (
        (CtrlState.DISARMED, False),
        (CtrlState.ARMED, True),
        (CtrlState.ARMED, True),
        (CtrlState.TRACKING, True),
        (CtrlState.FAILSAFE, False),
        (CtrlState.TRACKING, True),
    ):
        assert core.on_frame(status(state), 0.0) is False
        assert core.controller_state is state and core.armed() is armed
    assert core.summary.controller_states == ["DISARMED", "ARMED", "TRACKING", "FAILSAFE", "TRACKING"]


# --- the IMU and its faults ----------------------------------------------------------------------------------------


def test_feedback_is_the_measurement_valid_without_faults() -> None:
    core = make()
    core.on_frame(rudder(5.0), 0.0)
    for k in range(50):
        core.advance(k)
    yaw, rate = (float(x) for x in core.plant.measurement)
    assert yaw != 0.0 and rate != 0.0
    assert core.feedback(50 * DT) == YawFeedback(yaw, rate, VALID)


@pytest.mark.parametrize(
    ("yaw", "rate", "expected"),
    [
        (YAW_HI, 0.0, (YAW_HI, 0.0, VALID)),  # on the range's edge: valid
        (YAW_HI + 1.0, 2.0, (YAW_HI, 2.0, FeedbackStatus(0))),  # out of the sensor's range: saturated, invalid
        (1.0, RATE_LO - 1.0, (1.0, RATE_LO, FeedbackStatus(0))),
        (math.inf, 1.0, (YAW_HI, 1.0, FeedbackStatus(0))),
        (math.nan, 1.0, (0.0, 0.0, FeedbackStatus(0))),  # not a number: zeros, invalid
        (1.0, math.nan, (0.0, 0.0, FeedbackStatus(0))),
    ],
)
def test_a_measurement_out_of_the_signal_range_is_reported_invalid(
    yaw: float, rate: float, expected: tuple[float, float, FeedbackStatus]
) -> None:
    core = make()
    core.plant.measurement = (np.float64(yaw), np.float64(rate))
    assert core.feedback(0.0) == YawFeedback(*expected)


def test_silence_withholds_exactly_the_window() -> None:
    core = make(parse(["silence=0.5:0.25"]))
    sent = [core.feedback(k * DT) is not None for k in range(1024)]
    assert sent == [not (512 <= k < 768) for k in range(1024)]


@pytest.mark.parametrize("p", [0.1, 0.25, 0.7])
def test_drop_withholds_a_share_p_of_the_feedback(p: float) -> None:
    core = make(parse([f"drop={p}"]))
    n = 8000
    dropped = sum(core.feedback(k * DT) is None for k in range(n)) / n
    assert abs(dropped - p) < 4 * math.sqrt(p * (1 - p) / n), dropped  # 4 sigma of a binomial share


def test_drop_one_withholds_all_and_drop_is_seeded() -> None:
    core = make(parse(["drop=1"]))
    assert all(core.feedback(k * DT) is None for k in range(200))

    def pattern(seed: int) -> list[bool]:
        c = make(dataclasses.replace(parse(["drop=0.5"]), seed=seed))
        return [c.feedback(k * DT) is None for k in range(200)]

    assert pattern(1) == pattern(1) and pattern(1) != pattern(2)


def test_a_noise_burst_has_the_set_std_on_the_rate_a_tenth_on_the_yaw_only_inside_its_window() -> None:
    core = make(parse(["noise=0.5:2:3"]))
    core.plant.measurement = (np.float64(50.0), np.float64(-20.0))  # the noise is added to the measurement
    clean = YawFeedback(50.0, -20.0, VALID)
    assert core.feedback(0.5 - DT) == clean and core.feedback(2.5) == clean
    frames = [core.feedback(0.5 + k * DT) for k in range(2048)]
    yaw = np.array([f.yaw_deg for f in frames])
    rate = np.array([f.yaw_rate_deg_s for f in frames])
    assert all(f.status == VALID for f in frames)
    assert np.std(rate) == pytest.approx(3.0, rel=0.08) and np.std(yaw) == pytest.approx(0.3, rel=0.08)
    assert abs(np.mean(rate) + 20.0) < 0.3 and abs(np.mean(yaw) - 50.0) < 0.03
    again = make(parse(["noise=0.5:2:3"]))
    again.plant.measurement = core.plant.measurement
    assert [again.feedback(0.5 + k * DT) for k in range(2048)] == frames  # seeded


def test_the_noise_is_the_seeded_generators_stream_added_to_the_measurement() -> None:
    """Reproducible bit for bit: per noisy sample, a yaw draw (STD/10) then a rate draw (STD) of
    ``numpy.random.default_rng(seed)``; no draw is spent on a drop fault that is not configured."""
    core = make(dataclasses.replace(parse(["noise=0:1:2"]), seed=7))
    core.plant.measurement = (np.float64(1.0), np.float64(2.0))
    rng = np.random.default_rng(7)
    for k in range(50):
        yaw = 1.0 + float(rng.normal(0, 0.2))
        rate = 2.0 + float(rng.normal(0, 2.0))
        assert core.feedback(k * DT) == YawFeedback(yaw, rate, VALID)


def test_delay_fault_delivers_the_feedback_whole_samples_late() -> None:
    plain, late = make(dt_s=0.001), make(parse(["delay=3"]), dt_s=0.001)
    for core in (plain, late):
        core.on_frame(rudder(5.0), 0.0)
    seen_plain, seen_late = [], []
    for k in range(40):
        seen_plain.append(plain.feedback(k * 0.001))
        seen_late.append(late.feedback(k * 0.001))
        plain.advance(k)
        late.advance(k)
    assert seen_late[3:] == seen_plain[:-3] and seen_plain[10] != seen_plain[9]


def test_stuck_rudder_fault_freezes_that_rudder() -> None:
    core = make(parse(["stuck=2:3.5"]))
    core.on_frame(rudder(-1.0), 0.0)
    core.advance(0)
    np.testing.assert_array_equal(core.plant.applied_deg, [-1.0, 3.5, -1.0, -1.0])


@pytest.mark.parametrize("flag", ["kscale=2", "qscale=0.5", "pscale=3"])
def test_model_scale_faults_change_the_true_vehicle(flag: str) -> None:
    faults = parse([flag])
    core, nominal = make(faults), make()
    truth = YawPlant(plant_params("paper"), DT, faults=faults)
    for k in range(500):
        for c in (core, nominal):
            c.on_frame(rudder(5.0), k * DT)
        core.advance(k)
        nominal.advance(k)
        truth.step(np.full(4, 5.0))
    assert float(core.plant.yaw_deg) == float(truth.yaw_deg) != float(nominal.plant.yaw_deg)


# --- the flight computer's frames ------------------------------------------------------------------------------


def test_cyclic_frames_at_their_dbc_cycle_times() -> None:
    core = make(dt_s=0.001)
    assert (core.ctrl_cmd_every, core.status_every) == (
        round(dbc.cycle_time_s("CTRL_CMD") / 0.001),
        round(dbc.cycle_time_s("PLANT_STATUS") / 0.001),
    )
    cmd_at, status_at = [], []
    for k in range(401):
        for m in core.periodic(k):
            (cmd_at if isinstance(m, CtrlCmd) else status_at).append(k)
            if isinstance(m, CtrlCmd):
                assert m == CtrlCmd(ModeReq.TRACK, Law.SMC, Reference.SETPOINT)
    assert cmd_at == list(range(0, 401, core.ctrl_cmd_every)) and len(cmd_at) == 5
    assert status_at == list(range(0, 401, core.status_every)) and len(status_at) == 21


def test_cycle_times_are_at_least_one_sample() -> None:
    core = make(dt_s=0.5)
    assert (core.ctrl_cmd_every, core.status_every) == (1, 1)
    assert [type(m) for m in core.periodic(3)] == [CtrlCmd, PlantStatus]


def test_plant_status_carries_time_faults_lockstep_and_the_wrapping_step() -> None:
    core = make(parse(["noise=1:1:1"]), lockstep=True)
    k = 20 * 3277  # a multiple of the status cycle past the PLANT_STEP range
    assert k > PLANT_STEP_MODULO and k % core.status_every == 0
    st = next(m for m in core.periodic(k) if isinstance(m, PlantStatus))
    t = k * DT
    assert st.plant_step == k % 65536 == k - 65536 and st.lockstep is True
    assert abs(st.sim_time_s - t) <= 0.0005 and abs(st.sim_time_s * 1000 - round(st.sim_time_s * 1000)) < 1e-6
    assert st.active_faults == PlantFault(0)  # the noise window is [1, 2) s
    st = next(m for m in make(parse(["noise=1:1:1"])).periodic(1040) if isinstance(m, PlantStatus))
    assert st.active_faults == PlantFault.NOISE_BURST and st.lockstep is False and st.plant_step == 1040


def test_ctrl_cmd_requests_the_mode_with_the_runs_law() -> None:
    core = make()
    for mode in ModeReq:
        assert core.ctrl_cmd(mode) == CtrlCmd(mode, Law.SMC, Reference.SETPOINT)


@pytest.mark.parametrize(("every", "expected"), [(0, 1), (1, 1), (3, 3)])
def test_sample_sends_cyclic_frames_then_the_setpoint_every_n_samples(every: int, expected: int) -> None:
    core = make(dt_s=0.001, reference="d", setpoint_every=every)
    assert core.setpoint_every == expected
    for k in range(1, 13):
        frames, fb = core.sample(k)
        kinds = [type(m) for m in frames]
        assert (YawSetpoint in kinds) is (k % expected == 0), k
        if YawSetpoint in kinds:
            assert kinds[-1] is YawSetpoint
            yaw, rate, acc = (float(x) for x in evaluate(get_reference("d"), k * 0.001))
            assert frames[-1] == YawSetpoint(yaw, rate, acc) and rate != 0.0 and acc != 0.0
        assert fb == YawFeedback(0.0, 0.0, VALID)
    assert core.summary.feedback_sent == 12


def test_withheld_feedback_is_not_counted_as_sent() -> None:
    core = make(parse(["silence=0:1"]))
    assert core.sample(3)[1] is None and core.summary.feedback_sent == 0


def test_setpoints_saturate_at_their_dbc_range() -> None:
    core = make()
    core.spec = ReferenceSpec("huge", "sine", 1e4, 1.0, 0.0, 10.0, "beyond every setpoint signal")
    sp = core.setpoint(0.3)
    for value, signal in zip(
        (sp.yaw_ref_deg, sp.yaw_rate_ref_deg_s, sp.yaw_acc_ref_deg_s2),
        ("YAW_REF", "YAW_RATE_REF", "YAW_ACC_REF"),
        strict=True,
    ):
        assert value in dbc.signal_range("YAW_SETPOINT", signal), (signal, value)
    assert sp.yaw_ref_deg > 0 and sp.yaw_rate_ref_deg_s < 0 and sp.yaw_acc_ref_deg_s2 < 0  # sin > 0, cos < 0 at 0.3 s
    lo, hi = dbc.signal_range("YAW_FEEDBACK", "YAW")
    assert (_saturate("YAW_FEEDBACK", "YAW", -1e9), _saturate("YAW_FEEDBACK", "YAW", 1e9)) == (lo, hi)
    assert _saturate("YAW_FEEDBACK", "YAW", 1.0) == 1.0


def test_defaults_one_khz_free_running_no_fault_a_setpoint_every_sample() -> None:
    params = plant_params("paper")
    core = PlantCore(params, "c", Law.TDE_ISMC)
    assert (core.dt_s, core.lockstep, core.faults, core.setpoint_every, core.params) == (
        0.001,
        False,
        Faults(),
        1,
        params,
    )
    assert core.n_steps == round(get_reference("c").horizon_s / 0.001) and core.law is Law.TDE_ISMC
    assert core.spec is get_reference("c") and core.plant.dt_s == 0.001


def test_run_length_is_the_duration_or_the_reference_horizon() -> None:
    assert make(duration_s=0.5).n_steps == 512
    assert make(reference="a").n_steps == round(get_reference("a").horizon_s / DT)
    assert make(dt_s=0.001, duration_s=0.0).n_steps == 0
