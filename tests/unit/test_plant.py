"""The yaw plant against the analytic solution of eq. (1) and its servo, IMU and fault effects."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from firmware_py.control.quantise import quantise
from hil.faults import Faults
from hil.plant import PLANTS, FloatVehicle, PlantParams, YawPlant, channel_matrices, imu_noise, plant_params

K, Q, P = -0.501, -0.46975, -0.1905
U = np.array([1.0, 2.0, -1.5, 0.5])  # a different constant rudder on each channel [deg]


def analytic_channel(lag: str, u: float, t: float, T: float = 1.0) -> tuple[float, float]:
    """(measured psi*_i, measured psi*_i') at t for a step u from rest: expm of the augmented system."""
    if lag == "actuator":  # psi'' = K delta + Q psi' + P psi, T delta' = u - delta
        A = np.array([[0, 1, 0], [P, Q, K], [0, 0, -1 / T]])
        B = np.array([0, 0, 1 / T])
    elif lag == "sensor":  # psi'' = K u + Q psi' + P psi, T f' = psi - f, the IMU reports f and f'
        A = np.array([[0, 1, 0], [P, Q, 0], [1 / T, 0, -1 / T]])
        B = np.array([0, K, 0])
    else:
        A = np.array([[0, 1, 0], [P, Q, 0], [0, 0, 0]])
        B = np.array([0, K, 0])
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = A, B
    x = (expm(M * t) @ np.array([0, 0, 0, u]))[:3]
    if lag == "sensor":
        return float(x[2]), float((x[0] - x[2]) / T)
    return float(x[0]), float(x[1])


@pytest.mark.parametrize("lag", ["actuator", "sensor", "none"])
def test_step_response_equals_matrix_exponential(lag: str) -> None:
    plant = YawPlant(plant_params("paper", lag_placement=lag), dt_s=0.001)
    checkpoints = {1: None, 250: None, 1000: None, 3000: None}
    for n in range(1, 3001):
        m = plant.step(U)
        if n in checkpoints:
            yaw = sum(analytic_channel(lag, float(u), n * 0.001)[0] for u in U)
            rate = sum(analytic_channel(lag, float(u), n * 0.001)[1] for u in U)
            assert float(m[0]) == pytest.approx(yaw, rel=1e-9, abs=1e-12)
            assert float(m[1]) == pytest.approx(rate, rel=1e-9, abs=1e-12)
    # the true yaw is the sum of the components (before any sensor lag)
    true = sum(analytic_channel("none" if lag == "sensor" else lag, float(u), 3.0)[0] for u in U)
    assert float(plant.yaw_deg) == pytest.approx(true, rel=1e-9)


def test_channel_matrices_are_zoh_of_the_continuous_system() -> None:
    A, B, _, Ad, Bd = channel_matrices(PlantParams(), 0.01)
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3:] = A, B
    E = expm(M * 0.01)
    np.testing.assert_allclose(Ad, E[:3, :3], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Bd, E[:3, 3:], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("lag", ["actuator", "none"])
def test_constant_input_steady_state(lag: str) -> None:
    plant = YawPlant(plant_params("paper", lag_placement=lag), dt_s=0.01, batch_shape=(2,))
    u = np.stack([U, -2 * U])
    for _ in range(20000):  # 200 s, the slowest pole decays as exp(-0.235 t)
        m = plant.step(u)
    per_channel = -K * u / P
    np.testing.assert_allclose(plant.state[..., 0], per_channel, rtol=1e-9)
    np.testing.assert_allclose(m[0], per_channel.sum(axis=-1), rtol=1e-9)
    np.testing.assert_allclose(m[1], [0.0, 0.0], atol=1e-9)


def test_servo_deflection_limit() -> None:
    plant = YawPlant(plant_params("paper", rudder_limit_deg=2.0))
    plant.step(np.array([5.0, -5.0, 1.0, -2.5]))
    np.testing.assert_array_equal(plant.applied_deg, [2.0, -2.0, 1.0, -2.0])


def test_servo_rate_limit() -> None:
    plant = YawPlant(plant_params("paper", rudder_rate_limit_deg_s=100.0), dt_s=0.001)  # 0.1 deg per sample
    for n in range(1, 4):
        plant.step(np.array([5.0, -5.0, 0.05, 0.0]))
        np.testing.assert_allclose(plant.applied_deg, [0.1 * n, -0.1 * n, 0.05, 0.0], rtol=1e-12)


def test_stuck_rudder() -> None:
    plant = YawPlant(plant_params("paper"), faults=Faults(stuck_rudder=1, stuck_rudder_deg=3.0))
    cmd = np.array([1.0, -7.0, 1.0, 1.0])
    plant.step(cmd)
    np.testing.assert_array_equal(plant.applied_deg, [1.0, 3.0, 1.0, 1.0])
    np.testing.assert_array_equal(cmd, [1.0, -7.0, 1.0, 1.0])  # the caller's array is not modified


def test_applied_command_does_not_alias_the_callers_buffer() -> None:
    plant = YawPlant(plant_params("paper", rudder_rate_limit_deg_s=100.0))
    buf = np.full(4, 0.05)
    plant.step(buf)
    buf[:] = 99.0
    np.testing.assert_array_equal(plant.applied_deg, [0.05] * 4)


def test_transport_delay_of_one_sample() -> None:
    fast = YawPlant(plant_params("paper"))
    slow = YawPlant(plant_params("paper", transport_delay_samples=1))
    a = [float(fast.measurement[0])] + [float(fast.step(U)[0]) for _ in range(50)]
    b = [float(slow.measurement[0])] + [float(slow.step(U)[0]) for _ in range(50)]
    assert b[0] == a[0] == 0.0
    assert b[1:] == a[:-1]
    assert a[-1] != a[-2]  # the signal moves, so the shift is visible


def test_noise_is_deterministic_per_seed_and_has_the_set_std() -> None:
    params = plant_params("paper", yaw_noise_std_deg=0.5, yaw_rate_noise_std_deg_s=2.0, seed=7)

    def run(p: PlantParams) -> tuple[np.ndarray, np.ndarray]:
        plant = YawPlant(p, batch_shape=(10,))
        ms = [plant.step(np.zeros((10, 4))) for _ in range(500)]
        return np.array([m[0] for m in ms]), np.array([m[1] for m in ms])

    y1, r1 = run(params)
    y2, r2 = run(params)
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(r1, r2)
    y3, _ = run(replace(params, seed=8))
    assert not np.array_equal(y1, y3)
    # zero input: the measurement is the noise alone (5000 samples each)
    assert np.std(y1) == pytest.approx(0.5, rel=0.1)
    assert np.std(r1) == pytest.approx(2.0, rel=0.1)
    assert abs(np.mean(y1)) < 0.05
    plant = YawPlant(params)
    plant.reset()
    first = float(plant.step(np.zeros(4))[0])
    plant.reset()
    assert float(plant.step(np.zeros(4))[0]) == first  # reset reseeds


def test_quantisation_puts_the_measurement_on_the_grid() -> None:
    plant = YawPlant(PLANTS["realistic"])
    for _ in range(200):
        m = plant.step(U)
        y, r = float(m[0]), float(m[1])
        assert quantise(y, 0.0001) == y
        assert quantise(r, 0.0001) == r
        assert abs(y / 0.0001 - round(y / 0.0001)) < 1e-6
    assert float(plant.yaw_deg) != float(m[0])  # the true yaw is not on the grid


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lag_placement", "rudder"),
        ("lag_time_constant_s", 0.0),
        ("rudder_limit_deg", 0.0),
        ("rudder_rate_limit_deg_s", -1.0),
        ("yaw_noise_std_deg", -0.1),
        ("yaw_rate_noise_std_deg_s", -0.1),
        ("yaw_resolution_deg", -1.0),
        ("yaw_rate_resolution_deg_s", -1.0),
        ("transport_delay_samples", -1),
        ("servo_watchdog_s", 0.0),
    ],
)
def test_invalid_params_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        PlantParams(**{field: value})


def test_invalid_dt_and_plant() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        YawPlant(PlantParams(), dt_s=0.0)
    with pytest.raises(ValueError, match="unknown plant 'windy'"):
        plant_params("windy")


def test_realistic_plant_differs_from_paper() -> None:
    r = PLANTS["realistic"]
    assert r.transport_delay_samples == 1 and math.isfinite(r.rudder_limit_deg)
    assert PLANTS["paper"] == PlantParams()


def test_model_scale_faults_change_the_true_plant() -> None:
    nominal = channel_matrices(PlantParams(), 0.001)
    scaled = channel_matrices(PlantParams(), 0.001, Faults(k_scale=2.0, q_scale=0.5, p_scale=3.0))
    A0, A1 = nominal[0], scaled[0]
    assert A1[1, 2] == 2.0 * A0[1, 2] and A1[1, 1] == 0.5 * A0[1, 1] and A1[1, 0] == 3.0 * A0[1, 0]


def test_delay_fault_adds_whole_samples_to_the_transport_delay() -> None:
    plant = YawPlant(plant_params("realistic"), faults=Faults(delay_ms=3.0))
    assert plant.delay_samples == 1 + 3


def test_realistic_feedback_resolution_is_the_dbcs() -> None:
    from firmware_py.wire import dbc

    r = PLANTS["realistic"]
    assert (r.yaw_resolution_deg, r.yaw_rate_resolution_deg_s) == (
        dbc.scale("YAW_FEEDBACK", "YAW"),
        dbc.scale("YAW_FEEDBACK", "YAW_RATE"),
    )


# --- one vehicle on floats (``FloatVehicle``): the same plant as one row of ``YawPlant``'s arrays -------------------


def _alike(plant: YawPlant, u: float) -> tuple[float, float]:
    yaw, rate = plant.step(np.full(4, u))
    return float(yaw), float(rate)


@pytest.mark.parametrize("lag", ["actuator", "sensor", "none"])
def test_a_vehicle_on_floats_follows_the_arrays(lag: str) -> None:
    """One channel's ZOH step on floats for four rudders commanded alike: the yaw of the arrays within rounding (the
    arrays' matrix product may fuse or reorder the same sums), its true yaw the sum of the four components."""
    params = plant_params("paper", lag_placement=lag, rudder_limit_deg=4.0, rudder_rate_limit_deg_s=300.0)
    arrays, floats = YawPlant(params), FloatVehicle(params)
    assert floats.measurement == (0.0, 0.0) and floats.yaw_deg == 0.0
    for n in range(3000):
        u = 5.0 * math.sin(n * 0.01) + (3.0 if n % 7 == 0 else 0.0)  # through both servo limits
        want, got = _alike(arrays, u), floats.step_alike(u)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12), n
        assert floats.applied_deg == float(arrays.applied_deg[0])  # the servo: the same min/max, exactly
    assert floats.yaw_deg == pytest.approx(float(arrays.yaw_deg), rel=1e-12)
    assert floats.yaw_rate_deg_s == pytest.approx(float(arrays.yaw_rate_deg_s), rel=1e-12)
    assert floats.steps == arrays.steps == 3000


def test_a_vehicle_on_floats_gets_the_noise_its_row_of_the_batch_gets() -> None:
    """``imu_noise`` draws what ``YawPlant`` draws for the batch, in its order: at rest the measurement is the noise
    alone, bit for bit; with the realistic IMU (quantisation, one sample of delay) too."""
    params = plant_params("realistic", yaw_noise_std_deg=0.5, yaw_rate_noise_std_deg_s=2.0, seed=11)
    batch = YawPlant(params, batch_shape=(3,))
    yaw_noise, rate_noise = imu_noise(params, 101, 3)
    vehicles = [FloatVehicle(params, noise=(yaw_noise[b], rate_noise[b])) for b in range(3)]  # type: ignore[index]
    assert [v.measurement for v in vehicles] == [
        (float(batch.measurement[0][b]), float(batch.measurement[1][b])) for b in range(3)
    ]
    for _ in range(100):
        yaw, rate = batch.step_alike(np.zeros(3))
        assert [v.step_alike(0.0) for v in vehicles] == [(float(yaw[b]), float(rate[b])) for b in range(3)]
    only_rate = replace(params, yaw_noise_std_deg=0.0)
    assert imu_noise(only_rate, 5, 2)[0] is None and len(imu_noise(only_rate, 5, 2)[1][1]) == 5  # type: ignore[index]
    assert imu_noise(plant_params("paper"), 5, 2) == (None, None)


def test_a_vehicle_on_floats_with_its_own_true_plant_and_delay() -> None:
    faults = Faults(k_scale=1.3, q_scale=0.6, p_scale=1.4, delay_ms=2.0)
    params = plant_params("paper", transport_delay_samples=1)
    arrays, floats = YawPlant(params, faults=faults), FloatVehicle(params, faults=faults)
    assert floats.delay_samples == arrays.delay_samples == 3
    for n in range(500):
        assert floats.step_alike(1.0 + n * 0.01) == pytest.approx(_alike(arrays, 1.0 + n * 0.01), rel=1e-12, abs=1e-15)


def test_a_vehicle_on_floats_refuses_what_breaks_its_symmetry_or_lacks_its_noise() -> None:
    with pytest.raises(ValueError, match="stuck rudder"):
        FloatVehicle(plant_params("paper"), faults=Faults(stuck_rudder=1))
    with pytest.raises(ValueError, match="yaw noise must be given"):
        FloatVehicle(plant_params("paper", yaw_noise_std_deg=0.1))
    with pytest.raises(ValueError, match="yaw-rate noise must be given"):
        FloatVehicle(plant_params("paper"), noise=(None, [0.0]))
    with pytest.raises(ValueError, match="dt_s"):
        FloatVehicle(plant_params("paper"), dt_s=0.0)


def test_a_diverged_vehicle_on_floats_keeps_its_infinities() -> None:
    params = plant_params("realistic", rudder_limit_deg=math.inf, rudder_rate_limit_deg_s=math.inf)
    yaw_noise, rate_noise = imu_noise(params, 10, 1)
    vehicle = FloatVehicle(params, noise=(yaw_noise[0], rate_noise[0]))  # type: ignore[index]
    for _ in range(3):  # (one sample of transport delay)
        yaw, _rate = vehicle.step_alike(math.inf)
    assert not math.isfinite(yaw) and not math.isfinite(vehicle.yaw_deg)  # quantise leaves them, as np.round does
