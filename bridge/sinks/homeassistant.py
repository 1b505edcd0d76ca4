"""Home Assistant MQTT discovery: one device per node, its entities announced retained.

Off by default (`[homeassistant] enabled`). For each node (docs/home-assistant.md has the list):
sensors x, y, z and position uncertainty (m), speed (m/s), a binary sensor `rest`, the node's
state (diagnostic), and a `device_tracker` (latitude, longitude, gps_accuracy from
`<base>/<node>/geodetic`) when the node has a geodetic frame. The sensors read
`<base>/<node>/ha`, a summary of the filtered estimate published at most `rate_hz` times a
second per node (Home Assistant records every state change; the estimate topics run at up to
publish_rate_hz).

Topics and ids: `<discovery_prefix>/<component>/<bridge>/<node>_<key>/config`, where `<bridge>`
is the base topic made a Home Assistant node id (BridgeSlug: the base itself when it is one,
else its safe characters and a hash of it), so that every id depends on the base topic and the
node only: stable across hosts and restarts, and another bridge (another base topic) never has
the same. unique_id `<bridge>_<node>_<key>`, device identifier `<bridge>_<node>`.

Availability, as every subscriber reads it (bridge/sinks/mqtt.py): the bridge state AND the
node's own state (`"online": true`), availability_mode "all". The bridge state is the one with the
bridge's last will: `<base>/bridge/state`, or with claims `<base>/bridge/<id>/state`.

With claims (bridge/sinks/claims.py) several bridges share a base topic, so their configs share
topics too: a bridge announces a node only once it owns it (`owns`), publishes its summaries only
while it does, and when it loses the claim stops republishing the node's configs and clears each
whose retained copy, as last read back, names its own bridge state (the winner's, when it has
announced, is left alone; a clear of ours that lands on the winner's config is read back by the
winner, which announces it again).

Removal: with `nodes` set, only those nodes are announced, and a retained config under this
bridge's `<bridge>` level for any other node, naming this bridge's state topic, is cleared (an
empty retained message) when it is read back on connect: a node that leaves the list loses its
entities, another bridge's never match. With `nodes` empty every node heard is announced and
none is ever removed (a node not heard yet since a restart would be).

This module does no I/O: it hands retained configs and summaries to the sink.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Callable
from typing import Any, Final

import orjson

from ..config import HomeAssistantConfig
from ..pipeline.estimate import Estimate, EstimateKind

#: Home Assistant's node ids and object ids: [a-zA-Z0-9_-]
_SAFE: Final = re.compile(r"[^A-Za-z0-9_-]")
MANUFACTURER: Final = "accelbridge"
MODEL: Final = "accelerometer node"
_AVAILABLE: Final = "online"
_NOT_AVAILABLE: Final = "offline"

#: (component, key, name, summary field or None, extra config): the entities of every node
SENSORS: Final[tuple[tuple[str, str, str, dict[str, Any]], ...]] = (
    ("sensor", "x", "Position x", {"unit_of_measurement": "m", "device_class": "distance",
                                    "state_class": "measurement", "value_template": "{{ value_json.x }}"}),
    ("sensor", "y", "Position y", {"unit_of_measurement": "m", "device_class": "distance",
                                    "state_class": "measurement", "value_template": "{{ value_json.y }}"}),
    ("sensor", "z", "Position z", {"unit_of_measurement": "m", "device_class": "distance",
                                    "state_class": "measurement", "value_template": "{{ value_json.z }}"}),
    ("sensor", "speed", "Speed", {"unit_of_measurement": "m/s", "device_class": "speed",
                                  "state_class": "measurement", "value_template": "{{ value_json.speed }}"}),
    ("sensor", "uncertainty", "Position uncertainty",
     {"unit_of_measurement": "m", "device_class": "distance", "state_class": "measurement",
      "value_template": "{{ value_json.uncertainty }}", "icon": "mdi:crosshairs-question"}),
    ("binary_sensor", "rest", "At rest", {"value_template": "{{ 'ON' if value_json.rest else 'OFF' }}",
                                          "payload_on": "ON", "payload_off": "OFF", "icon": "mdi:sleep"}),
)  # fmt: skip
COMPONENTS: Final = ("sensor", "binary_sensor", "device_tracker")


def bridge_slug(base: str) -> str:
    """The base topic as a Home Assistant node id: itself when it is one, else its safe
    characters and 8 hex digits of its SHA-256 (two bases never share one)."""
    safe = _SAFE.sub("_", base)
    if safe == base:
        return base
    return f"{safe[:48]}_{hashlib.sha256(base.encode()).hexdigest()[:8]}"


class HomeAssistant:
    """The discovery configs and the summaries of one bridge (the module docstring)."""

    def __init__(self, config: HomeAssistantConfig, *, base: str, set_retained: Callable[[str, bytes], None],
                 clear_retained: Callable[[str], None], publish: Callable[[str, bytes], None],
                 geodetic_nodes: frozenset[int] = frozenset(), bridge_state: str | None = None,
                 owns: Callable[[int], bool] | None = None, forget: Callable[[str], None] | None = None) -> None:  # fmt: skip
        self.config = config
        self.base = base
        self.slug = bridge_slug(base)
        #: the bridge state with the last will (the sink's state_topic)
        self.bridge_state = bridge_state or f"{base}/bridge/state"
        self._set_retained, self._clear, self._publish = set_retained, clear_retained, publish
        #: with claims: whether this bridge owns a node now, and how a retained topic stops being
        #: republished (the sink's); None: every wanted node is this bridge's
        self._owns, self._forget = owns, forget
        self._versions: dict[int, int | None] = {}  # node -> its STATUS version as last heard (owned or not)
        self._seen: dict[str, str | None] = {}  # config topic -> the bridge state its retained copy names
        self.withdrawn = 0
        self.geodetic_nodes = geodetic_nodes
        self.period_s = 1.0 / config.rate_hz
        self.announced: dict[int, int | None] = {}  # node -> the STATUS version announced with
        self._last_t: dict[int, float] = {}
        self.removed = 0
        for node in sorted(config.nodes):  # listed: announced before they are heard (unavailable until)
            self.announce(node, None)

    # --- ids and topics ----------------------------------------------------------------------------

    def unique_id(self, node: int, key: str) -> str:
        return f"{self.slug}_{node}_{key}"

    def config_topic(self, component: str, node: int, key: str) -> str:
        return f"{self.config.discovery_prefix}/{component}/{self.slug}/{node}_{key}/config"

    @property
    def config_filter(self) -> str:
        """Every config of this bridge's (read back on connect: what to remove)."""
        return f"{self.config.discovery_prefix}/+/{self.slug}/+/config"

    def summary_topic(self, node: int) -> str:
        return f"{self.base}/{node}/ha"

    # --- the configs -------------------------------------------------------------------------------

    def device(self, node: int, version: int | None) -> dict[str, Any]:
        out: dict[str, Any] = {"identifiers": [f"{self.slug}_{node}"], "name": f"{self.base} node {node}",
                               "manufacturer": MANUFACTURER, "model": MODEL}  # fmt: skip
        if version is not None:
            out["sw_version"] = f"protocol {version}"
        return out

    def availability(self, node: int) -> list[dict[str, str]]:
        return [
            {"topic": self.bridge_state, "payload_available": _AVAILABLE, "payload_not_available": _NOT_AVAILABLE},
            {"topic": f"{self.base}/{node}/state", "payload_available": _AVAILABLE,
             "payload_not_available": _NOT_AVAILABLE,
             "value_template": "{{ 'online' if value_json.online else 'offline' }}"},
        ]  # fmt: skip

    def configs(self, node: int, version: int | None) -> dict[str, dict[str, Any]]:
        """Every discovery config of `node`, by topic."""
        common = {"availability": self.availability(node), "availability_mode": "all",
                  "device": self.device(node, version)}  # fmt: skip
        out: dict[str, dict[str, Any]] = {}
        for component, key, name, extra in SENSORS:
            out[self.config_topic(component, node, key)] = {
                "name": name, "unique_id": self.unique_id(node, key), "object_id": self.unique_id(node, key),
                "state_topic": self.summary_topic(node), **extra, **common}  # fmt: skip
        out[self.config_topic("sensor", node, "state")] = {
            "name": "Node state", "unique_id": self.unique_id(node, "state"),
            "object_id": self.unique_id(node, "state"), "state_topic": f"{self.base}/{node}/state",
            "value_template": "{{ value_json.state }}", "entity_category": "diagnostic", "icon": "mdi:state-machine",
            **common}  # fmt: skip
        if node in self.geodetic_nodes:
            out[self.config_topic("device_tracker", node, "location")] = {
                "name": "Location", "unique_id": self.unique_id(node, "location"),
                "object_id": self.unique_id(node, "location"), "source_type": "gps",
                "json_attributes_topic": f"{self.base}/{node}/geodetic",
                "json_attributes_template": "{{ {'latitude': value_json.lat, 'longitude': value_json.lon, "
                                            "'gps_accuracy': value_json.h_acc} | tojson }}",
                **common}  # fmt: skip
        return out

    def wanted(self, node: int) -> bool:
        return not self.config.nodes or node in self.config.nodes

    def announce(self, node: int, version: int | None) -> None:
        """The node's configs, retained (the sink republishes them on every connect); with claims,
        once the node is this bridge's (`owned`)."""
        self._versions[node] = version
        if not self.wanted(node) or (node in self.announced and self.announced[node] == version):
            return
        if self._owns is not None and not self._owns(node):
            return
        self.announced[node] = version
        for topic, payload in self.configs(node, version).items():
            self._set_retained(topic, orjson.dumps(payload))

    def owned(self, node: int) -> None:
        """The claims made `node` this bridge's: announced now, with the version last heard."""
        self.announce(node, self._versions.get(node))

    def lost(self, node: int) -> None:
        """Another bridge's claim on `node` won: withdraw this bridge's configs (module docstring)."""
        if node not in self.announced:  # (not wanted here, or never owned long enough to announce)
            return
        del self.announced[node]
        for topic in self.configs(node, None):
            if self._forget is not None:
                self._forget(topic)
            if self._seen.get(topic, self.bridge_state) == self.bridge_state:
                self._clear(topic)
                self.withdrawn += 1
        self._last_t.pop(node, None)

    # --- what the service and the sink call --------------------------------------------------------

    def node_state(self, node: int, state: dict[str, object]) -> None:
        """A node state about to be published: announce the node (again, once its version is known)."""
        version = state.get("version")
        v = version if isinstance(version, int) and not isinstance(version, bool) else None
        if v is None and node in self.announced:
            return  # (an offline state says no version: keep what was announced)
        self.announce(node, v)

    def on_estimate(self, est: Estimate) -> None:
        """An estimate listener: every `period_s` of sample time per node, the summary the sensors read."""
        if est.kind != EstimateKind.FILTERED or not self.wanted(est.node):
            return
        if self._owns is not None and not self._owns(est.node):
            return
        last = self._last_t.get(est.node)
        if last is not None and 0.0 <= est.t - last < self.period_s:
            return
        self._last_t[est.node] = est.t
        vx, vy, vz = est.velocity
        sx, sy, sz = est.std
        x, y, z = est.position
        self._publish(self.summary_topic(est.node), orjson.dumps({
            "x": round(x, 4), "y": round(y, 4), "z": round(z, 4), "speed": round(math.sqrt(vx * vx + vy * vy + vz * vz), 4),
            "uncertainty": round(math.sqrt(sx * sx + sy * sy + sz * sz), 4), "rest": est.stationary,
            "t": est.t}))  # fmt: skip

    def on_config(self, topic: str, payload: bytes) -> None:
        """A config under this bridge's level, read back (retained on connect, or our own echo):
        cleared when its node is not wanted and it names this bridge's state topic."""
        parts = topic.split("/")
        if len(parts) < 5 or parts[-3] != self.slug:
            return
        node_text = parts[-2].split("_", 1)[0]
        if not node_text.isdigit():
            return
        node = int(node_text)
        if not payload:
            self._seen[topic] = None
            if node in self.announced and self._owns is not None and self._owns(node):
                # (claims: a loser's clear landed after our config: ours again)
                self._reannounce(node, topic)
            return
        try:
            data = orjson.loads(payload)
            topics = [a.get("topic") for a in data.get("availability", ())]
        except (orjson.JSONDecodeError, AttributeError, TypeError):
            return
        self._seen[topic] = topics[0] if topics and isinstance(topics[0], str) else None
        if self.wanted(node):
            return
        if self.bridge_state in topics:
            self.removed += 1
            self._clear(topic)

    def _reannounce(self, node: int, topic: str) -> None:
        payload = self.configs(node, self.announced[node]).get(topic)
        if payload is not None:
            self._set_retained(topic, orjson.dumps(payload))

    def stats(self) -> dict[str, int]:
        out = {"announced": len(self.announced), "removed": self.removed}
        if self._owns is not None:  # (with claims only)
            out["withdrawn"] = self.withdrawn
        return out
