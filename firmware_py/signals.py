"""The signals the control core exchanges: yaw feedback in, yaw reference in, rudder command out.

Every field may be a float or a numpy array with a leading batch shape, so one law object can run one
vehicle (the controller node) or a batch of simulations at once (``duav sim``). Rudder vectors carry the
four servos on their last axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

N_RUDDERS = 4

FloatOrArray = float | npt.NDArray[np.float64]


@dataclass(frozen=True)
class YawMeasurement:
    """What the IMU reports (``YAW_FEEDBACK``): yaw angle psi [deg] and yaw rate dpsi/dt [deg/s]."""

    yaw_deg: FloatOrArray
    yaw_rate_deg_s: FloatOrArray


@dataclass(frozen=True)
class YawReference:
    """The desired yaw and its analytic derivatives (``YAW_SETPOINT``).

    psi_d [deg], dpsi_d/dt [deg/s], d²psi_d/dt² [deg/s²].
    """

    yaw_deg: FloatOrArray
    yaw_rate_deg_s: FloatOrArray
    yaw_acc_deg_s2: FloatOrArray


@dataclass(frozen=True)
class RudderCommand:
    """One control step's output (``RUDDER_CMD``).

    ``rudder_deg`` is what is sent (after the safety limits), ``raw_deg`` what the law asked for, and
    ``saturated`` is true on every rudder where a limit changed the value. Shapes: ``(..., 4)``.
    """

    rudder_deg: npt.NDArray[np.float64]
    raw_deg: npt.NDArray[np.float64]
    saturated: npt.NDArray[np.bool_]
