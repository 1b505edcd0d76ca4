"""Configuration: one TOML file, parsed once at start into frozen dataclasses.

Every key is checked here and nowhere else: an unknown key, a wrong type or a value out of
range raises ConfigError naming the key path (`mqtt.qos: must be 0, 1 or 2`). Every numeric key
has a finite range, in RANGES below and beside the key in config/bridge.example.toml. What needs
the machine rather than the file (sources present, record path writable, python-can's own
config) is checked by `bridge.cli.run.preflight`, which `run` and `run --check` share. Nothing deeper
in the bridge reads the environment, except the two places the config points at on purpose
(`mqtt.password_env`, python-can's own config for keys a CAN source leaves out). See
config/bridge.example.toml for every key with its default.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import pathlib
import re
import socket
import stat
import tomllib
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar

from protocol import Opcode, node_from_text

from .errors import ConfigError
from .geodetic_config import GeodeticConfig
from .geodetic_config import parse as parse_geodetic
from .state import user_state_dir
from .tables import Table

T = TypeVar("T")
HOST_COMMANDS: Final = frozenset({"recalibrate"})
COMMAND_NAMES: Final = frozenset(o.name.lower() for o in Opcode) | HOST_COMMANDS


@dataclass(frozen=True, slots=True)
class Range:
    """A closed interval `lo..hi`; with `off`, 0 is allowed too and means "no limit"."""

    lo: float
    hi: float
    off: bool = False

    def problem(self, value: float) -> str | None:
        if (self.off and value == 0) or self.lo <= value <= self.hi:
            return None
        return f"must be {self} (got {_num(value)})"

    def __str__(self) -> str:
        span = f"{_num(self.lo)}..{_num(self.hi)}"
        return f"0 (off) or {span}" if self.off else span


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


#: Every numeric key's range, by key path (`[]` stands for any index, `N` for a node table). The
#: upper bounds are about memory and sense: windows and buffers are allocated up front, so an
#: absurd window would take gigabytes before the first sample. config/bridge.example.toml states
#: each range beside its key, and tests/bridge/test_config.py holds the two equal.
RANGES: Final[dict[str, Range]] = {
    "bridge.metrics_port": Range(1, 65535),
    "bridge.smoother_total_mb": Range(1, 65536),  # all nodes' smoother histories together
    "mqtt.url port": Range(1, 65535),
    "mqtt.keepalive_s": Range(1, 65535),  # MQTT's keep-alive is a 16-bit field
    "mqtt.publish_rate_hz": Range(0.01, 100_000),
    "mqtt.buffer_size": Range(1, 100_000),  # each held estimate costs about 4 kB (docs/decisions/config.md)
    "mqtt.state_interval_s": Range(0.1, 86_400),
    "mqtt.max_packet_size": Range(1024, 268_435_455),  # MQTT's largest remaining length
    "mqtt.incoming_queue": Range(1, 1_000_000),
    "mqtt.message_expiry_s": Range(1, 4_294_967_295, off=True),  # MQTT 5's four-byte interval
    "commands.rate_per_s": Range(0.001, 1000),
    "commands.burst": Range(1, 1000),
    "commands.ack_timeout_s": Range(0.05, 60),
    "homeassistant.rate_hz": Range(0.01, 10),  # Home Assistant records every state change
    "pipeline.calibration_s": Range(0.05, 60),
    "pipeline.calibration_deadline_s": Range(0, 3600),
    "pipeline.start_velocity_sd_mps": Range(0, 1000),
    "pipeline.qc": Range(1e-6, 1e9),  # tools/qc_sweep.py runs 10..1e7 (docs/accuracy.md)
    "pipeline.zupt_sd_mps": Range(1e-6, 10),
    "pipeline.position_sd_m": Range(1e-6, 100),
    "pipeline.rest_window_s": Range(0.01, 10),
    "pipeline.rest_min_s": Range(0.005, 60),
    "pipeline.rest_accel_mps2": Range(1e-4, 10),
    "pipeline.rest_var_factor": Range(1, 10_000),
    "pipeline.max_segment_s": Range(0.1, 3600),
    "pipeline.smoother_budget_mb": Range(0.1, 4096),  # per node (docs/decisions/pipeline.md, "Smoother memory")
    "pipeline.bias_walk_mps2": Range(1e-9, 1),
    "pipeline.node_timeout_s": Range(2, 3600),  # at least two of the heartbeats SPEC.md sends each second
    # the rest policy (presets handheld and foot; bridge/pipeline/policy.py says what each does)
    "estimator.window_s": Range(0.005, 1),
    "estimator.tremor_mg": Range(0, 500),
    "estimator.min_rest_s": Range(0.005, 10),
    "estimator.gamma": Range(1, 1000),
    "estimator.exit_factor": Range(1, 100),
    "estimator.long_window_s": Range(0.01, 10),
    "estimator.max_back_s": Range(0, 60),
    "estimator.max_back_samples": Range(1, 100_000),  # held per node at rest (24 B a sample)
    "estimator.long_floor_mps2": Range(0, 10),
    "estimator.vector_sd": Range(0.1, 1000),
    "estimator.max_level": Range(1, 10_000),
    "estimator.learn_weight": Range(0, 1),
    "estimator.max_spread": Range(1, 10_000),
    "estimator.gate_chi2": Range(0.1, 1e6),
    "estimator.gate_floor_mps": Range(0, 10),
    "estimator.max_tilt_deg": Range(0, 90),
    "estimator.tilt_rate_dps": Range(0, 1000),
    "estimator.brisk_mps2": Range(0, 100),
    "estimator.recover_s": Range(0.1, 3600),
    "estimator.recover_run_s": Range(0.01, 60),
    "estimator.still_s": Range(0.01, 60),
    "estimator.still_sd": Range(0.1, 1000),
    "estimator.gravity_resolution_mps2": Range(0, 100),
    "estimator.rest_memory_s": Range(0.1, 3600),
    "estimator.revise_s": Range(0, 600),
    "estimator.relevel_model": Range(0, 10),
    "estimator.relevel_lag_s": Range(0, 10),
    "estimator.gravity_sd_mps2": Range(0, 10),
    "estimator.qc_std": Range(1e-9, 1e9),
    "estimator.correction_share": Range(0, 10),
    "nodes.N.counts_per_g": Range(0.001, 1e6),
    "nodes.N.zero_g_counts": Range(-1e6, 1e6),
    "sources[].bitrate": Range(1, 8_000_000),  # CAN FD data phases reach 8 Mbit/s
    "sources[].baudrate": Range(50, 12_000_000),
    "sources[].port port": Range(1, 65535),  # socket://host:port
    "record.max_bytes": Range(1_000_000, 1e12, off=True),  # smaller would rotate every few frames
    "record.max_seconds": Range(1, 31_536_000, off=True),  # up to a year
    "web.port": Range(1, 65535),
    "web.max_clients": Range(1, 10_000),  # each holds a socket and a small queue of updates
    "foxglove.port": Range(1, 65535),
}


def _in(key: str) -> Callable[[Any], str | None]:
    return RANGES[key].problem


#: the longest tail the bridge appends to mqtt.base_topic: "/+/cmd/" + the longest command name
TOPIC_TAIL_MAX: Final = len("/+/cmd/") + max(len(n) for n in COMMAND_NAMES)
MQTT_STRING_MAX: Final = 65535  # bytes of UTF-8 in an MQTT string (a 16-bit length prefix)


def _mqtt_string(v: str) -> str | None:
    """MQTT 3.1.1 section 1.5.3: UTF-8, no U+0000; control characters are refused here too."""
    if "\0" in v:
        return "must not contain NUL (MQTT strings never hold U+0000)"
    if any(ord(c) < 0x20 or 0x7F <= ord(c) <= 0x9F for c in v):
        bad = next(c for c in v if ord(c) < 0x20 or 0x7F <= ord(c) <= 0x9F)
        return f"must not contain control characters (U+{ord(bad):04X})"
    try:
        size = len(v.encode("utf-8"))
    except UnicodeEncodeError:
        return "must be valid UTF-8"
    return None if size <= MQTT_STRING_MAX else f"must be at most {MQTT_STRING_MAX} bytes of UTF-8"


def topic_problem(v: str, *, tail: int = TOPIC_TAIL_MAX) -> str | None:
    """Why `v` cannot start an MQTT topic name the bridge publishes and subscribes under, or None."""
    if not v:
        return "must not be empty"
    if (problem := _mqtt_string(v)) is not None:
        return problem
    if set(v) & set("+#"):
        return "must not contain the wildcards + or #"
    if v.startswith("$"):
        return "must not start with $ (broker topics; + and # never match them)"
    if v.endswith("/"):
        return "must not end with /"
    limit = MQTT_STRING_MAX - tail
    return None if len(v.encode("utf-8")) <= limit else f"must be at most {limit} bytes of UTF-8"


@dataclass(frozen=True, slots=True)
class AnalogConfig:
    """How counts become g for one node: `g = (count - zero_g_counts) / counts_per_g`."""

    counts_per_g: tuple[float, float, float] = (204.8, 204.8, 204.8)
    zero_g_counts: tuple[float, float, float] = (512.0, 512.0, 512.0)


log = logging.getLogger("accelbridge.config")
#: estimator.preset's values: the presets of the one estimator (docs/decisions/one-estimator.md).
#: handheld and foot run the rest policy (bridge/pipeline/policy.py), still the moving window
#: (the [pipeline] rest_* keys) with the learnt bias
PRESETS: Final = ("handheld", "foot", "still")
DEFAULT_PRESET: Final = "handheld"
#: pipeline.rest_detector's values, kept as aliases of the presets (with a warning)
REST_DETECTOR_ALIASES: Final = {"window": "still", "zupt": "handheld", "zupt-foot": "foot"}


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """`[estimator]`: the preset, and the rest policy's tunables (None: the preset's value;
    bridge/pipeline/policy.py's ZuptConfig documents each). The still preset reads none of them."""

    preset: str = DEFAULT_PRESET
    window_s: float | None = None
    tremor_mg: float | None = None
    min_rest_s: float | None = None
    gamma: float | None = None
    exit_factor: float | None = None
    long_window_s: float | None = None
    max_back_s: float | None = None
    max_back_samples: int | None = None
    long_floor_mps2: float | None = None
    vector_sd: float | None = None
    max_level: float | None = None
    learn_weight: float | None = None
    max_spread: float | None = None
    gate: bool | None = None
    gate_chi2: float | None = None
    gate_floor_mps: float | None = None
    max_tilt_deg: float | None = None
    tilt_rate_dps: float | None = None
    brisk_mps2: float | None = None
    recover_s: float | None = None
    recover_run_s: float | None = None
    still_s: float | None = None
    still_sd: float | None = None
    gravity_resolution_mps2: float | None = None
    rest_memory_s: float | None = None
    revise_s: float | None = None
    relevel_model: float | None = None
    relevel_lag_s: float | None = None
    gravity_sd_mps2: float | None = None
    qc_std: float | None = None
    correction_share: float | None = None

    def overrides(self) -> dict[str, Any]:
        """The tunables set, by name (ZuptConfig's field names)."""
        return {name: getattr(self, name) for name in EstimatorConfig.__dataclass_fields__
                if name != "preset" and getattr(self, name) is not None}  # fmt: skip


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    calibration_s: float = 1.0
    #: a node moving at start-up waits this long for a rest before its calibration is taken anyway
    calibration_deadline_s: float = 10.0
    #: the velocity sd a raw node's filter starts with, until its first rest: a start cannot be known
    #: to be at rest (constant velocity reads as rest). 0: taken as at rest, the filter starting
    #: after the start-up calibration instead of at its first sample
    start_velocity_sd_mps: float = 10.0
    #: white-noise jerk spectral density, (m/s^3)^2/Hz; docs/journal/2026-12-accuracy.md ("What the estimator does") says why 10
    qc: float = 10.0
    zupt_sd_mps: float = 0.002
    position_sd_m: float = 0.01  # measurement sd of a position-mode node's on-board position
    rest_window_s: float = 0.25
    rest_min_s: float = 0.3
    rest_accel_mps2: float = 0.05  # |mean acceleration| below this (gentle moves peak near 0.1)
    rest_var_factor: float = 6.0  # ...and variance below this many times the calibration noise
    #: the raw-mode estimator's preset and tunables: the `[estimator]` section (the old
    #: `pipeline.rest_detector` key is an alias of its preset)
    estimator: EstimatorConfig = EstimatorConfig()
    smoothing: bool = True
    max_segment_s: float = (
        120.0  # the smoother looks back at most this far: longer segments are smoothed over their newest part
    )
    #: the smoother's history per node, MB (1e6 bytes), 0.1 to 4096: it caps a segment's length in samples too
    smoother_budget_mb: float = 16.0
    bias_walk_mps2: float = 0.001  # accelerometer bias random walk, m/s^2 per sqrt(s), re-estimated at rests
    node_timeout_s: float = 3.0

    @property
    def preset(self) -> str:
        """The raw-mode estimator's preset (PRESETS)."""
        return self.estimator.preset


@dataclass(frozen=True, slots=True)
class MqttConfig:
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = 1883
    tls: bool = False
    base_topic: str = "accelbridge"
    client_id: str = ""
    qos: int = 1
    username: str | None = None
    password: str | None = field(default=None, repr=False)  # never logged
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    keepalive_s: int = 30
    publish_rate_hz: float = 100.0
    buffer_size: int = 10000
    state_interval_s: float = 5.0
    protocol: str = "5"  # "5" or "3.1.1"; never a silent fallback from one to the other
    max_packet_size: int = 65536  # MQTT 5 CONNECT Maximum Packet Size: the broker sends nothing bigger
    incoming_queue: int = 1024  # received messages waiting for the bridge; oldest dropped (counted)
    #: brokers to fail over to, in turn, after (host, port): the same TLS, credentials and protocol
    alternates: tuple[tuple[str, int], ...] = ()
    #: MQTT 5 Message Expiry Interval on positions, s; 0: none (a late subscriber gets what is queued)
    message_expiry_s: int = 0
    #: the bridge's id (bridge.id; default the host name): its own state topic and node claims
    bridge_id: str = ""
    #: claim nodes across bridges under one base topic (bridge.claims; bridge/sinks/claims.py)
    claims: bool = False

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    @property
    def brokers(self) -> tuple[tuple[str, int], ...]:
        """Every broker, in the order they are tried: mqtt.urls (or mqtt.url) as given."""
        return ((self.host, self.port), *self.alternates)


@dataclass(frozen=True, slots=True)
class CommandsConfig:
    enabled: bool = False
    allow: frozenset[str] = frozenset({"start", "stop", "request_status"})
    nodes: frozenset[int] = frozenset()  # empty: every node
    rate_per_s: float = 2.0
    burst: int = 5
    fixes: bool = False  # accept external position fixes on <base>/<node>/fix
    ack_timeout_s: float = 2.0  # a command's answer (bridge/core/acks.py) says "timeout" after this


@dataclass(frozen=True, slots=True)
class HomeAssistantConfig:
    """Home Assistant MQTT discovery (bridge/sinks/homeassistant.py; docs/home-assistant.md)."""

    enabled: bool = False
    discovery_prefix: str = "homeassistant"
    #: the nodes this bridge announces; empty: every node it hears, and none is ever removed.
    #: A node that leaves the list has its entities removed at the next connect.
    nodes: frozenset[int] = frozenset()
    rate_hz: float = 1.0  # the entities' state topic (<base>/<node>/ha): at most this often per node


EVENT_LOOPS: Final = ("auto", "asyncio", "uvloop")
#: `options.reader` of a socketcand or slcan source: on the event loop (bridge/sources/socketcand_loop.py,
#: slcan_loop.py), or python-can's Notifier thread (on bridge/sources/socketcand.py's bus; python-can's slcanBus)
SOCKETCAND_READERS: Final = ("loop", "notifier")
READER_INTERFACES: Final = ("socketcand", "slcan")


@dataclass(frozen=True, slots=True)
class SourceConfig:
    type: str  # "can" or "uart"
    name: str
    # can
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    options: tuple[tuple[str, Any], ...] = ()
    # uart
    port: str | None = None
    baudrate: int = 115200
    #: the nodes this source is limited to (empty: every node); a CAN bus also gets them as can_filters
    nodes: frozenset[int] = frozenset()


@dataclass(frozen=True, slots=True)
class RecordConfig:
    path: pathlib.Path
    max_bytes: int = 0
    max_seconds: float = 0.0


@dataclass(frozen=True, slots=True)
class WebConfig:
    """The live page and its WebSocket feed (bridge/sinks/web.py; docs/web.md)."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 8080
    max_clients: int = 64
    #: Host header names accepted besides the bound address (and, on loopback, localhost): what a
    #: browser on another machine calls this one once `host` is widened
    allowed_hosts: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class FoxgloveConfig:
    """The Foxglove WebSocket server (bridge/sinks/foxglove.py; docs/foxglove.md)."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 8765


@dataclass(frozen=True, slots=True)
class Config:
    sources: tuple[SourceConfig, ...] = ()
    mqtt: MqttConfig = MqttConfig()
    commands: CommandsConfig = CommandsConfig()
    pipeline: PipelineConfig = PipelineConfig()
    default_analog: AnalogConfig = AnalogConfig()
    node_analog: tuple[tuple[int, AnalogConfig], ...] = ()
    state_dir: pathlib.Path = pathlib.Path(".accelbridge-state")
    #: where versions before 0.3 kept state when `bridge.state_dir` is not set (beside the config
    #: file); None when the config sets it. bridge/state.py moves what it finds there to state_dir.
    legacy_state_dir: pathlib.Path | None = None
    #: one line per old key this file used that was accepted under its new name (RENAMED): `run`
    #: logs them and `run --check` prints them as warnings
    deprecations: tuple[str, ...] = ()
    record: RecordConfig | None = None
    log_level: str = "info"
    log_format: str = "text"
    metrics_port: int | None = None
    smoother_total_mb: float = 256.0  # all nodes' smoother histories, MB, 1 to 65536 (decisions/pipeline.md)
    #: the event loop `run` serves on: asyncio's, uvloop's, or uvloop's where installed (auto)
    #: (docs/decisions/loop-native-links.md says why asyncio's is the default)
    event_loop: str = "asyncio"
    geodetic: GeodeticConfig | None = None  # nodes with a geodetic frame (bridge/geodetic_config.py), or None
    web: WebConfig = WebConfig()
    foxglove: FoxgloveConfig = FoxgloveConfig()
    mcap: pathlib.Path | None = None  # [record] mcap: the Foxglove channels written to this MCAP file
    homeassistant: HomeAssistantConfig = HomeAssistantConfig()

    def analog(self, node: int) -> AnalogConfig:
        return dict(self.node_analog).get(node, self.default_analog)


# --- a small checked reader for nested tables ----------------------------------------------


def _positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def _triple(table: Table, name: str, default: tuple[float, float, float]) -> tuple[float, float, float]:
    value = table.get(name, (int, float, list), default)
    if isinstance(value, tuple):
        return value
    if isinstance(value, (int, float)):
        return (float(value),) * 3
    if len(value) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise ConfigError(f"{table.key(name)}: must be a number or a list of 3 numbers")
    return tuple(float(v) for v in value)


def _analog(table: Table, base: AnalogConfig) -> AnalogConfig:
    cpg = _triple(table, "counts_per_g", base.counts_per_g)
    zero = _triple(table, "zero_g_counts", base.zero_g_counts)
    for name, values in (("counts_per_g", cpg), ("zero_g_counts", zero)):
        for v in values:
            if not math.isfinite(v):
                raise ConfigError(f"{table.key(name)}: must be finite")
            if (problem := RANGES[f"nodes.N.{name}"].problem(v)) is not None:
                raise ConfigError(f"{table.key(name)}: {problem}")
    table.used.add("geodetic")  # [nodes.N.geodetic]: parsed by bridge/geodetic_config.py
    table.done()
    return AnalogConfig(cpg, zero)


#: bytes read from a file the config names at most: /dev/zero or a FIFO must not hang `--check`
CONFIG_FILE_MAX: Final = 1 << 20
#: a password is an MQTT string: at most 65535 bytes of UTF-8, plus a line end and some slack
PASSWORD_FILE_MAX: Final = MQTT_STRING_MAX + 16


def read_regular(path: pathlib.Path, limit: int) -> bytes:
    """The bytes of a regular file of at most `limit` bytes; OSError otherwise.

    Opened without blocking (a FIFO's open waits for a writer) and checked on the open
    descriptor, so a device, a FIFO or a file swapped in between is refused, not read for ever."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR))
        if not stat.S_ISREG(info.st_mode):
            raise OSError(errno.EINVAL, "not a regular file (a device or a FIFO would never end)")
        data = f.read(limit + 1)
    if len(data) > limit:
        raise OSError(errno.EFBIG, f"larger than {limit} bytes")
    return data


def _secret(t: Table, base_dir: pathlib.Path) -> str | None:
    password = t.get("password", str, None)
    env = t.get("password_env", str, None)
    path = t.get("password_file", str, None)
    given = [k for k, v in (("password", password), ("password_env", env), ("password_file", path)) if v]
    if len(given) > 1:
        raise ConfigError(f"{t.key(given[1])}: give only one of password, password_env, password_file")
    key, secret = "password", password
    if env:
        if env not in os.environ:
            raise ConfigError(f"{t.key('password_env')}: environment variable {env} is not set")
        key, secret = "password_env", os.environ[env]
    elif path:
        key = "password_file"
        try:
            secret = read_regular(base_dir / path, PASSWORD_FILE_MAX).decode("utf-8").strip()
        except OSError as exc:
            raise ConfigError(f"{t.key('password_file')}: cannot read {base_dir / path}: {exc.strerror}") from exc
        except UnicodeDecodeError:
            raise ConfigError(f"{t.key('password_file')}: {base_dir / path} is not UTF-8 text") from None
    if secret is not None and len(secret.encode("utf-8", "surrogatepass")) > MQTT_STRING_MAX:
        raise ConfigError(f"{t.key(key)}: must be at most {MQTT_STRING_MAX} bytes")  # never the value itself
    return secret


def _broker_url(key: str, url: str) -> urllib.parse.SplitResult:
    parsed = urllib.parse.urlsplit(url)
    if parsed.scheme not in ("mqtt", "mqtts") or not parsed.hostname or parsed.path.strip("/") or parsed.query:
        raise ConfigError(f"{key}: must look like mqtt://host:port or mqtts://host:port")
    # a name, an IPv4 or an IPv6 address (with a zone); not resolved here: connecting does that
    if not re.fullmatch(r"[A-Za-z0-9._-]+|[0-9A-Fa-f.]*:[0-9A-Fa-f:.]*(%[A-Za-z0-9._-]+)?", parsed.hostname):
        raise ConfigError(f"{key}: {parsed.hostname!r} is not a host name or address")
    return parsed


def _alternates(t: Table, first: urllib.parse.SplitResult) -> tuple[tuple[str, int], ...]:
    """mqtt.urls after its first: every one with the first's scheme and no credentials of its own
    (one TLS setting and one login for all, so that a failover never changes what is trusted)."""
    out = []
    for i, url in enumerate(t.get("urls", list, [])[1:], start=1):
        key = f"{t.key('urls')}[{i}]"
        if not isinstance(url, str):
            raise ConfigError(f"{key}: must be str (got {type(url).__name__})")
        parsed = _broker_url(key, url)
        if parsed.scheme != first.scheme:
            raise ConfigError(f"{key}: every URL must be {first.scheme}:// as the first is")
        if parsed.username or parsed.password:
            raise ConfigError(f"{key}: credentials go in the first URL or username/password keys only")
        port = _url_port(key, parsed, "mqtt.url port")
        assert parsed.hostname is not None  # (_broker_url)
        out.append((parsed.hostname, port if port is not None else (8883 if parsed.scheme == "mqtts" else 1883)))
    return tuple(out)


def _mqtt(t: Table, base_dir: pathlib.Path, bridge_id: str = "", explicit_id: bool = False,
          claims: bool = False) -> MqttConfig:  # fmt: skip
    d = MqttConfig()
    if "url" in t.data and "urls" in t.data:
        raise ConfigError(f"{t.key('urls')}: give url or urls, not both")
    urls = t.get("urls", list, [], lambda v: None if v else "must list at least one URL")
    url_key = f"{t.key('urls')}[0]" if urls else t.key("url")
    url = urls[0] if urls else t.get("url", str, d.url)
    if not isinstance(url, str):
        raise ConfigError(f"{url_key}: must be str (got {type(url).__name__})")
    parsed = _broker_url(url_key, url)
    assert parsed.hostname is not None  # (_broker_url)
    tls = parsed.scheme == "mqtts"
    port = _url_port(url_key, parsed, "mqtt.url port")
    alternates = _alternates(t, parsed) if urls else ()
    # an id given in the config names one bridge: its client id is the id (a second process with it
    # takes the session, which the broker reports); the default host name gets the pid too
    own_id = (
        f"accelbridge-{bridge_id}" if explicit_id else f"accelbridge-{bridge_id or socket.gethostname()}-{os.getpid()}"
    )
    qos = t.get("qos", int, d.qos, lambda v: None if v in (0, 1, 2) else "must be 0, 1 or 2")
    base = t.get("base_topic", str, d.base_topic, topic_problem)
    # userinfo in a URL is percent-encoded (mqtt://user%40site:p%3Aw@host)
    url_user = urllib.parse.unquote(parsed.username or "") or None
    url_password = urllib.parse.unquote(parsed.password or "") or None
    cfg = MqttConfig(
        enabled=t.get("enabled", bool, d.enabled),
        host=parsed.hostname,
        port=port if port is not None else (8883 if tls else 1883),
        tls=tls,
        base_topic=base,
        client_id=t.get("client_id", str, "", _mqtt_string) or own_id,
        qos=qos,
        username=t.get("username", str, url_user, _mqtt_string),
        password=_secret(t, base_dir) or url_password,
        ca_file=_path_key(t, "ca_file", base_dir),
        cert_file=_path_key(t, "cert_file", base_dir),
        key_file=_path_key(t, "key_file", base_dir),
        keepalive_s=t.get("keepalive_s", int, d.keepalive_s, _in("mqtt.keepalive_s")),
        publish_rate_hz=t.get("publish_rate_hz", float, d.publish_rate_hz, _in("mqtt.publish_rate_hz")),
        buffer_size=t.get("buffer_size", int, d.buffer_size, _in("mqtt.buffer_size")),
        state_interval_s=t.get("state_interval_s", float, d.state_interval_s, _in("mqtt.state_interval_s")),
        protocol=t.get(
            "protocol", str, d.protocol, lambda v: None if v in ("5", "3.1.1") else 'must be "5" or "3.1.1"'
        ),
        max_packet_size=t.get("max_packet_size", int, d.max_packet_size, _in("mqtt.max_packet_size")),
        incoming_queue=t.get("incoming_queue", int, d.incoming_queue, _in("mqtt.incoming_queue")),
        alternates=alternates,
        message_expiry_s=t.get("message_expiry_s", int, d.message_expiry_s, _in("mqtt.message_expiry_s")),
        bridge_id=bridge_id,
        claims=claims,
    )
    for name in ("ca_file", "cert_file", "key_file"):
        value = getattr(cfg, name)
        if value is not None and not pathlib.Path(value).is_file():
            raise ConfigError(f"{t.key(name)}: no such file {value}")
    if (cfg.ca_file or cfg.cert_file or cfg.key_file) and not cfg.tls:
        raise ConfigError(f"{url_key}: certificates are set, so the URL must be mqtts://")
    if cfg.username is not None and (problem := _mqtt_string(cfg.username)) is not None:
        raise ConfigError(f"{url_key}: the user name {problem}")
    if cfg.message_expiry_s and cfg.protocol != "5":
        raise ConfigError(f'{t.key("message_expiry_s")}: needs mqtt.protocol = "5" (MQTT 3.1.1 has no expiry)')
    t.done()
    return cfg


def _path_key(t: Table, name: str, base_dir: pathlib.Path) -> str | None:
    """A file key: relative to the config file's directory, as state_dir and record.path are."""
    value = t.get(name, str, None, _path_text)
    return None if value is None else str(base_dir / value)


def _url_port(key: str, parsed: urllib.parse.SplitResult, range_key: str) -> int | None:
    """The URL's explicit port, range-checked (urllib maps ":0" to 0 and raises above 65535)."""
    try:
        port = parsed.port
    except ValueError:  # not a number, or above 65535
        raise ConfigError(f"{key}: the port must be {RANGES[range_key]}") from None
    if port is not None and (problem := RANGES[range_key].problem(port)) is not None:
        raise ConfigError(f"{key}: the port {problem}")
    return port


def _commands(t: Table) -> CommandsConfig:
    d = CommandsConfig()

    def names(v: list[Any]) -> str | None:
        bad = [x for x in v if x not in COMMAND_NAMES]
        return None if not bad else f"unknown command {bad[0]!r} (known: {', '.join(sorted(COMMAND_NAMES))})"

    def nodes(v: list[Any]) -> str | None:
        ok = all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 127 for x in v)
        return None if ok else "must be node ids 0..127"

    cfg = CommandsConfig(
        enabled=t.get("enabled", bool, d.enabled),
        allow=frozenset(t.get("allow", list, sorted(d.allow), names)),
        nodes=frozenset(t.get("nodes", list, [], nodes)),
        rate_per_s=t.get("rate_per_s", float, d.rate_per_s, _in("commands.rate_per_s")),
        burst=t.get("burst", int, d.burst, _in("commands.burst")),
        fixes=t.get("fixes", bool, d.fixes),
        ack_timeout_s=t.get("ack_timeout_s", float, d.ack_timeout_s, _in("commands.ack_timeout_s")),
    )
    t.done()
    return cfg


def _choice(values: tuple[str, ...]) -> Callable[[Any], str | None]:
    return lambda v: None if v in values else "must be " + " or ".join(f'"{d}"' for d in values)


def _estimator(t: Table, legacy: str | None, legacy_key: str) -> EstimatorConfig:
    """`[estimator]`, with the old `pipeline.rest_detector` (`legacy`) as an alias of its preset."""
    preset = t.get("preset", str, None, _choice(PRESETS))
    if legacy is not None:
        if preset is not None:
            raise ConfigError(f"{legacy_key}: give [estimator] preset only (rest_detector is its old name)")
        preset = REST_DETECTOR_ALIASES[legacy]
        log.warning('%s = "%s" is the old name of [estimator] preset = "%s": set that instead', legacy_key, legacy,
                    preset)  # fmt: skip
    values: dict[str, Any] = {"preset": preset or DEFAULT_PRESET}
    for name, f in EstimatorConfig.__dataclass_fields__.items():
        if name == "preset":
            continue
        kind = str(f.type)
        if kind.startswith("bool"):
            values[name] = t.get(name, bool, None)
        elif kind.startswith("int"):
            values[name] = t.get(name, int, None, RANGES[f"estimator.{name}"].problem)
        else:
            values[name] = t.get(name, float, None, RANGES[f"estimator.{name}"].problem)
    t.done()
    return EstimatorConfig(**values)


def _pipeline(t: Table, estimator: Table) -> PipelineConfig:
    d = PipelineConfig()
    values: dict[str, Any] = {}  # bool or float, by the field's default
    legacy = t.get("rest_detector", str, None, _choice(tuple(REST_DETECTOR_ALIASES)))
    for name in PipelineConfig.__dataclass_fields__:
        default = getattr(d, name)
        if name == "estimator":
            values[name] = _estimator(estimator, legacy, t.key("rest_detector"))
        elif isinstance(default, bool):
            values[name] = t.get(name, bool, default)
        else:  # a numeric key without a range fails tests/bridge/test_config.py; > 0 until it has one
            check = RANGES[key].problem if (key := f"pipeline.{name}") in RANGES else _positive
            values[name] = t.get(name, float, float(default), check)
    if values["rest_min_s"] < values["rest_window_s"] / 2:
        raise ConfigError(f"{t.key('rest_min_s')}: must be at least half of rest_window_s")
    t.done()
    return PipelineConfig(**values)


def _source(t: Table, index: int, names: set[str], base_dir: pathlib.Path) -> SourceConfig:
    kind = t.get("type", str, "", lambda v: None if v in ("can", "uart") else "must be 'can' or 'uart'")
    if not kind:
        raise ConfigError(f"{t.key('type')}: missing (can or uart)")
    name = t.get("name", str, f"{kind}{index}", _source_name)
    if name in names:
        raise ConfigError(f"{t.key('name')}: duplicate source name {name!r}")
    names.add(name)
    nodes = frozenset(t.get("nodes", list, [], _source_nodes))
    if kind == "can":
        interface = t.get("interface", str, None)
        channel = t.get("channel", (str, int), None, lambda v: _path_text(v) if isinstance(v, str) else None)
        bitrate = t.get("bitrate", int, None, _in("sources[].bitrate"))
        options = t.get("options", dict, {})
        if clash := sorted(set(options) & {"interface", "channel", "bitrate"}):  # can.Bus would take either
            raise ConfigError(f"{t.key('options')}.{clash[0]}: set {clash[0]} beside options, not in them")
        if interface == "udp_multicast":
            raise ConfigError(f"{t.key('interface')}: udp_multicast is not supported (it leaves the host)")
        if interface is not None and (problem := can_interface_problem(interface)) is not None:
            raise ConfigError(f"{t.key('interface')}: {problem}")
        if "reader" in options and (interface not in READER_INTERFACES or options["reader"] not in SOCKETCAND_READERS):
            raise ConfigError(f"{t.key('options')}.reader: "
                              + (f"must be one of {', '.join(map(repr, SOCKETCAND_READERS))} (got {options['reader']!r})"
                                 if interface in READER_INTERFACES
                                 else "only for interface = \"socketcand\" or \"slcan\""))  # fmt: skip
        t.done()
        if nodes and "can_filters" in options:
            raise ConfigError(f"{t.key('options')}.can_filters: nodes sets the filters; give one or the other")
        return SourceConfig("can", name, interface, None if channel is None else str(channel), bitrate,
                            tuple(sorted(options.items())), nodes=nodes)  # fmt: skip
    port = t.get("port", str, "")
    if not port:
        raise ConfigError(f"{t.key('port')}: missing (a device path or socket://host:port)")
    if "\0" in port:
        raise ConfigError(f"{t.key('port')}: must not contain NUL")
    if port.startswith("socket://"):
        parsed = urllib.parse.urlsplit(port)
        if not parsed.hostname or _url_port(t.key("port"), parsed, "sources[].port port") is None:
            raise ConfigError(f"{t.key('port')}: socket:// URLs need host and port")
    elif "://" not in port:  # a device path (pyserial's URLs, loop:// rfc2217:// ..., stay as they are)
        port = str(base_dir / port)
    baudrate = t.get("baudrate", int, 115200, _in("sources[].baudrate"))
    t.done()
    return SourceConfig("uart", name, port=port, baudrate=baudrate, nodes=nodes)


def _source_nodes(v: list[Any]) -> str | None:
    ok = bool(v) and all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 127 for x in v)
    return None if ok else "must list node ids 1..127 (leave it out for every node)"


def bridge_id_problem(v: str) -> str | None:
    """Why `v` cannot be a bridge id (one topic level: `<base>/bridge/<id>/state`), or None."""
    if not 0 < len(v) <= 64 or not re.fullmatch(r"[A-Za-z0-9._-]+", v):
        return "must be 1..64 characters of A-Z a-z 0-9 . _ -"
    return None


def default_bridge_id() -> str:
    """The host name, as a bridge id (characters a topic level cannot hold become -)."""
    return re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname())[:64] or "bridge"


def _source_name(v: str) -> str | None:
    # names label metrics and log lines, and are the channel column of a candump .log record
    ok = 0 < len(v) <= 64 and not any(c.isspace() or not c.isprintable() for c in v)
    return None if ok else "must be 1..64 printable characters without spaces"


def can_interface_problem(interface: str) -> str | None:
    """python-can's interface table, entry-point plugins included (`can.interfaces.BACKENDS`)."""
    from can.interfaces import VALID_INTERFACES

    if interface in VALID_INTERFACES:
        return None
    known = ", ".join(sorted(VALID_INTERFACES - {"udp_multicast"}))
    return f"unknown python-can interface {interface!r} (known: {known})"


def _integers_problem(value: Any, path: str) -> None:
    """TOML integers are 64-bit (TOML 1.0, "Integer"); tomllib reads any length, and float() or
    the range messages would raise OverflowError on a longer one deep in a check."""
    if isinstance(value, dict):
        for k, v in value.items():
            _integers_problem(v, f"{path}.{k}" if path else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _integers_problem(v, f"{path}[{i}]")
    elif isinstance(value, int) and not isinstance(value, bool) and not INT64_MIN <= value <= INT64_MAX:
        raise ConfigError(f"{path}: integer out of range (TOML integers are 64-bit)")


INT64_MIN: Final = -(1 << 63)
INT64_MAX: Final = (1 << 63) - 1
LEGACY_STATE_DIR: Final = ".accelbridge-state"  # the default before 0.3: beside the config file


#: keys renamed in a release, old dotted name -> new: for one release the old name is accepted
#: (the value moved to the new name, one warning), then it is an unknown key (docs/upgrading.md)
RENAMED: Final[dict[str, str]] = {}


def _rename(data: dict[str, Any], renamed: dict[str, str]) -> list[str]:
    """Move each old key's value to its new name in `data` (TOML tables, dotted paths); one
    warning per key moved. A file that sets both names is refused: which one it means is unknown."""
    said = []
    for old, new in renamed.items():
        *old_path, old_leaf = old.split(".")
        table: Any = data
        for part in old_path:
            table = table.get(part) if isinstance(table, dict) else None
        if not isinstance(table, dict) or old_leaf not in table:
            continue
        *new_path, new_leaf = new.split(".")
        target = data
        for part in new_path:
            target = target.setdefault(part, {})
            if not isinstance(target, dict):
                raise ConfigError(f"{'.'.join(new_path)}: must be a table")
        if new_leaf in target:
            raise ConfigError(f"{old}: renamed {new}, which is set too: keep one")
        target[new_leaf] = table.pop(old_leaf)
        said.append(f"{old} is now {new}: the old name is accepted for this release only, rename it")
    return said


def parse(data: dict[str, Any], base_dir: pathlib.Path = pathlib.Path("."), *,
          renamed: dict[str, str] = RENAMED) -> Config:  # fmt: skip
    _integers_problem(data, "")
    deprecations = _rename(data, renamed)
    root = Table(data, "")
    bridge = root.sub("bridge")
    given = bridge.get("state_dir", str, None, _path_text)
    if given is None:
        state_dir, legacy = user_state_dir(), base_dir / LEGACY_STATE_DIR
    else:
        state_dir, legacy = base_dir / given, None
    log_level = bridge.get("log_level", str, "info",
                           lambda v: None if v in ("debug", "info", "warning", "error") else
                           "must be debug, info, warning or error")  # fmt: skip
    log_format = bridge.get(
        "log_format", str, "text", lambda v: None if v in ("text", "json") else "must be text or json"
    )
    metrics_port = bridge.get("metrics_port", int, None, _in("bridge.metrics_port"))
    explicit_id = "id" in bridge.data
    bridge_id = bridge.get("id", str, default_bridge_id(), bridge_id_problem)
    claims = bridge.get("claims", bool, False)
    smoother_total_mb = bridge.get(
        "smoother_total_mb", float, Config().smoother_total_mb, _in("bridge.smoother_total_mb")
    )
    event_loop = bridge.get("event_loop", str, Config().event_loop,
                            lambda v: None if v in EVENT_LOOPS else "must be auto, asyncio or uvloop")  # fmt: skip
    bridge.done()

    sources_raw = root.get("sources", list, [])
    names: set[str] = set()
    sources = tuple(_source(Table(s, f"sources[{i}]"), i, names, base_dir) for i, s in enumerate(sources_raw))

    nodes = root.sub("nodes")
    default_analog = _analog(nodes.sub("default"), AnalogConfig())
    node_analog = []
    seen: dict[int, str] = {}
    for key in sorted(k for k in nodes.data if k != "default"):
        node = node_from_text(key)
        if node is None:
            raise ConfigError(f"{nodes.key(key)}: node tables are 'default' or a node id 1..127")
        if node in seen:  # "5" and "05" are two TOML keys for one node: one table would be ignored
            raise ConfigError(f"{nodes.key(key)}: node {node} is already configured as [nodes.{seen[node]}]")
        seen[node] = key
        node_analog.append((node, _analog(nodes.sub(key), default_analog)))
    nodes.done()

    record = None
    mcap = None
    if "record" in data:
        rt = root.sub("record")
        mcap_text = rt.get("mcap", str, "", _path_text)
        if mcap_text:
            if not mcap_text.lower().endswith(".mcap"):
                raise ConfigError(f"{rt.key('mcap')}: must end in .mcap")
            mcap = base_dir / mcap_text
        path = rt.get("path", str, "", _path_text)
        if not path and mcap is None:
            raise ConfigError(f"{rt.key('path')}: missing (or give mcap alone)")
        max_bytes = rt.get("max_bytes", int, 0, _in("record.max_bytes"))
        max_seconds = rt.get("max_seconds", float, 0.0, _in("record.max_seconds"))
        if path:
            suffix = pathlib.Path(path).suffix.lower()
            if suffix not in (".log", ".asc", ".blf", ".csv"):
                raise ConfigError(f"{rt.key('path')}: must end in .log, .asc, .blf or .csv")
            record = RecordConfig(path=(base_dir / path), max_bytes=max_bytes, max_seconds=max_seconds)
        rt.done()

    cfg = Config(
        sources=sources,
        mqtt=_mqtt(root.sub("mqtt"), base_dir, bridge_id, explicit_id, claims),
        commands=_commands(root.sub("commands")),
        pipeline=_pipeline(root.sub("pipeline"), root.sub("estimator")),
        default_analog=default_analog,
        node_analog=tuple(node_analog),
        state_dir=state_dir,
        legacy_state_dir=legacy,
        deprecations=tuple(deprecations),
        record=record,
        log_level=log_level,
        log_format=log_format,
        metrics_port=metrics_port,
        smoother_total_mb=smoother_total_mb,
        event_loop=event_loop,
        geodetic=parse_geodetic(nodes.data, base_dir),
        web=_web(root.sub("web")),
        foxglove=_foxglove(root.sub("foxglove")),
        mcap=mcap,
        homeassistant=_homeassistant(root.sub("homeassistant")),
    )
    root.done()
    return cfg


def _homeassistant(t: Table) -> HomeAssistantConfig:
    d = HomeAssistantConfig()

    def nodes(v: list[Any]) -> str | None:
        ok = all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 127 for x in v)
        return None if ok else "must be node ids 1..127"

    cfg = HomeAssistantConfig(
        enabled=t.get("enabled", bool, d.enabled),
        discovery_prefix=t.get("discovery_prefix", str, d.discovery_prefix, topic_problem),
        nodes=frozenset(t.get("nodes", list, [], nodes)),
        rate_hz=t.get("rate_hz", float, d.rate_hz, _in("homeassistant.rate_hz")),
    )
    t.done()
    return cfg


def _host_text(v: str) -> str | None:
    """An address to bind: a name, an IPv4 or an IPv6 address (not resolved here: binding does that)."""
    ok = re.fullmatch(r"[A-Za-z0-9._-]+|[0-9A-Fa-f.]*:[0-9A-Fa-f:.]*", v) is not None
    return None if ok else "must be a host name or an IP address"


def _web(t: Table) -> WebConfig:
    d = WebConfig()

    def names(v: list[Any]) -> str | None:
        bad = [x for x in v if not isinstance(x, str) or _host_text(x) is not None]
        return None if not bad else f"{bad[0]!r} is not a host name or address"

    cfg = WebConfig(
        enabled=t.get("enabled", bool, d.enabled),
        host=t.get("host", str, d.host, _host_text),
        port=t.get("port", int, d.port, _in("web.port")),
        max_clients=t.get("max_clients", int, d.max_clients, _in("web.max_clients")),
        allowed_hosts=tuple(t.get("allowed_hosts", list, [], names)),
    )
    t.done()
    return cfg


def _foxglove(t: Table) -> FoxgloveConfig:
    d = FoxgloveConfig()
    cfg = FoxgloveConfig(
        enabled=t.get("enabled", bool, d.enabled),
        host=t.get("host", str, d.host, _host_text),
        port=t.get("port", int, d.port, _in("foxglove.port")),
    )
    t.done()
    return cfg


def _path_text(v: str) -> str | None:
    return "must not contain NUL" if "\0" in v else None


def load(path: pathlib.Path) -> Config:
    try:
        raw = read_regular(path, CONFIG_FILE_MAX)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start} is 0x{raw[exc.start]:02x})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return parse(data, path.resolve().parent)
