"""The motion plan of tde-preview (firmware_py.control.plan): its model, its constraints, its orbit and entry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from firmware_py.control.plan import PlanModel, Planner, PlanSettings, exponential
from firmware_py.control.references import evaluate, get_reference
from hil.plant import N_RUDDERS, YawPlant, channel_matrices, plant_params

K, Q, P, T, DT = -0.501, -0.46975, -0.1905, 1.0, 0.001
MODEL = PlanModel(K, Q, P, T, DT)


def period_samples(ref: str) -> np.ndarray:
    spec = get_reference(ref)
    return evaluate(spec, np.arange(round(spec.period_s / DT)) * DT)[0]


@pytest.fixture(scope="module")
def plans() -> dict[str, tuple[Planner, object, object]]:
    out = {}
    for ref in "cd":
        planner = Planner(MODEL, period_samples(ref), rudder_limit_deg=35.0, rudder_rate_limit_deg_s=400.0)
        orbit = planner.orbit()
        out[ref] = (planner, orbit, planner.entry(orbit, 0, (0.0, 0.0, 0.0), 0.0))
    return out


def test_the_exponential_series_is_scipys_expm() -> None:
    rng = np.random.default_rng(3)
    for scale in (1e-4, 1e-3, 1e-2, 0.1):
        m = rng.normal(size=(4, 4)) * scale
        np.testing.assert_allclose(exponential(m), expm(m), rtol=1e-13, atol=1e-16)
    with pytest.raises(ValueError, match="shorter period"):
        exponential(np.eye(3))


def test_the_plan_model_is_the_plants_zoh_of_the_summed_yaw() -> None:
    """psi = sum of the four alike components: the plan's state [psi, psi', delta] is the plant's channel state
    [psi*, psi*', delta] with psi = 4 psi*, so A_d = S A_ch S^-1, B_d = S B_ch (S = diag(4, 4, 1))."""
    ad, bd = MODEL.discrete()
    _, _, _, a_ch, b_ch = channel_matrices(plant_params("paper"), DT)
    s = np.diag([N_RUDDERS, N_RUDDERS, 1.0])
    np.testing.assert_allclose(ad, s @ a_ch @ np.linalg.inv(s), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(bd, s @ b_ch[:, 0], rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("ref", ["c", "d"])
def test_the_planned_command_drives_the_plant_along_the_planned_states(plans, ref: str) -> None:
    """The plan is one the vehicle follows: its command, run through the exact plant (no limits hit: the plan keeps
    within them), gives the states the plan predicted, over the entry and two orbits after it."""
    _, _, plan = plans[ref]
    n = len(plan.entry_command) + 2 * len(plan.orbit.command)
    samples = np.array([plan.sample(k) for k in range(n)])
    vehicle = YawPlant(
        plant_params(
            "realistic",
            yaw_noise_std_deg=0.0,
            yaw_rate_noise_std_deg_s=0.0,
            transport_delay_samples=0,
            yaw_resolution_deg=0.0,
            yaw_rate_resolution_deg_s=0.0,
        ),
        DT,
    )
    yaw = np.empty(n)
    for k in range(n):
        yaw[k] = float(vehicle.yaw_deg)
        vehicle.step(np.full(N_RUDDERS, samples[k, 0]))
    np.testing.assert_allclose(yaw, samples[:, 1], atol=1e-7)


@pytest.mark.parametrize("ref", ["c", "d"])
def test_the_plan_keeps_the_servo_limits_with_its_margin(plans, ref: str) -> None:
    _, orbit, plan = plans[ref]
    settings = PlanSettings()
    for command in (plan.entry_command, orbit.command):
        assert np.max(np.abs(command)) <= settings.margin * 35.0 + 1e-9
        assert np.max(np.abs(np.diff(command))) <= 400.0 * DT + 1e-9  # the ramps are slews a servo makes
    assert np.max(np.abs(np.diff(np.r_[0.0, plan.entry_command]))) <= 400.0 * DT + 1e-9  # from neutral on


@pytest.mark.parametrize("ref", ["c", "d"])
def test_the_orbit_closes_and_the_entry_joins_it(plans, ref: str) -> None:
    _, orbit, plan = plans[ref]
    ad, bd = MODEL.discrete()
    # the orbit's state after its last command is its first state: a period later it is where it began
    np.testing.assert_allclose(ad @ orbit.state[-1] + bd * orbit.command[-1], orbit.state[0], atol=1e-6)
    # the entry starts where the vehicle is and ends on the orbit's state at its phase, commands continuous
    np.testing.assert_allclose(plan.entry_state[0], (0.0, 0.0, 0.0), atol=1e-12)
    n0 = len(plan.entry_command)
    after = ad @ plan.entry_state[-1] + bd * plan.entry_command[-1]
    np.testing.assert_allclose(after, orbit.state[n0 % len(orbit.command)], atol=1e-6)
    assert abs(plan.sample(n0)[0] - plan.sample(n0 - 1)[0]) <= 400.0 * DT + 1e-9


def test_the_orbit_of_a_feasible_sine_tracks_it_and_an_infeasible_one_does_what_it_can(plans) -> None:
    """(c) needs about 2 deg of rudder: on the orbit the plan follows it to a small fraction of a degree. (d) needs
    67 deg: the plan holds the limit and tracks less than the reference but better than not moving."""
    for ref, most in (("c", 0.05), ("d", None)):
        _, orbit, _ = plans[ref]
        error = period_samples(ref) - orbit.state[:, 0]
        rmse = float(np.sqrt(np.mean(error**2)))
        if most is not None:
            assert rmse < most, rmse
        else:
            still = float(np.sqrt(np.mean(period_samples(ref) ** 2)))
            assert rmse < 0.6 * still and np.max(np.abs(orbit.command)) == pytest.approx(0.9 * 35.0, abs=1e-6)


def test_an_entry_from_a_moving_vehicle_at_a_later_sample(plans) -> None:
    """Tracking may start (or the reference change) at any time and in any state: the entry starts from it."""
    planner, orbit, _ = plans["c"]
    x0, before, start = (3.0, -2.0, 1.5), 2.0, 4321
    plan = planner.entry(orbit, start, x0, before)
    np.testing.assert_allclose(plan.entry_state[0], x0, atol=1e-12)
    assert plan.sample(start)[1:] == pytest.approx(x0)
    assert abs(plan.sample(start)[0] - before) <= 400.0 * DT + 1e-9
    late = start + len(plan.entry_command) + 5 * len(orbit.command) + 17
    j = late % len(orbit.command)
    assert plan.sample(late) == (orbit.command[j], *orbit.state[j])


def test_the_blocks_tile_the_period_at_any_rate() -> None:
    """At 1024 Hz a 10 s period is 10240 samples, no whole number of 0.1 s blocks: the planner takes the divisor
    nearest to it (80 samples); at 50 Hz (the emulated guest's rate) 5 samples."""
    assert (
        Planner(
            PlanModel(K, Q, P, T, 1 / 1024), np.zeros(10240), rudder_limit_deg=35.0, rudder_rate_limit_deg_s=400.0
        ).m
        == 80
    )
    assert (
        Planner(PlanModel(K, Q, P, T, 0.02), np.zeros(500), rudder_limit_deg=35.0, rudder_rate_limit_deg_s=400.0).m == 5
    )
    with pytest.raises(ValueError, match="one period"):
        Planner(MODEL, np.zeros((3, 3)), rudder_limit_deg=35.0, rudder_rate_limit_deg_s=400.0)
    with pytest.raises(ValueError, match="margin"):
        PlanSettings(margin=1.5)
