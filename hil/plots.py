"""The figures (PNG): the simulated runs of ``duav sim`` and a run recorded from the bus (``duav hil --plot``).

matplotlib is imported only when a figure is drawn (it costs start-up time every other command would pay).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from firmware_py.control.references import REFERENCES
from hil.bound import Bound
from hil.busmetrics import BusReport
from hil.identify import Estimate, frequency_response
from hil.robustness import Robustness
from hil.sim import RunRecord


def _pyplot():  # the module matplotlib.pyplot
    """matplotlib.pyplot on the file-only Agg backend (no display on a CI machine or in the VM)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:  # fig: a matplotlib Figure
    """Write ``fig`` to ``path`` (PNG, 100 dpi) and free it."""
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    _pyplot().close(fig)
    return path


def bus_figure(report: BusReport, out_dir: Path, name: str = "hil_tracking.png", law: str = "") -> Path:
    """``name``: yaw reference and feedback, and the four rudder commands, as they crossed the bus."""
    plt = _pyplot()
    import numpy as np

    s = report.series
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t = np.asarray(s.get("t_s", []))
    ax1.plot(t, s.get("yaw_ref_deg", []), "k--", label="YAW_REF (setpoint)")
    ax1.plot(t, s.get("yaw_deg", []), label="YAW (feedback)")
    ax1.set_ylabel("yaw [deg]")
    ax1.legend()
    ax1.grid(True)
    r = np.asarray(s.get("rudder_deg", []))
    if r.size:
        for i in range(4):
            ax2.plot(t[: len(r)], r[:, i], lw=0.6, label=f"RUDDER_{i + 1}")
    ax2.set_ylabel("rudder_cmd [deg]")
    ax2.set_xlabel("time [s]")
    ax2.legend(ncol=4, fontsize=8)
    ax2.grid(True)
    ax1.set_title(
        f"HIL run from the bus{' (' + law + ')' if law else ''}: "
        f"RMSE {report.rmse_measured or float('nan'):.4f} deg, "
        f"control TV {report.control_tv or float('nan'):.0f} deg, {report.samples} samples"
    )
    return _save(fig, out_dir / name)


def sim_figures(records: Sequence[RunRecord], out_dir: Path) -> list[Path]:
    """Figures equivalent to the paper's Figs. 3–18: tracking, error, and the four rudder commands."""
    plt = _pyplot()

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    by_ref: dict[str, list[RunRecord]] = {}
    for r in records:
        by_ref.setdefault(r.reference, []).append(r)
    for ref, runs in by_ref.items():
        spec = REFERENCES.get(ref)
        title = f"reference ({ref})" + (f": {spec.description}" if spec else "")
        for kind in ("tracking", "error"):
            fig, ax = plt.subplots(figsize=(8, 4))
            if kind == "tracking":
                ax.plot(runs[0].t_s, runs[0].yaw_ref_deg, "k--", label="reference")
            for r in runs:
                y = r.yaw_meas_deg if kind == "tracking" else r.yaw_ref_deg - r.yaw_meas_deg
                ax.plot(r.t_s, y, label=r.law.upper())
            ax.set_xlabel("time [s]")
            ax.set_ylabel("yaw [deg]" if kind == "tracking" else "yaw error [deg]")
            ax.set_title(f"{kind} — {title}")
            ax.grid(True)
            ax.legend()
            written.append(_save(fig, out_dir / f"{kind}_{ref}.png"))
        for r in runs:
            fig, axes = plt.subplots(4, 1, figsize=(8, 7), sharex=True)
            for i, ax in enumerate(axes):
                ax.plot(r.t_s, r.rudder_deg[:, i], lw=0.6)
                ax.set_ylabel(f"rudder {i + 1} [deg]")
                ax.grid(True)
            axes[-1].set_xlabel("time [s]")
            axes[0].set_title(f"rudder_cmd of {r.law.upper()} — {title}")
            written.append(_save(fig, out_dir / f"rudder_cmd_{r.law}_{ref}.png"))
    return written


def robustness_histograms(results: Sequence[Robustness], out_dir: Path) -> list[Path]:
    """``robustness_<law>.png``: the RMSE over the draws of each law, with the reference's own RMS marked."""
    plt = _pyplot()
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for r in results:
        finite = r.rmse_deg[np.isfinite(r.rmse_deg)]
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.hist(finite, bins=40)
        ax.axvline(r.reference_rms_deg, color="k", ls="--", label=f"reference RMS {r.reference_rms_deg:.2f} deg")
        ax.set_xlabel("RMSE of the true yaw [deg]")
        ax.set_ylabel("draws")
        ax.set_title(
            f"{r.law}, {r.plant} plant, reference ({r.reference}): {r.draws} draws, K, Q, P x "
            f"U[{1 - r.spread:g}, {1 + r.spread:g}], {int(r.diverged.sum())} diverged"
        )
        ax.grid(True)
        ax.legend()
        written.append(_save(fig, out_dir / f"robustness_{r.law}.png"))
    return written


def rudder_comparison(runs: Sequence[tuple[str, BusReport]], out_dir: Path) -> Path:
    """``hil_rudders.png``: the rudder command of each law as it crossed the bus, one panel per law, same axes."""
    plt = _pyplot()
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(runs), 1, figsize=(8, 2.6 * len(runs)), sharex=True, sharey=True, squeeze=False)
    for ax, (law, report) in zip(axes[:, 0], runs, strict=True):
        r = np.asarray(report.series.get("rudder_deg", []))
        t = np.asarray(report.series.get("t_s", []))[: len(r)]
        if r.size:
            ax.plot(t, r[:, 0], lw=0.6)
        ax.set_ylabel("RUDDER_1 [deg]")
        ax.set_title(
            f"{law}: control TV {report.control_tv or float('nan'):.0f} deg, RMSE "
            f"{report.rmse_measured or float('nan'):.3f} deg",
            fontsize=9,
        )
        ax.grid(True)
    axes[-1, 0].set_xlabel("time [s]")
    return _save(fig, out_dir / "hil_rudders.png")


def bound_figure(bound: Bound, runs: Sequence[RunRecord], out_dir: Path) -> Path:
    """``bound_<ref>.png``: the reference, the bound's yaw and each law's, and their rudder commands."""
    plt = _pyplot()
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    t = np.arange(len(bound.command_deg)) * bound.metrics.horizon_s / len(bound.command_deg)
    ax1.plot(t, bound.yaw_ref_deg, "k--", lw=1, label="reference")
    ax1.plot(t, bound.yaw_deg, lw=1.2, label=f"bound: RMSE {bound.metrics.rmse:.3f} deg")
    ax2.plot(t, bound.command_deg, lw=1.2, label=f"bound: TV {bound.metrics.control_tv:.0f} deg")
    for run in runs:
        m = run.metrics()
        ax1.plot(run.t_s, run.yaw_true_deg, lw=0.8, label=f"{run.law}: RMSE {m.rmse:.3f} deg")
        ax2.plot(run.t_s, run.rudder_deg[:, 0], lw=0.8, label=f"{run.law}: TV {m.control_tv:.0f} deg")
    ax1.set_ylabel("yaw [deg]")
    ax2.set_ylabel("rudder command [deg]")
    ax2.set_xlabel("time [s]")
    for ax in (ax1, ax2):
        ax.grid(True)
        ax.legend(fontsize=8)
    budget = "no TV budget" if bound.tv_budget_deg is None else f"TV budget {bound.tv_budget_deg:.0f} deg"
    ax1.set_title(f"reference ({bound.reference}), plant {bound.plant}: the best held command ({budget})")
    return _save(fig, out_dir / f"bound_{bound.reference}.png")


def identify_figures(est: Estimate, out_dir: Path) -> list[Path]:
    """``identify_output.png``: measured against predicted yaw rate and yaw over the window, the held-out blocks
    shaded; ``identify_frequency.png``: the identified response from the rudder sum to the yaw rate beside the one
    measured from the log (Welch: cross spectrum over input spectrum, over the window)."""
    plt = _pyplot()
    import numpy as np
    from scipy.signal import csd, welch

    s = est.series
    out_dir.mkdir(parents=True, exist_ok=True)
    t, held = np.asarray(s["t_s"]), np.asarray(s["held_out"])
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for ax, measured, predicted, label in (
        (axes[0], "yaw_rate_deg_s", "yaw_rate_hat_deg_s", "yaw rate [deg/s]"),
        (axes[1], "yaw_deg", "yaw_hat_deg", "yaw [deg]"),
    ):
        ax.plot(t, s[measured], lw=0.4, label="measured (YAW_FEEDBACK)")
        ax.plot(t, s[predicted], lw=0.8, label="predicted by the model (output error)")
        ax.fill_between(t, 0, 1, where=held, transform=ax.get_xaxis_transform(), color="0.85", label="held out")
        ax.set_ylabel(label)
        ax.grid(True)
        ax.legend(fontsize=8, loc="upper right")
    axes[2].plot(t, s["u_deg"], lw=0.5)
    axes[2].set_ylabel("sum of RUDDER_CMD [deg]")
    axes[2].set_xlabel("time [s]")
    axes[2].grid(True)
    v = est.validation
    axes[0].set_title(
        f"duav identify: K {est.k:.4g}, Q {est.q:.4g}, P {est.p:.4g}, T_delta {est.rudder_lag_s:.4g} s, "
        f"delay {est.delay_samples}; held-out yaw rate VAF {v['vaf_yaw_rate_pct']:.3f} %",
        fontsize=9,
    )
    written = [_save(fig, out_dir / "identify_output.png")]

    u = np.asarray(s["u_deg"], dtype=float)
    rate = np.asarray(s["yaw_rate_deg_s"], dtype=float)
    rate = np.where(
        np.isfinite(rate),
        rate,
        np.interp(np.arange(len(rate)), np.flatnonzero(np.isfinite(rate)), rate[np.isfinite(rate)]),
    )
    fs = 1.0 / est.dt_s
    nperseg = min(len(u), 1 << int(np.log2(max(16, len(u) // 2))))
    f, puu = welch(u, fs, nperseg=nperseg)
    _, puy = csd(u, rate, fs, nperseg=nperseg)
    _, pyy = welch(rate, fs, nperseg=nperseg)

    band = (f > 0) & (f <= min(fs / 2, 20.0))
    f = f[band]
    measured = puy[band] / puu[band]
    # in closed loop the estimate holds where the excitation drives the command: in its band (the log's SYSID_CMD)
    lo, hi = est.band_hz if est.band_hz is not None else (0.0, math.inf)
    coherent = (f >= lo) & (f <= hi) & (np.abs(puy[band]) ** 2 / (puu[band] * pyy[band]) >= 0.5)
    model = frequency_response(est.k, est.q, est.p, est.rudder_lag_s, est.delay_samples, est.dt_s, f)
    phase = np.degrees(np.angle(measured * np.conj(model)))  # the measured phase against the model's
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, y, ym in (
        (ax1, np.abs(measured), np.abs(model)),
        (ax2, np.degrees(np.unwrap(np.angle(model))) + phase, np.degrees(np.unwrap(np.angle(model)))),
    ):
        ax.plot(f[coherent], y[coherent], "o", ms=3, label="measured from the log, in the excitation's band")
        ax.plot(
            f[~coherent], y[~coherent], ".", ms=3, color="0.7", label="measured, outside the band or coherence < 0.5"
        )
        ax.plot(f, ym, label="identified model")
        ax.set_xscale("log")
        ax.grid(True, which="both")
    ax1.set_yscale("log")
    ax1.set_ylabel("|yaw rate / rudder sum| [1/s]")
    ax1.legend(fontsize=8)
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [Hz]")
    ax1.set_title(
        "from the sum of the rudder commands to the yaw rate (Welch: cross over input spectrum; in closed "
        "loop it is biased\noutside the excitation's band, where the command is mostly the controller's "
        "answer to the IMU noise: grey)",
        fontsize=8,
    )
    written.append(_save(fig, out_dir / "identify_frequency.png"))
    return written
