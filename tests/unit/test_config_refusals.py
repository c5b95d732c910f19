"""Every refusal of the controller configuration and every declared range boundary (issue 14)."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import pytest

from firmware_py import config
from firmware_py.config import KEYS, ConfigError, ControllerSettings, Key, build, check, load_toml
from firmware_py.control.limits import RudderLimits
from firmware_py.wire import dbc

NUMERIC = [k for k in KEYS.values() if k.kind in (int, float)]


def _below(key: Key) -> float:
    return key.low - 1 if key.kind is int else math.nextafter(key.low, -math.inf)


def _above(key: Key) -> float:
    return key.high + 1 if key.kind is int else math.nextafter(key.high, math.inf)


@pytest.mark.parametrize("key", NUMERIC, ids=lambda k: k.name)
def test_each_range_boundary_is_inclusive_or_exclusive_as_declared(key: Key) -> None:
    where = rf"\[{key.section}\] {key.name} = "
    if key.low_open:
        with pytest.raises(ConfigError, match=where + r".*allowed range is \("):
            check(key.name, key.low)
        assert check(key.name, math.nextafter(key.low, math.inf)) > key.low
    else:
        got = check(key.name, key.low)
        assert got == key.low and type(got) is key.kind
        with pytest.raises(ConfigError, match=where + r".*allowed range is "):
            check(key.name, _below(key))
    if math.isfinite(key.high):
        got = check(key.name, key.high)
        assert got == key.high and type(got) is key.kind
        with pytest.raises(ConfigError, match=where + ".*allowed range is .*" + re.escape(f"{key.high:g}]")):
            check(key.name, _above(key))
    else:
        assert check(key.name, math.inf) == math.inf
    with pytest.raises(
        ConfigError, match=where + ("nan: must be a whole number" if key.kind is int else "nan: allowed range")
    ):
        check(key.name, math.nan)


@pytest.mark.parametrize("key", [k for k in NUMERIC if k.kind is int], ids=lambda k: k.name)
def test_integer_keys_refuse_fractions_and_take_whole_floats(key: Key) -> None:
    with pytest.raises(
        ConfigError,
        match=rf"\[{key.section}\] {key.name} = {key.low + 0.5}: must be a whole number, "
        rf"allowed whole number in \[{key.low:g}, {key.high:g}\]",
    ):
        check(key.name, key.low + 0.5)
    got = check(key.name, float(key.low + 1))
    assert got == key.low + 1 and type(got) is int
    got = check(key.name, str(key.low + 1))
    assert got == key.low + 1 and type(got) is int
    with pytest.raises(ConfigError, match="must be a whole number"):
        check(key.name, f"{key.low + 1}.25")


@pytest.mark.parametrize("value", ["fast", "", True, False, None, [1.0], {"a": 1}, b"1"])
def test_a_number_key_refuses_what_is_not_a_number(value: object) -> None:
    with pytest.raises(ConfigError, match=r"\[controller\] rate_hz = .*: must be a number, allowed \[1, 10000\] Hz"):
        check("rate_hz", value)


def test_numbers_given_as_text_are_read() -> None:
    assert check("rate_hz", "500") == 500.0 and type(check("rate_hz", 500)) is float
    assert check("rudder_rate_limit_deg_s", "inf") == math.inf
    assert check("spin_us", "0") == 0.0
    with pytest.raises(ConfigError, match=r"rate_hz = 'nan': allowed range is \[1, 10000\] Hz"):
        check("rate_hz", "nan")
    with pytest.raises(ConfigError, match=r"rudder_limit_deg = '0': allowed range is \(0, 40\.95\] deg"):
        check("rudder_limit_deg", "0")


@pytest.mark.parametrize(("name", "value"), [("law", "pid"), ("law", "TDE-ISMC"), ("timing", "cron"), ("law", 1)])
def test_choices_refuse_anything_else(name: str, value: object) -> None:
    key = KEYS[name]
    with pytest.raises(
        ConfigError, match=rf"\[controller\] {name} = {value!r}: allowed values are " + ", ".join(key.choices)
    ):
        check(name, value)


def test_each_choice_is_taken() -> None:
    for name in ("law", "timing"):
        for choice in KEYS[name].choices:
            assert check(name, choice) == choice


def test_booleans_are_only_true_or_false() -> None:
    assert check("mlockall", True) is True and check("mlockall", False) is False
    for value in (1, 0, "true", None):
        with pytest.raises(ConfigError, match=rf"\[realtime\] mlockall = {value!r}: allowed true or false"):
            check("mlockall", value)


def test_cpu_lists_are_whole_cpu_numbers_in_range_sorted_once_each() -> None:
    assert check("cpu_affinity", [3, 1, 3, 0]) == (0, 1, 3)
    assert check("cpu_affinity", (1023,)) == (1023,) and check("cpu_affinity", []) == ()
    for value in ([1024], [-1], [1.0], [True], "0", 3, [0, "1"], None):
        with pytest.raises(
            ConfigError,
            match=r"\[realtime\] cpu_affinity = .*: allowed a list of CPU numbers in "
            r"\[0, 1023\], \[\] for any CPU",
        ):
            check("cpu_affinity", value)


def test_allowed_says_the_range_in_the_keys_own_words() -> None:
    assert KEYS["law"].allowed() == "one of tde-ismc, smc, tde-ismc-smooth, smc-smooth, tde-preview"
    assert KEYS["timing"].allowed() == "one of timer, feedback"
    assert KEYS["mlockall"].allowed() == "true or false"
    assert KEYS["cpu_affinity"].allowed() == "a list of CPU numbers in [0, 1023], [] for any CPU"
    assert KEYS["rate_hz"].allowed() == "[1, 10000] Hz"
    assert KEYS["recovery_frames"].allowed() == "whole number in [1, 10000]"
    assert KEYS["rudder_limit_deg"].allowed() == f"(0, {dbc.signal_range('RUDDER_CMD', 'RUDDER_1')[1]:g}] deg"
    assert KEYS["separation"].allowed() == "[1, 50]"  # no unit: nothing after the bracket


def test_the_key_table_is_the_settings_fields_with_their_declared_kinds() -> None:
    table = config._keys()
    assert list(table) == [f.name for f in dataclasses.fields(ControllerSettings)] == list(KEYS)
    assert table == KEYS
    kinds = {name: key.kind for name, key in table.items()}
    assert (
        kinds["law"],
        kinds["timing"],
        kinds["rate_hz"],
        kinds["recovery_frames"],
        kinds["mlockall"],
        kinds["cpu_affinity"],
    ) == (str, str, float, int, bool, tuple)
    assert table["recovery_frames"] == Key(
        "recovery_frames", "controller", table["recovery_frames"].doc, kind=int, low=1, high=10000, bus="restart"
    )
    assert table["rudder_limit_deg"].low_open and not table["rate_hz"].low_open


def test_a_key_declaration_carries_its_default_section_doc_and_spec() -> None:
    f = config._key(2.5, "limits", "a doc", unit="deg", low=0.0)
    assert f.default == 2.5
    assert f.metadata["key"] == ("limits", "a doc", {"unit": "deg", "low": 0.0})


# --- files -----------------------------------------------------------------------------------------------------


def test_a_file_is_read_into_flat_keys(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[controller]\nrate_hz = 500\nlaw = "smc"\n[realtime]\ncpu_affinity = [1]\n[gains]\nk_i = 0.5\n')
    assert load_toml(f) == {"rate_hz": 500, "law": "smc", "cpu_affinity": [1], "k_i": 0.5}
    assert load_toml(str(f)) == load_toml(f)
    s = build(f, rate_hz=250.0, k_i=None)  # a flag overrides the file; None is no flag
    assert (s.rate_hz, s.law, s.cpu_affinity, s.k_i) == (250.0, "smc", (1,), 0.5)
    assert build() == ControllerSettings()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[controller]\nrate_hz = \n", r"config file .*c\.toml is not valid TOML: "),
        (
            "[other]\nx = 1\n",
            r"unknown section \[other\] in .*c\.toml: allowed are controller, realtime, limits, model, "
            r"gains, smooth, preview, sysid",
        ),
        (
            "controller = 5\n",
            r"controller = 5 in .*c\.toml: controller must be a section \[controller\] of keys, not a "
            r"value",
        ),
        (
            "[limits]\nrate_hz = 100\n",
            r"unknown key 'rate_hz' in \[limits\] of .*c\.toml \(it belongs in "
            r"\[controller\]\)",
        ),
        ("[controller]\nspeed = 3\n", r"unknown key 'speed' in \[controller\] of .*c\.toml$"),
        ("[controller]\nrecovery_frames = 2.5\n", r"\[controller\] recovery_frames = 2\.5: must be a whole number"),
        ('[controller]\nrate_hz = "fast"\n', r"\[controller\] rate_hz = 'fast': must be a number"),
        ("[gains]\nk_i = -1\n", r"\[gains\] k_i = -1: allowed range is \[0, 1e\+06\] 1/s²"),
    ],
)
def test_each_file_refusal_names_the_file_or_key(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "c.toml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=message):
        build(f)


def test_missing_directory_binary_and_unreadable_files_are_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(ConfigError, match=r"config file .*nope\.toml does not exist"):
        load_toml(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match=r"config file .* is a directory, not a TOML file"):
        load_toml(tmp_path)
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"[controller]\n\xff\xfe")
    with pytest.raises(ConfigError, match=r"config file .*b\.toml is not UTF-8 text \(byte 13\): is it a TOML file\?"):
        load_toml(binary)

    def denied(self: Path) -> bytes:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_bytes", denied)
    with pytest.raises(ConfigError, match=r"config file .*b\.toml cannot be read \(permission denied\)"):
        load_toml(binary)


def test_the_timeout_must_be_at_least_one_period() -> None:
    assert build(rate_hz=25.0, feedback_timeout_ms=40.0).feedback_timeout_ms == 40.0  # exactly one period
    with pytest.raises(
        ConfigError,
        match=r"\[controller\] feedback_timeout_ms = 39\.9 is shorter than one period at "
        r"rate_hz = 25 \(40 ms\): every tick would time out; allowed range is "
        r"\[one period, 60000\] ms",
    ):
        build(rate_hz=25.0, feedback_timeout_ms=39.9)


# --- what the settings make -------------------------------------------------------------------------------------


def test_describe_lists_every_key_with_its_unit_and_the_derived_design() -> None:
    s = build(rate_hz=500.0, cpu_affinity=[2])
    lines = config.describe(s).splitlines()
    assert len(lines) == len(KEYS) + 1
    assert "[controller] rate_hz = 500.0 Hz" in lines and "[controller] law = 'tde-ismc-smooth'" in lines
    assert "[realtime] cpu_affinity = (2,)" in lines and "[limits] rudder_limit_deg = 35.0 deg" in lines
    assert lines[-1].startswith("smooth laws, derived: ")
    derived = s.smooth_design().parameters(config.NominalModel().k)
    assert lines[-1] == "smooth laws, derived: " + ", ".join(f"{k} = {v:.6g}" for k, v in derived.items())


@pytest.mark.parametrize("value", [True, False, 0, 17, 2.5, 1e-6, math.inf, (), (1, 2), [3], "smc", 'a "b"'])
def test_toml_values_read_back_as_themselves(value: object) -> None:
    got = tomllib.loads(f"x = {config._toml_value(value)}")["x"]
    assert got == (list(value) if isinstance(value, tuple) else value) and type(got) is (
        list if isinstance(value, tuple | list) else type(value)
    )


def test_a_value_without_a_toml_form_is_refused() -> None:
    with pytest.raises(TypeError, match=r"no TOML form for \{1: 2\}"):
        config._toml_value({1: 2})


def test_the_rendered_file_reads_back_as_the_settings_it_was_rendered_from() -> None:
    s = build(rate_hz=500.0, law="smc", cpu_affinity=[1, 2], mlockall=True, rudder_rate_limit_deg_s="inf")
    text = config.render_toml(s)
    uncommented = "\n".join(
        line[2:]
        if line.startswith("# ")
        and " = " in line
        and not line.startswith("# allowed")
        and line[2:].split(" = ")[0] in KEYS
        else line
        for line in text.splitlines()
    )
    assert build(**load_toml_text(uncommented)) == s
    assert config.render_toml() == config.render_toml(ControllerSettings())
    for section in config.SECTIONS:
        assert f"\n[{section}]\n" in text
    assert text.endswith("\n") and not text.endswith("\n\n")


def load_toml_text(text: str) -> dict[str, object]:
    flat: dict[str, object] = {}
    for table in tomllib.loads(text).values():
        flat.update(table)
    return flat


@pytest.mark.parametrize("law", config.LAW_NAMES)
def test_make_law_builds_each_law_with_these_gains(law: str) -> None:
    s = build(k_sigma=2.0, k_i=0.25, k_n=0.5, k_s=3.0, k_dot=4.0, tde_filter_s=0.5, rate_hz=500.0)
    made = s.make_law(law)
    assert (
        type(made).__name__
        == {
            "tde-ismc": "TdeIsmc",
            "smc": "Smc",
            "tde-ismc-smooth": "TdeIsmcSmooth",
            "smc-smooth": "SmcSmooth",
            "tde-preview": "TdePreview",
        }[law]
    )
    assert made.dt_s == 0.002 and s.make_law(law, dt_s=0.01).dt_s == 0.01
    if law == "tde-ismc":
        assert (made.gains.k_sigma, made.gains.k_i, made.gains.k_n, made.tde_filter_s) == (2.0, 0.25, 0.5, 0.5)
    if law == "smc":
        assert (made.gains.k_s, made.gains.k_dot) == (3.0, 4.0)


def test_make_law_refuses_an_unknown_law() -> None:
    with pytest.raises(ValueError, match=r"unknown law 'pid': choose one of tde-ismc, smc, tde-ismc-smooth"):
        ControllerSettings().make_law("pid")


def test_smooth_design_and_limits_come_from_the_settings() -> None:
    s = build(
        rudder_limit_deg=20.0,
        rudder_rate_limit_deg_s=100.0,
        rudder_lag_s=0.5,
        feedback_delay_samples=2,
        yaw_noise_deg=0.02,
        yaw_rate_noise_deg_s=0.1,
        lag_inversion=3.0,
        separation=4.0,
        rho_margin=5.0,
    )
    d = s.smooth_design()
    assert (
        d.rudder_lag_s,
        d.feedback_delay_samples,
        d.yaw_noise_deg,
        d.yaw_rate_noise_deg_s,
        d.lag_inversion,
        d.separation,
        d.rho_margin,
    ) == (0.5, 2, 0.02, 0.1, 3.0, 4.0, 5.0)
    assert dataclasses.astuple(d)[2] == 20.0  # the deflection bound is the rudder limit
    assert s.rudder_limits() == RudderLimits(20.0, 100.0, 0.0)
    assert s.rudder_limits(resolution_deg=0.01) == RudderLimits(20.0, 100.0, 0.01)
