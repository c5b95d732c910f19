"""The [model] keys (the nominal model the laws use) and the [sysid] keys (the excitation) of the configuration."""

from __future__ import annotations

import tomllib

import pytest

from firmware_py import config
from firmware_py.commands.controller import sysid_spec
from firmware_py.config import KEYS, ConfigError, ControllerSettings, build, check
from firmware_py.control.excitation import Excitation
from firmware_py.control.laws import NominalModel


def test_the_model_defaults_are_the_papers_nominal_model() -> None:
    s = ControllerSettings()
    assert s.nominal_model() == NominalModel()
    assert (s.k_deg_s2_per_deg, s.q_per_s, s.p_per_s2) == (-0.501, -0.46975, -0.1905)


def test_k_must_be_non_zero_and_says_so() -> None:
    assert KEYS["k_deg_s2_per_deg"].allowed() == "non-zero number in [-1000, 1000] 1/s²"
    with pytest.raises(
        ConfigError,
        match=r"\[model\] k_deg_s2_per_deg = 0.0: allowed range is non-zero number in "
        r"\[-1000, 1000\] 1/s²",
    ):
        check("k_deg_s2_per_deg", 0.0)
    assert check("k_deg_s2_per_deg", 1e-9) == 1e-9 and check("q_per_s", 0.0) == 0.0  # only K divides


@pytest.mark.parametrize("law", config.LAW_NAMES)
def test_every_law_flies_the_configured_model(law: str) -> None:
    s = build(k_deg_s2_per_deg=-0.8, q_per_s=-0.3, p_per_s2=-0.25)
    made = s.make_law(law)
    assert (made.model.k, made.model.q, made.model.p) == (-0.8, -0.3, -0.25)
    if law.endswith("smooth"):  # the smooth laws' cap is one rudder's authority |K| delta_max
        assert made.k_cap == pytest.approx(0.8 * s.rudder_limit_deg)
    other = NominalModel(k=2.0)
    assert s.make_law(law, model=other).model is other  # an explicit model still wins


def test_describe_derives_the_smooth_design_from_the_configured_k() -> None:
    text = config.describe(build(k_deg_s2_per_deg=-1.0))
    assert "[model] k_deg_s2_per_deg = -1.0 1/s²" in text
    assert "K_sigma_deg_s2 = 35," in text  # |K| delta_max = 1 * 35


def test_the_configured_excitation() -> None:
    assert ControllerSettings().sysid_excitation() is None
    s = build(
        sysid_signal="prbs", sysid_amplitude_deg=2.0, sysid_f_start_hz=0.1, sysid_f_end_hz=10.0, sysid_duration_s=30.0
    )
    assert s.sysid_excitation() == Excitation("prbs", 2.0, 0.1, 10.0, 30.0)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"sysid_amplitude_deg": 6.0},
            r"\[sysid\] sysid_amplitude_deg = 6 is above sysid_max_amplitude_deg = 5: "
            r"allowed range is \(0, 5\] deg",
        ),
        ({"sysid_f_start_hz": 6.0}, r"\[sysid\] sysid_f_start_hz = 6 is above sysid_f_end_hz = 5"),
        (
            {"rate_hz": 8.0, "feedback_timeout_ms": 500.0},
            r"\[sysid\] sysid_f_end_hz = 5 is above half of rate_hz = 8 .*allowed range is \(0, 4\] Hz",
        ),
    ],
)
def test_a_configured_excitation_the_controller_cannot_run_is_refused(overrides: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build(sysid_signal="chirp", **overrides)
    build(sysid_signal="none", **overrides)  # no excitation configured: nothing to refuse


def test_the_sysid_ranges_are_the_dbc_signals() -> None:
    assert KEYS["sysid_max_amplitude_deg"].allowed() == "(0, 10.23] deg"
    assert KEYS["sysid_f_end_hz"].allowed() == "(0, 40.95] Hz"
    assert KEYS["sysid_duration_s"].allowed() == "(0, 409.5] s"
    assert KEYS["sysid_signal"].allowed() == "one of none, chirp, multisine, prbs"


def test_the_controllers_sysid_flag_sets_the_sysid_keys() -> None:
    keys = sysid_spec("multisine:amplitude_deg=3,duration_s=12,start_s=4")
    assert keys == {
        "sysid_signal": "multisine",
        "sysid_amplitude_deg": 3.0,
        "sysid_f_start_hz": 0.05,
        "sysid_f_end_hz": 5.0,
        "sysid_duration_s": 12.0,
        "sysid_start_s": 4.0,
    }
    s = build(**keys)
    assert s.sysid_excitation() == Excitation("multisine", 3.0, 0.05, 5.0, 12.0) and s.sysid_start_s == 4.0
    with pytest.raises(ConfigError, match=r"\[sysid\] sysid_duration_s = 500.0: allowed range is \(0, 409.5\] s"):
        build(**sysid_spec("chirp:duration_s=500"))


def test_render_toml_sets_the_given_keys_and_leaves_the_rest_at_their_defaults() -> None:
    s = build(k_deg_s2_per_deg=-0.7, rudder_lag_s=1.5, rate_hz=500.0)
    text = config.render_toml(s, given=("k_deg_s2_per_deg", "rudder_lag_s"), header="# test")
    assert text.startswith("# test\n")
    assert "\nk_deg_s2_per_deg = -0.7\n" in text and "\nrudder_lag_s = 1.5\n" in text
    assert "# allowed: non-zero number in [-1000, 1000] 1/s²; default: -0.501" in text
    assert "\n# rate_hz = 500.0\n" in text  # not given: commented, at the settings' value
    data = tomllib.loads(text)
    assert data["model"] == {"k_deg_s2_per_deg": -0.7} and data["smooth"] == {"rudder_lag_s": 1.5}
    with pytest.raises(ValueError, match="unknown configuration keys bogus"):
        config.render_toml(s, given=("bogus",))
