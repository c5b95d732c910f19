"""The DUAV yaw plant of eq. (1), discretised exactly (zero-order hold), with two named profiles.

Model (paper §2, §4.1). Each rudder i drives one yaw component psi*_i::

    psi*_i'' = k_i u_i + q_i psi*_i' + p_i psi*_i            eq. (1), K, Q, P diagonal

and the yaw is their sum, ``psi = sum_i psi*_i``: the weighting column c = [0.25]^4 of
``psi*(t) = c psi(t)`` is each component's share of the yaw in symmetric flight (sum(c) = 1), which is
the reading under which the paper's control laws close (see ``firmware_py.laws``).

The paper's "low pass filter 1/(s + 1)" is a first-order lag with time constant ``lag_time_constant_s``.
``lag_placement`` chooses where it sits:
- ``actuator`` (default): between the commanded rudder and the actual rudder, ``T delta' = u - delta``.
  This reproduces the paper's pattern (SMC delayed and underdamped); without any lag the exact-model SMC
  tracks perfectly.
- ``sensor``: on the measured yaw (the IMU reports the filtered yaw and its rate).
- ``none``: no lag.

Each channel's state is [psi*_i (deg), psi*_i' (deg/s), z_i] with z the lag state (rudder deflection in
deg, or the filtered psi*_i in deg). The linear part is discretised with ``scipy.signal.cont2discrete``
(ZOH) at ``dt_s``. Nonlinear servo effects act on the sampled command *before* the linear part, once
per sample: deflection limit, then rate limit, then a stuck rudder (fault). The IMU output is the sum over
channels, then sensor noise (seeded, so runs are deterministic), quantisation to the CAN resolution and a
transport delay of whole samples.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.signal import cont2discrete

from firmware_py.quantise import quantise
from firmware_py.signals import N_RUDDERS, YawMeasurement

LagPlacement = Literal["actuator", "sensor", "none"]


@dataclass(frozen=True)
class PlantParams:
    """Plant parameters, each with its unit. Defaults are the paper's nominal values (§4.1)."""

    k_deg_s2_per_deg: float = -0.501  # K diagonal: yaw acceleration per rudder deflection [1/s²]
    q_per_s: float = -0.46975  # Q diagonal: yaw-rate damping [1/s]
    p_per_s2: float = -0.1905  # P diagonal: yaw stiffness [1/s²]
    k_scale: float = 1.0  # fault: true K = k_scale * nominal (the model-free claim) [-]
    q_scale: float = 1.0  # fault: true Q scale [-]
    p_scale: float = 1.0  # fault: true P scale [-]
    lag_placement: LagPlacement = "actuator"
    lag_time_constant_s: float = 1.0  # the paper's 1/(s + 1) [s]
    rudder_limit_deg: float = math.inf  # servo deflection limit [deg]
    rudder_rate_limit_deg_s: float = math.inf  # servo slew-rate limit [deg/s]
    yaw_noise_std_deg: float = 0.0  # IMU yaw noise, 1 sigma [deg]
    yaw_rate_noise_std_deg_s: float = 0.0  # IMU yaw-rate noise, 1 sigma [deg/s]
    yaw_resolution_deg: float = 0.0  # IMU output quantum (CAN YAW scale) [deg]; 0: none
    yaw_rate_resolution_deg_s: float = 0.0  # IMU output quantum (CAN YAW_RATE scale) [deg/s]; 0: none
    transport_delay_samples: int = 0  # IMU -> controller delay [samples]
    stuck_rudder: int | None = None  # fault: index 0..3 of a rudder frozen at stuck_rudder_deg
    stuck_rudder_deg: float = 0.0  # [deg]
    seed: int = 0  # noise generator seed [-]

    def __post_init__(self) -> None:
        if self.lag_placement not in ("actuator", "sensor", "none"):
            raise ValueError(f"lag_placement must be actuator, sensor or none, got {self.lag_placement!r}")
        if self.lag_placement != "none" and not self.lag_time_constant_s > 0:
            raise ValueError(f"lag_time_constant_s must be > 0 s, got {self.lag_time_constant_s}")
        for name in ("rudder_limit_deg", "rudder_rate_limit_deg_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("yaw_noise_std_deg", "yaw_rate_noise_std_deg_s", "yaw_resolution_deg",
                     "yaw_rate_resolution_deg_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.transport_delay_samples < 0:
            raise ValueError(f"transport_delay_samples must be >= 0, got {self.transport_delay_samples}")
        if self.stuck_rudder is not None and self.stuck_rudder not in range(N_RUDDERS):
            raise ValueError(f"stuck_rudder must be a rudder index 0..3, got {self.stuck_rudder}")


# CAN resolutions of YAW_FEEDBACK (dbc/duav.dbc); tests check they equal the DBC's scales.
WIRE_YAW_RESOLUTION_DEG = 0.0001
WIRE_YAW_RATE_RESOLUTION_DEG_S = 0.0001

PROFILES: dict[str, PlantParams] = {
    "paper": PlantParams(),
    "realistic": PlantParams(
        rudder_limit_deg=35.0,
        rudder_rate_limit_deg_s=400.0,
        yaw_noise_std_deg=0.01,
        yaw_rate_noise_std_deg_s=0.05,
        yaw_resolution_deg=WIRE_YAW_RESOLUTION_DEG,
        yaw_rate_resolution_deg_s=WIRE_YAW_RATE_RESOLUTION_DEG_S,
        transport_delay_samples=1,
    ),
}


def profile(name: str, **overrides: object) -> PlantParams:
    """A named profile (``paper`` or ``realistic``) with optional field overrides."""
    if name not in PROFILES:
        raise ValueError(f"unknown plant profile {name!r}: choose one of {', '.join(PROFILES)}")
    return replace(PROFILES[name], **overrides)  # type: ignore[arg-type]


def channel_matrices(params: PlantParams, dt_s: float):
    """Continuous (A, B, C) and ZOH-discrete (Ad, Bd) of one channel; C maps state to (yaw, yaw rate)."""
    k = params.k_deg_s2_per_deg * params.k_scale
    q = params.q_per_s * params.q_scale
    p = params.p_per_s2 * params.p_scale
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
    Ad, Bd, *_ = cont2discrete((A, B, C, np.zeros((2, 1))), dt_s, method="zoh")
    return A, B, C, Ad, Bd


class YawPlant:
    """The simulated vehicle. ``measurement`` is what the IMU reports now; ``step(u)`` advances one sample.

    Deterministic for given params and seed. Works on a batch: state shape ``(*batch_shape, 4, 3)``.
    """

    def __init__(self, params: PlantParams, dt_s: float = 0.001, batch_shape: tuple[int, ...] = ()) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 s, got {dt_s}")
        self.params = params
        self.dt_s = dt_s
        self.batch_shape = batch_shape
        _, _, self._C, Ad, Bd = channel_matrices(params, dt_s)
        self._AdT = Ad.T.copy()
        self._Bd = Bd[:, 0].copy()
        self.reset()

    def reset(self) -> None:
        self.state = np.zeros((*self.batch_shape, N_RUDDERS, 3))
        self.applied_deg = np.zeros((*self.batch_shape, N_RUDDERS))
        self.steps = 0
        self._rng = np.random.default_rng(self.params.seed)
        self._history: deque[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]] = deque()
        self._measured = self._measure()

    @property
    def measurement(self) -> YawMeasurement:
        """What the IMU reports now (after noise, quantisation and the transport delay)."""
        return YawMeasurement(*self._measured)

    @property
    def measured(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """``measurement`` as a bare (yaw [deg], yaw rate [deg/s]) pair (the simulator's hot path)."""
        return self._measured

    @property
    def yaw_deg(self) -> npt.NDArray[np.float64]:
        """True yaw psi = sum of the components [deg]."""
        return np.add.reduce(self.state[..., 0], axis=-1)

    @property
    def yaw_rate_deg_s(self) -> npt.NDArray[np.float64]:
        return np.add.reduce(self.state[..., 1], axis=-1)

    def _servo(self, u_deg: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        p = self.params
        u = np.array(u_deg, dtype=float)  # a copy: ``applied_deg`` must not alias the caller's buffer
        if math.isfinite(p.rudder_limit_deg):  # np.clip is minimum(maximum(.)); skipped for an inf limit
            u = np.minimum(np.maximum(u, -p.rudder_limit_deg), p.rudder_limit_deg)
        if math.isfinite(p.rudder_rate_limit_deg_s):
            d = p.rudder_rate_limit_deg_s * self.dt_s
            u = np.minimum(np.maximum(u, self.applied_deg - d), self.applied_deg + d)
        if p.stuck_rudder is not None:
            u[..., p.stuck_rudder] = p.stuck_rudder_deg
        return u

    def step(self, rudder_cmd_deg: npt.NDArray[np.float64]) -> YawMeasurement:
        """Hold ``rudder_cmd_deg`` (shape (..., 4)) for one sample; return the new measurement."""
        return YawMeasurement(*self.advance(rudder_cmd_deg))

    def advance(
        self, rudder_cmd_deg: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """``step`` returning the measurement as a bare (yaw, yaw rate) pair (the simulator's hot path)."""
        u = self._servo(rudder_cmd_deg)
        self.applied_deg = u
        self.state = self.state @ self._AdT + u[..., None] * self._Bd
        self.steps += 1
        self._measured = self._measure()
        return self._measured

    def _measure(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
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
        if p.transport_delay_samples == 0:
            return m
        self._history.append(m)
        if len(self._history) > p.transport_delay_samples + 1:
            self._history.popleft()
        return self._history[0]
