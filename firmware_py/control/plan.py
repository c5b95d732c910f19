"""The motion plan of the preview law: the best nominal rudder command for a reference known ahead (pure).

When the controller generates the reference itself (CTRL_CMD REFERENCE A-D) it knows all of it in advance, and
a controller that knows the future can start a manoeuvre before the reference does, shape it to what the servo
can give, and do without the error a reactive law needs to act at all. The plan is that knowledge put to use:
the command that, on the *nominal* model, tracks the reference best within the servo's limits. The preview law
(``firmware_py.control.laws.TdePreview``) feeds it forward and closes its loops around the trajectory it predicts.

Model (paper §2, eq. (1), the four rudders alike): psi = sum_i psi*_i with psi*_i'' = K delta + Q psi*_i' + P psi*_i,
so that the yaw obeys ``psi'' = 4 K delta + Q psi' + P psi``, and the rudder lags its command, ``T_delta delta' =
tau - delta``. State x = [psi, psi', delta] [deg, deg/s, deg]. Discretised at the control period L by the matrix
exponential of the augmented system (zero-order hold), its series summed to double precision (``exponential``).

Plan (a quadratic programme, solved by DAQP, a dense active-set solver): command knots U_j every ``block_s``, the
command ramping linearly from one knot to the next (a first-order hold: with |U_j - U_{j-1}| <= r_delta block_s
the ramp is exactly what a servo of slew r_delta does, so the planned trajectory is one the plant can follow)::

    minimise   sum_n w (r_n - psi_n)^2  +  lambda sum_j |U_j - U_{j-1}|  +  eps sum_j U_j^2
    subject to |U_j| <= margin delta_max,   |U_j - U_{j-1}| <= r_delta block_s

with the error sampled every ``cost_every_s`` (w = that interval: the sum is the integral of e^2), the moves
weighed by lambda = mu RMS(r)^2 / delta_max (mu dimensionless: the same trade of squared error against rudder
travel for a 10 deg sine and a 40 deg trapezium) and ``margin`` leaving the feedback room below the limit. The
references are periodic, so the plan is two: the periodic orbit (one period, the state and the command at its end
equal to those at its start), and an entry from the state the vehicle is in when tracking starts, over at least
``entry_s``, that joins the orbit (its end state and command are the orbit's at that phase). Together they cover any
time from the entry on, forever, without planning again.
"""

from __future__ import annotations

import math
from ctypes import c_int
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
_EQUALITY = 5  # DAQP's sense of an equality constraint row
_FREE = 1e30  # DAQP's "no bound"


def exponential(m: Array) -> Array:
    """e^M of a small square matrix by its series sum_k M^k / k!, to double precision.

    Used for the one-period ZOH (||M|| = ||[A B; 0 0]|| L is about 1e-3 at 1 ms); the firmware has no scipy
    (``scipy.linalg.expm`` is what the plant and the tests use, and a test holds this to it). Refused above
    ||M||_1 = 0.5, where the terms would need scaling and squaring."""
    norm = float(np.max(np.sum(np.abs(m), axis=0)))
    if norm > 0.5:
        raise ValueError(f"exponential: ||M||_1 = {norm:g} > 0.5; discretise at a shorter period")
    term, total, k = np.eye(len(m)), np.eye(len(m)), 0
    while True:
        k += 1
        term = term @ m / k
        if float(np.max(np.abs(term))) <= 1e-18 * float(np.max(np.abs(total))):
            return total
        total = total + term


@dataclass(frozen=True)
class PlanModel:
    """The nominal model the plan is made on: K [deg/s² per deg], Q [1/s], P [1/s²] of one channel of eq. (1), the
    rudder lag T_delta [s], the control period L [s]."""

    k: float
    q: float
    p: float
    rudder_lag_s: float
    dt_s: float

    def discrete(self) -> tuple[Array, Array]:
        """(A_d, B_d) of x = [psi, psi', delta] over one period L, command held (eq. (1) with the lag)."""
        a = np.array(
            [
                [0.0, 1.0, 0.0],
                [self.p, self.q, 4.0 * self.k],  # psi'' = 4 K delta + Q psi' + P psi, eq. (1) summed
                [0.0, 0.0, -1.0 / self.rudder_lag_s],
            ]
        )  # T_delta delta' = tau - delta
        b = np.array([0.0, 0.0, 1.0 / self.rudder_lag_s])
        augmented = np.zeros((4, 4))
        augmented[:3, :3], augmented[:3, 3] = a, b
        e = exponential(augmented * self.dt_s)
        return e[:3, :3], e[:3, 3]


@dataclass(frozen=True)
class PlanSettings:
    """How the plan is made: knot spacing [s], error sampling [s], the move weight mu [-], the command margin below
    the deflection limit [-], a small effort weight eps [1/s], the entry's length at least [s]."""

    block_s: float = 0.1
    cost_every_s: float = 0.02
    mu: float = 0.03
    margin: float = 0.9
    eps: float = 1e-6
    entry_s: float = 8.0

    def __post_init__(self) -> None:
        for name in ("block_s", "cost_every_s", "mu", "margin", "entry_s"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if self.margin > 1:
            raise ValueError(f"margin must be in (0, 1], got {self.margin}")


@dataclass(frozen=True)
class Orbit:
    """The periodic part of a plan: one period of commands [deg] and the nominal states [psi, psi', delta] before
    each, one sample per control period, the state and the command at its end equal to those at its start."""

    command: Array  # (Np,)
    state: Array  # (Np, 3)


@dataclass(frozen=True)
class MotionPlan:
    """A plan from sample ``start`` of the reference on: the entry (``entry_*``, from the state tracking started in)
    and then the orbit for ever, which the entry joins at its phase ``(start + len(entry)) % Np``. ``command`` [deg]
    is the rudder command, ``state`` [psi, psi', delta] the nominal trajectory *before* it."""

    start: int
    entry_command: Array  # (N0,)
    entry_state: Array  # (N0, 3)
    orbit: Orbit

    def sample(self, n: int) -> tuple[float, float, float, float]:
        """(command, psi, psi', delta) at sample ``n`` >= ``start`` of the reference."""
        i = n - self.start
        if i < len(self.entry_command):
            s, u = self.entry_state[max(i, 0)], self.entry_command[max(i, 0)]
        else:
            j = n % len(self.orbit.command)
            s, u = self.orbit.state[j], self.orbit.command[j]
        return float(u), float(s[0]), float(s[1]), float(s[2])


class _Block:
    """One knot block at the control period: the command ramps from the previous knot a to this one b over m
    periods, u_i = (1 - rho_i) a + rho_i b with rho_i = (i + 1) / m, and the state i periods into the block is
    ``power[i] @ x + ramp_a[i] a + ramp_b[i] b`` (i = 0..m; i = m is the next block's start)."""

    def __init__(self, ad: Array, bd: Array, m: int) -> None:
        rho = (np.arange(m) + 1.0) / m
        self.power, self.ramp_a, self.ramp_b = np.empty((m + 1, 3, 3)), np.empty((m + 1, 3)), np.empty((m + 1, 3))
        p, ga, gb = np.eye(3), np.zeros(3), np.zeros(3)
        for i in range(m + 1):
            self.power[i], self.ramp_a[i], self.ramp_b[i] = p, ga, gb
            if i < m:
                p, ga, gb = ad @ p, ad @ ga + bd * (1.0 - rho[i]), ad @ gb + bd * rho[i]
        self.m = m

    def starts(self, nb: int, x0: Array, knots: Array, before: Array) -> Array:
        """(nb + 1, 3, ...): the state at each block start as a linear map of what ``x0``, ``knots`` (nb, ...) and
        ``before`` (the command before the first knot) stand for; plain numbers or maps alike."""
        out = [x0]
        a, b, p = self.ramp_a[-1], self.ramp_b[-1], self.power[-1]
        prev = before
        for j in range(nb):
            out.append(np.tensordot(p, out[-1], axes=1) + np.multiply.outer(a, prev) + np.multiply.outer(b, knots[j]))
            prev = knots[j]
        return np.stack(out)

    def inside(self, starts: Array, knots: Array, before: Array, rows: npt.NDArray[np.int64]) -> Array:
        """The states at periods ``rows`` (< m) of every block: (nb, len(rows), 3, ...)."""
        prevs = np.concatenate([before[None], knots[:-1]])
        return (
            np.einsum("ikl,jl...->jik...", self.power[rows], starts[:-1])
            + np.einsum("ik,j...->jik...", self.ramp_a[rows], prevs)
            + np.einsum("ik,j...->jik...", self.ramp_b[rows], knots)
        )


def _commands(knots: Array, before: float, m: int) -> Array:
    """The command at every period: ramps from ``before`` through the knots (first-order hold)."""
    ramp = (np.arange(m) + 1.0) / m
    starts = np.concatenate(([before], knots[:-1]))
    return (starts[:, None] + (knots - starts)[:, None] * ramp[None, :]).ravel()


def _trajectory(block: _Block, x0: Array, knots: Array, before: float) -> Array:
    """The state before every period's command, (nb m, 3)."""
    k, b = np.asarray(knots, dtype=float), np.asarray(before, dtype=float)
    starts = block.starts(len(k), np.asarray(x0, dtype=float), k, b)
    return block.inside(starts, k, b, np.arange(block.m)).reshape(-1, 3)


def _solve(h: Array, f: Array, a: Array, upper: Array, lower: Array, equalities: int) -> Array:
    """DAQP on min 1/2 z'Hz + f'z, lower <= [z; A z] <= upper, the last ``equalities`` rows of A equalities."""
    import daqp

    sense = np.zeros(len(upper), dtype=c_int)
    if equalities:
        sense[-equalities:] = _EQUALITY
    z, _, flag, _ = daqp.solve(h, f, a, upper, lower, sense)
    if flag < 1:
        raise RuntimeError(f"the motion plan has no solution (DAQP exit flag {flag})")
    return np.asarray(z, dtype=float)


class Planner:
    """Makes the plans of one periodic reference, given as its yaw psi_d [deg] at every control period over one
    period, for one nominal model, servo and ``settings``: ``orbit()`` once, then ``entry(...)`` per entry."""

    def __init__(
        self,
        model: PlanModel,
        reference: npt.ArrayLike,
        *,
        rudder_limit_deg: float,
        rudder_rate_limit_deg_s: float,
        settings: PlanSettings = PlanSettings(),
    ) -> None:
        self.r = np.asarray(reference, dtype=float)
        period = len(self.r)
        dt = model.dt_s
        if self.r.ndim != 1 or period < 2:
            raise ValueError(f"the reference needs its samples over one period, got shape {self.r.shape}")
        # the blocks tile the period: the divisor of its sample count nearest to block_s
        wanted = settings.block_s / dt
        self.m = m = min((d for d in range(1, period + 1) if period % d == 0), key=lambda d: (abs(d - wanted), d))
        every = max(1, min(m, round(settings.cost_every_s / dt)))
        self.block = _Block(*model.discrete(), m)
        self.block_dt = dt
        self.settings = settings
        self.limit = settings.margin * rudder_limit_deg
        self.move = rudder_rate_limit_deg_s * m * dt  # the largest knot-to-knot change a servo ramp allows
        self.lam = settings.mu * float(np.mean(self.r * self.r)) / rudder_limit_deg  # the move weight, mu
        self.w = every * dt
        self.rows = np.arange(0, m, every)  # the error samples inside a block

    def _window(
        self,
        psi: Array,
        target: Array,
        nb: int,
        *,
        cyclic: bool,
        extra: int,
        equality: tuple[Array, Array],
        before: float = 0.0,
    ) -> Array:
        return _solve_window(
            psi,
            target,
            self.w,
            self.lam,
            self.settings.eps,
            nb,
            self.limit,
            self.move,
            cyclic=cyclic,
            extra=extra,
            equality=equality,
            before=before,
        )

    def orbit(self) -> Orbit:
        """The periodic orbit, in v = [U (nb), x_s (3)]: cyclic, U_{-1} = U_{nb-1} and x(Np) = x_s."""
        m, block = self.m, self.block
        nb = len(self.r) // m
        eye = np.eye(nb + 3)
        knots_map, start_map = eye[:nb], eye[nb:]  # each knot and the start state as maps of v
        starts = block.starts(nb, start_map, knots_map, knots_map[-1])
        psi = block.inside(starts, knots_map, knots_map[-1], self.rows)[:, :, 0].reshape(-1, nb + 3)
        z = self._window(
            psi,
            self.r[_sample_rows(nb, m, self.rows)],
            nb,
            cyclic=True,
            extra=3,
            equality=(starts[-1] - start_map, np.zeros(3)),
        )  # x(Np) - x_s = 0
        knots, x_s = z[:nb], z[2 * nb :]
        return Orbit(_commands(knots, knots[-1], m), _trajectory(block, x_s, knots, knots[-1]))

    def entry(self, orbit: Orbit, start: int, x0: npt.ArrayLike, command_before_deg: float) -> MotionPlan:
        """The plan from sample ``start`` of the reference, the vehicle in state ``x0`` [psi, psi', delta] and last
        commanded ``command_before_deg``: whole blocks of at least ``entry_s``, in v = U (nb0) with an affine part,
        ending on the orbit's state and knot at that phase."""
        m, block, period = self.m, self.block, len(self.r)
        nb0 = math.ceil(self.settings.entry_s / (m * self.block_dt))
        phase = (start + nb0 * m) % period
        x0 = np.asarray(x0, dtype=float)
        one = np.eye(nb0 + 1)  # the last column carries the constants
        knots_map = one[:nb0]
        x0_map, before_map = np.outer(x0, one[-1]), command_before_deg * one[-1]
        starts = block.starts(nb0, x0_map, knots_map, before_map)
        psi = block.inside(starts, knots_map, before_map, self.rows)[:, :, 0].reshape(-1, nb0 + 1)
        target = self.r[(start + _sample_rows(nb0, m, self.rows)) % period] - psi[:, -1]
        join_knot = orbit.command[phase - 1]  # the command the orbit holds at that phase (index -1: its last)
        last = np.zeros((1, nb0))
        last[0, -1] = 1.0
        z = self._window(
            psi[:, :-1],
            target,
            nb0,
            cyclic=False,
            extra=0,
            equality=(
                np.vstack([starts[-1][:, :-1], last]),
                np.concatenate([orbit.state[phase] - starts[-1][:, -1], [join_knot]]),
            ),
            before=command_before_deg,
        )
        knots = z[:nb0]
        return MotionPlan(
            start, _commands(knots, command_before_deg, m), _trajectory(block, x0, knots, command_before_deg), orbit
        )


def _sample_rows(nb: int, m: int, rows: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """The period index of every error sample, block by block."""
    return (np.arange(nb)[:, None] * m + rows[None, :]).ravel()


def _solve_window(
    design: Array,
    target: Array,
    w: float,
    lam: float,
    eps: float,
    nb: int,
    limit: float,
    move: float,
    *,
    cyclic: bool,
    extra: int,
    equality: tuple[Array, Array],
    before: float = 0.0,
) -> Array:
    """One window's QP in z = [U (nb), S (nb), extra]: w |design [U; extra] - target|^2 + lam sum S + eps |U|^2,
    S_j >= |U_j - U_{j-1}| (U_{-1}: the last knot if cyclic, else ``before``), |U| <= limit, S <= move."""
    nz = 2 * nb + extra
    cols = np.r_[np.arange(nb), np.arange(2 * nb, nz)]  # the design acts on U and the extra variables
    h = np.zeros((nz, nz))
    h[np.ix_(cols, cols)] = 2.0 * w * design.T @ design
    h[np.arange(nb), np.arange(nb)] += 2.0 * eps
    h[np.arange(nb, 2 * nb), np.arange(nb, 2 * nb)] += 2e-9  # DAQP needs a positive definite H: S barely weighed
    f = np.zeros(nz)
    f[cols] = -2.0 * w * design.T @ target
    f[nb : 2 * nb] = lam
    diff = np.eye(nb) - np.eye(nb, k=-1)
    if cyclic:
        diff[0, nb - 1] = -1.0
    prior = np.zeros(nb)
    if not cyclic:
        prior[0] = before
    moves = np.zeros((2 * nb, nz))
    moves[:nb, :nb], moves[:nb, nb : 2 * nb] = diff, -np.eye(nb)  # U_j - U_{j-1} - S_j <= prior
    moves[nb:, :nb], moves[nb:, nb : 2 * nb] = -diff, -np.eye(nb)  # U_{j-1} - U_j - S_j <= -prior
    eq_a, eq_b = equality
    eq = np.zeros((len(eq_b), nz))
    eq[:, cols[: eq_a.shape[1]]] = eq_a
    a = np.vstack([moves, eq])
    upper = np.r_[np.full(nb, limit), np.full(nb, move), np.full(extra, _FREE), prior, -prior, eq_b]
    lower = np.r_[np.full(nb, -limit), np.zeros(nb), np.full(extra, -_FREE), np.full(2 * nb, -_FREE), eq_b]
    return _solve(h, f, a, upper, lower, len(eq_b))
