"""The bus parameters (firmware_py.params and the core's use of them), without a bus or a clock: get and set by
name and by index, refusals that keep the old value, the change classes (TRACKING / IDLE / RESTART), SAVE's content
read back by the next start, ERASE; and the node's GetSet / ExecuteOpcode responses as the ``dronecan`` package's
own transport and DSDL code read them."""

from __future__ import annotations

import json
import math
import re
import struct

import dronecan
import pytest
from dronecan import transport as dt

from firmware_py import config, params
from firmware_py.config import KEYS, ConfigError, ControllerSettings
from firmware_py.controller import ControllerCore
from firmware_py.wire import profile, transfer
from firmware_py.wire.codec import Accepted
from firmware_py.wire.messages import CtrlCmd, CtrlState, Law, ModeReq, Reference, YawFeedback
from firmware_py.wire.services import EXECUTE_OPCODE, GET_SET, Client, ServiceRequest, ServiceResponse

CLIENT = Client(100, 7, transfer.PRIORITY_MEDIUM)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def get(p: params.Parameters, name: str = "", index: int = 0, state: CtrlState = CtrlState.DISARMED) -> dict:
    return p.get_set({"index": index, "value": {"empty": {}}, "name": name.encode()}, state)[0]


def set_(p: params.Parameters, name: str, value: dict, state: CtrlState = CtrlState.DISARMED):
    return p.get_set({"index": 0, "value": value, "name": name.encode()}, state)


# --- one source -------------------------------------------------------------------------------------------------


def test_the_parameters_are_the_config_keys_that_say_so_in_key_order() -> None:
    on_bus = [k.name for k in KEYS.values() if k.bus]
    assert [p.name for p in params.PARAMETERS] == on_bus
    assert [p.index for p in params.PARAMETERS] == list(range(len(on_bus)))
    assert {"k_sigma", "k_i", "k_n", "k_s", "k_dot", "rudder_limit_deg", "rate_hz", "k_deg_s2_per_deg"} <= set(on_bus)
    # off the bus: privileges, experiments, the wire profile and the state directory itself
    assert not {"mlockall", "cpu_affinity", "sysid_signal", "actuators", "attitude", "state_dir"} & set(on_bus)
    defaults = ControllerSettings()
    for p in params.PARAMETERS:
        key = KEYS[p.name]
        assert p.default == getattr(defaults, p.name) and p.change == key.bus
        if key.kind in (int, float) and not key.choices:
            assert p.min == (key.low if math.isfinite(key.low) else None)
            assert p.max == (key.high if math.isfinite(key.high) else None)


def test_every_name_fits_the_dsdl_and_is_the_toml_key() -> None:
    t = dronecan.TYPENAMES[GET_SET]
    (name_field,) = [f for f in t.request_fields if f.name == "name"]
    assert max(len(p.name.encode()) for p in params.PARAMETERS) <= name_field.type.max_size
    rendered = config.render_toml()
    assert all(f"# {p.name} = " in rendered for p in params.PARAMETERS)


# --- get -----------------------------------------------------------------------------------------------------------


def test_get_by_name_and_by_index_and_the_enumeration_ends_with_an_empty_response() -> None:
    p = params.Parameters(config.build(k_sigma=12.5, node_id=42))
    got = get(p, "k_sigma")
    assert got["value"] == {"real_value": 12.5} and got["name"] == b"k_sigma"
    assert got["default_value"] == {"real_value": ControllerSettings().k_sigma}
    assert got["min_value"] == {"real_value": 0.0} and got["max_value"] == {"real_value": 1e6}
    assert get(p, "node_id")["value"] == {"integer_value": 42}
    assert get(p, "node_id")["min_value"] == {"integer_value": 1}
    law = get(p, "law")
    assert law["value"] == {"string_value": b"tde-ismc-smooth"} and law["min_value"] == {"empty": {}}
    assert get(p, "rudder_rate_limit_deg_s")["max_value"] == {"empty": {}}  # no upper bound: inf
    names = [get(p, index=i)["name"].decode() for i in range(len(params.PARAMETERS))]
    assert names == [q.name for q in params.PARAMETERS]
    assert get(p, index=len(params.PARAMETERS)) == params.EMPTY_RESPONSE
    assert get(p, index=3, name="k_n")["name"] == b"k_n"  # a name wins over the index
    assert p.events == []  # the end of an enumeration is no event


def test_an_unknown_name_is_an_empty_response_and_logged() -> None:
    p = params.Parameters(ControllerSettings())
    got, running = set_(p, "k_sigmaa", {"real_value": 1.0})
    assert got == params.EMPTY_RESPONSE and running is None
    assert p.events == ["GetSet: no parameter 'k_sigmaa'"]
    with pytest.raises(ConfigError, match=r"^no bus parameter 'nope': `duav controller --print-params` lists"):
        params.lookup("nope")


# --- set -----------------------------------------------------------------------------------------------------------


def test_a_gain_set_in_tracking_is_in_effect_and_reported() -> None:
    p = params.Parameters(ControllerSettings())
    got, running = set_(p, "k_sigma", {"real_value": 20.0}, CtrlState.TRACKING)
    assert got["value"] == {"real_value": 20.0}
    assert running is not None and running.k_sigma == 20.0 == p.configured.k_sigma
    assert p.events == ["parameter k_sigma = 20.0 (was 46.40958140559668): in effect from the next tick"]
    assert get(p, "k_sigma")["value"] == {"real_value": 20.0}


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("k_sigma", {"real_value": -1.0}, r"\[gains\] k_sigma = -1.0: allowed range is \[0, 1e\+06\] deg/s²"),
        ("k_sigma", {"real_value": math.nan}, r"allowed range"),
        ("rudder_limit_deg", {"real_value": 50.0}, r"allowed range is \(0, 40.95\] deg"),
        ("rudder_limit_deg", {"real_value": 0.0}, r"allowed range is \(0, 40.95\] deg"),  # an open bound
        ("k_deg_s2_per_deg", {"real_value": 0.0}, r"non-zero"),
        ("node_id", {"integer_value": 0}, r"\[dronecan\] node_id = 0: allowed range is whole number in \[1, 127\]"),
        ("node_id", {"integer_value": 128}, r"allowed range"),
        ("actuator_id_2", {"integer_value": 1}, r"two rudders with one actuator id"),  # validate(), as the TOML's
        ("k_sigma", {"integer_value": 20}, r"a integer_value for a real parameter \(type mismatch\)"),
        ("k_sigma", {"string_value": b"20"}, r"type mismatch"),
        ("node_id", {"real_value": 12.0}, r"a real_value for a integer parameter \(type mismatch\)"),
        ("law", {"string_value": b"pid"}, r"allowed values are tde-ismc, smc"),
        ("law", {"string_value": b"\xff"}, r"not UTF-8"),
        ("law", {"boolean_value": 1}, r"type mismatch"),
    ],
)
def test_a_refused_set_answers_the_old_value_changes_nothing_and_is_logged(name: str, value: dict, why: str) -> None:
    settings = ControllerSettings()
    p = params.Parameters(settings)
    got, running = set_(p, name, value, CtrlState.DISARMED)
    assert got == params.response(params.BY_NAME[name], getattr(settings, name))  # the old value
    assert running is None and p.running is settings and p.configured is settings
    (event,) = p.events
    assert event.startswith(f"parameter {name}: set refused, keeps {getattr(settings, name)!r}: ")
    assert re.search(why, event.split(": ", 2)[2]), event


def test_idle_parameters_change_only_in_disarmed_or_armed() -> None:
    for state in (CtrlState.TRACKING, CtrlState.FAILSAFE):
        p = params.Parameters(ControllerSettings())
        got, running = set_(p, "k_deg_s2_per_deg", {"real_value": -0.6}, state)
        assert running is None and got["value"] == {"real_value": -0.501}
        assert p.events[0].endswith(f"it changes only in DISARMED or ARMED (the law is rebuilt), not in {state.name}")
    for state in (CtrlState.BOOT, CtrlState.DISARMED, CtrlState.ARMED):
        p = params.Parameters(ControllerSettings())
        _, running = set_(p, "k_deg_s2_per_deg", {"real_value": f32(-0.6)}, state)  # float32, as on the wire
        assert running is not None and running.k_deg_s2_per_deg == f32(-0.6)


def test_restart_parameters_are_configured_not_run_and_saved() -> None:
    settings = ControllerSettings()
    p = params.Parameters(settings)
    got, running = set_(p, "rate_hz", {"real_value": 500.0}, CtrlState.TRACKING)
    assert running is None and p.running is settings
    assert got["value"] == {"real_value": 500.0} and get(p, "rate_hz")["value"] == {"real_value": 500.0}
    assert p.events == [
        "parameter rate_hz = 500.0 (running 1000.0): takes effect at the next start, once saved (ExecuteOpcode SAVE)"
    ]
    assert p.saved() == {"rate_hz": 500.0}


def test_float32_on_the_wire_keeps_the_float64_value_and_the_bounds() -> None:
    settings = ControllerSettings()
    p = params.Parameters(settings)
    # a client writing back what it read changes nothing (0.0081 is no float32)
    _, running = set_(p, "k_i", {"real_value": f32(settings.k_i)}, CtrlState.TRACKING)
    assert running is None and p.configured.k_i == settings.k_i and p.events == []
    # the minimum it was told (a float32 below the float64 bound 0.01) is the minimum
    assert f32(0.01) < 0.01
    _, running = set_(p, "rudder_lag_s", {"real_value": f32(0.01)})
    assert running is not None and running.rudder_lag_s == 0.01


# --- ExecuteOpcode: SAVE, the next start, ERASE ----------------------------------------------------------------------


def test_save_keeps_what_differs_from_the_start_and_the_next_start_applies_it_over_the_toml(tmp_path) -> None:
    toml = tmp_path / "c.toml"
    toml.write_text("[gains]\nk_n = 0.5\n[controller]\nrate_hz = 800.0\n")
    base = config.build(toml)
    p = params.Parameters(base, base)
    set_(p, "k_sigma", {"real_value": 30.0}, CtrlState.TRACKING)
    set_(p, "node_id", {"integer_value": 55})
    set_(p, "k_n", {"real_value": 0.5})  # = the TOML's: nothing to keep
    action = p.execute_opcode("save")
    assert action is not None and action.kind == "save"
    doc = json.loads(action.text)
    assert doc == {"format": "duav parameters", "version": 1, "parameters": {"k_sigma": 30.0, "node_id": 55}}
    # the next start: defaults, the TOML, then the state file, then flags
    saved = params.parse_state(action.text, "parameters.json")
    again = config.build(toml, state=saved, rate_hz=900.0)
    assert (again.k_sigma, again.node_id, again.k_n, again.rate_hz) == (30.0, 55, 0.5, 900.0)
    # that run's SAVE keeps the state file's values (they still differ from the TOML), ERASE drops the file
    p2 = params.Parameters(again, config.build(toml, rate_hz=900.0))
    assert p2.saved() == {"k_sigma": 30.0, "node_id": 55}
    assert p2.execute_opcode("erase") == params.StateAction("erase")
    assert p2.execute_opcode(7) is None and p2.events == ["ExecuteOpcode: opcode 7 unknown, nothing done"]


def test_an_infinite_limit_survives_the_state_file() -> None:
    p = params.Parameters(ControllerSettings())
    set_(p, "rudder_rate_limit_deg_s", {"real_value": math.inf})
    text = p.state_text()
    assert params.parse_state(text, "s")["rudder_rate_limit_deg_s"] == math.inf


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("{", r"^state file S is not valid JSON \(.*\): fix it or delete it to start from the configuration alone$"),
        ("[]", r"^state file S is not a 'duav parameters' file: fix it or delete it"),
        ('{"format": "duav parameters", "version": 2, "parameters": {}}', r"has version 2, not 1"),
        (
            '{"format": "duav parameters", "version": 1, "parameters": {"k_sigmaa": 1}}',
            r"^state file S: no bus parameter 'k_sigmaa': .*; fix it or delete it",
        ),
        (
            '{"format": "duav parameters", "version": 1, "parameters": {"mlockall": true}}',
            r"no bus parameter 'mlockall'",
        ),
        (
            '{"format": "duav parameters", "version": 1, "parameters": {"k_sigma": -3}}',
            r"^state file S: \[gains\] k_sigma = -3: allowed range is \[0, 1e\+06\] deg/s²; fix it or delete it",
        ),
    ],
)
def test_a_bad_state_file_is_one_line_naming_the_file(text: str, why: str) -> None:
    with pytest.raises(ConfigError, match=why) as exc:
        params.parse_state(text, "S")
    assert "\n" not in str(exc.value)


def test_the_state_directory_is_the_key_else_systemds() -> None:
    from pathlib import Path

    assert params.state_directory(ControllerSettings(), {}) is None
    assert params.state_directory(ControllerSettings(), {"STATE_DIRECTORY": "/var/lib/duav:/x"}) == Path(
        "/var/lib/duav"
    )
    assert params.state_directory(config.build(state_dir="/s"), {"STATE_DIRECTORY": "/v"}) == Path("/s")


# --- the core: a change between ticks, the behaviour it makes ---------------------------------------------------------


def _tracking_core(**kw) -> ControllerCore:
    core = ControllerCore(config.build(law="tde-ismc", **kw), autostart=True)
    now = 0.0
    for _ in range(3):
        core.on_frame(Accepted(YawFeedback(0.0, 0.0, profile._VALID)), now)
        core.tick(now)
        now += core.dt_s
    assert core.state is CtrlState.TRACKING
    return core


def _run(core: ControllerCore, ticks: int, start: float = 0.003) -> list[float]:
    out, now = [], start
    for k in range(ticks):
        core.on_frame(Accepted(YawFeedback(-5.0 + 0.01 * k, 0.5, profile._VALID)), now)
        out.append(core.tick(now).rudder_deg)
        now += core.dt_s
    return out


def _request(service: str, request: dict) -> Accepted:
    return Accepted(ServiceRequest(service, request, CLIENT), 0, 0x1F0A8AE4)  # type: ignore[arg-type]


def test_a_gain_set_between_ticks_changes_the_commands_from_the_next_tick_and_the_reply_goes_with_it() -> None:
    same, changed = _tracking_core(), _tracking_core()
    assert _run(same, 5) == _run(changed, 5)
    changed.on_frame(_request(GET_SET, {"index": 0, "value": {"real_value": 5.0}, "name": b"k_sigma"}), 0.008)
    assert changed.law.gains.k_sigma == 5.0 and changed.settings.k_sigma == 5.0  # type: ignore[union-attr]
    assert changed.state is CtrlState.TRACKING and changed.law.integral_e == same.law.integral_e  # state kept
    report = changed.tick(0.008)
    (reply,) = [m for m in report.sent if isinstance(m, ServiceResponse)]
    assert reply.client == CLIENT and reply.response["value"] == {"real_value": 5.0}
    assert report.sent[0] == type(report.sent[0])((report.rudder_deg,) * 4)  # the rudders first
    a, b = _run(same, 50, 0.009), _run(changed, 50, 0.009)
    assert a != b
    # the change is rate limited like every command: no step beyond the slew limit
    step = changed.settings.rudder_rate_limit_deg_s * changed.dt_s
    assert max(abs(y - x) for x, y in zip([report.rudder_deg, *b], b, strict=False)) <= step + 1e-9
    # an out-of-range value changes nothing
    changed.on_frame(_request(GET_SET, {"index": 0, "value": {"real_value": -1.0}, "name": b"k_sigma"}), 0.06)
    assert changed.law.gains.k_sigma == 5.0  # type: ignore[union-attr]
    assert next(m for m in changed.tick(0.06).sent if isinstance(m, ServiceResponse)).response["value"] == {
        "real_value": 5.0
    }


def test_a_model_set_while_disarmed_rebuilds_the_law_and_a_gain_for_another_law_waits_for_it() -> None:
    core = ControllerCore(ControllerSettings())  # tde-ismc-smooth, DISARMED after the first tick
    core.tick(0.0)
    law = core.law
    core.on_frame(
        _request(GET_SET, {"index": 0, "value": {"real_value": f32(-0.7)}, "name": b"k_deg_s2_per_deg"}), 0.001
    )
    assert core.law is not law and core.law.model.k == f32(-0.7)
    core.on_frame(_request(GET_SET, {"index": 0, "value": {"real_value": 2.0}, "name": b"k_dot"}), 0.001)
    core.on_frame(Accepted(CtrlCmd(ModeReq.DISARM, Law.SMC, Reference.SETPOINT)), 0.001)
    assert core.law.gains.k_dot == 2.0  # type: ignore[union-attr]


def test_save_and_erase_are_file_work_for_the_shell_and_answered_when_done() -> None:
    core = ControllerCore(ControllerSettings())
    core.on_frame(_request(EXECUTE_OPCODE, {"opcode": "save", "argument": 0}), 0.0)
    ((action, req),) = core.state_actions
    assert action.kind == "save" and json.loads(action.text)["parameters"] == {}
    assert not [m for m in core.tick(0.0).sent if isinstance(m, ServiceResponse)]  # not before the file is written
    core.state_actions.clear()
    core.on_state_done(action, req, "no state directory")
    assert core.params.events == ["ExecuteOpcode SAVE (parameters saved: none): failed: no state directory"]
    (reply,) = [m for m in core.tick(0.001).sent if isinstance(m, ServiceResponse)]
    assert reply.response == {"argument": 0, "ok": False} and reply.service == EXECUTE_OPCODE
    core.on_frame(_request(EXECUTE_OPCODE, {"opcode": 9, "argument": 0}), 0.002)
    (reply,) = [m for m in core.tick(0.002).sent if isinstance(m, ServiceResponse)]
    assert reply.response["ok"] is False and not core.state_actions


# --- the wire: dronecan's own code reads our responses ----------------------------------------------------------------


def _their(frames: list[tuple[int, bytes]]) -> dt.Transfer:
    got = dt.Transfer()
    got.from_frames([dt.Frame(can_id, data) for can_id, data in frames])
    return got


def _ask(link: profile.DroneCanLink, payload: object, tid: int) -> Accepted:
    frames = dt.Transfer(
        transfer_id=tid,
        source_node_id=100,
        dest_node_id=42,
        service_not_message=True,
        request_not_response=True,
        transfer_priority=transfer.PRIORITY_MEDIUM,
        payload=payload,
    ).to_frames()
    results = [link.take(f.message_id, bytes(f.bytes)) for f in frames]
    assert results[:-1] == [None] * (len(frames) - 1)
    return results[-1]  # type: ignore[return-value]


def test_dronecan_reads_our_getset_and_execute_opcode_responses_as_the_values_we_meant() -> None:
    P = dronecan.uavcan.protocol.param
    settings = config.build(actuators="dronecan", attitude="dronecan", node_id=42, law="tde-ismc")
    link = profile.link_for(profile.CONTROLLER, settings)
    core = ControllerCore(settings)
    core.tick(0.0)
    cases = [
        (P.GetSet.Request(name="k_sigma", value=P.Value(real_value=12.25)), "k_sigma", ("real_value", 12.25)),
        (P.GetSet.Request(name="k_sigma", value=P.Value(real_value=-1.0)), "k_sigma", ("real_value", 12.25)),
        (P.GetSet.Request(name="node_id"), "node_id", ("integer_value", 42)),
        (P.GetSet.Request(name="law"), "law", ("string_value", "tde-ismc")),
        (P.GetSet.Request(index=params.BY_NAME["rate_hz"].index), "rate_hz", ("real_value", 1000.0)),
    ]
    for tid, (request, name, (field, want)) in enumerate(cases):
        got = _ask(link, request, tid)
        assert isinstance(got.message, ServiceRequest) and got.message.client.node_id == 100
        core.on_frame(got, 0.001)
        (reply,) = [m for m in core.tick(0.001).sent if isinstance(m, ServiceResponse)]
        answer = _their(link.frames(reply))  # type: ignore[arg-type]
        assert (answer.transfer_id, answer.dest_node_id, answer.source_node_id) == (tid, 100, 42)
        assert not answer.request_not_response
        r = answer.payload
        assert bytes(r.name).decode() == name
        assert dronecan.get_active_union_field(r.value) == field
        value = getattr(r.value, field)
        assert (bytes(value).decode() if field == "string_value" else value) == want
        p = params.BY_NAME[name]
        if p.min is not None:
            assert getattr(r.min_value, field) == pytest.approx(p.min, rel=1e-7)
            assert getattr(r.max_value, field) == pytest.approx(p.max, rel=1e-7)
        else:
            assert dronecan.get_active_union_field(r.min_value) in (None, "empty")
    # the end of an enumeration, and an unknown name: empty
    for tid, request in enumerate([P.GetSet.Request(index=len(params.PARAMETERS)), P.GetSet.Request(name="zz")], 20):
        core.on_frame(_ask(link, request, tid), 0.002)
        (reply,) = [m for m in core.tick(0.002).sent if isinstance(m, ServiceResponse)]
        r = _their(link.frames(reply)).payload  # type: ignore[arg-type]
        assert bytes(r.name) == b"" and dronecan.get_active_union_field(r.value) in (None, "empty")
    # ExecuteOpcode: dronecan's OPCODE_SAVE is our save; the response reads as ok / not ok
    got = _ask(link, P.ExecuteOpcode.Request(opcode=P.ExecuteOpcode.Request().OPCODE_SAVE), 30)
    assert got.message.request["opcode"] == "save"  # type: ignore[union-attr]
    core.on_frame(got, 0.003)
    ((action, req),) = core.state_actions
    core.state_actions.clear()
    core.on_state_done(action, req, None)
    (reply,) = [m for m in core.tick(0.003).sent if isinstance(m, ServiceResponse)]
    answer = _their(link.frames(reply))  # type: ignore[arg-type]
    assert answer.transfer_id == 30 and answer.payload.ok and answer.payload.argument == 0
    got = _ask(link, P.ExecuteOpcode.Request(opcode=P.ExecuteOpcode.Request().OPCODE_ERASE), 31)
    assert got.message.request["opcode"] == "erase"  # type: ignore[union-attr]


def test_a_request_to_another_node_or_malformed_is_not_served() -> None:
    P = dronecan.uavcan.protocol.param
    link = profile.link_for(profile.CONTROLLER, config.build(actuators="dronecan", node_id=43))
    frames = dt.Transfer(
        transfer_id=1,
        source_node_id=100,
        dest_node_id=42,
        service_not_message=True,
        request_not_response=True,
        payload=P.GetSet.Request(name="k_sigma"),
    ).to_frames()
    assert [link.take(f.message_id, bytes(f.bytes)) for f in frames] == [None] * len(frames)
    # a single-frame ExecuteOpcode request cut short: the generated codec refuses it, counted
    can_id = transfer.service_id(transfer.PRIORITY_MEDIUM, 10, True, 43, 100)
    assert link.take(can_id, bytes((0, 0xC0 | 2))) is None
    assert link.node.malformed_requests == 1  # type: ignore[union-attr]
