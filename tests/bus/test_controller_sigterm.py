"""The stop-signal path of the controller task: neutral RUDDER_CMD, final status, summary, exit 0."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from firmware_py.wire.codec import Accepted, Decoder
from firmware_py.wire.messages import CtrlFault, CtrlState, CtrlStatus, Law, RudderCmd

SCRIPT = textwrap.dedent("""
    import sys, threading, time, logging
    import can
    from firmware_py import config
    from firmware_py.wire.codec import Encoder
    from firmware_py.wire.messages import FeedbackStatus, YawFeedback, YawSetpoint
    from firmware_py.node import ControllerNode

    logging.basicConfig(level=logging.INFO)
    ch = "sigterm-test"
    rec = can.Bus(interface="virtual", channel=ch)
    logger = can.Logger(sys.argv[1])
    notifier = can.Notifier(rec, [logger])
    node = ControllerNode(can.Bus(interface="virtual", channel=ch), config.build(), autostart=True)
    node.install_signal_handlers()
    feeder_bus = can.Bus(interface="virtual", channel=ch)
    enc = Encoder()

    def feed():  # a scripted plant: 10 deg setpoint, vehicle at 0 deg
        while not node.stopping:
            feeder_bus.send(enc.encode_can(YawSetpoint(10.0, 0.0, 0.0)))
            feeder_bus.send(enc.encode_can(YawFeedback(0.0, 0.0, FeedbackStatus(3))))
            time.sleep(0.001)

    threading.Thread(target=feed, daemon=True).start()
    print("ready", flush=True)
    node.run(sys.argv[2])
    time.sleep(0.1)
    notifier.stop()
    logger.stop()
""")


@pytest.mark.parametrize(
    ("sig", "timing"),
    [(signal.SIGTERM, "timer"), (signal.SIGHUP, "timer"), (signal.SIGINT, "timer"), (signal.SIGTERM, "feedback")],
)
def test_stop_signal_sends_neutral_and_final_status(tmp_path: Path, sig: signal.Signals, timing: str) -> None:
    """SIGTERM (systemd, kill), SIGINT (Ctrl-C) and SIGHUP (issue 10 item 7: an ssh session dropping), in both
    timing modes: neutral rudders, then a final CTRL_STATUS that tells the state and the law it stopped in."""
    log = tmp_path / "run.log"
    proc = subprocess.Popen(
        [sys.executable, "-c", SCRIPT, str(log), timing],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert f"received {sig.name}, stopping" in err and "summary: ticks" in err
    dec = Decoder()
    msgs = [r.message for r in (dec.decode_can(f) for f in can.LogReader(str(log))) if isinstance(r, Accepted)]
    rudders = [m.rudder_deg for m in msgs if isinstance(m, RudderCmd)]
    assert any(any(abs(x) > 0 for x in r) for r in rudders), "the controller should have been tracking"
    assert rudders[-1] == (0.0, 0.0, 0.0, 0.0)
    controller_frames = [m for m in msgs if isinstance(m, RudderCmd | CtrlStatus)]
    assert isinstance(controller_frames[-1], CtrlStatus) and isinstance(controller_frames[-2], RudderCmd)
    final = controller_frames[-1]
    assert final.state is CtrlState.TRACKING and final.law is Law.TDE_ISMC_SMOOTH  # the default law
    healthy = CtrlFault.FEEDBACK_TIMEOUT | CtrlFault.E2E_ERROR | CtrlFault.BUS_ERROR | CtrlFault.ID_CONFLICT
    assert not final.faults & healthy, final  # a clean stop (OVERRUN, SATURATED: what the noisy machine and law did)
    assert final.yaw_error_deg == pytest.approx(10.0, abs=0.01)  # setpoint 10 deg, vehicle at 0 deg


def test_a_stop_signal_while_the_bus_opens_still_sends_the_neutral_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 10 item 7: a signal during start-up, once the bus is open, must not skip the neutral frame."""
    import argparse
    import os

    from firmware_py.commands import controller

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    listener = can.Bus(interface="virtual", channel="startup-signal")

    def open_bus_then_hang_up(_args: argparse.Namespace) -> can.BusABC:
        bus = can.Bus(interface="virtual", channel="startup-signal")
        os.kill(os.getpid(), signal.SIGHUP)  # the terminal closes while the controller is still starting
        return bus

    monkeypatch.setattr(controller, "open_bus", open_bus_then_hang_up)
    parser = argparse.ArgumentParser(conflict_handler="resolve")
    controller.add_arguments(parser)
    try:
        assert controller._do_controller(parser.parse_args(["--autostart", "--duration", "5"])) == 0
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
    dec = Decoder()
    msgs = []
    while (m := listener.recv(timeout=0.0)) is not None:
        res = dec.decode_can(m)
        if isinstance(res, Accepted):
            msgs.append(res.message)
    listener.shutdown()
    assert [type(m) for m in msgs] == [RudderCmd, CtrlStatus]  # no tick ran: just the neutral frame and the status
    assert msgs[0].rudder_deg == (0.0,) * 4
