"""The acceptance of ``duav identify`` (``duav identify --monte-carlo N``): identify seeded true plants, fly the
controller configured from each estimate (pure: the simulator, no bus).

Per true plant (the nominal realistic plant first, then N drawn ones: K, Q, P each x U[0.5, 1.5], T_delta in
U[0.5, 2] s, the feedback delay 0..3 samples, the realistic IMU noise with its own seed):

1. **the identification run**: ``tde-ismc-smooth`` configured for the *nominal* plant (the controller does not know
   the true one yet) tracks reference (c) on the true plant while a 20 s logarithmic chirp of 5 deg from 0.05 to 5
   Hz is added to its rudder command from 1 s on (``CHIRP``, as ``SYSID_CMD`` asks the controller), with the wire's
   quantisation (``closed_loop(wire=True)``: what a lockstep run on the plant node puts on the bus); 22 s;
2. **the fit** (``hil.identify.fit``) of that run, on the grid a lockstep log gives;
3. **the estimate against the truth**: K within 3 %, T_delta within 5 %, Q and P within 15 %, the delay exact;
4. **the controller configured from it** (``hil.identify.configured``, what ``--write-config`` writes) against the
   same law configured from the true plant (its K, Q, P, T_delta, delay and noise): both track references (a) and
   (c) on the true plant; the RMSE of the true yaw must be within 10 % of the true-plant configuration's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from firmware_py.config import ControllerSettings
from firmware_py.control.excitation import Excitation
from firmware_py.control.references import get_reference
from hil.faults import Faults
from hil.identify import PARAMETERS, Estimate, configured, fit, record_from_trajectories
from hil.plant import PLANTS, PlantParams, plant_params
from hil.sim import closed_loop, sim_settings

LAW = "tde-ismc-smooth"
IDENTIFY_REFERENCE = "c"
CHIRP = Excitation("chirp", 5.0, 0.05, 5.0, 20.0)
CHIRP_START_S = 1.0
TAIL_S = 1.0
TRACKING_REFERENCES = ("a", "c")
TOLERANCE = {"k": 0.03, "q": 0.15, "p": 0.15, "rudder_lag_s": 0.05}  # relative error of each estimate
RMSE_TOLERANCE = 0.10  # the estimate's configuration against the true plant's
SCALE_RANGE = (0.5, 1.5)
LAG_RANGE_S = (0.5, 2.0)
DELAY_RANGE = (0, 3)
DT_S = 0.001


@dataclass(frozen=True)
class TruePlant:
    """One true plant: the realistic plant with K, Q, P scaled, its own lag, delay and noise seed."""

    k_scale: float = 1.0
    q_scale: float = 1.0
    p_scale: float = 1.0
    rudder_lag_s: float = PLANTS["realistic"].lag_time_constant_s
    delay_samples: int = PLANTS["realistic"].transport_delay_samples
    seed: int = 0

    def params(self) -> PlantParams:
        return plant_params(
            "realistic",
            lag_time_constant_s=self.rudder_lag_s,
            transport_delay_samples=self.delay_samples,
            seed=self.seed,
        )

    def faults(self) -> Faults:
        return Faults(k_scale=self.k_scale, q_scale=self.q_scale, p_scale=self.p_scale)

    def truth(self) -> dict[str, float]:
        """What an exact estimate would be, by the names of ``hil.identify.Estimate``."""
        p = self.params()
        return {
            "k": p.k_deg_s2_per_deg * self.k_scale,
            "q": p.q_per_s * self.q_scale,
            "p": p.p_per_s2 * self.p_scale,
            "rudder_lag_s": self.rudder_lag_s,
            "delay_samples": self.delay_samples,
            "yaw_noise_deg": p.yaw_noise_std_deg,
            "yaw_rate_noise_deg_s": p.yaw_rate_noise_std_deg_s,
        }


def draw_plants(draws: int, seed: int) -> list[TruePlant]:
    """The nominal realistic plant, then ``draws`` true plants drawn with ``seed``."""
    rng = np.random.default_rng(seed)
    scales = rng.uniform(*SCALE_RANGE, size=(draws, 3))
    lags = rng.uniform(*LAG_RANGE_S, size=draws)
    delays = rng.integers(DELAY_RANGE[0], DELAY_RANGE[1] + 1, size=draws)
    plants = [TruePlant(seed=seed)]
    plants += [
        TruePlant(float(k), float(q), float(p), float(lag), int(d), seed + 1 + i)
        for i, ((k, q, p), lag, d) in enumerate(zip(scales, lags, delays, strict=True))
    ]
    return plants


def identification_run(plant: TruePlant, progress: Callable[[float], None] | None = None) -> Estimate:
    """The chirp while tracking (c), with the nominal controller, fitted."""
    params = plant.params()
    n = round((CHIRP_START_S + CHIRP.duration_s + TAIL_S) / DT_S)
    excitation = CHIRP.value(np.arange(n) * DT_S - CHIRP_START_S)
    traj = closed_loop(
        LAW,
        [get_reference(IDENTIFY_REFERENCE)],
        params,
        sim_settings(params),
        n_steps=n,
        dt_s=DT_S,
        wire=True,
        faults=plant.faults(),
        excitation_deg=excitation,
        progress=progress,
    )
    rec = record_from_trajectories(DT_S, traj.rudder_deg[:, 0], traj.yaw_meas_deg[:, 0], traj.yaw_rate_meas_deg_s[:, 0])
    return fit(rec)


def tracking_rmse(
    plant: TruePlant, settings: ControllerSettings, progress: Callable[[float], None] | None = None
) -> dict[str, float]:
    """RMSE [deg] of the true yaw of ``LAW`` with ``settings`` on each tracking reference, on the true plant."""
    specs = [get_reference(r) for r in TRACKING_REFERENCES]
    n = round(max(s.horizon_s for s in specs) / DT_S)
    traj = closed_loop(
        LAW, specs, plant.params(), settings, n_steps=n, dt_s=DT_S, wire=True, faults=plant.faults(), progress=progress
    )
    with np.errstate(all="ignore"):
        rmse = np.sqrt(np.mean(np.square(traj.yaw_ref_deg - traj.yaw_true_deg), axis=0))
    return {r: float(x) if math.isfinite(x) else math.inf for r, x in zip(TRACKING_REFERENCES, rmse, strict=True)}


@dataclass
class PlantResult:
    """One true plant: its estimate, the relative errors, and the two configurations' tracking."""

    plant: TruePlant
    estimate: Estimate
    errors: dict[str, float]  # relative error of each of PARAMETERS
    rmse_estimate: dict[str, float]  # per tracking reference, configured from the estimate
    rmse_true: dict[str, float]  # ... from the true plant

    @property
    def delay_exact(self) -> bool:
        return self.estimate.delay_samples == self.plant.delay_samples

    def rmse_ratio(self, reference: str) -> float:
        return self.rmse_estimate[reference] / self.rmse_true[reference]

    def passed(self) -> dict[str, bool]:
        out = {name: abs(self.errors[name]) <= TOLERANCE[name] for name in PARAMETERS}
        out["delay_samples"] = self.delay_exact
        out.update({f"rmse_{r}": abs(self.rmse_ratio(r) - 1.0) <= RMSE_TOLERANCE for r in TRACKING_REFERENCES})
        return out

    def as_dict(self) -> dict[str, object]:
        e = self.estimate
        return {
            "true": self.plant.truth(),
            "seed": self.plant.seed,
            "estimate": {
                **{n: {"value": e.value(n), "stderr": e.stderr[n]} for n in PARAMETERS},
                "delay_samples": e.delay_samples,
                "yaw_noise_deg": e.yaw_noise_deg,
                "yaw_rate_noise_deg_s": e.yaw_rate_noise_deg_s,
                "validation": e.validation,
            },
            "relative_error": self.errors,
            "rmse_estimate_deg": self.rmse_estimate,
            "rmse_true_deg": self.rmse_true,
            "rmse_ratio": {r: self.rmse_ratio(r) for r in TRACKING_REFERENCES},
            "passed": self.passed(),
        }


def evaluate(plant: TruePlant, progress: Callable[[float], None] | None = None) -> PlantResult:
    """Identify ``plant``, then fly both configurations on it."""

    def part(lo: float, hi: float) -> Callable[[float], None] | None:
        return None if progress is None else (lambda f: progress(lo + (hi - lo) * f))

    est = identification_run(plant, part(0.0, 0.4))
    truth = plant.truth()
    errors = {n: (est.value(n) - truth[n]) / truth[n] for n in PARAMETERS}
    base = sim_settings(plant.params())
    rmse_est = tracking_rmse(plant, configured(est, base), part(0.4, 0.7))
    rmse_true = tracking_rmse(plant, configured(truth, base), part(0.7, 1.0))
    return PlantResult(plant, est, errors, rmse_est, rmse_true)


@dataclass
class Campaign:
    """Every plant's result and the summary (``as_dict`` is the ``--json`` object)."""

    draws: int
    seed: int
    results: list[PlantResult] = field(default_factory=list)

    def summary(self) -> dict[str, object]:
        rs = self.results
        worst = {n: max(abs(r.errors[n]) for r in rs) for n in PARAMETERS}
        ratios = {ref: [r.rmse_ratio(ref) for r in rs] for ref in TRACKING_REFERENCES}
        passed = [r.passed() for r in rs]
        criteria = list(passed[0]) if passed else []
        return {
            "plants": len(rs),
            "passed_all": sum(all(p.values()) for p in passed),
            "passed": {c: sum(p[c] for p in passed) for c in criteria},
            "worst_relative_error": worst,
            "tolerance": {**TOLERANCE, "rmse": RMSE_TOLERANCE},
            "delay_exact": sum(r.delay_exact for r in rs),
            "rmse_ratio": {
                ref: {"min": min(v), "max": max(v), "median": float(np.median(v))} for ref, v in ratios.items()
            },
            "nominal": rs[0].as_dict() if rs else None,
        }

    def as_dict(self) -> dict[str, object]:
        return {
            "draws": self.draws,
            "seed": self.seed,
            "law": LAW,
            "excitation": {
                "signal": CHIRP.signal,
                "amplitude_deg": CHIRP.amplitude_deg,
                "f_start_hz": CHIRP.f_start_hz,
                "f_end_hz": CHIRP.f_end_hz,
                "duration_s": CHIRP.duration_s,
                "start_s": CHIRP_START_S,
            },
            "summary": self.summary(),
            "results": [r.as_dict() for r in self.results],
        }

    def text(self) -> str:
        s = self.summary()
        lines = [
            f"{s['plants']} true plants (the nominal realistic plant and {self.draws} drawn with seed "
            f"{self.seed}: K, Q, P x U{list(SCALE_RANGE)}, T_delta U{list(LAG_RANGE_S)} s, delay "
            f"{DELAY_RANGE[0]}..{DELAY_RANGE[1]} samples, the realistic noise); identification: {LAW} for the "
            f"nominal plant tracking ({IDENTIFY_REFERENCE}) with a {CHIRP.duration_s:g} s log chirp of "
            f"{CHIRP.amplitude_deg:g} deg, {CHIRP.f_start_hz:g}..{CHIRP.f_end_hz:g} Hz",
            f"{'plant':>5s} {'K err':>8s} {'Q err':>8s} {'P err':>8s} {'T err':>8s} {'delay':>9s} "
            + " ".join(f"{'RMSE ' + r + ' est/true':>24s}" for r in TRACKING_REFERENCES)
            + "  passed",
        ]
        for i, r in enumerate(self.results):
            e = r.errors
            lines.append(
                f"{'nom' if i == 0 else i:>5} {100 * e['k']:7.3f}% {100 * e['q']:7.3f}% {100 * e['p']:7.3f}% "
                f"{100 * e['rudder_lag_s']:7.3f}% {r.estimate.delay_samples:>4d} ({r.plant.delay_samples}) "
                + " ".join(
                    f"{r.rmse_estimate[ref]:9.4f}/{r.rmse_true[ref]:7.4f} {r.rmse_ratio(ref):5.3f}"
                    for ref in TRACKING_REFERENCES
                )
                + "  "
                + ("yes" if all(r.passed().values()) else "NO: " + ", ".join(k for k, v in r.passed().items() if not v))
            )
        w, ratio = s["worst_relative_error"], s["rmse_ratio"]
        lines.append(
            f"worst |error|: K {100 * w['k']:.3f} % (<= 3), Q {100 * w['q']:.3f} % (<= 15), P {100 * w['p']:.3f} % "  # type: ignore[index]
            f"(<= 15), T_delta {100 * w['rudder_lag_s']:.3f} % (<= 5); delay exact {s['delay_exact']} of "  # type: ignore[index]
            f"{s['plants']}; RMSE estimate/true "
            + ", ".join(f"({ref}) {ratio[ref]['min']:.4f}..{ratio[ref]['max']:.4f}" for ref in TRACKING_REFERENCES)  # type: ignore[index]
            + f" (within 1 ± {RMSE_TOLERANCE:g}); every criterion met by {s['passed_all']} of {s['plants']} plants"
        )
        return "\n".join(lines)


def monte_carlo(draws: int, seed: int, progress: Callable[[float], None] | None = None) -> Campaign:
    """The nominal plant and ``draws`` seeded true plants, each identified and flown (see the module docstring)."""
    if draws < 0:
        raise ValueError(f"draws must be at least 0, got {draws}")
    plants = draw_plants(draws, seed)
    campaign = Campaign(draws, seed)
    for i, plant in enumerate(plants):

        def part(f: float, i: int = i) -> None:
            if progress is not None:
                progress((i + f) / len(plants))

        campaign.results.append(evaluate(plant, part))
    if progress is not None:
        progress(1.0)
    return campaign
