"""MQTT command and fix parsing: strict, bounded, never raising anything but CommandRefused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge import config as config_mod
from bridge.commands import CommandGate, CommandRefused, HostCommand, TokenBucket, parse_command, parse_fix
from protocol import Command, Mode, Opcode
from tests.bridge.test_pipeline import _feed, _pipe, _status
from tests.support import KERNELS


@pytest.mark.parametrize(
    ("node", "name", "payload", "expect"),
    [
        ("5", "start", b"", Command(5, Opcode.START, 0)),
        ("0", "stop", b"", Command(0, Opcode.STOP, 0)),
        ("5", "set_mode", b"position", Command(5, Opcode.SET_MODE, int(Mode.POSITION))),
        ("5", "set_mode", b"1", Command(5, Opcode.SET_MODE, 1)),
        ("5", "set_period", b" 20000\n", Command(5, Opcode.SET_PERIOD, 20000)),
        ("5", "set_oversample", b"64", Command(5, Opcode.SET_OVERSAMPLE, 64)),
        ("5", "recalibrate", b"", HostCommand(5, "recalibrate")),
    ],
)
def test_valid_commands(node: str, name: str, payload: bytes, expect: object) -> None:
    assert parse_command(node, name, payload) == expect


@pytest.mark.parametrize(
    ("node", "name", "payload", "counter"),
    [
        ("128", "start", b"", "bad_node"),
        ("x", "start", b"", "bad_node"),
        ("5", "launch", b"", "unknown_command"),
        ("5", "start", b"1", "bad_argument"),
        ("5", "set_oversample", b"65", "bad_argument"),
        ("5", "set_period", b"0", "bad_argument"),
        ("5", "set_period", b"-5", "bad_payload"),
        ("5", "set_period", b"99999999999", "bad_payload"),
        ("5", "set_mode", b"fast", "bad_payload"),
        ("5", "set_period", b"\xff", "bad_payload"),
        ("5", "set_period", b"1" * 40, "bad_payload"),
        ("0", "recalibrate", b"", "bad_node"),
    ],
)
def test_refused_commands(node: str, name: str, payload: bytes, counter: str) -> None:
    with pytest.raises(CommandRefused) as info:
        parse_command(node, name, payload)
    assert info.value.counter == counter


@given(st.text(max_size=8), st.text(max_size=20), st.binary(max_size=64))
def test_parser_never_raises_anything_else(node: str, name: str, payload: bytes) -> None:
    try:
        cmd = parse_command(node, name, payload)
    except CommandRefused:
        return
    assert isinstance(cmd, Command | HostCommand)


def test_gate_applies_config_and_rate() -> None:
    now = [0.0]
    cfg = config_mod.parse({"commands": {"enabled": True, "allow": ["stop"], "nodes": [5], "rate_per_s": 1.0,
                                         "burst": 2}}).commands  # fmt: skip
    gate = CommandGate(cfg, clock=lambda: now[0])
    assert gate.check("5", "stop", b"", False) == Command(5, Opcode.STOP, 0)
    for node, name, retained, counter in (("5", "start", False, "not_allowed"), ("6", "stop", False, "not_allowed"),
                                          ("5", "stop", True, "retained")):  # fmt: skip
        with pytest.raises(CommandRefused) as info:
            gate.check(node, name, b"", retained)
        assert info.value.counter == counter
    gate.check("5", "stop", b"", False)
    with pytest.raises(CommandRefused, match="rate limit"):
        gate.check("5", "stop", b"", False)
    now[0] += 1.0
    gate.check("5", "stop", b"", False)  # one token back after a second
    off = CommandGate(config_mod.parse({}).commands)
    with pytest.raises(CommandRefused, match="disabled"):
        off.check("5", "stop", b"", False)


def test_token_bucket() -> None:
    now = [0.0]
    bucket = TokenBucket(2.0, 3, clock=lambda: now[0])
    assert [bucket.take() for _ in range(4)] == [True, True, True, False]
    now[0] = 0.5
    assert bucket.take() and not bucket.take()


def test_fix_parsing() -> None:
    fix = parse_fix("7", json.dumps({"position": [1, 2, 3.5], "sd": 0.1}).encode())
    assert fix.position == (1.0, 2.0, 3.5) and fix.sd == (0.1, 0.1, 0.1)
    for payload, counter in ((b"{", "bad_payload"), (b'{"position": [1, 2], "sd": 1}', "bad_value"),
                             (b'{"position": [1, 2, NaN], "sd": 1}', "bad_value"),
                             (b'{"position": [1, 2, 3], "sd": -1}', "bad_value"),
                             (b'{"position": [1, 2, 3], "sd": 0}', "bad_value"),
                             (b'{"position": [1, 2, 3], "sd": [1, 1, "a"]}', "bad_value"),
                             (b'{"position": [1, 2, 3], "sd": 1, "x": 0}', "bad_payload"),
                             (b'[1, 2, 3]', "bad_payload"),
                             (b'{"position": [1, 2, ' + b"9" * 400 + b'], "sd": 1}', "bad_value"),  # no float holds it
                             (b'{"position": [1, 2, 3], "sd": ' + b"9" * 400 + b'}', "bad_value")):  # fmt: skip
        with pytest.raises(CommandRefused) as info:
            parse_fix("7", payload)
        assert info.value.counter == counter, payload
    with pytest.raises(CommandRefused):
        parse_fix("0", b'{"position": [1, 2, 3], "sd": 1}')


@pytest.mark.parametrize("kernel", KERNELS)
def test_fix_pulls_the_estimate(kernel: bool) -> None:
    pipe = _pipe(kernel=kernel)
    pipe.on_message(_status(), 0.0)
    _feed(pipe, range(0, 150))
    state = pipe.filter_state()
    assert state is not None
    p0 = state[1].copy()
    p0[:, 0, 0] = 1.0  # 1 m of position sd (a long move): 0.5 m away passes the innovation gate
    pipe.set_filter_state(state[0], p0)
    before = pipe.filter_state()
    assert before is not None
    prior, x0 = float(before[1][0, 0, 0]), float(before[0][0, 0])
    assert pipe.apply_fix(np.array([0.5, 0.0, 0.0]), np.full(3, 1e-3))
    x, p = pipe.filter_state()  # type: ignore[misc]
    # a scalar Kalman update: the fix weighs against the filter's own (small, at rest) uncertainty
    assert float(x[0, 0]) == pytest.approx(x0 + (0.5 - x0) * prior / (prior + 1e-6), rel=1e-9)
    assert float(p[0, 0, 0]) < prior and pipe.counters.fixes == 1
    est = next(e for e in _feed(pipe, [150]) if e.kind == "filtered")
    assert est.position[0] > 0.0


def test_histogram_quantiles_are_bucket_bounds() -> None:
    from bridge.mqtt import Histogram

    h = Histogram((0.001, 0.01, 0.1))
    assert h.quantile(0.5) is None
    for v in [0.0005] * 90 + [0.05] * 9 + [5.0]:
        h.observe(v)
    assert (h.quantile(0.5), h.quantile(0.9), h.quantile(0.99), h.quantile(1.0)) == (0.001, 0.001, 0.1, float("inf"))
