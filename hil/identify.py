"""``duav identify``: the vehicle's model of eq. (1) fitted to a recorded run (pure: frames in, an estimate out).

The model, in the project's reading (``hil.plant``): the yaw psi is the sum of the four components of eq. (1), all
with the same K, Q, P, each driven by its own rudder through the lag delta_i = tau_i / (T_delta s + 1). Summed, with
u = tau_1 + ... + tau_4 (4 tau when the rudders are commanded alike) and delta = the lagged u::

    psi'' = K delta + Q psi' + P psi,   T_delta delta' = u - delta        eq. (1), summed over the four components

and the IMU reports psi and psi' ``delay_samples`` samples late, with white noise. Its exact zero-order-hold
discretisation is the plant's own (``hil.plant.continuous_matrices``, exponentiated as ``channel_matrices`` does it:
the matrix exponential of the augmented matrix; ``zoh``).

**The sample grid** (``read_log``): one sample per ``YAW_FEEDBACK``; the input of a sample is the command in effect when
the feedback was sent, i.e. the sum of the four rudders of the last ``RUDDER_CMD`` before it by timestamp (0 before the
first; ``time_ordered``). In the model x_k = A x_(k-1) + B u_(k-d), y_k = C x_k: a command first shows in the feedback d
samples after it is in effect, beyond the hold's one sample. On the plant node in lockstep d is the plant's transport
delay (``PlantParams.transport_delay_samples``); in real time the plant applies the command in effect at its next
sample, which adds one (the delay as the controller sees it, which is what the smooth laws' ``feedback_delay_samples``
needs). Sample times: in lockstep (``PLANT_STATUS``) the simulated time (``SIM_TIME`` against the feedback count); in a
real-time run of the plant node each ``PLANT_STATUS`` names its sample (``PLANT_STEP``), and a feedback is that
sample plus its time since the status over dt; otherwise the feedback timestamps on a uniform grid (a missing
feedback leaves a gap, its input held).

**The window**: with ``CTRL_STATUS`` in the log, the stretch of TRACKING around the first excitation
(``SYSID_ACTIVE``), at most ``MARGIN_S`` before and after it; without ``CTRL_STATUS`` (another controller, an
open-loop test) the whole log from the first ``RUDDER_CMD``, provided the command varies.

**The fit** (``fit``): output error, the criterion sum of ((psi - psi_hat)/sigma_psi)² + ((psi' - psi_hat')
/sigma_omega)² over the samples not held out, minimised by ``scipy.optimize.least_squares`` (trust region
reflective, T_delta > 0) over K, Q, P, T_delta and the initial state, for each delay 0..``max_delay``; the delay is
the one of least cost. Closed loop is no obstacle: the vehicle has no process noise, the IMU noise is white and the
model's response to the input is strictly causal, so the residual at the true parameters (the noise) is
uncorrelated with everything the fit regresses on, feedback or not. Start values come from the integral form of
the equation, rate(t) = c + K int(delta) + Q psi + P int(psi), linear least squares over a grid of lags. The noise
weights: first from the second differences of the measurements (a smooth signal has almost none), then from the
residuals of the best fit, which is refitted. Standard errors: the Jacobian J of the weighted residuals at the
optimum, cov = (J^T J)^-1 s² with s² the residual variance per degree of freedom. The noise estimates are the
residuals' standard deviations. A parameter whose standard error exceeds ``POOR_RELATIVE_STDERR`` of its value,
or a delay whose runner-up fits within ``DELAY_MARGIN_CHI2``, is reported as not identified by the excitation.

**Validation**: every ``HOLD_OUT_EVERY``-th block of ``BLOCK_S`` seconds is held out of the criterion; the model is
simulated over the whole window (its input is known everywhere) and scored on those samples alone: the variance
accounted for (VAF) and the NRMSE of the predicted yaw rate, and the VAF of the yaw.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from firmware_py.config import ControllerSettings, check
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Decoder
from firmware_py.wire.messages import (
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    PlantStatus,
    RudderCmd,
    SysidCmd,
    SysidSignal,
    YawFeedback,
)
from hil.plant import N_RUDDERS, PlantParams, channel_matrices

Array = npt.NDArray[np.float64]
MIN_WINDOW_S = 5.0  # shorter than a few time constants of the slowest mode (about 2 s) identifies nothing
MIN_SAMPLES = 200
MARGIN_S = 10.0  # tracking fitted before and after the excitation
REORDER_WINDOW_S = 1.0  # frames are put in timestamp order within this window
BLOCK_S = 1.0
HOLD_OUT_EVERY = 5  # every 5th block of 1 s: 20 % of the window held out for validation
MAX_DELAY_SAMPLES = 10
POOR_RELATIVE_STDERR = 0.10
DELAY_MARGIN_CHI2 = 10.0  # the runner-up delay must cost this much more (a likelihood ratio of e^5)
LAG_GRID_S = np.geomspace(0.02, 50.0, 41)  # start values of T_delta
START_DECIMATION = 5
COARSE_TOLERANCE, FINE_TOLERANCE = 1e-6, 1e-10  # the delay search, then the best delay's fit
VALID = int(FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID)
PARAMETERS = ("k", "q", "p", "rudder_lag_s")
#: the configuration keys an estimate sets (``--write-config``), by the estimate's name
CONFIG_KEYS = {
    "k": "k_deg_s2_per_deg",
    "q": "q_per_s",
    "p": "p_per_s2",
    "rudder_lag_s": "rudder_lag_s",
    "delay_samples": "feedback_delay_samples",
    "yaw_noise_deg": "yaw_noise_deg",
    "yaw_rate_noise_deg_s": "yaw_rate_noise_deg_s",
}


class IdentifyError(ValueError):
    """The log cannot be identified; the message names what is missing (``duav identify`` exits 2)."""


@dataclass
class Record:
    """The sample grid of a run: N samples, one per feedback, and the window to fit."""

    dt_s: float
    u_deg: Array  # (N,) sum of the four rudder commands in effect at each sample [deg]
    yaw_deg: Array  # (N,) measured yaw [deg], NaN where no valid feedback
    yaw_rate_deg_s: Array  # (N,) measured yaw rate [deg/s], NaN where none
    window: tuple[int, int]  # the samples [i0, i1) to fit
    lockstep: bool = False
    source: str = ""  # how the window was found
    band_hz: tuple[float, float] | None = None  # what the last SYSID_CMD in the log asked for (f_start, f_end)
    clock: str = "simulated time"  # what gives each feedback its sample

    @property
    def n(self) -> int:
        return self.window[1] - self.window[0]


# --- reading a log ----------------------------------------------------------------------------------------------


def time_ordered(frames: Iterable[can.Message], window_s: float = REORDER_WINDOW_S) -> Iterator[can.Message]:
    """``frames`` in timestamp order (ties in log order), reordered within ``window_s``: a log records frames as its
    socket received them, and on a multi-core vcan two senders' frames can reach two sockets in different orders
    (candump once saw a YAW_FEEDBACK 48 ms after the RUDDER_CMD answering it); the timestamps are when they were
    sent. A heap of the last ``window_s`` seconds, so a long log costs no more memory than a short one."""
    heap: list[tuple[float, int, can.Message]] = []
    for i, frame in enumerate(frames):
        heapq.heappush(heap, (frame.timestamp, i, frame))
        while heap and heap[0][0] < frame.timestamp - window_s:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


def read_log(frames: Iterable[can.Message], rate_hz: float | None = None, name: str = "the log") -> Record:
    """The sample grid and window of a recorded run (see the module docstring); ``IdentifyError`` names what the
    log lacks. ``rate_hz`` overrides the sample rate found in the log."""
    dec = Decoder()
    times: list[float] = []
    yaws: list[float] = []
    rates: list[float] = []
    inputs: list[float] = []
    statuses: list[tuple[int, CtrlState, bool]] = []  # (index of the next feedback, state, SYSID_ACTIVE)
    plant: list[tuple[int, float, int, float]] = []  # (index of the next feedback, SIM_TIME, PLANT_STEP, timestamp)
    lockstep = False
    u_now, commands = 0.0, 0
    band: tuple[float, float] | None = None
    for frame in time_ordered(frames):
        res = dec.decode_can(frame)
        if not isinstance(res, Accepted):
            continue
        msg = res.message
        if isinstance(msg, RudderCmd):
            u_now = float(sum(msg.rudder_deg))
            commands += 1
        elif isinstance(msg, YawFeedback):
            ok = int(msg.status) & VALID == VALID
            times.append(frame.timestamp)
            yaws.append(msg.yaw_deg if ok else math.nan)
            rates.append(msg.yaw_rate_deg_s if ok else math.nan)
            inputs.append(u_now if commands else math.nan)  # NaN: before the first RUDDER_CMD
        elif isinstance(msg, CtrlStatus):
            statuses.append((len(times), msg.state, bool(msg.sysid_active)))
        elif isinstance(msg, PlantStatus):
            lockstep = lockstep or bool(msg.lockstep)
            plant.append((len(times), msg.sim_time_s, msg.plant_step, frame.timestamp))
        elif isinstance(msg, SysidCmd) and msg.signal is not SysidSignal.NONE:
            band = (msg.f_start_hz, msg.f_end_hz)
    if not times:
        raise IdentifyError(f"{name} has no YAW_FEEDBACK: the yaw the vehicle reported is needed")
    if commands == 0:
        raise IdentifyError(f"{name} has no RUDDER_CMD: the rudder commands sent are needed")
    t = np.asarray(times)
    u, yaw, rate = np.asarray(inputs), np.asarray(yaws), np.asarray(rates)
    if lockstep and plant:  # simulated time: the samples from the first PLANT_STATUS on (before it: the pre-roll)
        first = plant[0][0]
        spans = [(i - first, s - plant[0][1]) for i, s, _, _ in plant if i > first]
        if rate_hz is not None:
            dt = 1.0 / rate_hz
        elif spans and spans[-1][0] > 0:
            dt = spans[-1][1] / spans[-1][0]
        else:
            raise IdentifyError(
                f"{name} is too short: fewer than two PLANT_STATUS give its sample time (or pass --rate-hz)"
            )
        u, yaw, rate = u[first:], yaw[first:], rate[first:]
        index = np.arange(len(u))
        clock = "lockstep, simulated time"
        statuses = [(max(0, i - first), s, a) for i, s, a in statuses]
    elif len(plant) >= 2 and rate_hz is None:  # the plant node in real time: each PLANT_STATUS names its sample
        dt, index = _anchored(plant, t, name)
        clock = "PLANT_STATUS samples, frame timestamps between them"
    else:  # the timestamps, on a uniform grid
        clock = "frame timestamps"
        steps = np.diff(t)
        if rate_hz is not None:
            dt = 1.0 / rate_hz
        elif len(steps) and np.median(steps) > 0:
            dt = float(np.median(steps))
            m = 200
            while True:  # the slope of time against sample number, over growing prefixes (jitter averages out)
                idx = np.round((t[:m] - t[0]) / dt)
                if idx[-1] > 0:
                    dt = float(np.polyfit(idx, t[:m], 1)[0])
                if m >= len(t):
                    break
                m = min(len(t), 10 * m)
        else:
            raise IdentifyError(f"{name} is too short: its feedback timestamps give no sample time (or pass --rate-hz)")
        index = np.round((t - t[0]) / dt).astype(np.int64)
    n = int(index[-1]) + 1
    grid_u, grid_yaw, grid_rate = np.full(n, math.nan), np.full(n, math.nan), np.full(n, math.nan)
    grid_u[index], grid_yaw[index], grid_rate[index] = u, yaw, rate
    commanded = int(np.argmax(np.isfinite(grid_u)))  # the first sample with a RUDDER_CMD before it
    grid_u = _hold(grid_u)
    sample_of = index if not lockstep else np.arange(len(u))
    status_samples = [
        (int(sample_of[min(i, len(sample_of) - 1)]) if i < len(sample_of) else n, s, a) for i, s, a in statuses
    ]
    window, source = _window(status_samples, grid_u, commanded, n, dt, name)
    if (window[1] - window[0]) * dt < MIN_WINDOW_S or np.sum(
        np.isfinite(grid_yaw[window[0] : window[1]])
    ) < MIN_SAMPLES:
        raise IdentifyError(
            f"{name} is too short: {source} spans {(window[1] - window[0]) * dt:.3g} s of samples, "
            f"at least {MIN_WINDOW_S:g} s and {MIN_SAMPLES} feedback frames are needed"
        )
    return Record(dt, grid_u, grid_yaw, grid_rate, window, lockstep, source, band, clock)


def _anchored(plant: list[tuple[int, float, int, float]], t: Array, name: str) -> tuple[float, npt.NDArray[np.int64]]:
    """The sample time and each feedback's sample in a real-time log of the plant node: ``PLANT_STATUS`` of sample k
    (its ``PLANT_STEP``, modulo 65536) goes out just before that sample's feedback, so each feedback is k plus its
    time since the last status over dt; samples the node was late for (simulated without a feedback) are gaps."""
    steps = np.array([p[2] for p in plant], dtype=np.int64)
    modulo = int(dbc.signal_range("PLANT_STATUS", "PLANT_STEP")[1]) + 1
    k = steps[0] + np.concatenate(([0], np.cumsum(np.mod(np.diff(steps), modulo))))
    sim = np.array([p[1] for p in plant])
    if k[-1] == k[0]:
        raise IdentifyError(f"{name} is too short: its PLANT_STATUS frames name one sample (or pass --rate-hz)")
    dt = float((sim[-1] - sim[0]) / (k[-1] - k[0]))
    before = np.array([p[0] for p in plant])  # the feedback count when each status came
    which = np.searchsorted(before, np.arange(len(t)), side="right") - 1  # the last status before each feedback
    which = np.maximum(which, 0)
    stamp = np.array([p[3] for p in plant])
    index = k[which] + np.round((t - stamp[which]) / dt).astype(np.int64)
    index = index - index.min()
    return dt, index


def _hold(x: Array) -> Array:
    """NaN entries replaced by the last finite one before them (0 before the first: the servos' neutral)."""
    idx = np.where(np.isfinite(x), np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = x[idx]
    return np.where(np.isfinite(out), out, 0.0)


def _window(
    statuses: list[tuple[int, CtrlState, bool]], u: Array, first: int, n: int, dt: float, name: str
) -> tuple[tuple[int, int], str]:
    if not statuses:  # another controller, or an open-loop test: the whole log from the first command
        if np.ptp(u[first:]) == 0:
            raise IdentifyError(
                f"{name} has no excitation: its RUDDER_CMD never changes (and no CTRL_STATUS reports SYSID_ACTIVE)"
            )
        return (first, n), "the log (no CTRL_STATUS: the whole of it)"
    state = np.empty(n, dtype=object)
    active = np.zeros(n, dtype=bool)
    marks = [*statuses, (n, None, False)]
    state[: marks[0][0]] = None
    for (i, s, a), (j, _, _) in itertools.pairwise(marks):
        state[i:j], active[i:j] = s, a
    if not active.any():
        raise IdentifyError(
            f"{name} has no excitation: no CTRL_STATUS reports SYSID_ACTIVE (request one, e.g. "
            "duav hil --sysid chirp:amplitude_deg=5,duration_s=20 --log run.log)"
        )
    start = int(np.argmax(active))
    end = start + int(np.argmax(~active[start:])) if not active[start:].all() else n
    tracking = state == CtrlState.TRACKING
    lo = start
    while lo > 0 and tracking[lo - 1]:
        lo -= 1
    hi = end
    while hi < n and tracking[hi]:
        hi += 1
    margin = round(MARGIN_S / dt)
    window = (max(lo, start - margin), min(hi, end + margin))
    return window, (f"the excitation ({(end - start) * dt:.3g} s of SYSID_ACTIVE) and the tracking around it")


def record_from_trajectories(dt_s: float, sent_deg: Array, yaw_deg: Array, yaw_rate_deg_s: Array) -> Record:
    """The record of a simulated run (``hil.sim.closed_loop``, one run of its batch), on the grid of a lockstep log:
    the command in effect at sample k is the one sent at k - 1 (the four rudders alike)."""
    u = np.concatenate(([0.0], N_RUDDERS * np.asarray(sent_deg, dtype=float)[:-1]))
    return Record(
        dt_s,
        u,
        np.asarray(yaw_deg, dtype=float),
        np.asarray(yaw_rate_deg_s, dtype=float),
        (0, len(u)),
        True,
        "the simulated run",
        clock="simulated time",
    )


# --- the model --------------------------------------------------------------------------------------------------


def zoh(k: float, q: float, p: float, lag_s: float, dt_s: float) -> tuple[Array, Array]:
    """(Ad, Bd) of one channel: the plant's own discretisation (``hil.plant.channel_matrices``, scipy's matrix
    exponential of the augmented matrix). One call per evaluation of the fit: with OpenBLAS on one thread (``duav``
    and the test suite set it), a few tens of microseconds."""
    params = PlantParams(k_deg_s2_per_deg=k, q_per_s=q, p_per_s2=p, lag_time_constant_s=lag_s)
    _, _, _, ad, bd = channel_matrices(params, dt_s)
    return ad, bd


def simulate(theta: Array, dt_s: float, v: Array) -> tuple[Array, Array]:
    """(yaw, rate) of the model theta = (K, Q, P, T_delta, psi_0, psi'_0, delta_0) over len(v) samples:
    x_0 = the initial state, x_k = Ad x_(k-1) + Bd v_k, y_k = C x_k (v: the delayed input; v_0 is not used).

    Ad, Bd are the plant's (``channel_matrices``); the recursion uses their block-triangular structure (the lag
    does not see the yaw): delta_k = a delta_(k-1) + b v_k, a first-order filter, then z = (psi, psi') with
    z_k = A2 z_(k-1) + g delta_(k-1) + h v_k, a second-order one (``scipy.signal.lfilter``, exact to rounding: its
    poles lie within 1e-3 of 1, where one third-order polynomial would lose six digits)."""
    from scipy.signal import lfilter

    Ad, Bd = zoh(*(float(x) for x in theta[:4]), dt_s)
    v = np.asarray(v, dtype=float)
    a, b = Ad[2, 2], Bd[2, 0]
    e = b * v
    e[0] = theta[6]
    delta = lfilter([1.0], [1.0, -a], e)
    w1 = Ad[0, 2] * np.concatenate(([0.0], delta[:-1])) + Bd[0, 0] * v
    w2 = Ad[1, 2] * np.concatenate(([0.0], delta[:-1])) + Bd[1, 0] * v
    w1[0], w2[0] = theta[4], theta[5]
    a11, a12, a21, a22 = Ad[0, 0], Ad[0, 1], Ad[1, 0], Ad[1, 1]
    den = [1.0, -(a11 + a22), a11 * a22 - a12 * a21]  # det(I - A2 q^-1)
    w1p, w2p = np.concatenate(([0.0], w1[:-1])), np.concatenate(([0.0], w2[:-1]))
    yaw = lfilter([1.0], den, w1 - a22 * w1p + a12 * w2p)  # adj(I - A2 q^-1) w / det
    rate = lfilter([1.0], den, a21 * w1p + w2 - a11 * w2p)
    return yaw, rate


def frequency_response(
    k: float, q: float, p: float, lag_s: float, delay_samples: int, dt_s: float, f_hz: Array
) -> Array:
    """The model's yaw rate per deg of u (the sum of the four rudders) at ``f_hz``: s K e^(-s d dt) /
    ((T s + 1)(s² - Q s - P)) (the continuous lag and plant; the delay as a pure delay)."""
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    return s * k * np.exp(-s * delay_samples * dt_s) / ((lag_s * s + 1) * (s * s - q * s - p))  # type: ignore


# --- the fit ----------------------------------------------------------------------------------------------------


@dataclass
class Estimate:
    """What ``fit`` found (``as_dict`` is the ``--json`` object)."""

    k: float
    q: float
    p: float
    rudder_lag_s: float
    stderr: dict[str, float]
    delay_samples: int
    delay_chi2: dict[int, float]  # the criterion at each delay tried (chi², noise-weighted)
    yaw_noise_deg: float
    yaw_rate_noise_deg_s: float
    validation: dict[str, float]
    initial_state: tuple[float, float, float]
    dt_s: float
    window_s: tuple[float, float]
    samples: int
    lockstep: bool
    source: str
    band_hz: tuple[float, float] | None = None  # the excitation's band, when the log has its SYSID_CMD
    clock: str = "simulated time"
    equivalent_models: list[dict[str, float]] = field(default_factory=list)  # the others with the same response
    poorly_identified: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    series: dict[str, Any] = field(default_factory=dict, repr=False)  # for the figures; not in as_dict()

    def value(self, name: str) -> float:
        return float(getattr(self, name))

    def as_dict(self) -> dict[str, object]:
        d: dict[str, object] = {n: {"value": self.value(n), "stderr": self.stderr[n]} for n in PARAMETERS}
        margin = self.delay_margin_chi2()
        d.update(
            {
                "delay_samples": self.delay_samples,
                "yaw_noise_deg": self.yaw_noise_deg,
                "yaw_rate_noise_deg_s": self.yaw_rate_noise_deg_s,
                "validation": self.validation,
                "delay_chi2_margin": margin if math.isfinite(margin) else None,
                "dt_s": self.dt_s,
                "window_s": list(self.window_s),
                "samples": self.samples,
                "lockstep": self.lockstep,
                "clock": self.clock,
                "window": self.source,
                "poorly_identified": self.poorly_identified,
                "notes": self.notes,
                "equivalent_models": self.equivalent_models,
            }
        )
        return d

    def delay_margin_chi2(self) -> float:
        """How much worse the runner-up delay fits (chi²): the evidence for the delay."""
        others = [c for d, c in self.delay_chi2.items() if d != self.delay_samples]
        return min(others) - self.delay_chi2[self.delay_samples] if others else math.inf

    def text(self) -> str:
        def row(name: str, label: str, unit: str) -> str:
            v, se = self.value(name), self.stderr[name]
            rel = f"{100 * se / abs(v):.2g} %" if v else "-"
            flag = "  NOT IDENTIFIED by this excitation" if name in self.poorly_identified else ""
            return f"  {label:14s} {v:12.6g} {unit:8s} ± {se:.3g} ({rel}){flag}"

        v = self.validation
        lines = [
            f"window: {self.source}, {self.window_s[0]:.3f}..{self.window_s[1]:.3f} s, {self.samples} samples at "
            f"{1 / self.dt_s:g} Hz ({self.clock})",
            "model psi'' = K delta + Q psi' + P psi, T_delta delta' = (sum of the four rudders) - delta (eq. (1)):",
            row("k", "K", "1/s²"),
            row("q", "Q", "1/s"),
            row("p", "P", "1/s²"),
            row("rudder_lag_s", "T_delta", "s"),
            f"  {'delay':14s} {self.delay_samples:12d} samples  (the runner-up fits worse by chi² "
            f"{self.delay_margin_chi2():.4g})"
            + ("  NOT IDENTIFIED by this excitation" if "delay_samples" in self.poorly_identified else ""),
            f"  {'yaw noise':14s} {self.yaw_noise_deg:12.4g} deg",
            f"  {'yaw-rate noise':14s} {self.yaw_rate_noise_deg_s:12.4g} deg/s",
            f"validation on the {v['samples']:.0f} held-out samples (every {HOLD_OUT_EVERY}th {BLOCK_S:g} s block): "
            f"yaw rate VAF {v['vaf_yaw_rate_pct']:.3f} %, NRMSE {v['nrmse_yaw_rate']:.4f}; yaw VAF "
            f"{v['vaf_yaw_pct']:.4f} %",
        ]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _noise_guess(x: Array) -> float:
    """White-noise sigma from second differences (a smooth signal has almost none): MAD of d²x / sqrt(6)."""
    d2 = np.diff(x[np.isfinite(x)], 2)
    if not len(d2):
        return 1.0
    sigma = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
    return sigma if sigma > 0 else max(float(np.std(d2)) / math.sqrt(6.0), 1e-6)


def _lag_filter(u: Array, lag_s: float, dt_s: float) -> Array:
    """delta_k = a delta_(k-1) + (1 - a) u_k, exact for the held input, started in steady state at u_0."""
    from scipy.signal import lfilter

    a = math.exp(-dt_s / lag_s)
    out, _ = lfilter([1.0 - a], [1.0, -a], u, zi=[a * u[0]])
    return out  # type: ignore[no-any-return]


def _delayed(u: Array, i0: int, i1: int, d: int) -> Array:
    """v_k = u_(k-d) over the window (before the log: its first command)."""
    idx = np.arange(i0, i1) - d
    return u[np.maximum(idx, 0)]


def _start_values(rec: Record, max_delay: int, mask: Array) -> tuple[Array, int]:
    """K, Q, P, T_delta, x_0 and a delay from the integral form rate = c + K int(delta) + Q psi + P int(psi): linear
    least squares over a grid of lags and delays (on every ``START_DECIMATION``-th sample: start values only), the
    best."""
    i0, i1 = rec.window
    dt = rec.dt_s
    yaw = _fill(rec.yaw_deg[i0:i1])
    rate = rec.yaw_rate_deg_s[i0:i1]
    int_yaw = np.cumsum(yaw) * dt
    rows = mask & np.isfinite(rate)
    rows[np.arange(len(rows)) % START_DECIMATION != 0] = False
    v_all = _delayed(rec.u_deg, i0 - max_delay, i1, 0)  # the input from max_delay samples before the window
    best: tuple[float, Array, int] | None = None
    for lag in LAG_GRID_S:
        delta_all = _lag_filter(v_all, float(lag), dt)
        for d in range(max_delay + 1):
            int_delta = np.cumsum(delta_all[max_delay - d : len(delta_all) - d]) * dt
            regressors = np.stack([np.ones(int(rows.sum())), int_delta[rows], yaw[rows], int_yaw[rows]], axis=1)
            coef, *_ = np.linalg.lstsq(regressors, rate[rows], rcond=None)
            cost = float(np.sum((regressors @ coef - rate[rows]) ** 2))
            if coef[1] != 0 and (best is None or cost < best[0]):
                best = (cost, np.array([coef[1], coef[2], coef[3], lag]), d)
    (k, q, p, lag), d0 = (best[1], best[2]) if best is not None else ((1.0, -1.0, -1.0, 1.0), 0)
    first = np.flatnonzero(np.isfinite(rec.yaw_deg[i0:i1]))
    j = int(first[0]) if len(first) else 0
    return np.array([k, q, p, lag, yaw[j], np.nan_to_num(rec.yaw_rate_deg_s[i0 + j]), rec.u_deg[i0]]), d0


def _fill(x: Array) -> Array:
    """NaN entries linearly interpolated (a start value only)."""
    ok = np.isfinite(x)
    if ok.all() or not ok.any():
        return np.nan_to_num(x)
    i = np.arange(len(x))
    return np.interp(i, i[ok], x[ok])


def _held_out(n: int, dt_s: float) -> Array:
    """True on every HOLD_OUT_EVERY-th block of BLOCK_S seconds of n samples."""
    block = np.arange(n) // max(1, round(BLOCK_S / dt_s))
    return block % HOLD_OUT_EVERY == HOLD_OUT_EVERY - 1  # type: ignore[no-any-return]


@dataclass
class _Fit:
    theta: Array
    jac: Array  # of the weighted residuals at theta
    ssr: tuple[float, float]  # sums of squared residuals of yaw [deg²] and yaw rate [(deg/s)²]
    counts: tuple[int, int]  # how many of each

    def chi2(self, sigma: tuple[float, float]) -> float:
        return self.ssr[0] / sigma[0] ** 2 + self.ssr[1] / sigma[1] ** 2

    def residual_std(self) -> tuple[float, float]:
        return (math.sqrt(self.ssr[0] / max(1, self.counts[0])), math.sqrt(self.ssr[1] / max(1, self.counts[1])))


def _fit_delay(
    rec: Record, d: int, mask: Array, sigma: tuple[float, float], theta0: Array, tolerance: float = FINE_TOLERANCE
) -> _Fit:
    from scipy.optimize import least_squares

    i0, i1 = rec.window
    yaw, rate = rec.yaw_deg[i0:i1], rec.yaw_rate_deg_s[i0:i1]
    v = _delayed(rec.u_deg, i0, i1, d)
    use_yaw, use_rate = mask & np.isfinite(yaw), mask & np.isfinite(rate)

    def residuals(phi: Array) -> Array:  # phi: theta with ln T_delta for T_delta (which stays positive)
        theta = np.concatenate((phi[:3], [math.exp(min(phi[3], 50.0))], phi[4:]))
        y_hat, r_hat = simulate(theta, rec.dt_s, v)
        return np.concatenate(
            ((yaw[use_yaw] - y_hat[use_yaw]) / sigma[0], (rate[use_rate] - r_hat[use_rate]) / sigma[1])
        )

    phi0 = np.concatenate((theta0[:3], [math.log(max(float(theta0[3]), 1e-6))], theta0[4:]))
    with np.errstate(all="ignore"):  # MINPACK's Levenberg-Marquardt: its own QR, no LAPACK call per step
        res = least_squares(
            residuals,
            phi0,
            method="lm",
            x_scale="jac",
            xtol=tolerance,
            ftol=tolerance,
            gtol=tolerance,
            max_nfev=2000,
            diff_step=1e-6,
        )
    lag = math.exp(min(res.x[3], 50.0))
    theta = np.concatenate((res.x[:3], [lag], res.x[4:]))
    jac = res.jac.copy()
    jac[:, 3] /= lag  # d r / d T = (d r / d ln T) / T
    r = res.fun
    n_yaw, n_rate = int(use_yaw.sum()), int(use_rate.sum())
    ssr = (float(r[:n_yaw] @ r[:n_yaw]) * sigma[0] ** 2, float(r[n_yaw:] @ r[n_yaw:]) * sigma[1] ** 2)
    return _Fit(theta, jac, ssr, (n_yaw, n_rate))


def fit(rec: Record, max_delay: int = MAX_DELAY_SAMPLES) -> Estimate:
    """The output-error fit of ``rec`` (see the module docstring)."""
    i0, i1 = rec.window
    n = i1 - i0
    held = _held_out(n, rec.dt_s)
    mask = ~held
    sigma = (_noise_guess(rec.yaw_deg[i0:i1]), _noise_guess(rec.yaw_rate_deg_s[i0:i1]))
    start, d0 = _start_values(rec, max_delay, mask)
    fits: dict[int, _Fit] = {}
    best = d0
    while True:  # from the start's delay, step towards the lower criterion until both neighbours are worse
        for d in (best - 1, best, best + 1):
            if 0 <= d <= max_delay and d not in fits:
                fits[d] = _fit_delay(rec, d, mask, sigma, start, COARSE_TOLERANCE)
        step = min(fits, key=lambda d: fits[d].chi2(sigma))
        if step == best:
            break
        best = step
    # the residuals' noise as the weights: refit the best delay to the end and its neighbours (the margin) as the
    # search did; the others keep their fit, an upper bound of their criterion under the new weights
    sigma = tuple(max(x, 1e-12) for x in fits[best].residual_std())  # type: ignore[assignment]
    for d in sorted({max(0, best - 1), best, min(max_delay, best + 1)}):
        fits[d] = _fit_delay(rec, d, mask, sigma, fits[d].theta, FINE_TOLERANCE if d == best else COARSE_TOLERANCE)
    chi2 = {d: f.chi2(sigma) for d, f in fits.items()}
    best = min(chi2, key=lambda d: chi2[d])
    f = fits[best]
    equivalent = equivalent_models(f.theta)
    if len(equivalent) > 1 and not np.array_equal(equivalent[0], f.theta[:4]):  # the lag as the fastest pole
        swapped = _fit_delay(rec, best, mask, sigma, np.concatenate((equivalent[0], f.theta[4:])))
        f = fits[best] = swapped
        chi2[best] = swapped.chi2(sigma)
        equivalent = equivalent_models(f.theta)
    dof = sum(f.counts) - len(f.theta)
    s2 = chi2[best] / max(1, dof)
    with np.errstate(all="ignore"):
        try:
            cov = np.linalg.inv(f.jac.T @ f.jac) * s2
            se = np.sqrt(np.abs(np.diag(cov)))
        except np.linalg.LinAlgError:
            se = np.full(len(f.theta), math.inf)
    theta = f.theta
    v = _delayed(rec.u_deg, i0, i1, best)
    y_hat, r_hat = simulate(theta, rec.dt_s, v)
    yaw, rate = rec.yaw_deg[i0:i1], rec.yaw_rate_deg_s[i0:i1]
    val = held & np.isfinite(rate) & np.isfinite(yaw)
    fit_rate = mask & np.isfinite(rate)
    validation = {
        "samples": int(val.sum()),
        "vaf_yaw_rate_pct": _vaf(rate[val], r_hat[val]),
        "nrmse_yaw_rate": float(
            np.linalg.norm(rate[val] - r_hat[val]) / max(1e-300, float(np.linalg.norm(rate[val] - np.mean(rate[val]))))
        ),
        "vaf_yaw_pct": _vaf(yaw[val], y_hat[val]),
        "vaf_yaw_rate_fit_pct": _vaf(rate[fit_rate], r_hat[fit_rate]),
    }
    noise = f.residual_std()
    stderr = dict(zip(PARAMETERS, (float(x) for x in se[:4]), strict=True))
    est = Estimate(
        float(theta[0]),
        float(theta[1]),
        float(theta[2]),
        float(theta[3]),
        stderr,
        best,
        chi2,
        noise[0],
        noise[1],
        validation,
        (float(theta[4]), float(theta[5]), float(theta[6])),
        rec.dt_s,
        (i0 * rec.dt_s, i1 * rec.dt_s),
        n,
        rec.lockstep,
        rec.source,
        rec.band_hz,
        rec.clock,
    )
    for name in PARAMETERS:
        if not est.stderr[name] <= POOR_RELATIVE_STDERR * abs(est.value(name)):
            est.poorly_identified.append(name)
            est.notes.append(
                f"{name}: its standard error is {est.stderr[name]:.3g}, more than "
                f"{100 * POOR_RELATIVE_STDERR:g} % of its value {est.value(name):.4g}: the excitation is "
                "too poor to identify it (excite longer, larger, or down to lower frequencies)"
            )
    if len(equivalent) > 1:
        est.equivalent_models = [dict(zip(PARAMETERS, (float(x) for x in m), strict=True)) for m in equivalent]
        others = "; ".join(", ".join(f"{n} {v:.4g}" for n, v in m.items()) for m in est.equivalent_models[1:])
        est.notes.append(
            "the vehicle's poles are real: the log cannot tell the rudder lag from them (exchanging the "
            f"lag with one gives the same response to the rudders: {others}); taken: the lag as the "
            "fastest of the three (the servo faster than the vehicle's yaw modes)"
        )
    if est.delay_margin_chi2() < DELAY_MARGIN_CHI2:
        est.poorly_identified.append("delay_samples")
        est.notes.append(
            f"delay_samples: the runner-up delay fits within chi² {est.delay_margin_chi2():.3g} of "
            f"{best}: the excitation is too poor to tell them apart (excite up to higher frequencies)"
        )
    if best == max_delay:
        est.notes.append(f"delay_samples: the best delay is the largest tried ({max_delay}): raise --max-delay")
    est.series = {
        "t_s": (i0 + np.arange(n)) * rec.dt_s,
        "yaw_deg": yaw,
        "yaw_rate_deg_s": rate,
        "yaw_hat_deg": y_hat,
        "yaw_rate_hat_deg_s": r_hat,
        "u_deg": v,
        "held_out": held,
    }
    return est


def equivalent_models(theta: Array) -> list[Array]:
    """(K, Q, P, T_delta) of every model with the same response to the rudders, the lag as the fastest pole first.

    The response is (K/T_delta) / ((s + 1/T_delta)(s² - Q s - P)): with complex poles of s² - Q s - P the lag is
    the one real pole, and the model is unique (one entry). With real poles, exchanging 1/T_delta with one of them
    and K with K T_delta'/T_delta keeps the response exactly: three models no log of RUDDER_CMD and YAW_FEEDBACK
    tells apart. They are listed with the lag as the pole of the largest decay rate first (the servo faster than
    the vehicle's yaw modes: the rule ``fit`` takes)."""
    k, q, p, lag = (float(x) for x in theta[:4])
    disc = q * q + 4.0 * p
    if disc <= 0.0:
        return [np.array([k, q, p, lag])]
    root = math.sqrt(disc)
    rates = sorted((1.0 / lag, -(q + root) / 2.0, -(q - root) / 2.0), reverse=True)  # decay rates, fastest first
    gain = k / lag
    out = []
    for i, a in enumerate(rates):
        if a <= 0.0:  # a lag decays
            continue
        b, c = (r for j, r in enumerate(rates) if j != i)
        out.append(np.array([gain / a, -(b + c), -b * c, 1.0 / a]))
    return out


def _vaf(y: Array, y_hat: Array) -> float:
    """Variance accounted for [%]: 100 (1 - var(y - y_hat) / var(y))."""
    if len(y) < 2 or np.var(y) == 0:
        return math.nan
    return float(100.0 * (1.0 - np.var(y - y_hat) / np.var(y)))


def identify(
    frames: Iterable[can.Message],
    rate_hz: float | None = None,
    max_delay: int = MAX_DELAY_SAMPLES,
    name: str = "the log",
) -> Estimate:
    """Read and fit a recorded run."""
    return fit(read_log(frames, rate_hz, name), max_delay)


# --- the controller configured from the estimate ---------------------------------------------------------------


def configured(est: Estimate | dict[str, float], base: ControllerSettings | None = None) -> ControllerSettings:
    """``base`` (default: the defaults) with the nominal model and the smooth laws' design inputs of ``est``
    (each rounded to 6 significant digits and checked against its key's range: ``ConfigError`` names it)."""
    values = est if isinstance(est, dict) else {n: getattr(est, n) for n in CONFIG_KEYS}
    changes: dict[str, Any] = {}
    for name, key in CONFIG_KEYS.items():
        x = values[name]
        changes[key] = check(key, int(x) if key == "feedback_delay_samples" else float(f"{float(x):.6g}"))
    return replace(base or ControllerSettings(), **changes)


def config_text(est: Estimate, log: str) -> str:
    """The controller configuration ``--write-config`` writes: the estimate's keys set, the rest commented."""
    from firmware_py.config import render_toml

    settings = configured(est)
    header = (
        f"# duav controller configuration written by `duav identify {log} --write-config`: the nominal model\n"
        "# ([model]) and the smooth laws' design inputs ([smooth] rudder_lag_s, feedback_delay_samples,\n"
        "# yaw_noise_deg, yaw_rate_noise_deg_s) identified from that log; every other key is commented out at\n"
        "# its default. Check it with `duav controller --check-config FILE`; run with `--config FILE`.\n"
        + "".join(f"#   {n} = {est.value(n):.6g} ± {est.stderr[n]:.3g}\n" for n in PARAMETERS)
        + f"#   validation: yaw rate VAF {est.validation['vaf_yaw_rate_pct']:.3f} % on held-out samples"
    )
    return render_toml(settings, given=tuple(CONFIG_KEYS.values()), header=header)
