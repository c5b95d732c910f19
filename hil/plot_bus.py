"""PNG of a recorded run: yaw reference and feedback, and the four rudder commands, from the bus."""

from __future__ import annotations

from pathlib import Path

from hil.busmetrics import BusReport


def plot_report(report: BusReport, out_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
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
    ax1.set_title(f"HIL run from the bus: RMSE {report.rmse or float('nan'):.4f} deg, {report.samples} samples")
    path = out_dir / "hil_tracking.png"
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
