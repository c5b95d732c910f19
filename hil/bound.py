"""The lower bound: the best rudder command any controller could send, knowing the reference in advance (pure).

``duav bound`` answers how far a law is from what the vehicle could do at all. On a plant known exactly (the
named plant's eq. (1), rudder lag, deflection and slew limits), the command is chosen to minimise the squared yaw
error over the reference's horizon, as a quadratic programme:

    minimise    sum_k (psi_d,k - psi_k)^2                      (every 1 ms sample of the horizon)
    subject to  x_{j+1} = A x_j + B u_j                        (exact ZOH over one 10 ms block; u held per block)
                |u_j| <= delta_max,  |u_j - u_{j-1}| <= r_delta 10 ms  (u_{-1} = 0: the rudders start at neutral)
                4 sum_j |u_j - u_{j-1}| <= TV budget           (optional: the control TV a law is held to)

with the yaw at the ten 1 ms samples inside a block written exactly in terms of the block's start state and its
command, so the cost is the 1 ms squared error of the held command. States are variables (a sparse, banded
programme; Clarabel, an interior-point solver, solves 20 s in well under a second). The command found is then
run through the plant itself at 1 ms (``hil.plant.YawPlant``: the servo's limits act on it as on any command),
and its RMSE, control TV and saturated share are reported.

It is a *lower* bound on what a controller achieves: it leaves out the IMU noise, the feedback delay and the wire
quantisation (the plant's ideal sensor is used), and it knows the true plant and the whole reference beforehand.
It is not the exact optimum over 1 ms commands: holding the command for 10 ms costs a little (the bound is of the
10 ms-held command, as measured in issue 21); ``--block-ms 1`` is the 1 ms programme, about ten times slower.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from firmware_py.control.references import ReferenceSpec, evaluate
from hil import metrics as metrics_mod
from hil.plant import N_RUDDERS, PlantParams, YawPlant, channel_matrices

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Bound:
    """The best command found and what it achieves on the plant (1 ms samples)."""

    reference: str
    plant: str
    tv_budget_deg: float | None  # None: no budget
    block_s: float
    command_deg: Array  # (N,) the command, all four rudders alike
    yaw_deg: Array  # (N,) the yaw it produces
    yaw_ref_deg: Array  # (N,)
    metrics: metrics_mod.Metrics  # RMSE, TV, saturated share (a limit active) of that command on the plant
    solver_status: str
    solve_s: float

    def as_dict(self) -> dict[str, object]:
        m = self.metrics
        return {
            "reference": self.reference,
            "plant": self.plant,
            "tv_budget_deg": self.tv_budget_deg,
            "block_s": self.block_s,
            "rmse_deg": m.rmse,
            "control_tv_deg": m.control_tv,
            "saturated_share": m.saturated_share,
            "max_abs_error_deg": m.max_abs_error,
            "horizon_s": m.horizon_s,
            "solver_status": self.solver_status,
            "solve_s": self.solve_s,
        }


def ideal_sensor(params: PlantParams) -> PlantParams:
    """The plant as the bound sees it: no IMU noise, no feedback delay, no output quantisation."""
    return replace(
        params,
        yaw_noise_std_deg=0.0,
        yaw_rate_noise_std_deg_s=0.0,
        transport_delay_samples=0,
        yaw_resolution_deg=0.0,
        yaw_rate_resolution_deg_s=0.0,
    )


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 1e12  # the solver's "no bound" within its numerics


def solve(
    spec: ReferenceSpec,
    params: PlantParams,
    *,
    plant: str = "",
    tv_budget_deg: float | None = None,
    horizon_s: float | None = None,
    block_s: float = 0.01,
    dt_s: float = 0.001,
) -> Bound:
    """The bound for reference ``spec`` on plant ``params`` (see the module docstring)."""
    import clarabel
    import scipy.sparse as sp

    if tv_budget_deg is not None and not tv_budget_deg > 0:
        raise ValueError(f"the TV budget must be > 0 deg, got {tv_budget_deg}")
    n_sub = round(block_s / dt_s)
    if n_sub < 1 or not math.isclose(n_sub * dt_s, block_s):
        raise ValueError(f"the block ({block_s:g} s) must be a whole number of samples of {dt_s:g} s")
    horizon = spec.horizon_s if horizon_s is None else horizon_s
    n = round(horizon / dt_s)
    nb = math.ceil(n / n_sub)
    r = evaluate(spec, np.arange(nb * n_sub) * dt_s)[0]
    _, _, c, a1, b1 = channel_matrices(params, dt_s)
    b1 = b1[:, 0]
    yaw_row = N_RUDDERS * c[0]  # psi = the sum of the four alike components
    # the yaw i samples into a block: yaw_row (A^i x_j + G_i u_j); after the block: x_{j+1} = A^m x_j + G_m u_j
    rows, gains = [], []
    p, g = np.eye(3), np.zeros(3)
    for _ in range(n_sub):
        rows.append(yaw_row @ p)
        gains.append(float(yaw_row @ g))
        p, g = a1 @ p, a1 @ g + b1
    ab, gb = p, g
    cost = np.array([np.r_[row, gi] for row, gi in zip(rows, gains, strict=True)])  # (n_sub, 4) per [x_j, u_j]
    hess = 2.0 * cost.T @ cost
    nx, nu = 3 * (nb + 1), nb
    ns = nb - 1 if tv_budget_deg is not None else 0
    nz = nx + nu + ns

    def ix(j: int) -> int:
        return 3 * j

    def iu(j: int) -> int:
        return nx + j

    def is_(j: int) -> int:
        return nx + nu + j - 1

    pr, pc, pv = [], [], []
    q = np.zeros(nz)
    for j in range(nb):
        idx = [ix(j), ix(j) + 1, ix(j) + 2, iu(j)]
        for a in range(4):
            for b in range(a, 4):  # Clarabel takes the upper triangle
                pr.append(idx[a]), pc.append(idx[b]), pv.append(hess[a, b])
        target = r[j * n_sub : (j + 1) * n_sub]
        q[idx] += -2.0 * cost.T @ target
    p_mat = sp.csc_matrix((pv, (pr, pc)), shape=(nz, nz))
    ar, ac, av, rhs = [], [], [], []

    def row(entries: list[tuple[int, float]], bound: float) -> None:
        for col, val in entries:
            ar.append(len(rhs)), ac.append(col), av.append(val)
        rhs.append(bound)

    for k in range(3):  # x_0 = 0: the vehicle at rest
        row([(ix(0) + k, 1.0)], 0.0)
    for j in range(nb):  # x_{j+1} = A^m x_j + G_m u_j
        for k in range(3):
            row([(ix(j + 1) + k, 1.0), *((ix(j) + i, -ab[k, i]) for i in range(3)), (iu(j), -gb[k])], 0.0)
    equalities = len(rhs)
    limit = _finite(params.rudder_limit_deg)
    slew = _finite(params.rudder_rate_limit_deg_s * block_s)
    for j in range(nb):
        row([(iu(j), 1.0)], limit), row([(iu(j), -1.0)], limit)
        prev = [(iu(j - 1), -1.0)] if j else []
        row([(iu(j), 1.0), *prev], slew), row([(iu(j), -1.0), *((c_, -v) for c_, v in prev)], slew)
        if ns and j:
            row([(iu(j), 1.0), (iu(j - 1), -1.0), (is_(j), -1.0)], 0.0)
            row([(iu(j), -1.0), (iu(j - 1), 1.0), (is_(j), -1.0)], 0.0)
    if ns:
        row([(is_(j), 1.0) for j in range(1, nb)], tv_budget_deg / N_RUDDERS)  # type: ignore[operator]
    a_mat = sp.csc_matrix((av, (ar, ac)), shape=(len(rhs), nz))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    cones = [clarabel.ZeroConeT(equalities), clarabel.NonnegativeConeT(len(rhs) - equalities)]
    t0 = time.perf_counter()
    solution = clarabel.DefaultSolver(p_mat, q, a_mat, np.asarray(rhs), cones, settings).solve()
    solve_s = time.perf_counter() - t0
    status = str(solution.status)
    if "Solved" not in status:
        raise RuntimeError(f"the bound's programme was not solved: {status}")
    command = np.repeat(np.asarray(solution.x)[nx : nx + nu], n_sub)[:n]
    return _evaluate(spec, params, plant, tv_budget_deg, block_s, command, r[:n], dt_s, status, solve_s)


def _evaluate(
    spec: ReferenceSpec,
    params: PlantParams,
    plant: str,
    tv_budget_deg: float | None,
    block_s: float,
    command: Array,
    yaw_ref: Array,
    dt_s: float,
    status: str,
    solve_s: float,
) -> Bound:
    """Run the command through the plant (its servo limits act on it) and score what it does."""
    vehicle = YawPlant(ideal_sensor(params), dt_s)
    yaw = np.empty(len(command))
    applied = np.empty(len(command))
    for k, u in enumerate(command):
        yaw[k] = float(vehicle.yaw_deg)
        vehicle.step(np.full(N_RUDDERS, u))
        applied[k] = float(vehicle.applied_deg[0])
    # a sample is saturated where a limit is reached: the deflection limit, or a slew the servo had to cut
    saturated = (np.abs(applied) >= params.rudder_limit_deg - 1e-6) | (np.abs(applied - command) > 1e-9)
    m = metrics_mod.compute(yaw_ref - yaw, np.repeat(command[:, None], N_RUDDERS, axis=1), saturated, dt_s)
    return Bound(spec.name, plant, tv_budget_deg, block_s, command, yaw, yaw_ref, m, status, solve_s)


def ratio(rmse_deg: float, bound: Bound) -> float:
    """A law's RMSE as a multiple of the bound's (inf where the bound is 0: perfect tracking was possible)."""
    return rmse_deg / bound.metrics.rmse if bound.metrics.rmse > 0 else math.inf
