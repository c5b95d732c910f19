"""The ``--fault`` parser and the fault windows (issue 14): every kind, every refusal, every boundary."""

from __future__ import annotations

import pytest

from firmware_py.wire import dbc
from firmware_py.wire.messages import PlantFault
from hil.faults import MAX_TIME_S, NAMES, Faults, parse

RUDDER_RANGE = dbc.signal_range("RUDDER_CMD", "RUDDER_1")[1]


def test_no_flags_is_no_fault() -> None:
    f = parse([])
    assert f == Faults() and f.active(0.0) == PlantFault(0) and f.flags_given == ()


@pytest.mark.parametrize(
    ("flag", "expected"),
    [
        ("drop=0.25", Faults(drop_probability=0.25)),
        ("drop=0", Faults(drop_probability=0.0)),
        ("drop=1", Faults(drop_probability=1.0)),
        ("delay=12", Faults(delay_ms=12.0)),
        ("delay=0", Faults()),
        ("delay=10000", Faults(delay_ms=10000.0)),
        ("stuck=1:5", Faults(stuck_rudder=0, stuck_rudder_deg=5.0)),
        ("stuck=4:-2.5", Faults(stuck_rudder=3, stuck_rudder_deg=-2.5)),
        (f"stuck=3:{RUDDER_RANGE}", Faults(stuck_rudder=2, stuck_rudder_deg=RUDDER_RANGE)),
        (f"stuck=2:-{RUDDER_RANGE}", Faults(stuck_rudder=1, stuck_rudder_deg=-RUDDER_RANGE)),
        ("noise=1.5:0.5:3", Faults(noise_window_s=(1.5, 0.5), noise_std_deg_s=3.0)),
        ("noise=0:1:0", Faults(noise_window_s=(0.0, 1.0), noise_std_deg_s=0.0)),
        ("noise=0:1:1000", Faults(noise_window_s=(0.0, 1.0), noise_std_deg_s=1000.0)),
        (
            f"noise={MAX_TIME_S:g}:{MAX_TIME_S:g}:1",
            Faults(noise_window_s=(MAX_TIME_S, MAX_TIME_S), noise_std_deg_s=1.0),
        ),
        ("kscale=2", Faults(k_scale=2.0)),
        ("qscale=-0.5", Faults(q_scale=-0.5)),
        ("pscale=100", Faults(p_scale=100.0)),
        ("kscale=-100", Faults(k_scale=-100.0)),
        ("silence=2:0.25", Faults(silence_window_s=(2.0, 0.25))),
        ("silence=0:1e-9", Faults(silence_window_s=(0.0, 1e-9))),
    ],
)
def test_each_fault_kind_parses_to_its_field(flag: str, expected: Faults) -> None:
    got = parse([flag])
    assert got.flags_given == (flag,)
    assert got == Faults(**{**expected.__dict__, "flags_given": (flag,)})


def test_flags_combine_and_a_later_one_wins() -> None:
    flags = [
        "drop=0.1",
        "kscale=2",
        "qscale=3",
        "pscale=4",
        "drop=0.2",
        "silence=1:2",
        "noise=3:4:5",
        "stuck=2:1",
        "delay=7",
    ]
    f = parse(flags)
    assert f == Faults(
        drop_probability=0.2,
        delay_ms=7.0,
        stuck_rudder=1,
        stuck_rudder_deg=1.0,
        noise_window_s=(3.0, 4.0),
        noise_std_deg_s=5.0,
        k_scale=2.0,
        q_scale=3.0,
        p_scale=4.0,
        silence_window_s=(1.0, 2.0),
        flags_given=tuple(flags),
    )


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("drop", r"fault 'drop': expected NAME=VALUE with NAME one of " + ", ".join(NAMES)),
        ("", "expected NAME=VALUE"),
        ("speed=3", r"unknown fault 'speed': choose one of drop, delay"),
        ("Drop=0.5", r"unknown fault 'Drop'"),
        ("drop=0.5=1", r"fault drop: '0.5=1' is not 1 number\(s\) separated by ':'"),
        ("drop=x", r"fault drop: 'x' is not 1 number"),
        ("drop=-0.01", r"fault drop: probability must be in \[0, 1\], got -0.01"),
        ("drop=1.01", r"fault drop: probability must be in \[0, 1\], got 1.01"),
        ("drop=0.1:0.2", r"fault drop: expected 1 value\(s\) separated by ':', got '0.1:0.2'"),
        ("drop=nan", r"fault drop: every value must be a finite number, got 'nan'"),
        ("delay=-1", r"fault delay: must be in \[0, 10000\] ms, got -1"),
        ("delay=10000.5", r"fault delay: must be in \[0, 10000\] ms"),
        ("delay=inf", r"fault delay: every value must be a finite number"),
        ("stuck=0:1", r"fault stuck: rudder must be 1..4 and the angle within ±40.95 deg, got 0:1"),
        ("stuck=5:1", r"fault stuck: rudder must be 1..4"),
        ("stuck=2.5:1", r"fault stuck: rudder must be 1..4"),
        (f"stuck=1:{RUDDER_RANGE + 0.01}", r"fault stuck: rudder must be 1..4 and the angle"),
        (f"stuck=1:-{RUDDER_RANGE + 0.01}", r"fault stuck: rudder must be 1..4 and the angle"),
        ("stuck=1", r"fault stuck: expected 2 value\(s\)"),
        ("stuck=1:2:3", r"fault stuck: expected 2 value\(s\)"),
        ("noise=0:1", r"fault noise: expected 3 value\(s\)"),
        ("noise=0:1:-0.5", r"fault noise: STD must be in \[0, 1000\] deg/s, got -0.5"),
        ("noise=0:1:1000.5", r"fault noise: STD must be in \[0, 1000\] deg/s"),
        ("noise=-0.5:1:1", r"fault noise: need 0 <= T0 <= 1e\+07 s and 0 < DUR <= 1e\+07 s, got -0.5:1:1"),
        ("noise=1:0:1", r"fault noise: need 0 <= T0"),
        ("noise=1:-1:1", r"fault noise: need 0 <= T0"),
        ("noise=1e7:1.5e7:1", r"fault noise: need 0 <= T0"),
        ("noise=1.5e7:1:1", r"fault noise: need 0 <= T0"),
        ("kscale=0", r"fault kscale: scale must be non-zero and \|x\| <= 100, got 0"),
        ("qscale=100.5", r"fault qscale: scale must be non-zero"),
        ("pscale=-100.5", r"fault pscale: scale must be non-zero"),
        ("kscale=1:2", r"fault kscale: expected 1 value"),
        ("silence=0:0", r"fault silence: need 0 <= T0 <= 1e\+07 s and 0 < DUR <= 1e\+07 s, got 0:0$"),
        ("silence=-1:1", r"fault silence: need 0 <= T0"),
        ("silence=1", r"fault silence: expected 2 value"),
        ("silence=1:inf", r"fault silence: every value must be a finite number"),
    ],
)
def test_each_refusal_names_the_fault_and_what_it_expects(flag: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse([flag])


def test_a_bad_flag_among_good_ones_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown fault 'x'"):
        parse(["drop=0.5", "x=1"])


@pytest.mark.parametrize(
    ("faults", "bit"),
    [
        (Faults(drop_probability=0.01), PlantFault.DROP),
        (Faults(delay_ms=1.0), PlantFault.DELAY),
        (Faults(stuck_rudder=0), PlantFault.STUCK_RUDDER),
        (Faults(k_scale=1.5), PlantFault.MODEL_SCALE),
        (Faults(q_scale=0.5), PlantFault.MODEL_SCALE),
        (Faults(p_scale=-1.0), PlantFault.MODEL_SCALE),
    ],
)
def test_each_static_fault_has_its_plant_status_bit_all_the_time(faults: Faults, bit: PlantFault) -> None:
    for t in (0.0, 1.0, 1e6):
        assert faults.active(t) == bit


def test_no_fault_bit_without_faults_and_every_bit_together() -> None:
    assert Faults().active(5.0) == PlantFault(0)
    f = parse(["drop=0.5", "delay=1", "stuck=1:0", "noise=0:10:1", "kscale=2", "silence=0:10"])
    assert f.active(5.0) == (
        PlantFault.DROP
        | PlantFault.DELAY
        | PlantFault.STUCK_RUDDER
        | PlantFault.NOISE_BURST
        | PlantFault.MODEL_SCALE
        | PlantFault.FEEDBACK_SILENCE
    )


@pytest.mark.parametrize("kind", ["noise", "silence"])
def test_a_window_holds_from_its_start_inclusive_to_its_end_exclusive(kind: str) -> None:
    """Window [T0, T0 + DUR): times are exact binary fractions here."""
    f = parse([f"{kind}=1.5:0.25:2" if kind == "noise" else f"{kind}=1.5:0.25"])
    inside = f.noisy if kind == "noise" else f.silent
    bit = PlantFault.NOISE_BURST if kind == "noise" else PlantFault.FEEDBACK_SILENCE
    for t, expected in (
        (0.0, False),
        (1.5 - 2**-20, False),
        (1.5, True),
        (1.625, True),
        (1.75 - 2**-20, True),
        (1.75, False),
        (2.0, False),
    ):
        assert inside(t) is expected, t
        assert f.active(t) == (bit if expected else PlantFault(0)), t
    other = f.silent if kind == "noise" else f.noisy
    assert not other(1.6)
