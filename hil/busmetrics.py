"""What actually crossed the bus: score a recorded run from its frames alone (``duav metrics LOG``).

The scored window starts at the first ``YAW_SETPOINT`` after the last ``CTRL_CMD`` TRACK that precedes
it, and ends at the first ``CTRL_CMD`` DISARM after that. In it, every accepted ``YAW_FEEDBACK`` is a sample:
its error is the newest setpoint's ``YAW_REF`` minus its ``YAW``, and the first ``RUDDER_CMD`` after it is
the command answering it (feedback -> command latency from the frame timestamps). Sample times are
``k / rate`` in lockstep (``PLANT_STATUS`` lockstep flag; simulated time) and frame timestamps otherwise.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from firmware_py.wire.codec import Accepted, Decoder, spec_of
from firmware_py.wire.logread import CanLog
from firmware_py.wire.messages import CtrlCmd, CtrlStatus, ModeReq, PlantStatus, RudderCmd, YawFeedback, YawSetpoint
from hil import metrics as metrics_mod


@dataclass
class BusReport:
    samples: int = 0
    lockstep: bool = False
    # the error is the setpoint's YAW_REF minus the YAW the IMU reported: the measured yaw, as `duav sim`'s
    # `*_measured` keys (the true yaw never crosses the bus)
    rmse_measured: float | None = None
    itae_measured: float | None = None
    iae_measured: float | None = None
    max_abs_error_measured: float | None = None
    control_tv: float | None = None
    horizon_s: float = 0.0
    frames: dict[str, int] = field(default_factory=dict)
    rates_hz: dict[str, float] = field(default_factory=dict)
    e2e_errors: dict[str, int] = field(default_factory=dict)
    latency_us: dict[str, float] = field(default_factory=dict)
    controller_states: list[str] = field(default_factory=list)
    controller_rejected_frames: int = 0
    controller_overruns: int = 0
    duration_s: float = 0.0
    unreadable: str = ""  # what of the log could not be read (skipped lines), '' when all of it was
    series: dict[str, list] = field(default_factory=dict, repr=False)  # for plots; not in as_dict()

    def as_dict(self) -> dict[str, object]:
        return {k: v for k, v in self.__dict__.items() if k != "series"}

    def text(self) -> str:
        def f(x: float | None, d: int = 4) -> str:
            return "-" if x is None else f"{x:.{d}f}"

        lines = [
            f"samples {self.samples} ({'lockstep' if self.lockstep else 'real time'}), horizon {self.horizon_s:.3f} s",
            f"RMSE {f(self.rmse_measured)} deg, ITAE {f(self.itae_measured)} deg*s^2, "
            f"IAE {f(self.iae_measured)} deg*s, "
            f"max|e| {f(self.max_abs_error_measured)} deg, control TV {f(self.control_tv, 1)} deg",
            "frames: "
            + ", ".join(f"{k} {v} ({self.rates_hz.get(k, 0):.0f} Hz)" for k, v in sorted(self.frames.items())),
            "E2E/decode rejections: " + (", ".join(f"{k} {v}" for k, v in sorted(self.e2e_errors.items())) or "none"),
            "feedback->command latency: " + (", ".join(f"{k} {v:.0f} us" for k, v in self.latency_us.items()) or "-"),
            f"controller states: {' -> '.join(self.controller_states) or '-'}; CTRL_STATUS rejected frames "
            f"{self.controller_rejected_frames}, overruns {self.controller_overruns}",
        ]
        if self.unreadable:
            lines.append(f"log: {self.unreadable}")
        return "\n".join(lines)


def score(frames: Iterable[can.Message], rate_hz: float = 1000.0, full_deflection_deg: float = 35.0) -> BusReport:
    """The run's figures; 29-bit frames are read as the DroneCAN profile (``DroneCanObserver``: an ArrayCommand is
    the RUDDER_CMD, an ahrs.Solution the YAW_FEEDBACK; ``full_deflection_deg`` scales UNITLESS commands)."""
    rep = BusReport()
    dec = Decoder()
    observer = None
    counts: collections.Counter[str] = collections.Counter()
    first_ts: dict[str, float] = {}
    last_ts: dict[str, float] = {}
    errors, refs, yaws, times, rudders, latencies = [], [], [], [], [], []
    setpoint: YawSetpoint | None = None
    tracking = False
    scoring = False
    pending_fb_ts: float | None = None
    t_begin = t_end = None
    for fr in frames:
        t_begin = fr.timestamp if t_begin is None else t_begin
        t_end = fr.timestamp
        if observer is None and fr.is_extended_id:
            from firmware_py.wire.profile import DroneCanObserver

            observer = DroneCanObserver(full_deflection_deg)
        kind, got = ("", None)
        if fr.is_extended_id and not fr.is_error_frame and not fr.is_remote_frame:
            kind, got = observer.take(fr.arbitration_id, fr.data)  # type: ignore[union-attr]
        if kind:  # a DroneCAN type of the profile (any other 29-bit frame: the DBC decoder's EXTENDED_ID)
            if got is None:
                continue  # a transfer under way, or a DroneCAN type the score does not read
            if not isinstance(got, Accepted):
                dec.rejections[got.reason] += 1
                counts["rejected"] += 1
                continue
            res, name = got, kind
        else:
            res = dec.decode_can(fr)
            if not isinstance(res, Accepted):
                counts["rejected"] += 1
                continue
            name = spec_of(res.message).name
        msg = res.message
        counts[name] += 1
        first_ts.setdefault(name, fr.timestamp)
        last_ts[name] = fr.timestamp
        if isinstance(msg, CtrlCmd):
            if msg.mode_req == ModeReq.TRACK and not scoring:
                tracking = True
            elif msg.mode_req == ModeReq.DISARM and scoring:
                scoring = tracking = False
        elif isinstance(msg, PlantStatus):
            rep.lockstep = rep.lockstep or bool(msg.lockstep)
        elif isinstance(msg, CtrlStatus):
            if not rep.controller_states or rep.controller_states[-1] != msg.state.name:
                rep.controller_states.append(msg.state.name)
            rep.controller_rejected_frames = max(rep.controller_rejected_frames, msg.rejected_frames)
            rep.controller_overruns = max(rep.controller_overruns, msg.overruns)
        elif isinstance(msg, YawSetpoint):
            setpoint = msg
            if tracking and not scoring:
                scoring = True
        elif isinstance(msg, YawFeedback) and scoring and setpoint is not None:
            refs.append(setpoint.yaw_ref_deg)
            yaws.append(msg.yaw_deg)
            errors.append(setpoint.yaw_ref_deg - msg.yaw_deg)
            times.append(fr.timestamp)
            pending_fb_ts = fr.timestamp
        elif isinstance(msg, RudderCmd) and pending_fb_ts is not None:
            rudders.append(msg.rudder_deg)
            latencies.append((fr.timestamp - pending_fb_ts) * 1e6)
            pending_fb_ts = None
    for reason, n in dec.rejections.items():
        rep.e2e_errors[reason.value] = n
    rep.frames = dict(counts)
    for name in last_ts:
        span = last_ts[name] - first_ts[name]
        rep.rates_hz[name] = (counts[name] - 1) / span if span > 0 else 0.0
    rep.duration_s = (t_end - t_begin) if t_begin is not None and t_end is not None else 0.0
    rep.samples = len(errors)
    t_s = list(np.arange(len(times)) * (1.0 / rate_hz)) if rep.lockstep else [t - times[0] for t in times]
    rep.series = {"t_s": t_s, "yaw_ref_deg": refs, "yaw_deg": yaws, "rudder_deg": rudders}
    if errors:
        e = np.asarray(errors)
        dt = 1.0 / rate_hz
        itae = float(np.sum(np.asarray(t_s) * np.abs(e)) * dt)  # eq. (13); simulated time in lockstep
        rep.rmse_measured = float(metrics_mod.rmse(e))
        rep.itae_measured = itae
        rep.iae_measured = float(metrics_mod.iae(e, dt))
        rep.max_abs_error_measured = float(np.max(np.abs(e)))
        rep.horizon_s = len(e) * dt
        rep.control_tv = float(metrics_mod.control_tv(np.asarray(rudders))) if len(rudders) > 1 else 0.0
    if latencies:
        a = np.asarray(latencies)
        rep.latency_us = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    return rep


def score_log(path: Path, rate_hz: float = 1000.0, full_deflection_deg: float = 35.0) -> BusReport:
    """Score a recorded run (candump ``.log``, ``.asc``, ``.blf``, ...); unreadable lines are skipped and reported,
    a log with no readable frame at all is a ``ValueError`` naming the file and its first unreadable line."""
    log = CanLog(Path(path))
    report = score(log, rate_hz, full_deflection_deg)
    if (empty := log.nothing_read()) is not None:
        raise ValueError(empty)
    report.unreadable = log.problems()
    return report
