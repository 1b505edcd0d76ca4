"""SPEC.md, vectors.json, the DBC and the codec agree."""

from __future__ import annotations

import json
import pathlib
import re

import cantools
import pytest

from protocol import (
    RawSample,
    UartDecoder,
    crc16_ccitt_false,
    decode_can,
    encode_can,
    encode_uart,
    message_from_dict,
    message_to_dict,
)
from protocol.dbc import render_dbc
from protocol.vectors import build_vectors, render_spec_tables, render_vectors_json

PROTO = pathlib.Path(__file__).resolve().parents[2] / "protocol"
VECTORS = json.loads((PROTO / "vectors.json").read_text())
MESSAGES = VECTORS["messages"]


def test_crc_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert VECTORS["crc16_ccitt_false"]["check"] == "0x29B1"


def test_hand_computed_raw_frame() -> None:
    # RAW_SAMPLE node 5 = (3 << 7) | 5; seq 0, x 8100 = 0x1FA4, y 8286 = 0x205E, z 11428 = 0x2CA4.
    assert encode_can(RawSample(5, 0, 8100, 8286, 11428)) == (0x185, bytes.fromhex("0000a41f5e20a42c"))


@pytest.mark.parametrize("vector", MESSAGES, ids=[v["name"] for v in MESSAGES])
def test_codec_matches_frozen_vector(vector: dict) -> None:
    msg = message_from_dict(vector["message"])
    arbitration_id, data = encode_can(msg)
    assert f"0x{arbitration_id:03X}" == vector["can_id"]
    assert data.hex() == vector["can_data"]
    assert encode_uart(msg).hex() == vector["uart"]
    assert decode_can(int(vector["can_id"], 16), bytes.fromhex(vector["can_data"])) == msg
    assert UartDecoder().feed(bytes.fromhex(vector["uart"])) == [msg]


@pytest.mark.parametrize("vector", VECTORS["uart_errors"], ids=[v["name"] for v in VECTORS["uart_errors"]])
def test_uart_error_vectors_are_counted(vector: dict) -> None:
    decoder = UartDecoder()
    events = decoder.feed(bytes.fromhex(vector["uart"]))
    assert [e.kind.value for e in events] == [vector["kind"]]
    assert decoder.counters[vector["kind"]] == 1


def test_vectors_json_is_what_the_generator_writes() -> None:
    assert (PROTO / "vectors.json").read_text() == render_vectors_json(build_vectors())


def test_spec_tables_match_vectors() -> None:
    spec = (PROTO / "SPEC.md").read_text()
    block = re.search(r"<!-- vectors:begin -->\n(.*?)<!-- vectors:end -->", spec, re.S)
    assert block is not None
    assert block.group(1) == render_spec_tables(VECTORS)
    # and every row is really there, read back from the Markdown
    rows = re.findall(r"^\| (\w+) \| `(\{.*?\})` \| `(0x[0-9A-F]+)` \| `([0-9a-f]+)` \| `([0-9a-f]+)` \|$", spec, re.M)
    assert len(rows) == len(MESSAGES)
    for (name, fields, cid, data, uart), vector in zip(rows, MESSAGES, strict=True):
        assert (name, json.loads(fields), cid, data, uart) == (
            vector["name"],
            vector["message"],
            vector["can_id"],
            vector["can_data"],
            vector["uart"],
        )


def test_dbc_file_is_what_the_generator_writes() -> None:
    assert (PROTO / "accelbridge.dbc").read_text() == render_dbc()


@pytest.fixture(scope="module")
def dbc() -> cantools.database.Database:
    return cantools.database.load_file(str(PROTO / "accelbridge.dbc"))


@pytest.mark.parametrize("vector", MESSAGES, ids=[v["name"] for v in MESSAGES])
def test_cantools_decodes_vectors_like_the_codec(dbc: cantools.database.Database, vector: dict) -> None:
    frame_id = int(vector["can_id"], 16)
    signals = dbc.decode_message(frame_id, bytes.fromhex(vector["can_data"]), decode_choices=False)
    ours = message_to_dict(decode_can(frame_id, bytes.fromhex(vector["can_data"])))
    expected = {k: v for k, v in ours.items() if k not in ("node", "type")}
    if "axis" in expected:
        expected["axis"] = {"x": 0, "y": 1, "z": 2}[expected["axis"]]
    if "opcode" in expected:
        expected["opcode"] = {
            "start": 1,
            "stop": 2,
            "set_mode": 3,
            "set_period": 4,
            "set_oversample": 5,
            "calibrate": 6,
            "reset_integrator": 7,
            "request_status": 8,
        }[expected["opcode"]]
    assert signals == expected
    message = dbc.get_message_by_frame_id(frame_id)
    assert message.name.endswith("BROADCAST" if ours["node"] == 0 else f"_{ours['node']}")
    assert message.name.startswith(ours["type"].upper())
    # and cantools encodes the same bytes back
    assert message.encode(signals).hex() == vector["can_data"]


def test_dbc_covers_every_node_and_type(dbc: cantools.database.Database) -> None:
    assert len(dbc.messages) == 128 + 4 * 127
    assert dbc.get_message_by_name("RAW_SAMPLE_127").frame_id == (3 << 7) | 127
    assert dbc.get_message_by_name("COMMAND_BROADCAST").frame_id == 0x080
