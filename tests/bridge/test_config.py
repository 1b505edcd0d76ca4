"""Configuration: every bad key or value is refused naming the key path; the CLI exits 2, no traceback.

ROWS holds one row per key and bad value with the message expected; test_rows_cover_every_key
derives the keys from the config dataclasses, so a new key without a row fails. Every numeric
key's range is in config.RANGES and, the same, beside the key in config/bridge.example.toml.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import subprocess
from typing import Final

import pytest

from bridge import config as config_mod
from bridge.cli import main
from bridge.errors import ConfigError
from tests.support import REPO, cli

NAN, INF = float("nan"), float("inf")
UNSET_ENV = "ACCELBRIDGE_SURELY_UNSET"
A_FILE = str(REPO / "README.md")  # exists, is a file


def _can(**keys: object) -> dict:
    return {"sources": [{"type": "can", "interface": "virtual", "channel": "x", **keys}]}


def _uart(**keys: object) -> dict:
    return {"sources": [{"type": "uart", "port": "/dev/null", **keys}]}


# (key path as the table names it, config, expected message fragment)
ROWS: list[tuple[str, dict, str]] = [
    ("unknown", {"surprise": 1}, "surprise: unknown key"),
    ("bridge.state_dir", {"bridge": {"state_dir": 5}}, "bridge.state_dir: must be str (got int)"),
    ("bridge.state_dir", {"bridge": {"state_dir": "a\0b"}}, "bridge.state_dir: must not contain NUL"),
    ("bridge.log_level", {"bridge": {"log_level": "loud"}}, "bridge.log_level: must be debug, info, warning or error"),
    ("bridge.log_format", {"bridge": {"log_format": "xml"}}, "bridge.log_format: must be text or json"),
    ("bridge.event_loop", {"bridge": {"event_loop": "trio"}}, "bridge.event_loop: must be auto, asyncio or uvloop"),
    ("bridge.metrics_port", {"bridge": {"metrics_port": 0}}, "bridge.metrics_port: must be 1..65535 (got 0)"),
    ("bridge.metrics_port", {"bridge": {"metrics_port": 65536}}, "bridge.metrics_port: must be 1..65535 (got 65536)"),
    ("bridge.metrics_port", {"bridge": {"metrics_port": True}}, "bridge.metrics_port: must be int (got bool)"),
    (
        "bridge.smoother_total_mb",
        {"bridge": {"smoother_total_mb": 0.5}},
        "bridge.smoother_total_mb: must be 1..65536 (got 0.5)",
    ),
    ("mqtt", {"mqtt": 5}, "mqtt: must be a table"),
    ("mqtt.enabled", {"mqtt": {"enabled": "yes"}}, "mqtt.enabled: must be bool (got str)"),
    ("mqtt.url", {"mqtt": {"url": "http://x"}}, "mqtt.url: must look like mqtt://host:port"),
    ("mqtt.url", {"mqtt": {"url": "mqtt://:1883"}}, "mqtt.url: must look like mqtt://host:port"),
    ("mqtt.url", {"mqtt": {"url": "mqtt://h:1883/topic"}}, "mqtt.url: must look like mqtt://host:port"),
    ("mqtt.url", {"mqtt": {"url": "mqtt://127.0.0.1:0"}}, "mqtt.url: the port must be 1..65535 (got 0)"),
    ("mqtt.url", {"mqtt": {"url": "mqtt://127.0.0.1:65536"}}, "mqtt.url: the port must be 1..65535"),
    ("mqtt.url", {"mqtt": {"url": "mqtt://127.0.0.1:x"}}, "mqtt.url: the port must be 1..65535"),
    ("mqtt.url", {"mqtt": {"url": "mqtt://a%00b:1883"}}, "mqtt.url: 'a%00b' is not a host name or address"),
    ("mqtt.url", {"mqtt": {"url": "mqtt://u%00@127.0.0.1"}}, "mqtt.url: the user name must not contain NUL"),
    ("mqtt.base_topic", {"mqtt": {"base_topic": "a/#"}}, "mqtt.base_topic: must not contain the wildcards + or #"),
    ("mqtt.base_topic", {"mqtt": {"base_topic": "a/+/b"}}, "mqtt.base_topic: must not contain the wildcards + or #"),
    ("mqtt.base_topic", {"mqtt": {"base_topic": "a\0b"}}, "mqtt.base_topic: must not contain NUL"),
    (
        "mqtt.base_topic",
        {"mqtt": {"base_topic": "a\nb"}},
        "mqtt.base_topic: must not contain control characters (U+000A)",
    ),
    ("mqtt.base_topic", {"mqtt": {"base_topic": ""}}, "mqtt.base_topic: must not be empty"),
    ("mqtt.base_topic", {"mqtt": {"base_topic": "$SYS/x"}}, "mqtt.base_topic: must not start with $"),
    ("mqtt.base_topic", {"mqtt": {"base_topic": "a/"}}, "mqtt.base_topic: must not end with /"),
    ("mqtt.base_topic", {"mqtt": {"base_topic": "\u00e9" * 32757}}, "mqtt.base_topic: must be at most 65512 bytes"),
    ("mqtt.client_id", {"mqtt": {"client_id": "a\0"}}, "mqtt.client_id: must not contain NUL"),
    ("mqtt.client_id", {"mqtt": {"client_id": "x" * 65536}}, "mqtt.client_id: must be at most 65535 bytes"),
    ("mqtt.qos", {"mqtt": {"qos": 3}}, "mqtt.qos: must be 0, 1 or 2"),
    ("mqtt.username", {"mqtt": {"username": "u\0"}}, "mqtt.username: must not contain NUL"),
    ("mqtt.password", {"mqtt": {"password": 5}}, "mqtt.password: must be str (got int)"),
    ("mqtt.password", {"mqtt": {"password": "x" * 65536}}, "mqtt.password: must be at most 65535 bytes"),
    ("mqtt.password", {"mqtt": {"password": "a", "password_file": A_FILE}}, "mqtt.password_file: give only one of"),
    (
        "mqtt.password_env",
        {"mqtt": {"password_env": UNSET_ENV}},
        f"mqtt.password_env: environment variable {UNSET_ENV} is not set",
    ),
    (
        "mqtt.password_file",
        {"mqtt": {"password_file": "/nonexistent/pw"}},
        "mqtt.password_file: cannot read /nonexistent/pw: No such file or directory",
    ),
    ("mqtt.password_file", {"mqtt": {"password_file": "/"}}, "mqtt.password_file: cannot read /: Is a directory"),
    ("mqtt.password_file", {"mqtt": {"password_file": "/dev/zero"}}, "cannot read /dev/zero: not a regular file"),
    ("mqtt.password_file", {"mqtt": {"password_file": "/dev/null"}}, "cannot read /dev/null: not a regular file"),
    ("mqtt.ca_file", {"mqtt": {"ca_file": "/nonexistent.pem", "url": "mqtts://h"}}, "mqtt.ca_file: no such file"),
    ("mqtt.ca_file", {"mqtt": {"ca_file": A_FILE}}, "mqtt.url: certificates are set, so the URL must be mqtts://"),
    ("mqtt.cert_file", {"mqtt": {"cert_file": "/nonexistent.pem", "url": "mqtts://h"}}, "mqtt.cert_file: no such file"),
    ("mqtt.cert_file", {"mqtt": {"cert_file": A_FILE}}, "mqtt.url: certificates are set, so the URL must be mqtts://"),
    ("mqtt.key_file", {"mqtt": {"key_file": "/nonexistent.pem", "url": "mqtts://h"}}, "mqtt.key_file: no such file"),
    ("mqtt.key_file", {"mqtt": {"key_file": A_FILE}}, "mqtt.url: certificates are set, so the URL must be mqtts://"),
    ("mqtt.keepalive_s", {"mqtt": {"keepalive_s": 0}}, "mqtt.keepalive_s: must be 1..65535 (got 0)"),
    ("mqtt.keepalive_s", {"mqtt": {"keepalive_s": 65536}}, "mqtt.keepalive_s: must be 1..65535 (got 65536)"),
    ("mqtt.keepalive_s", {"mqtt": {"keepalive_s": 1.5}}, "mqtt.keepalive_s: must be int (got float)"),
    ("mqtt.publish_rate_hz", {"mqtt": {"publish_rate_hz": 0}}, "mqtt.publish_rate_hz: must be 0.01..100000 (got 0)"),
    ("mqtt.publish_rate_hz", {"mqtt": {"publish_rate_hz": 1e6}}, "mqtt.publish_rate_hz: must be 0.01..100000"),
    ("mqtt.publish_rate_hz", {"mqtt": {"publish_rate_hz": INF}}, "mqtt.publish_rate_hz: must be finite"),
    ("mqtt.buffer_size", {"mqtt": {"buffer_size": 0}}, "mqtt.buffer_size: must be 1..100000 (got 0)"),
    ("mqtt.buffer_size", {"mqtt": {"buffer_size": 10**6}}, "mqtt.buffer_size: must be 1..100000 (got 1000000)"),
    ("mqtt.protocol", {"mqtt": {"protocol": "3"}}, 'mqtt.protocol: must be "5" or "3.1.1"'),
    ("nodes.N.geodetic", {"nodes": {"5": {"geodetic": {"lon": 11.5}}}}, "nodes.5.geodetic.lat: missing"),
    ("mqtt.protocol", {"mqtt": {"protocol": 5}}, "mqtt.protocol: must be str"),
    (
        "mqtt.max_packet_size",
        {"mqtt": {"max_packet_size": 100}},
        "mqtt.max_packet_size: must be 1024..268435455 (got 100)",
    ),
    ("mqtt.incoming_queue", {"mqtt": {"incoming_queue": 0}}, "mqtt.incoming_queue: must be 1..1000000 (got 0)"),
    ("mqtt.state_interval_s", {"mqtt": {"state_interval_s": 0.01}}, "mqtt.state_interval_s: must be 0.1..86400"),
    ("mqtt.state_interval_s", {"mqtt": {"state_interval_s": NAN}}, "mqtt.state_interval_s: must be finite"),
    ("commands", {"commands": 1}, "commands: must be a table"),
    ("commands.enabled", {"commands": {"enabled": 1}}, "commands.enabled: must be bool (got int)"),
    ("commands.allow", {"commands": {"allow": ["nuke"]}}, "commands.allow: unknown command 'nuke'"),
    ("commands.nodes", {"commands": {"nodes": [300]}}, "commands.nodes: must be node ids 0..127"),
    ("commands.rate_per_s", {"commands": {"rate_per_s": 0}}, "commands.rate_per_s: must be 0.001..1000 (got 0)"),
    ("commands.rate_per_s", {"commands": {"rate_per_s": 1e4}}, "commands.rate_per_s: must be 0.001..1000 (got 10000)"),
    ("commands.burst", {"commands": {"burst": 0}}, "commands.burst: must be 1..1000 (got 0)"),
    ("commands.burst", {"commands": {"burst": 10**6}}, "commands.burst: must be 1..1000 (got 1000000)"),
    ("homeassistant", {"homeassistant": {"enabled": True, "bogus": 1}}, "homeassistant.bogus: unknown key"),
    ("homeassistant.enabled", {"homeassistant": {"enabled": 1}}, "homeassistant.enabled"),
    (
        "homeassistant.discovery_prefix",
        {"homeassistant": {"discovery_prefix": "a/+"}},
        "homeassistant.discovery_prefix",
    ),
    ("homeassistant.nodes", {"homeassistant": {"nodes": [200]}}, "homeassistant.nodes: must be node ids 1..127"),
    ("homeassistant.rate_hz", {"homeassistant": {"rate_hz": 0}}, "homeassistant.rate_hz: must be 0.01..10 (got 0)"),
    ("commands.ack_timeout_s", {"commands": {"ack_timeout_s": 0}}, "commands.ack_timeout_s: must be 0.05..60 (got 0)"),
    (
        "commands.ack_timeout_s",
        {"commands": {"ack_timeout_s": 61}},
        "commands.ack_timeout_s: must be 0.05..60 (got 61)",
    ),
    ("commands.fixes", {"commands": {"fixes": "no"}}, "commands.fixes: must be bool (got str)"),
    ("pipeline", {"pipeline": []}, "pipeline: must be a table"),
    ("pipeline.calibration_s", {"pipeline": {"calibration_s": 0}}, "pipeline.calibration_s: must be 0.05..60 (got 0)"),
    ("pipeline.calibration_s", {"pipeline": {"calibration_s": 3600}}, "pipeline.calibration_s: must be 0.05..60"),
    (
        "pipeline.calibration_deadline_s",
        {"pipeline": {"calibration_deadline_s": -1}},
        "pipeline.calibration_deadline_s: must be 0..3600 (got -1)",
    ),
    (
        "pipeline.start_velocity_sd_mps",
        {"pipeline": {"start_velocity_sd_mps": -1}},
        "pipeline.start_velocity_sd_mps: must be 0..1000 (got -1)",
    ),
    ("pipeline.qc", {"pipeline": {"qc": -1.0}}, "pipeline.qc: must be 1e-06..1000000000 (got -1)"),
    ("pipeline.qc", {"pipeline": {"qc": "big"}}, "pipeline.qc: must be float (got str)"),
    ("pipeline.qc", {"pipeline": {"qc": INF}}, "pipeline.qc: must be finite"),
    ("pipeline.zupt_sd_mps", {"pipeline": {"zupt_sd_mps": 0}}, "pipeline.zupt_sd_mps: must be 1e-06..10 (got 0)"),
    ("pipeline.zupt_sd_mps", {"pipeline": {"zupt_sd_mps": NAN}}, "pipeline.zupt_sd_mps: must be finite"),
    ("pipeline.position_sd_m", {"pipeline": {"position_sd_m": 1000}}, "pipeline.position_sd_m: must be 1e-06..100"),
    (
        "pipeline.rest_window_s",
        {"pipeline": {"rest_window_s": 1e7}},
        "pipeline.rest_window_s: must be 0.01..10 (got 10000000)",
    ),
    ("pipeline.rest_window_s", {"pipeline": {"rest_window_s": 0.001}}, "pipeline.rest_window_s: must be 0.01..10"),
    (
        "pipeline.rest_min_s",
        {"pipeline": {"rest_window_s": 1.0, "rest_min_s": 0.4}},
        "pipeline.rest_min_s: must be at least half of rest_window_s",
    ),
    ("pipeline.rest_min_s", {"pipeline": {"rest_min_s": 1e5}}, "pipeline.rest_min_s: must be 0.005..60"),
    ("pipeline.rest_accel_mps2", {"pipeline": {"rest_accel_mps2": 0}}, "pipeline.rest_accel_mps2: must be 0.0001..10"),
    (
        "pipeline.rest_var_factor",
        {"pipeline": {"rest_var_factor": 0.5}},
        "pipeline.rest_var_factor: must be 1..10000 (got 0.5)",
    ),
    ("pipeline.smoothing", {"pipeline": {"smoothing": 1}}, "pipeline.smoothing: must be bool (got int)"),
    (
        "pipeline.rest_detector",
        {"pipeline": {"rest_detector": "shoe"}},
        'pipeline.rest_detector: must be "window" or "zupt" or "zupt-foot"',
    ),
    ("pipeline.rest_detector", {"pipeline": {"rest_detector": 1}}, "pipeline.rest_detector: must be str"),
    (
        "pipeline.rest_detector",
        {"pipeline": {"rest_detector": "zupt"}, "estimator": {"preset": "foot"}},
        "pipeline.rest_detector: give [estimator] preset only (rest_detector is its old name)",
    ),
    (
        "estimator.preset",
        {"estimator": {"preset": "window"}},
        'estimator.preset: must be "handheld" or "foot" or "still"',
    ),
    ("estimator.gate", {"estimator": {"gate": 1}}, "estimator.gate: must be bool (got int)"),
    ("estimator.max_back_samples", {"estimator": {"max_back_samples": 0.5}}, "estimator.max_back_samples: must be int"),
    *[
        (key, {"estimator": {key.split(".")[1]: 10**12}}, f"{key}: must be {rng}")
        for key, rng in config_mod.RANGES.items()
        if key.startswith("estimator.")
    ],
    ("pipeline.max_segment_s", {"pipeline": {"max_segment_s": 1e6}}, "pipeline.max_segment_s: must be 0.1..3600"),
    (
        "pipeline.smoother_budget_mb",
        {"pipeline": {"smoother_budget_mb": 0.01}},
        "pipeline.smoother_budget_mb: must be 0.1..4096 (got 0.01)",
    ),
    (
        "pipeline.smoother_budget_mb",
        {"pipeline": {"smoother_budget_mb": 1e9}},
        "pipeline.smoother_budget_mb: must be 0.1..4096",
    ),
    (
        "pipeline.bias_walk_mps2",
        {"pipeline": {"bias_walk_mps2": 0}},
        "pipeline.bias_walk_mps2: must be 1e-09..1 (got 0)",
    ),
    ("pipeline.node_timeout_s", {"pipeline": {"node_timeout_s": -INF}}, "pipeline.node_timeout_s: must be finite"),
    ("pipeline.node_timeout_s", {"pipeline": {"node_timeout_s": 0.01}}, "pipeline.node_timeout_s: must be 2..3600"),
    (
        "nodes.default.counts_per_g",
        {"nodes": {"default": {"counts_per_g": [1, 2]}}},
        "nodes.default.counts_per_g: must be a number or a list of 3 numbers",
    ),
    (
        "nodes.default.counts_per_g",
        {"nodes": {"default": {"counts_per_g": 0}}},
        "nodes.default.counts_per_g: must be 0.001..1000000 (got 0)",
    ),
    (
        "nodes.default.counts_per_g",
        {"nodes": {"default": {"counts_per_g": [1, 1, NAN]}}},
        "nodes.default.counts_per_g: must be finite",
    ),
    (
        "nodes.default.zero_g_counts",
        {"nodes": {"default": {"zero_g_counts": INF}}},
        "nodes.default.zero_g_counts: must be finite",
    ),
    (
        "nodes.default.zero_g_counts",
        {"nodes": {"default": {"zero_g_counts": "512"}}},
        "nodes.default.zero_g_counts: must be int or float or list (got str)",
    ),
    ("nodes.N", {"nodes": {"200": {}}}, "nodes.200: node tables are 'default' or a node id 1..127"),
    ("nodes.N", {"nodes": {"\u00b2": {}}}, "nodes.\u00b2: node tables are 'default' or a node id 1..127"),
    ("nodes.N", {"nodes": {"5": {"gain": 2}}}, "nodes.5.gain: unknown key"),
    (
        "nodes.N.counts_per_g",
        {"nodes": {"5": {"counts_per_g": [210.0, -1, 200]}}},
        "nodes.5.counts_per_g: must be 0.001..1000000 (got -1)",
    ),
    (
        "nodes.N.zero_g_counts",
        {"nodes": {"7": {"zero_g_counts": [0, 0, 2e6]}}},
        "nodes.7.zero_g_counts: must be -1000000..1000000 (got 2000000)",
    ),
    ("sources", {"sources": {"type": "can"}}, "sources: must be list (got dict)"),
    ("sources", {"sources": [1]}, "sources[0]: must be a table"),
    ("sources[].type", {"sources": [{}]}, "sources[0].type: missing (can or uart)"),
    ("sources[].type", {"sources": [{"type": "x"}]}, "sources[0].type: must be 'can' or 'uart'"),
    (
        "sources[].name",
        {"sources": [{"type": "can", "name": "a"}, {"type": "can", "name": "a"}]},
        "sources[1].name: duplicate source name 'a'",
    ),
    ("sources[].name", _can(name="my bus"), "sources[0].name: must be 1..64 printable characters without spaces"),
    ("sources[].name", _can(name=""), "sources[0].name: must be 1..64 printable characters without spaces"),
    ("sources[].interface", _can(interface="udp_multicast"), "sources[0].interface: udp_multicast is not supported"),
    ("sources[].interface", _can(interface="nosuch"), "sources[0].interface: unknown python-can interface 'nosuch'"),
    ("sources[].channel", _can(channel=[1]), "sources[0].channel: must be str or int (got list)"),
    ("sources[].channel", _can(channel="can\0"), "sources[0].channel: must not contain NUL"),
    ("sources[].bitrate", _can(bitrate=0), "sources[0].bitrate: must be 1..8000000 (got 0)"),
    ("sources[].bitrate", _can(bitrate=10**9), "sources[0].bitrate: must be 1..8000000 (got 1000000000)"),
    ("sources[].options", _can(options="fast"), "sources[0].options: must be dict (got str)"),
    ("sources[].options", _can(options={"channel": "y"}), "sources[0].options.channel: set channel beside options"),
    ("sources[].options", _can(options={"bitrate": 1}), "sources[0].options.bitrate: set bitrate beside options"),
    (
        "sources[].options",
        _can(options={"reader": "loop"}),
        'sources[0].options.reader: only for interface = "socketcand" or "slcan"',
    ),
    (
        "sources[].options",
        _can(interface="socketcand", options={"reader": "thread"}),
        "sources[0].options.reader: must be one of 'loop', 'notifier' (got 'thread')",
    ),
    (
        "sources[].port",
        {"sources": [{"type": "uart"}]},
        "sources[0].port: missing (a device path or socket://host:port)",
    ),
    ("sources[].port", _uart(port="socket://127.0.0.1"), "sources[0].port: socket:// URLs need host and port"),
    ("sources[].port", _uart(port="socket://127.0.0.1:0"), "sources[0].port: the port must be 1..65535 (got 0)"),
    ("sources[].port", _uart(port="socket://127.0.0.1:99999"), "sources[0].port: the port must be 1..65535"),
    ("sources[].port", _uart(port="/dev/tty\0"), "sources[0].port: must not contain NUL"),
    ("sources[].baudrate", _uart(baudrate=0), "sources[0].baudrate: must be 50..12000000 (got 0)"),
    ("sources[].baudrate", _uart(baudrate=10**8), "sources[0].baudrate: must be 50..12000000 (got 100000000)"),
    ("sources[0].speed", _can(speed=1), "sources[0].speed: unknown key"),
    ("sources[].nodes", _can(nodes=[0]), "sources[0].nodes: must list node ids 1..127"),
    ("sources[].nodes", _uart(nodes=[]), "sources[0].nodes: must list node ids 1..127"),
    ("sources[].nodes", _can(nodes=[3], options={"can_filters": []}), "nodes sets the filters"),
    ("bridge.id", {"bridge": {"id": "a/b"}}, "bridge.id: must be 1..64 characters"),
    ("bridge.claims", {"bridge": {"claims": 1}}, "bridge.claims: must be bool"),
    ("mqtt.urls", {"mqtt": {"urls": []}}, "mqtt.urls: must list at least one URL"),
    ("mqtt.urls", {"mqtt": {"urls": ["mqtt://a", 5]}}, "mqtt.urls[1]: must be str"),
    ("mqtt.urls", {"mqtt": {"urls": ["mqtt://a", "mqtts://b"]}}, "mqtt.urls[1]: every URL must be mqtt://"),
    ("mqtt.urls", {"mqtt": {"urls": ["mqtt://a", "mqtt://u:p@b"]}}, "mqtt.urls[1]: credentials go in the first"),
    ("mqtt.urls", {"mqtt": {"urls": ["mqtt://a", "mqtt://b:0"]}}, "mqtt.urls[1]: the port must be 1..65535"),
    ("mqtt.urls", {"mqtt": {"urls": ["mqtt://a"], "url": "mqtt://b"}}, "mqtt.urls: give url or urls, not both"),
    ("mqtt.message_expiry_s", {"mqtt": {"message_expiry_s": -1}}, "mqtt.message_expiry_s: must be 0 (off) or"),
    (
        "mqtt.message_expiry_s",
        {"mqtt": {"message_expiry_s": 5, "protocol": "3.1.1"}},
        'mqtt.message_expiry_s: needs mqtt.protocol = "5"',
    ),
    ("record", {"record": "x.log"}, "record: must be a table"),
    ("record.path", {"record": {}}, "record.path: missing"),
    ("record.mcap", {"record": {"mcap": "x.log"}}, "record.mcap: must end in .mcap"),
    ("record.mcap", {"record": {"mcap": 1}}, "record.mcap: must be str (got int)"),
    ("web", {"web": 1}, "web: must be a table"),
    ("web.enabled", {"web": {"enabled": "yes"}}, "web.enabled: must be bool (got str)"),
    ("web.host", {"web": {"host": "a b"}}, "web.host: must be a host name or an IP address"),
    ("web.port", {"web": {"port": 0}}, "web.port: must be 1..65535 (got 0)"),
    ("web.max_clients", {"web": {"max_clients": 0}}, "web.max_clients: must be 1..10000 (got 0)"),
    ("web.allowed_hosts", {"web": {"allowed_hosts": ["ok", "x/y"]}}, "web.allowed_hosts: 'x/y' is not a host name"),
    ("web.surprise", {"web": {"surprise": 1}}, "web.surprise: unknown key"),
    ("foxglove", {"foxglove": []}, "foxglove: must be a table"),
    ("foxglove.enabled", {"foxglove": {"enabled": 1}}, "foxglove.enabled: must be bool (got int)"),
    ("foxglove.host", {"foxglove": {"host": ""}}, "foxglove.host: must be a host name or an IP address"),
    ("foxglove.port", {"foxglove": {"port": 70000}}, "foxglove.port: must be 1..65535 (got 70000)"),
    ("record.path", {"record": {"path": "x.txt"}}, "record.path: must end in .log, .asc, .blf or .csv"),
    (
        "record.max_bytes",
        {"record": {"path": "x.log", "max_bytes": 1}},
        "record.max_bytes: must be 0 (off) or 1000000..1000000000000 (got 1)",
    ),
    ("record.max_bytes", {"record": {"path": "x.log", "max_bytes": -1}}, "record.max_bytes: must be 0 (off) or"),
    (
        "record.max_seconds",
        {"record": {"path": "x.log", "max_seconds": 0.5}},
        "record.max_seconds: must be 0 (off) or 1..31536000 (got 0.5)",
    ),
    ("record.max_seconds", {"record": {"path": "x.log", "max_seconds": NAN}}, "record.max_seconds: must be finite"),
]


@pytest.mark.parametrize(("key", "data", "message"), ROWS, ids=[f"{r[0]}:{i}" for i, r in enumerate(ROWS)])
def test_bad_values_name_the_key(key: str, data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_mod.parse(data)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


#: config keys that are not a dataclass field of the same name
KEYS_OF_FIELD = {
    "mqtt.host": ["mqtt.url"], "mqtt.port": ["mqtt.url"], "mqtt.tls": ["mqtt.url"],
    "mqtt.password": ["mqtt.password", "mqtt.password_env", "mqtt.password_file"],
    "bridge.sources": ["sources"], "bridge.mqtt": ["mqtt"], "bridge.commands": ["commands"],
    "bridge.pipeline": ["pipeline"], "bridge.default_analog": [], "bridge.node_analog": ["nodes.N"],
    "bridge.record": ["record"], "bridge.web": ["web"], "bridge.foxglove": ["foxglove"], "bridge.mcap": ["record.mcap"],
    "bridge.homeassistant": ["homeassistant"],
    "bridge.geodetic": ["nodes.N.geodetic"],  # its own keys: tests/bridge/gps/test_gps_config.py
    "bridge.legacy_state_dir": [],  # not a key: where state_dir was by default before 0.3
    "bridge.deprecations": [],  # not a key: the old key names the file used (config.RENAMED)
    "mqtt.alternates": ["mqtt.urls"], "mqtt.bridge_id": ["bridge.id"], "mqtt.claims": ["bridge.claims"],
    "pipeline.estimator": ["pipeline.rest_detector"],  # the [estimator] section's; rest_detector is its old key
}  # fmt: skip
SECTIONS = {
    config_mod.Config: ["bridge"], config_mod.MqttConfig: ["mqtt"], config_mod.CommandsConfig: ["commands"],
    config_mod.PipelineConfig: ["pipeline"], config_mod.SourceConfig: ["sources[]"],
    config_mod.RecordConfig: ["record"], config_mod.AnalogConfig: ["nodes.default", "nodes.N"],
    config_mod.WebConfig: ["web"], config_mod.FoxgloveConfig: ["foxglove"], config_mod.EstimatorConfig: ["estimator"],
    config_mod.HomeAssistantConfig: ["homeassistant"],
}  # fmt: skip


def _config_keys() -> set[str]:
    keys = set()
    for cls, sections in SECTIONS.items():
        for f in dataclasses.fields(cls):
            for section in sections:
                keys.update(KEYS_OF_FIELD.get(f"{section}.{f.name}", [f"{section}.{f.name}"]))
    return keys


def test_rows_cover_every_key() -> None:
    covered = {key for key, _, _ in ROWS}
    missing = _config_keys() - covered
    assert not missing, f"no row in ROWS for {sorted(missing)}"
    assert {k.split(" ")[0] for k in config_mod.RANGES} <= covered  # and every ranged key has a bad value


def test_every_numeric_field_has_a_range() -> None:
    enumerated = {"mqtt.qos"}  # 0, 1 or 2
    numeric = set()
    for cls, sections in SECTIONS.items():
        for f in dataclasses.fields(cls):
            kind = str(f.type)
            if re.search(r"\b(int|float)\b", kind) and not kind.startswith(("tuple[tuple", "frozenset")):
                numeric.update(f"{s}.{f.name}" for s in sections if s != "nodes.default")
    numeric = {"mqtt.url port" if k == "mqtt.port" else k for k in numeric} - enumerated
    assert numeric <= set(config_mod.RANGES), sorted(numeric - set(config_mod.RANGES))
    assert len(numeric) >= 20  # the derivation found the keys (it reads annotations)


def test_example_states_every_range() -> None:
    """Each RANGES entry appears as [range] on its key's line, under its table, in the example."""
    section, lines = "", {}
    for line in (REPO / "config" / "bridge.example.toml").read_text().splitlines():
        if m := re.match(r"#?\s*\[\[?([\w.]+)\]", line):
            section = {"sources": "sources[]"}.get(m[1], re.sub(r"^nodes\.(default|\d+)$", "nodes.N", m[1]))
        elif m := re.match(r"#?\s*(\w+)\s*=", line):
            lines.setdefault(f"{section}.{m[1]}", line)  # the first: [nodes.5] repeats a key
    for key, rng in config_mod.RANGES.items():
        name, _, part = key.partition(" ")
        assert name in lines, f"{key} is not in config/bridge.example.toml"
        assert f"[{part + ' ' if part else ''}{rng}]" in lines[name], (key, str(rng), lines[name])


def test_range_edges_are_accepted() -> None:
    cfg = config_mod.parse({"mqtt": {"url": "mqtt://127.0.0.1:65535", "keepalive_s": 65535},
                            "bridge": {"metrics_port": 1},
                            "record": {"path": "x.log", "max_bytes": 0, "max_seconds": 0},
                            "pipeline": {"rest_window_s": 10.0, "rest_min_s": 5.0}})  # fmt: skip
    assert (cfg.mqtt.port, cfg.mqtt.keepalive_s, cfg.metrics_port) == (65535, 65535, 1)
    assert cfg.record is not None and (cfg.record.max_bytes, cfg.record.max_seconds) == (0, 0.0)
    assert config_mod.parse({"mqtt": {"url": "mqtts://127.0.0.1"}}).mqtt.port == 8883  # no port: the default
    mqtt = config_mod.parse({"mqtt": {"url": "mqtt://a%40b:p%3Aw@127.0.0.1"}}).mqtt
    assert (mqtt.username, mqtt.password) == ("a@b", "p:w")  # userinfo is percent-decoded


def test_a_registered_plugin_interface_is_accepted(tmp_path: pathlib.Path) -> None:
    """A python-can plugin (an entry point in group can.interface) passes; one not registered does not."""
    dist = tmp_path / "site" / "abplug-1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: abplug\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[can.interface]\nabplug = abplug:Bus\n")
    (tmp_path / "site" / "abplug.py").write_text(
        "import can\n\n\nclass Bus(can.BusABC):\n    def __init__(self, channel=None, **kwargs):\n"
        "        super().__init__(channel, **kwargs)\n\n    def send(self, msg, timeout=None):\n        pass\n"
    )
    cfg = tmp_path / "plugin.toml"
    cfg.write_text('[mqtt]\nenabled = false\n[[sources]]\ntype = "can"\ninterface = "abplug"\nchannel = "x"\n')
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), str(REPO)])}
    with_plugin = cli("run", "--config", str(cfg), "--check", env=env)
    assert with_plugin.returncode == 0, with_plugin.stderr
    without = cli("run", "--config", str(cfg), "--check")
    assert without.returncode == 2 and "sources[0].interface: unknown python-can interface 'abplug'" in without.stderr


def test_example_configs_are_valid() -> None:
    for path in (REPO / "config").glob("*.toml"):
        cfg = config_mod.load(path)
        assert cfg.sources


def test_defaults() -> None:
    cfg = config_mod.parse({})
    assert cfg.mqtt.qos == 1 and cfg.mqtt.base_topic == "accelbridge" and cfg.mqtt.publish_rate_hz == 100.0
    assert cfg.pipeline.calibration_s == 1.0
    assert cfg.commands.enabled is False


def test_password_sources(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "pw"
    secret.write_text("s3cret\n")
    assert config_mod.parse({"mqtt": {"password_file": str(secret)}}).mqtt.password == "s3cret"
    monkeypatch.setenv("AB_PW", "envpw")
    cfg = config_mod.parse({"mqtt": {"password_env": "AB_PW", "url": "mqtts://u@h"}})
    assert (cfg.mqtt.password, cfg.mqtt.username, cfg.mqtt.tls, cfg.mqtt.port) == ("envpw", "u", True, 8883)
    assert "envpw" not in repr(cfg)  # never logged
    with pytest.raises(ConfigError, match="only one"):
        config_mod.parse({"mqtt": {"password": "a", "password_env": "AB_PW"}})


@pytest.mark.parametrize(
    ("toml", "expect"),
    [
        ("[mqtt]\nqos = 5\n", "mqtt.qos"),
        ("[mqtt\n", "not valid TOML"),
        ("[pipeline]\nwhat = 1\n", "pipeline.what"),
    ],
)
def test_cli_exits_2_with_one_line(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str], toml: str,
                                   expect: str) -> None:  # fmt: skip
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    for argv in (["run", "--config", str(path)], ["replay", "x.log", "--config", str(path)]):
        result = in_process(capsys, *argv)
        assert result.returncode == 2, result
        assert expect in result.stderr
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


VIRTUAL = '[[sources]]\ntype = "can"\ninterface = "virtual"\nchannel = "ab-test"\n'
NO_BROKER = "[mqtt]\nenabled = false\n"
#: refusals also run as real processes: a decode error of the file, python-can's own config read
#: from $HOME, the record directory's probe
KEEP_SUBPROCESS: Final = (
    b"# caf\xe9\n" + VIRTUAL.encode(),
    NO_BROKER + '[[sources]]\ntype = "can"\nchannel = "x"\n',
    NO_BROKER + '[record]\npath = "blocker/rec/bridge.log"\n' + VIRTUAL,
)


def in_process(capsys: pytest.CaptureFixture[str], *argv: str) -> subprocess.CompletedProcess[str]:
    """`accelbridge ARGV` run by bridge.cli.main in this process (a refusal returns before any
    service starts): what cli() gives, without a Python start-up per case. A few cases stay in
    subprocesses (KEEP_SUBPROCESS), so that the real entry point and exit path are held too."""
    capsys.readouterr()
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's own refusals
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(list(argv), code, out, err)


def _env_without_can_config(home: pathlib.Path) -> dict[str, str]:
    # python-can's own config: CAN_* variables and files under $HOME (cli() runs in the repo)
    return {**{k: v for k, v in os.environ.items() if not k.startswith("CAN_")}, "HOME": str(home)}


@pytest.mark.parametrize(
    ("toml", "expect"),
    [
        (b"# caf\xe9\n" + VIRTUAL.encode(), "not UTF-8 text (byte 5 is 0xe9)"),
        (f'[mqtt]\nurl = "mqtt://127.0.0.1:0"\n{VIRTUAL}', "mqtt.url: the port must be 1..65535 (got 0)"),
        (f'[mqtt]\nbase_topic = "a\\u0000b"\n{VIRTUAL}', "mqtt.base_topic: must not contain NUL"),
        (f"[pipeline]\nrest_window_s = 1e7\n{VIRTUAL}", "pipeline.rest_window_s: must be 0.01..10 (got 10000000)"),
        (f"[pipeline]\nqc = nan\n{VIRTUAL}", "pipeline.qc: must be finite"),
        (VIRTUAL.replace("virtual", "nosuch"), "sources[0].interface: unknown python-can interface 'nosuch'"),
        ('[[sources]]\ntype = "uart"\nport = "socket://127.0.0.1"\n', "sources[0].port: socket:// URLs need host"),
        (NO_BROKER, "no [[sources]]: nothing to bridge"),
        (
            NO_BROKER + '[[sources]]\ntype = "can"\nchannel = "x"\n',
            "sources[0].interface: missing here and in python-can's own config",
        ),
        (NO_BROKER + '[record]\npath = "blocker/rec/bridge.log"\n' + VIRTUAL, "record.path: cannot write in"),
        (NO_BROKER + '[record]\npath = "adir.log"\n' + VIRTUAL, "adir.log exists and is not a file"),
        (
            NO_BROKER + VIRTUAL.replace("virtual", "socketcand") + 'options = { host = "127.0.0.1", port = "x" }\n',
            "sources[0].options.port: the socketcand interface wants int (got str)",
        ),
    ],
)
def test_run_and_check_refuse_alike(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str],
                                    monkeypatch: pytest.MonkeyPatch, toml: str | bytes, expect: str) -> None:  # fmt: skip
    """`run --check` refuses what `run` refuses, with the same line, before connecting anywhere."""
    path = tmp_path / "bad.toml"
    path.write_bytes(toml if isinstance(toml, bytes) else toml.encode())
    (tmp_path / "blocker").write_text("a file where the record directory would go\n")
    (tmp_path / "adir.log").mkdir()
    env = _env_without_can_config(tmp_path)
    subprocess_too = toml in KEEP_SUBPROCESS
    for key in [k for k in os.environ if k.startswith("CAN_")]:
        monkeypatch.delenv(key)
    monkeypatch.setenv("HOME", str(tmp_path))
    lines = []
    for argv in (["run", "--config", str(path), "--check"], ["run", "--config", str(path), "--duration", "30"]):
        result = cli(*argv, env=env) if subprocess_too else in_process(capsys, *argv)
        assert result.returncode == 2, result
        assert expect in result.stderr, result.stderr
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr
        lines.append(result.stderr)
    assert lines[0] == lines[1]


def test_unwritable_state_dir_is_a_warning(tmp_path: pathlib.Path) -> None:
    (tmp_path / "blocker").write_text("")
    path = tmp_path / "bridge.toml"
    path.write_text(f'[bridge]\nstate_dir = "blocker/state"\n{NO_BROKER}{VIRTUAL}')
    result = cli("run", "--config", str(path), "--check")
    assert result.returncode == 0 and "ok" in result.stdout, result
    assert result.stderr.strip().splitlines() == [
        f"accelbridge run: warning: bridge.state_dir: cannot write in {tmp_path}/blocker/state: "
        f"{tmp_path}/blocker is not a directory; calibrations will not survive a restart"]  # fmt: skip


@pytest.mark.parametrize("link", ["dangling", "loop"])
def test_a_state_dir_that_is_a_link_to_nothing_is_a_warning(tmp_path: pathlib.Path, link: str,
                                                            capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """A link to an unmounted disk, or a loop: no directory can be made there, though its parent
    is writable (every calibration would fail to save, and --check said nothing)."""
    (tmp_path / "state").symlink_to(tmp_path / ("mnt/usb/state" if link == "dangling" else "state"))
    path = tmp_path / "bridge.toml"
    path.write_text(f'[bridge]\nstate_dir = "state/cal"\n{NO_BROKER}{VIRTUAL}')
    result = in_process(capsys, "run", "--config", str(path), "--check")
    assert result.returncode == 0 and "ok" in result.stdout, result
    assert result.stderr.strip().splitlines() == [
        f"accelbridge run: warning: bridge.state_dir: cannot write in {tmp_path}/state/cal: "
        f"{tmp_path}/state is a link to no directory; calibrations will not survive a restart"]  # fmt: skip


def test_check_leaves_nothing_behind(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "bridge.toml"
    path.write_text(f'[bridge]\nstate_dir = "a/state"\n[record]\npath = "b/rec/x.log"\n{NO_BROKER}{VIRTUAL}')
    result = cli("run", "--config", str(path), "--check")
    assert result.returncode == 0, result
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bridge.toml"]


def test_an_interface_python_can_cannot_load_is_refused(tmp_path: pathlib.Path) -> None:
    """An interface in python-can's table whose vendor package is missing here would fail every reopen."""
    import importlib

    from can.interfaces import BACKENDS

    def loads(module: str, name: str) -> bool:
        try:
            return hasattr(importlib.import_module(module), name)
        except Exception:  # what can.Bus would meet: ImportError, OSError, AttributeError
            return False

    missing = sorted(i for i, (module, name) in BACKENDS.items() if i != "udp_multicast" and not loads(module, name))
    if not missing:
        pytest.skip("every python-can interface loads on this machine")
    path = tmp_path / "bridge.toml"
    path.write_text(NO_BROKER + VIRTUAL.replace("virtual", missing[0]))
    result = cli("run", "--config", str(path), "--check")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result
    lines = result.stderr.strip().splitlines()  # one line: the backends' import-time warnings are held back
    assert len(lines) == 1, lines
    assert lines[0].startswith(
        f"accelbridge run: error: sources[0].interface: python-can cannot load the {missing[0]} "
    )


def test_non_utf8_password_file(tmp_path: pathlib.Path) -> None:
    secret = tmp_path / "pw"
    secret.write_bytes(b"\xff\xfe")
    with pytest.raises(ConfigError, match=f"mqtt.password_file: {secret} is not UTF-8 text"):
        config_mod.parse({"mqtt": {"password_file": str(secret)}})


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--config", "/nonexistent.toml"],
        ["run"],
        ["nosuch"],
        ["sim", "--node", "0"],
        ["sim", "--scenario", "nosuch", "--transport", "file", "--out", "/tmp/x.log"],
        ["sim", "--transport", "file", "--out", "/tmp/x.txt"],
        [
            "sim",
            "--node",
            "1",
            "--node",
            "2",
            "--adc-trace",
            "/tmp/x.adc",
            "--transport",
            "file",
            "--out",
            "/tmp/x.log",
        ],
        ["sim", "--duration", "1", "--adc-trace", "/nonexistent/x.adc", "--transport", "file", "--out", "/tmp/x.log"],
        ["sim", "--play", "/nonexistent.log"],
        ["sim", "--play", "/nonexistent.log", "--truth", "/tmp/t.csv"],
        ["evaluate", "--set", "nosuch=1", "--rates", "10", "--seeds", "1"],
        ["demo", "--duration", "-1"],
        ["replay", "/nonexistent.log"],
        ["decode", "/nonexistent.log"],
    ],
)
def test_user_mistakes_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    result = cli(*argv) if argv in (["run"], ["nosuch"], ["sim", "--node", "0"]) else in_process(capsys, *argv)
    assert result.returncode == 2, result
    assert "Traceback" not in result.stderr
    assert result.stderr.strip()


def test_check_validates_without_running() -> None:
    result = cli("run", "--config", str(REPO / "config" / "bridge.example.toml"), "--check")
    assert result.returncode == 0 and "ok" in result.stdout


HUGE = 10**400  # what tomllib reads from a 401-digit integer


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"mqtt": {"keepalive_s": HUGE}}, "mqtt.keepalive_s"),  # an int key
        ({"mqtt": {"publish_rate_hz": -HUGE}}, "mqtt.publish_rate_hz"),  # a float key
        ({"nodes": {"default": {"counts_per_g": [1, 2, HUGE]}}}, "nodes.default.counts_per_g[2]"),
        ({"nodes": {"3": {"geodetic": {"lat": 1, "lon": HUGE}}}}, "nodes.3.geodetic.lon"),
        ({"commands": {"nodes": [HUGE]}}, "commands.nodes[0]"),
        (_can(options={"port": HUGE}), "sources[0].options.port"),
        ({"surprise": HUGE}, "surprise"),  # refused as too long before it is refused as unknown
        ({"record": {"path": "x.log", "max_bytes": 2**63}}, "record.max_bytes"),
    ],
)
def test_integers_beyond_64_bits_are_refused_by_key(data: dict, key: str) -> None:
    """TOML integers are 64-bit; a longer one is refused naming its key, never an OverflowError."""
    with pytest.raises(ConfigError) as info:
        config_mod.parse(data)
    assert str(info.value) == f"{key}: integer out of range (TOML integers are 64-bit)"


def test_the_64_bit_edges_reach_the_key_checks() -> None:
    with pytest.raises(ConfigError, match=r"mqtt.keepalive_s: must be 1..65535 \(got 9.22337e\+18\)"):
        config_mod.parse({"mqtt": {"keepalive_s": 2**63 - 1}})
    with pytest.raises(ConfigError, match=r"mqtt.publish_rate_hz: must be 0\.01\.\.100000"):
        config_mod.parse({"mqtt": {"publish_rate_hz": -(2**63)}})


def test_a_huge_integer_in_a_file_exits_2_in_one_line(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "bridge.toml"
    path.write_text(f"[mqtt]\npublish_rate_hz = {'9' * 400}\n{VIRTUAL}")
    result = cli("run", "--config", str(path), "--check")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result
    assert (
        result.stderr.strip()
        == "accelbridge run: error: mqtt.publish_rate_hz: integer out of range (TOML integers are 64-bit)"
    )


@pytest.mark.parametrize(("a", "b"), [("5", "05"), ("7", "007"), ("05", "005")])
def test_two_keys_for_one_node_are_refused(a: str, b: str) -> None:
    data = {"nodes": {a: {"counts_per_g": 200.0}, b: {"counts_per_g": 210.0}}}
    first, second = sorted((a, b))
    with pytest.raises(ConfigError) as info:
        config_mod.parse(data)
    assert str(info.value) == f"nodes.{second}: node {int(a)} is already configured as [nodes.{first}]"
    # one node table under either spelling is still that node
    assert config_mod.parse({"nodes": {b: {"counts_per_g": 210.0}}}).analog(int(a)).counts_per_g == (210.0,) * 3


def test_files_the_config_names_are_never_read_for_ever(tmp_path: pathlib.Path) -> None:
    """A FIFO (open waits for a writer) or a device (reads never end) is refused at once."""
    fifo = tmp_path / "pw.fifo"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match=f"mqtt.password_file: cannot read {fifo}: not a regular file"):
        config_mod.parse({"mqtt": {"password_file": str(fifo)}})
    with pytest.raises(ConfigError, match=f"{fifo}: cannot read: not a regular file"):
        config_mod.load(fifo)
    big = tmp_path / "pw.big"
    big.write_bytes(b"x" * (config_mod.PASSWORD_FILE_MAX + 1))
    with pytest.raises(ConfigError, match=f"cannot read {big}: larger than {config_mod.PASSWORD_FILE_MAX} bytes"):
        config_mod.parse({"mqtt": {"password_file": str(big)}})
    big.write_bytes(b"#" * (config_mod.CONFIG_FILE_MAX + 1))
    with pytest.raises(ConfigError, match=f"{big}: cannot read: larger than"):
        config_mod.load(big)


def test_every_path_is_relative_to_the_config_file(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Files, state, record and device paths resolve against the config file's directory, wherever
    the bridge is started; absolute paths stay as they are."""
    here = tmp_path / "etc"
    here.mkdir()
    for name in ("ca.pem", "client.pem", "client.key"):
        (here / name).write_text("-----\n")
    (here / "pw").write_text("s3cret\n")
    path = here / "bridge.toml"
    path.write_text('[bridge]\nstate_dir = "state"\n'
                    '[mqtt]\nurl = "mqtts://127.0.0.1"\nca_file = "ca.pem"\ncert_file = "client.pem"\n'
                    'key_file = "client.key"\npassword_file = "pw"\n[record]\npath = "rec/x.log"\n'
                    '[[sources]]\ntype = "uart"\nport = "tty-link"\n'
                    '[[sources]]\ntype = "uart"\nport = "/dev/ttyUSB0"\n'
                    '[[sources]]\ntype = "uart"\nport = "socket://127.0.0.1:5555"\n')  # fmt: skip
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = config_mod.load(pathlib.Path("..") / "etc" / "bridge.toml")
    etc = here.resolve()
    assert (cfg.mqtt.ca_file, cfg.mqtt.cert_file, cfg.mqtt.key_file) == tuple(
        str(etc / n) for n in ("ca.pem", "client.pem", "client.key"))  # fmt: skip
    assert cfg.mqtt.password == "s3cret"
    assert (cfg.state_dir, cfg.record and cfg.record.path) == (etc / "state", etc / "rec" / "x.log")
    assert [s.port for s in cfg.sources] == [str(etc / "tty-link"), "/dev/ttyUSB0", "socket://127.0.0.1:5555"]


@pytest.mark.parametrize(
    ("interface", "options", "expect"),
    [
        (
            "socketcand",
            {"host": "127.0.0.1", "port": "x"},
            "sources[0].options.port: the socketcand interface wants int (got str)",
        ),
        ("socketcand", {"host": "127.0.0.1", "port": 0}, "sources[0].options.port: must be 1..65535 (got 0)"),
        (
            "socketcand",
            {"host": 1, "port": 29536},
            "sources[0].options.host: the socketcand interface wants str (got int)",
        ),
        (
            "socketcand",
            {"host": "h", "port": 1, "tcp_tune": "yes"},
            "options.tcp_tune: the socketcand interface wants bool",
        ),
        (
            "slcan",
            {"tty_baudrate": "115200"},
            "sources[0].options.tty_baudrate: the slcan interface wants int (got str)",
        ),
        ("slcan", {"rtscts": 1}, "sources[0].options.rtscts: the slcan interface wants bool (got int)"),
        ("virtual", {"rx_queue_size": 1.5}, "sources[0].options.rx_queue_size: the virtual interface wants int"),
    ],
)
def test_can_options_are_checked_against_the_interface(interface: str, options: dict, expect: str) -> None:
    """can.Bus(**options) with a wrong keyword fails every reopen: --check refuses it first."""
    from bridge.cli.run import preflight

    cfg = config_mod.parse({"mqtt": {"enabled": False}, **_can(interface=interface, options=options)})
    with pytest.raises(ConfigError) as info:
        preflight(cfg, pathlib.Path("bridge.toml"))
    assert expect in str(info.value)
    good = {"socketcand": {"host": "127.0.0.1", "port": 29536, "tcp_tune": True}, "slcan": {"tty_baudrate": 115200},
            "virtual": {"rx_queue_size": 8, "receive_own_messages": True}}[interface]  # fmt: skip
    preflight(config_mod.parse({"mqtt": {"enabled": False}, **_can(interface=interface, options=good)}),
              pathlib.Path("bridge.toml"))  # fmt: skip


@pytest.mark.parametrize(
    ("keys", "expect"),
    [
        ({"channel": ""}, "sources[0].channel: missing: slcan needs a serial device (e.g. /dev/ttyACM0)"),
        ({"channel": None}, "sources[0].channel: missing: slcan needs a serial device (e.g. /dev/ttyACM0)"),
        ({"channel": "/dev/ttyACM0@fast"}, "sources[0].channel: the baud rate after @ must be a whole number"),
        ({"bitrate": 123}, "sources[0].bitrate: slcan has no code for 123 (one of 10000, 20000, 50000"),
        ({"bitrate": 500000, "options": {"btr": "011C"}}, "sources[0].options.btr: give bitrate or btr, not both"),
        (
            {"options": {"listen_onyl": True}},
            "sources[0].options.listen_onyl: the slcan interface takes no such option",
        ),
    ],
)
def test_slcan_mistakes_are_refused_before_opening(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch,
                                                   keys: dict, expect: str) -> None:  # fmt: skip
    """Each would fail every reopen (python-can ignores an unknown keyword: a typo changes nothing)."""
    from bridge.cli.run import preflight

    for key in [k for k in os.environ if k.startswith("CAN_")]:
        monkeypatch.delenv(key)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc to name a channel
    monkeypatch.chdir(tmp_path)
    source = {k: v for k, v in {"channel": "/dev/ttyACM0", **keys}.items() if v is not None}
    table = _can(interface="slcan", **source)
    if "channel" not in source:
        del table["sources"][0]["channel"]
    cfg = config_mod.parse({"mqtt": {"enabled": False}, **table})
    with pytest.raises(ConfigError) as info:
        preflight(cfg, pathlib.Path("bridge.toml"))
    assert expect in str(info.value)
    good = {"channel": "/dev/ttyACM0@921600", "bitrate": 500000,
            "options": {"listen_only": True, "sleep_after_open": 0, "reader": "loop"}}  # fmt: skip
    warnings = preflight(config_mod.parse({"mqtt": {"enabled": False}, **_can(interface="slcan", **good)}),
                         pathlib.Path("bridge.toml"))  # fmt: skip
    assert warnings == ["sources[0].channel: /dev/ttyACM0 does not exist (yet): the source retries until it does"]
