"""The DUAV yaw plant of eq. (1), discretised exactly (zero-order hold), with two named plants (pure).

Model (paper §2, §4.1). Each rudder i drives one yaw component psi*_i::

    psi*_i'' = k_i u_i + q_i psi*_i' + p_i psi*_i            eq. (1), K, Q, P diagonal

and the yaw is their sum, ``psi = sum_i psi*_i``: the weighting column c = [0.25]^4 of ``psi*(t) = c psi(t)`` is
each component's share of the yaw in symmetric flight (sum(c) = 1), which is the reading under which the
paper's control laws close (see ``firmware_py.control.laws``).

The paper's "low pass filter 1/(s + 1)" is a first-order lag with time constant ``lag_time_constant_s``.
``lag_placement`` chooses where it sits:
- ``actuator`` (default): between the commanded rudder and the actual rudder, ``T delta' = u - delta``. This
  reproduces the paper's pattern (SMC delayed and underdamped); without any lag the exact-model SMC tracks
  perfectly.
- ``sensor``: on the measured yaw (the IMU reports the filtered yaw and its rate).
- ``none``: no lag.

Each channel's state is [psi*_i (deg), psi*_i' (deg/s), z_i] with z the lag state (rudder deflection in deg, or
the filtered psi*_i in deg). The linear part is discretised exactly: ``expm`` of the augmented matrix
[[A, B], [0, 0]] dt, the zero-order-hold construction. Nonlinear servo effects act on the sampled command
*before* the linear part, once per sample: deflection limit, then rate limit, then a stuck rudder (fault). The
IMU output is the sum over channels, then sensor noise (seeded, so runs are deterministic), quantisation to
the CAN resolution and a transport delay of whole samples.

Faults (``hil.faults.Faults``) that change the physics act here: K, Q, P scaled (the true plant differs from
the nominal one the controller knows), a stuck rudder, a feedback delay.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from firmware_py.control.quantise import quantise
from firmware_py.wire import dbc
from hil.faults import Faults

LagPlacement = Literal["actuator", "sensor", "none"]
N_RUDDERS = 4
Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PlantParams:
    """Plant parameters, each with its unit. Defaults are the paper's nominal values (§4.1)."""

    k_deg_s2_per_deg: float = -0.501  # K diagonal: yaw acceleration per rudder deflection [1/s²]
    q_per_s: float = -0.46975  # Q diagonal: yaw-rate damping [1/s]
    p_per_s2: float = -0.1905  # P diagonal: yaw stiffness [1/s²]
    lag_placement: LagPlacement = "actuator"
    lag_time_constant_s: float = 1.0  # the paper's 1/(s + 1) [s]
    rudder_limit_deg: float = math.inf  # servo deflection limit [deg]
    rudder_rate_limit_deg_s: float = math.inf  # servo slew-rate limit [deg/s]
    yaw_noise_std_deg: float = 0.0  # IMU yaw noise, 1 sigma [deg]
    yaw_rate_noise_std_deg_s: float = 0.0  # IMU yaw-rate noise, 1 sigma [deg/s]
    yaw_resolution_deg: float = 0.0  # IMU output quantum (CAN YAW scale) [deg]; 0: none
    yaw_rate_resolution_deg_s: float = 0.0  # IMU output quantum (CAN YAW_RATE scale) [deg/s]; 0: none
    transport_delay_samples: int = 0  # IMU -> controller delay [samples]
    servo_watchdog_s: float = 0.050  # servos go neutral after this long without a valid RUDDER_CMD (HIL) [s]
    seed: int = 0  # noise generator seed [-]

    def __post_init__(self) -> None:
        if self.lag_placement not in ("actuator", "sensor", "none"):
            raise ValueError(f"lag_placement must be actuator, sensor or none, got {self.lag_placement!r}")
        if self.lag_placement != "none" and not self.lag_time_constant_s > 0:
            raise ValueError(f"lag_time_constant_s must be > 0 s, got {self.lag_time_constant_s}")
        for name in ("rudder_limit_deg", "rudder_rate_limit_deg_s", "servo_watchdog_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "yaw_noise_std_deg",
            "yaw_rate_noise_std_deg_s",
            "yaw_resolution_deg",
            "yaw_rate_resolution_deg_s",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.transport_delay_samples < 0:
            raise ValueError(f"transport_delay_samples must be >= 0, got {self.transport_delay_samples}")


def wire_feedback(params: PlantParams) -> PlantParams:
    """The plant with its IMU output on the ``YAW_FEEDBACK`` grid of the DBC (idempotent)."""
    return replace(
        params,
        yaw_resolution_deg=dbc.scale("YAW_FEEDBACK", "YAW"),
        yaw_rate_resolution_deg_s=dbc.scale("YAW_FEEDBACK", "YAW_RATE"),
    )


PLANTS: dict[str, PlantParams] = {
    "paper": PlantParams(),
    "realistic": wire_feedback(
        PlantParams(
            rudder_limit_deg=35.0,
            rudder_rate_limit_deg_s=400.0,
            yaw_noise_std_deg=0.01,
            yaw_rate_noise_std_deg_s=0.05,
            transport_delay_samples=1,
        )
    ),
}
PLANT_NAMES = tuple(PLANTS)


def plant_params(name: str, **overrides: object) -> PlantParams:
    """A named plant (``paper`` or ``realistic``) with optional field overrides."""
    if name not in PLANTS:
        raise ValueError(f"unknown plant {name!r}: choose one of {', '.join(PLANTS)}")
    return replace(PLANTS[name], **overrides)  # type: ignore[arg-type]


def continuous_matrices(params: PlantParams, faults: Faults = Faults()) -> tuple[Array, Array, Array]:
    """Continuous (A, B, C) of one channel; C maps the state to (yaw, yaw rate)."""
    k = params.k_deg_s2_per_deg * faults.k_scale
    q = params.q_per_s * faults.q_scale
    p = params.p_per_s2 * faults.p_scale
    T = params.lag_time_constant_s
    if params.lag_placement == "actuator":
        a = [[0, 1, 0], [p, q, k], [0, 0, -1 / T]]
        b = [[0], [0], [1 / T]]
        c = [[1, 0, 0], [0, 1, 0]]
    elif params.lag_placement == "sensor":
        a = [[0, 1, 0], [p, q, 0], [1 / T, 0, -1 / T]]
        b = [[0], [k], [0]]
        c = [[0, 0, 1], [1 / T, 0, -1 / T]]
    else:
        a = [[0, 1, 0], [p, q, 0], [0, 0, 0]]
        b = [[0], [k], [0]]
        c = [[1, 0, 0], [0, 1, 0]]
    A, B, C = (np.asarray(m, dtype=float) for m in (a, b, c))
    return A, B, C


def channel_matrices(params: PlantParams, dt_s: float, faults: Faults = Faults()) -> tuple[Array, ...]:
    """Continuous (A, B, C) and ZOH-discrete (Ad, Bd) of one channel; C maps the state to (yaw, yaw rate)."""
    from scipy.linalg import expm  # the discretisation is computed once per plant: import it only here

    A, B, C = continuous_matrices(params, faults)
    augmented = np.vstack((np.hstack((A, B)), np.zeros((1, 4))))
    E = expm(dt_s * augmented)[:3, :]  # zero-order hold: [Ad Bd] of the augmented matrix exponential
    return A, B, C, E[:, :3], E[:, 3:]


class YawPlant:
    """The simulated vehicle. ``measurement`` is what the IMU reports now; ``step(u)`` advances one sample.

    Deterministic for given params, faults and seed. Works on a batch: state shape ``(*batch_shape, 4, 3)``. One
    vehicle whose four rudders are commanded alike also runs on Python floats: ``FloatVehicle``.
    """

    def __init__(
        self, params: PlantParams, dt_s: float = 0.001, batch_shape: tuple[int, ...] = (), faults: Faults = Faults()
    ) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 s, got {dt_s}")
        self.params = params
        self.faults = faults
        self.dt_s = dt_s
        self.batch_shape = batch_shape
        self.delay_samples = params.transport_delay_samples + round(faults.delay_ms / 1000 / dt_s)
        scales = np.broadcast_arrays(faults.k_scale, faults.q_scale, faults.p_scale)
        if scales[0].ndim == 0:  # one true plant for the whole batch
            _, _, self._C, Ad, Bd = channel_matrices(params, dt_s, faults)
            self._AdT, self._Bd = Ad.T.copy(), Bd[:, 0].copy()
        else:  # one true plant per run of the batch (Monte Carlo): matrices of shape (B, 3, 3) and (B, 1, 3)
            if scales[0].shape != batch_shape:
                raise ValueError(f"per-run model scales need the batch shape {batch_shape}, got {scales[0].shape}")
            per_run = [
                channel_matrices(params, dt_s, replace(faults, k_scale=float(k), q_scale=float(q), p_scale=float(p)))
                for k, q, p in zip(*(s.ravel() for s in scales), strict=True)
            ]
            self._C = per_run[0][2]
            self._AdT = np.stack([m[3].T for m in per_run]).reshape(*batch_shape, 3, 3)
            self._Bd = np.stack([m[4][:, 0] for m in per_run]).reshape(*batch_shape, 1, 3)
        self.reset()

    def reset(self) -> None:
        self.state = np.zeros((*self.batch_shape, N_RUDDERS, 3))
        self.applied_deg = np.zeros((*self.batch_shape, N_RUDDERS))
        self.steps = 0
        self._rng = np.random.default_rng(self.params.seed)
        self._history: deque[tuple[Array, Array]] = deque(maxlen=self.delay_samples + 1)  # the transport delay
        self.measurement = self._measure()

    @property
    def yaw_deg(self) -> Array:
        """True yaw psi = sum of the components [deg]."""
        return np.add.reduce(self.state[..., 0], axis=-1)

    @property
    def yaw_rate_deg_s(self) -> Array:
        return np.add.reduce(self.state[..., 1], axis=-1)

    def _servo(self, u_deg: Array) -> Array:
        p, f = self.params, self.faults
        u = np.array(u_deg, dtype=float)  # a copy: ``applied_deg`` must not alias the caller's buffer
        if math.isfinite(p.rudder_limit_deg):  # np.clip is minimum(maximum(.)); skipped for an inf limit
            u = np.minimum(np.maximum(u, -p.rudder_limit_deg), p.rudder_limit_deg)
        if math.isfinite(p.rudder_rate_limit_deg_s):
            d = p.rudder_rate_limit_deg_s * self.dt_s
            u = np.minimum(np.maximum(u, self.applied_deg - d), self.applied_deg + d)
        if f.stuck_rudder is not None:
            u[..., f.stuck_rudder] = f.stuck_rudder_deg
        return u

    def step_alike(self, rudder_cmd_deg: Array) -> tuple[Array, Array]:
        """``step`` with the same command (shape ``batch_shape``) on all four rudders of each vehicle."""
        return self.step(rudder_cmd_deg[..., None].repeat(N_RUDDERS, axis=-1))

    def step(self, rudder_cmd_deg: Array) -> tuple[Array, Array]:
        """Hold ``rudder_cmd_deg`` (shape (..., 4)) for one sample; return the new (yaw [deg], rate [deg/s])
        measurement (also kept in ``measurement``)."""
        u = self._servo(rudder_cmd_deg)
        self.applied_deg = u
        self.state = self.state @ self._AdT + u[..., None] * self._Bd
        self.steps += 1
        self.measurement = self._measure()
        return self.measurement

    def _measure(self) -> tuple[Array, Array]:
        p = self.params
        y = np.add.reduce(self.state @ self._C.T, axis=-2)  # (..., 2): yaw, yaw rate summed over channels
        yaw, rate = y[..., 0], y[..., 1]
        if p.yaw_noise_std_deg > 0:
            yaw = yaw + self._rng.normal(0.0, p.yaw_noise_std_deg, np.shape(yaw))
        if p.yaw_rate_noise_std_deg_s > 0:
            rate = rate + self._rng.normal(0.0, p.yaw_rate_noise_std_deg_s, np.shape(rate))
        if p.yaw_resolution_deg > 0:
            yaw = np.asarray(quantise(yaw, p.yaw_resolution_deg))
        if p.yaw_rate_resolution_deg_s > 0:
            rate = np.asarray(quantise(rate, p.yaw_rate_resolution_deg_s))
        m = (yaw, rate)
        if self.delay_samples == 0:
            return m
        self._history.append(m)  # the oldest of the last delay + 1 measurements is what the controller gets now
        return self._history[0]


def imu_noise(params: PlantParams, n_measurements: int, batch: int) -> tuple[list[list[float]] | None, ...]:
    """(yaw noise, yaw-rate noise) of each vehicle of a batch of ``batch`` over its first ``n_measurements``
    measurements, each a list per vehicle (None where the noise is off): the very numbers ``YawPlant`` with
    ``batch_shape=(batch,)`` draws, in its order (per measurement the batch's yaw noise, then its rate noise, from
    the generator seeded with ``params.seed``)."""
    stds = [s for s in (params.yaw_noise_std_deg, params.yaw_rate_noise_std_deg_s) if s > 0]
    rng = np.random.default_rng(params.seed)
    drawn = rng.normal(0.0, np.array(stds)[:, None], (n_measurements, len(stds), batch))  # drawn in C order
    noise = iter(drawn.transpose(1, 2, 0).tolist())  # (which noise, vehicle, measurement)
    return tuple(next(noise) if s > 0 else None for s in (params.yaw_noise_std_deg, params.yaw_rate_noise_std_deg_s))


class FloatVehicle:
    """One vehicle whose four rudders are commanded alike, on Python floats: the small batches of the simulator.

    The model, its discretisation (``channel_matrices``: scipy's matrix exponential, once), the servo, the IMU and
    the transport delay are ``YawPlant``'s; only the representation differs. Four channels with the same parameters
    that start at rest and get the same command stay equal, so one channel's state [psi*_i, psi*_i', z_i] stands
    for all four and the yaw is still their sum, psi = sum_i psi*_i (added channel by channel, as the arrays do).
    The IMU noise is handed in (``imu_noise``: what the batch's arrays would draw for this vehicle). A stuck rudder
    breaks the symmetry: that vehicle runs on ``YawPlant``.
    """

    def __init__(
        self,
        params: PlantParams,
        dt_s: float = 0.001,
        faults: Faults = Faults(),
        noise: tuple[list[float] | None, list[float] | None] = (None, None),
    ) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 s, got {dt_s}")
        if faults.stuck_rudder is not None:
            raise ValueError("a stuck rudder makes the four channels differ: use YawPlant")
        for std, drawn, name in zip(
            (params.yaw_noise_std_deg, params.yaw_rate_noise_std_deg_s), noise, ("yaw", "yaw-rate"), strict=True
        ):
            if (std > 0) != (drawn is not None):
                raise ValueError(f"the {name} noise must be given exactly when its std is > 0 (imu_noise)")
        self.params, self.faults, self.dt_s = params, faults, dt_s
        self.delay_samples = params.transport_delay_samples + round(faults.delay_ms / 1000 / dt_s)
        _, _, C, Ad, Bd = channel_matrices(params, dt_s, faults)
        self._zoh = (*Ad.ravel().tolist(), *Bd[:, 0].tolist())  # Ad row by row, then Bd
        self._c = tuple(C.ravel().tolist())
        self._noise = noise
        self._limit = params.rudder_limit_deg if math.isfinite(params.rudder_limit_deg) else None
        rate = params.rudder_rate_limit_deg_s
        self._slew = rate * dt_s if math.isfinite(rate) else None
        # the IMU is ideal: no noise, no quantisation, no delay (what the measurement skips)
        self._ideal = (
            noise == (None, None)
            and params.yaw_resolution_deg == 0
            and params.yaw_rate_resolution_deg_s == 0
            and self.delay_samples == 0
        )
        self.reset()

    def reset(self) -> None:
        self.x = (0.0, 0.0, 0.0)  # one channel: psi*_i [deg], psi*_i' [deg/s], z_i
        self.yaw_deg = 0.0  # the true yaw psi = sum of the four components psi*_i [deg]
        self.applied_deg = 0.0
        self.steps = 0
        self._history: deque[tuple[float, float]] = deque(maxlen=self.delay_samples + 1)  # the transport delay
        self.measurement = self._measure()

    @property
    def yaw_rate_deg_s(self) -> float:
        x1 = self.x[1]
        return x1 + x1 + x1 + x1

    def step_alike(self, rudder_cmd_deg: float) -> tuple[float, float]:
        """Hold ``rudder_cmd_deg`` on all four rudders for one sample; return the new (yaw [deg], rate [deg/s])
        measurement (also kept in ``measurement``)."""
        u = rudder_cmd_deg
        if self._limit is not None:  # the servo: deflection limit, then rate limit
            u = min(max(u, -self._limit), self._limit)
        if self._slew is not None:
            u = min(max(u, self.applied_deg - self._slew), self.applied_deg + self._slew)
        self.applied_deg = u
        x0, x1, x2 = self.x
        a00, a01, a02, a10, a11, a12, a20, a21, a22, b0, b1, b2 = self._zoh
        self.x = x0, x1, x2 = (
            a00 * x0 + a01 * x1 + a02 * x2 + b0 * u,  # x_k+1 = Ad x_k + Bd u_k (ZOH)
            a10 * x0 + a11 * x1 + a12 * x2 + b1 * u,
            a20 * x0 + a21 * x1 + a22 * x2 + b2 * u,
        )
        self.yaw_deg = x0 + x0 + x0 + x0
        self.steps += 1
        self.measurement = m = self._measure()
        return m

    def _measure(self) -> tuple[float, float]:
        x0, x1, x2 = self.x
        c00, c01, c02, c10, c11, c12 = self._c
        y, r = c00 * x0 + c01 * x1 + c02 * x2, c10 * x0 + c11 * x1 + c12 * x2  # one channel's (yaw, yaw rate)
        yaw, rate = y + y + y + y, r + r + r + r  # summed over the four channels
        if self._ideal:
            return yaw, rate
        p = self.params
        yaw_noise, rate_noise = self._noise
        if yaw_noise is not None:
            yaw = yaw + yaw_noise[self.steps]
        if rate_noise is not None:
            rate = rate + rate_noise[self.steps]
        if p.yaw_resolution_deg > 0:
            yaw = quantise(yaw, p.yaw_resolution_deg)
        if p.yaw_rate_resolution_deg_s > 0:
            rate = quantise(rate, p.yaw_rate_resolution_deg_s)
        m = (yaw, rate)
        if self.delay_samples == 0:
            return m
        self._history.append(m)  # the oldest of the last delay + 1 measurements is what the controller gets now
        return self._history[0]
