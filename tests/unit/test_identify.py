"""duav identify's pure parts (hil.identify): the model against the plant, the fit on data of known parameters,
the sample grid and window of a log, the refusals, and the configuration written from an estimate."""

from __future__ import annotations

import math
from dataclasses import replace

import can
import numpy as np
import pytest

from firmware_py import config
from firmware_py.config import ConfigError
from firmware_py.control.excitation import Excitation
from firmware_py.wire.codec import Encoder
from firmware_py.wire.messages import (
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    PlantFault,
    PlantStatus,
    RudderCmd,
    YawFeedback,
)
from hil import identify as idf
from hil.plant import N_RUDDERS, PlantParams, YawPlant, channel_matrices, plant_params
from tests.unit.sysid_logs import excitation_run, frames_of

VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID


def test_the_model_is_the_plant_on_the_grid_of_a_lockstep_log() -> None:
    """YawPlant (four channels, all rudders alike, a transport delay) against ``simulate`` on the record's grid:
    the command in effect at sample k is the one sent at k - 1, and the model's delay is the plant's."""
    params = PlantParams(
        k_deg_s2_per_deg=-0.7, q_per_s=-0.3, p_per_s2=-0.25, lag_time_constant_s=0.6, transport_delay_samples=2
    )
    plant = YawPlant(params, 0.001)
    rng = np.random.default_rng(1)
    sent = np.cumsum(rng.normal(0, 0.2, 3000))
    yaw, rate = np.empty(3000), np.empty(3000)
    for k in range(3000):
        yaw[k], rate[k] = plant.measurement
        plant.step(np.full(N_RUDDERS, sent[k]))
    rec = idf.record_from_trajectories(0.001, sent, yaw, rate)
    assert rec.u_deg[0] == 0.0 and np.all(rec.u_deg[1:] == 4 * sent[:-1])
    v = idf._delayed(rec.u_deg, 0, 3000, 2)
    y_hat, r_hat = idf.simulate(np.array([-0.7, -0.3, -0.25, 0.6, 0.0, 0.0, 0.0]), 0.001, v)
    assert np.max(np.abs(y_hat - yaw)) < 1e-9 * np.max(np.abs(yaw))
    assert np.max(np.abs(r_hat - rate)) < 1e-9 * np.max(np.abs(rate))


def test_the_model_starts_from_its_initial_state() -> None:
    theta = np.array([-0.5, -0.4, -0.2, 1.3, 2.0, -0.5, 3.0])
    v = np.random.default_rng(2).normal(0, 1, 2000)
    y_hat, r_hat = idf.simulate(theta, 0.002, v)
    _, _, c, ad, bd = channel_matrices(
        PlantParams(k_deg_s2_per_deg=-0.5, q_per_s=-0.4, p_per_s2=-0.2, lag_time_constant_s=1.3), 0.002
    )
    x = theta[4:].copy()
    for k in range(2000):
        if k:
            x = ad @ x + bd[:, 0] * v[k]
        assert c @ x == pytest.approx([y_hat[k], r_hat[k]], abs=1e-9)


def _open_loop(
    delay: int, dt: float = 0.005, seconds: float = 40.0, amplitude: float = 3.0, seed: int = 4
) -> tuple[idf.Record, dict[str, float]]:
    """A PRBS on the four rudders of a noisy true plant (open loop), recorded on the lockstep grid. The servos
    follow the command (no slew limit: the model has none; in closed loop the controller's limits are the servo's)."""
    params = replace(
        plant_params("realistic", seed=seed),
        k_deg_s2_per_deg=-0.9,
        q_per_s=-0.6,
        p_per_s2=-0.12,
        lag_time_constant_s=0.7,
        transport_delay_samples=delay,
        rudder_rate_limit_deg_s=math.inf,
    )
    n = round(seconds / dt)
    plant = YawPlant(params, dt)
    cmd = Excitation("prbs", amplitude, 0.05, 2.0, seconds).value(np.arange(n) * dt)
    yaw, rate = np.empty(n), np.empty(n)
    for k in range(n):
        yaw[k], rate[k] = (float(x) for x in plant.measurement)
        plant.step(np.full(N_RUDDERS, cmd[k]))
    truth = {"k": -0.9, "q": -0.6, "p": -0.12, "rudder_lag_s": 0.7}
    return idf.record_from_trajectories(dt, cmd, yaw, rate), truth


@pytest.mark.parametrize("delay", [0, 3])
def test_an_open_loop_prbs_gives_the_true_parameters_within_their_standard_errors(delay: int) -> None:
    rec, truth = _open_loop(delay)
    est = idf.fit(rec)
    assert est.delay_samples == delay and est.delay_margin_chi2() > idf.DELAY_MARGIN_CHI2
    for name, value in truth.items():
        se = est.stderr[name]
        assert 0 < se < 0.01 * abs(value), name  # the standard error is a real, small number
        assert abs(est.value(name) - value) < 5 * se, (name, est.value(name), value, se)
    assert est.yaw_noise_deg == pytest.approx(0.01, rel=0.05)
    assert est.yaw_rate_noise_deg_s == pytest.approx(0.05, rel=0.05)
    assert est.validation["vaf_yaw_rate_pct"] > 99.0 and est.validation["samples"] > 0.15 * rec.n
    assert est.poorly_identified == []


def test_a_closed_loop_chirp_on_a_far_from_nominal_plant_meets_the_acceptance() -> None:
    """The controller configured for the nominal plant, the true one K x 1.3, Q x 0.7, P x 1.2, T_delta 1.6 s,
    delay 2: the fit of the chirp while tracking meets the acceptance tolerances."""
    traj, dt = excitation_run(k_scale=1.3, q_scale=0.7, p_scale=1.2, lag_s=1.6, delay=2)
    rec = idf.record_from_trajectories(
        dt, traj.rudder_deg[:, 0], traj.yaw_meas_deg[:, 0], traj.yaw_rate_meas_deg_s[:, 0]
    )
    est = idf.fit(rec)
    truth = {"k": -0.501 * 1.3, "q": -0.46975 * 0.7, "p": -0.1905 * 1.2, "rudder_lag_s": 1.6}
    tolerance = {"k": 0.03, "q": 0.15, "p": 0.15, "rudder_lag_s": 0.05}
    for name, value in truth.items():
        assert abs(est.value(name) / value - 1) < tolerance[name], name
        assert abs(est.value(name) - value) < 5 * est.stderr[name], name
    assert est.delay_samples == 2


def test_with_real_poles_three_models_respond_alike_and_the_lag_is_taken_as_the_fastest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """K x 0.91, Q x 1.41, P x 0.54 has real poles (0.41, 0.25 1/s) beside the lag's 0.51 1/s (T_delta 1.97 s):
    exchanging the lag with either gives the very same response, so the fit lists the three and takes the lag as
    the fastest pole, which is the true one here."""
    truth = np.array([-0.4542, -0.6623, -0.1035, 1.9674])
    models = idf.equivalent_models(truth)
    assert len(models) == 3 and np.allclose(models[0], truth, rtol=1e-12)
    f = np.array([0.01, 0.1, 1.0, 5.0])
    responses = [idf.frequency_response(*m, 0, 0.001, f) for m in models]
    assert all(np.allclose(r, responses[0], rtol=1e-12) for r in responses)
    assert [1 / m[3] for m in models] == sorted((1 / m[3] for m in models), reverse=True)
    assert idf.equivalent_models(np.array([-0.501, -0.46975, -0.1905, 1.0]))[0].tolist() == [
        -0.501,
        -0.46975,
        -0.1905,
        1.0,
    ]
    assert len(idf.equivalent_models(np.array([-0.501, -0.46975, -0.1905, 1.0]))) == 1  # complex poles: unique
    # a fit started in the basin of another of the three comes back to the fastest-lag one
    params = replace(
        plant_params("realistic", seed=8),
        k_deg_s2_per_deg=truth[0],
        q_per_s=truth[1],
        p_per_s2=truth[2],
        lag_time_constant_s=truth[3],
        transport_delay_samples=0,
        rudder_rate_limit_deg_s=math.inf,
    )
    dt, n = 0.005, 8000
    plant = YawPlant(params, dt)
    cmd = Excitation("prbs", 3.0, 0.05, 2.0, 40.0).value(np.arange(n) * dt)
    yaw, rate = np.empty(n), np.empty(n)
    for k in range(n):
        yaw[k], rate[k] = (float(x) for x in plant.measurement)
        plant.step(np.full(N_RUDDERS, cmd[k]))
    rec = idf.record_from_trajectories(dt, cmd, yaw, rate)
    for start in models:  # whichever of the three the search starts from (and converges to)
        monkeypatch.setattr(idf, "_start_values", lambda *_, m=start: (np.array([*m, 0.0, 0.0, 0.0]), 0))
        est = idf.fit(rec)
        assert len(est.equivalent_models) == 3 and "the lag as the fastest" in est.notes[0]
        assert np.allclose([est.k, est.q, est.p, est.rudder_lag_s], truth, rtol=0.02), start


def test_a_poor_excitation_is_reported_for_the_parameters_it_cannot_identify() -> None:
    """A 0.02 deg PRBS in 10 s barely moves the yaw above the IMU noise: the fit says which parameters it could not
    identify and why, instead of returning them as if it could."""
    rec, _ = _open_loop(1, seconds=10.0, amplitude=0.02)
    est = idf.fit(rec)
    assert est.poorly_identified
    assert all(n in idf.PARAMETERS or n == "delay_samples" for n in est.poorly_identified)
    assert any("too poor to identify" in note or "too poor to tell" in note for note in est.notes)
    assert "NOT IDENTIFIED" in est.text()


# --- the grid and window of a log ---------------------------------------------------------------------------------


def _frame(msg: object, ts: float, enc: Encoder) -> can.Message:
    f = enc.encode_can(msg)  # type: ignore[arg-type]
    f.timestamp = ts
    return f


def test_lockstep_samples_run_on_simulated_time_from_the_first_plant_status() -> None:
    traj, dt = excitation_run(duration_s=8.0, start_s=1.0, excitation=Excitation("chirp", 5.0, 0.05, 5.0, 6.0))
    frames = frames_of(traj, dt, preroll=37, sysid_until_s=7.0)
    rec = idf.read_log(frames)
    assert rec.lockstep and rec.dt_s == pytest.approx(dt, rel=1e-12)
    assert len(rec.u_deg) == len(traj.t_s)  # the pre-roll is not on the grid
    assert np.array_equal(rec.yaw_deg, traj.yaw_meas_deg[:, 0])
    assert np.array_equal(rec.u_deg[1:], 4 * traj.rudder_deg[:-1, 0])  # the command in effect: the last before
    assert rec.u_deg[0] == 0.0  # the pre-roll's neutral command


def test_real_time_samples_come_from_the_timestamps_a_missing_feedback_leaves_a_gap() -> None:
    enc = Encoder()
    frames, t = [], 50.0
    rng = np.random.default_rng(0)
    for k in range(6000):
        ts = t + k * 0.001 + rng.uniform(-1e-4, 1e-4)
        if k != 700:  # lost
            frames.append(_frame(YawFeedback(0.001 * k, 0.1, VALID), ts, enc))
        frames.append(_frame(RudderCmd((0.01 * (k % 1000),) * 4), ts + 3e-4, enc))
    # no CTRL_STATUS: the whole log, the commands vary
    rec = idf.read_log(frames)
    assert not rec.lockstep and rec.dt_s == pytest.approx(0.001, rel=1e-5) and len(rec.u_deg) == 6000
    assert math.isnan(rec.yaw_deg[700]) and rec.yaw_deg[701] == pytest.approx(0.701)
    assert rec.u_deg[701] == pytest.approx(4 * 0.01 * 700) and rec.u_deg[700] == rec.u_deg[699]  # held
    assert rec.u_deg[699] == pytest.approx(4 * 0.01 * 698)
    assert rec.u_deg[0] == 0.0 and rec.window == (1, 6000)  # from the first feedback after a command


def test_the_window_is_the_tracking_around_the_excitation() -> None:
    enc = Encoder()
    frames = []
    for k in range(60000):  # 60 s at 1 kHz: TRACKING from 5 s, the excitation 30..40 s, ARMED from 55 s
        t = 10.0 + k * 0.001
        frames.append(_frame(YawFeedback(0.0, 0.0, VALID), t, enc))
        frames.append(_frame(RudderCmd((math.sin(k * 0.01),) * 4), t + 1e-4, enc))
        if k % 20 == 0:
            state = CtrlState.TRACKING if 5000 <= k < 55000 else CtrlState.ARMED
            frames.append(
                _frame(CtrlStatus(state, CtrlFault(0), Law.SMC, 30000 <= k < 40000, 0, 0, 0, 0.0), t + 2e-4, enc)
            )
    rec = idf.read_log(frames)
    assert rec.window == (30001 - idf.MARGIN_S * 1000, 40001 + idf.MARGIN_S * 1000)
    assert "10 s of SYSID_ACTIVE" in rec.source


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda e: [_frame(RudderCmd((1.0,) * 4), 1.0, e)], "has no YAW_FEEDBACK"),
        (
            lambda e: [_frame(YawFeedback(0.0, 0.0, VALID), 1.0 + i * 1e-3, e) for i in range(20000)],
            "has no RUDDER_CMD: the rudder commands sent are needed",
        ),
        (
            lambda e: [
                f
                for i in range(20000)
                for f in (
                    _frame(YawFeedback(0.0, 0.0, VALID), i * 1e-3, e),
                    _frame(RudderCmd((2.0,) * 4), i * 1e-3 + 1e-4, e),
                )
            ],
            "has no excitation: its RUDDER_CMD never changes",
        ),
        (
            lambda e: [
                f
                for i in range(20000)
                for f in (
                    _frame(YawFeedback(0.0, 0.0, VALID), i * 1e-3, e),
                    _frame(RudderCmd((math.sin(i),) * 4), i * 1e-3, e),
                    _frame(CtrlStatus(CtrlState.TRACKING, CtrlFault(0), Law.SMC, False, 0, 0, 0, 0.0), i * 1e-3, e),
                )
            ],
            "has no excitation: no CTRL_STATUS reports SYSID_ACTIVE",
        ),
        (
            lambda e: [
                f
                for i in range(3000)
                for f in (
                    _frame(YawFeedback(0.0, 0.0, VALID), i * 1e-3, e),
                    _frame(RudderCmd((math.sin(i),) * 4), i * 1e-3 + 1e-4, e),
                )
            ],
            r"is too short: the log \(no CTRL_STATUS: the whole of it\) spans 3 s of samples, at least 5 s",
        ),
        (
            lambda e: [
                _frame(PlantStatus(0.0, PlantFault(0), True, 0), 0.0, e),
                _frame(RudderCmd((1.0,) * 4), 0.1, e),
                _frame(YawFeedback(0.0, 0.0, VALID), 0.2, e),
            ],
            "is too short: fewer than two PLANT_STATUS",
        ),
    ],
)
def test_a_log_it_cannot_identify_is_refused_naming_what_is_missing(make, message: str) -> None:
    with pytest.raises(idf.IdentifyError, match=r"^run\.log " + message):
        idf.read_log(make(Encoder()), name="run.log")


# --- the configuration from an estimate ----------------------------------------------------------------------------


def _estimate(**changes: object) -> idf.Estimate:
    base = idf.Estimate(
        -0.5012345678,
        -0.47,
        -0.19,
        1.0004,
        {n: 0.001 for n in idf.PARAMETERS},
        1,
        {1: 0.0, 0: 50.0},
        0.0100432,
        0.0501,
        {
            "samples": 100,
            "vaf_yaw_rate_pct": 99.9,
            "nrmse_yaw_rate": 0.01,
            "vaf_yaw_pct": 99.99,
            "vaf_yaw_rate_fit_pct": 99.9,
        },
        (0.0, 0.0, 0.0),
        0.001,
        (0.0, 22.0),
        22000,
        True,
        "test",
    )
    return replace(base, **changes)


def test_the_configuration_carries_the_estimate_and_the_controller_reads_it_back(tmp_path) -> None:
    est = _estimate()
    s = idf.configured(est)
    assert (
        s.k_deg_s2_per_deg,
        s.q_per_s,
        s.p_per_s2,
        s.rudder_lag_s,
        s.feedback_delay_samples,
        s.yaw_noise_deg,
        s.yaw_rate_noise_deg_s,
    ) == (-0.501235, -0.47, -0.19, 1.0004, 1, 0.0100432, 0.0501)
    path = tmp_path / "id.toml"
    path.write_text(idf.config_text(est, "run.log"))
    assert config.build(path) == s
    text = path.read_text()
    assert text.startswith("# duav controller configuration written by `duav identify run.log --write-config`")
    assert "\nk_deg_s2_per_deg = -0.501235\n" in text and "\n# law = " in text  # the rest stays commented


def test_an_estimate_outside_a_keys_range_is_refused_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"\[smooth\] rudder_lag_s = 500.0: allowed range is \[0.01, 100\] s"):
        idf.configured(_estimate(rudder_lag_s=500.0))


def test_over_the_campaigns_plants_the_fastest_pole_is_the_lag_whenever_the_poles_are_real() -> None:
    """The rule the fit takes for real poles holds on the acceptance's distribution (20 000 draws, seed 1)."""
    from hil.identify_montecarlo import draw_plants

    real = 0
    for plant in draw_plants(20000, 1):
        t = plant.truth()
        models = idf.equivalent_models(np.array([t["k"], t["q"], t["p"], t["rudder_lag_s"]]))
        if len(models) > 1:
            real += 1
            assert models[0][3] == pytest.approx(t["rudder_lag_s"], rel=1e-12)
    assert real == 306


def test_frames_are_taken_in_timestamp_order_within_the_window() -> None:
    """A socket may receive a RUDDER_CMD before the YAW_FEEDBACK it answers (two senders on a multi-core vcan):
    the command in effect is the last one *sent* before the feedback."""
    enc = Encoder()
    fb = [_frame(YawFeedback(0.0, 0.0, VALID), 10.0 + 0.001 * k, enc) for k in range(3)]
    cmd = [_frame(RudderCmd((float(k),) * 4), 10.0005 + 0.001 * k, enc) for k in range(3)]
    log = [fb[0], cmd[0], cmd[1], fb[1], fb[2], cmd[2]]  # cmd[1] received before fb[1], which it answers
    assert list(idf.time_ordered(log)) == [fb[0], cmd[0], fb[1], cmd[1], fb[2], cmd[2]]
    same = [_frame(YawFeedback(0.0, 0.0, VALID), 5.0, enc), _frame(RudderCmd((1.0,) * 4), 5.0, enc)]
    assert list(idf.time_ordered(same)) == same  # ties: the log's order
    stream = (_frame(YawFeedback(0.0, 0.0, VALID), 0.001 * k, enc) for k in range(5000))
    ordered = idf.time_ordered(stream, window_s=0.01)
    first = next(ordered)
    assert first.timestamp == 0.0 and stream.gi_frame.f_locals["k"] < 20  # it streams: 10 ms held, not the log


def test_a_real_time_plant_node_log_takes_each_sample_from_its_plant_status() -> None:
    """Real time on the plant node: PLANT_STATUS (not lockstep) names its sample k; the feedback after it is k, the
    next ones k + their time since it over dt, however late the frames (here up to 0.45 ms) and across the samples
    the node was too late to send (a 3-sample stall) and across PLANT_STEP's wrap at 65536."""
    enc = Encoder()
    rng = np.random.default_rng(5)
    frames, k0 = [], 65536 - 100
    sent = [k for k in range(7000) if not 3000 <= k < 3003]
    for k in sent:
        t = 500.0 + k * 0.001 + rng.uniform(0, 4.5e-4)
        if k % 20 == 0:
            frames.append(
                _frame(PlantStatus(round((k0 + k) * 0.001, 3), PlantFault(0), False, (k0 + k) % 65536), t, enc)
            )
        frames.append(_frame(YawFeedback(0.001 * k, 0.0, VALID), t + 1e-5, enc))
        frames.append(_frame(RudderCmd((0.001 * (k % 1000),) * 4), t + 2e-4, enc))
    rec = idf.read_log(frames)
    assert not rec.lockstep and rec.clock.startswith("PLANT_STATUS") and rec.dt_s == pytest.approx(0.001, rel=1e-9)
    assert len(rec.yaw_deg) == 7000
    present = np.flatnonzero(np.isfinite(rec.yaw_deg))
    assert present.tolist() == sent
    assert np.allclose(rec.yaw_deg[present], 0.001 * np.asarray(sent))
