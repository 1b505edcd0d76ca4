"""Home Assistant discovery payloads (bridge/sinks/homeassistant.py): every key is one of Home
Assistant's MQTT discovery keys (tests/bridge/sinks/data/ha_mqtt_abbreviations.json, from its
abbreviations.py: full names and abbreviations), ids depend on the base topic and node only, a
node that left the list is removed and another bridge's never are, the summary's rate."""

from __future__ import annotations

import json
import pathlib
from typing import Any

import orjson
import pytest

from bridge import config as config_mod
from bridge.config import HomeAssistantConfig
from bridge.errors import ConfigError
from bridge.pipeline.estimate import Estimate
from bridge.sinks.homeassistant import HomeAssistant, bridge_slug

DATA = json.loads((pathlib.Path(__file__).parent / "data" / "ha_mqtt_abbreviations.json").read_text())
KEYS = set(DATA["ABBREVIATIONS"]) | set(DATA["ABBREVIATIONS"].values())
DEVICE_KEYS = set(DATA["DEVICE_ABBREVIATIONS"]) | set(DATA["DEVICE_ABBREVIATIONS"].values())
#: each component's documented keys this bridge uses that a config of that component may carry
COMPONENT_ONLY = {"source_type": {"device_tracker"}, "payload_on": {"binary_sensor"}, "payload_off": {"binary_sensor"},
                  "state_class": {"sensor"}, "unit_of_measurement": {"sensor"}}  # fmt: skip


class Recorder:
    def __init__(self) -> None:
        self.retained: dict[str, bytes] = {}
        self.cleared: list[str] = []
        self.published: list[tuple[str, bytes]] = []

    def ha(self, nodes: frozenset[int] = frozenset(), base: str = "accelbridge", **kw: Any) -> HomeAssistant:
        cfg = HomeAssistantConfig(enabled=True, nodes=nodes, **kw)
        return HomeAssistant(cfg, base=base, set_retained=self.retained.__setitem__, clear_retained=self.cleared.append,
                             publish=lambda t, p: self.published.append((t, p)), geodetic_nodes=frozenset({5}))  # fmt: skip


def _configs(ha: HomeAssistant, nodes: tuple[int, ...] = (5, 6)) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for node in nodes:
        out.update(ha.configs(node, 1))
    return out


def test_every_key_is_a_documented_discovery_key() -> None:
    configs = _configs(Recorder().ha())
    assert {t.split("/")[1] for t in configs} == {"sensor", "binary_sensor", "device_tracker"}
    for topic, payload in configs.items():
        component = topic.split("/")[1]
        assert set(payload) <= KEYS, (topic, set(payload) - KEYS)
        assert set(payload["device"]) <= DEVICE_KEYS, (topic, set(payload["device"]) - DEVICE_KEYS)
        for entry in payload["availability"]:
            assert set(entry) <= KEYS, (topic, set(entry) - KEYS)
        for key, components in COMPONENT_ONLY.items():
            assert key not in payload or component in components, (topic, key)


def test_the_key_list_is_home_assistants() -> None:
    """The data file is what its source says (a few entries anyone can check there)."""
    assert DATA["source"].startswith("https://github.com/home-assistant/core/blob/")
    abbr = DATA["ABBREVIATIONS"]
    assert (
        abbr["uniq_id"] == "unique_id"
        and abbr["avty_mode"] == "availability_mode"
        and abbr["pl_avail"] == "payload_available"
    )
    assert DATA["DEVICE_ABBREVIATIONS"]["ids"] == "identifiers" and len(abbr) == 254


def test_ids_depend_on_the_base_topic_and_the_node_only() -> None:
    first, again = _configs(Recorder().ha()), _configs(Recorder().ha())
    assert first == again  # a restart, another host: the same topics, ids and payloads
    ids = [c["unique_id"] for c in first.values()]
    assert len(set(ids)) == len(ids) == 2 * 7 + 1  # seven entities per node, a tracker for the geodetic node 5
    assert all(i.startswith("accelbridge_5_") or i.startswith("accelbridge_6_") for i in ids)
    other = _configs(Recorder().ha(base="site/a"))
    assert not set(ids) & {c["unique_id"] for c in other.values()}
    assert bridge_slug("site/a") != bridge_slug("site_a") and bridge_slug("accelbridge") == "accelbridge"
    assert set(bridge_slug("site/a #1")) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")


def test_availability_is_the_bridge_and_the_node_together() -> None:
    cfg = _configs(Recorder().ha())["homeassistant/sensor/accelbridge/5_x/config"]
    assert cfg["availability_mode"] == "all"
    assert [a["topic"] for a in cfg["availability"]] == ["accelbridge/bridge/state", "accelbridge/5/state"]
    assert "value_json.online" in cfg["availability"][1]["value_template"]


def test_listed_nodes_are_announced_and_the_others_removed_never_another_bridges() -> None:
    rec = Recorder()
    ha = rec.ha(nodes=frozenset({5}))
    assert set(rec.retained) == set(ha.configs(5, None)) and all(rec.retained.values())  # before it is heard
    ha.node_state(6, {"online": True, "version": 1})  # not listed: never announced
    assert not any("/6_" in t for t in rec.retained)
    ha.node_state(5, {"online": True, "version": 1})  # its version known: announced again with it
    assert (
        orjson.loads(rec.retained["homeassistant/sensor/accelbridge/5_x/config"])["device"]["sw_version"]
        == "protocol 1"
    )
    old = rec.ha()  # this bridge when node 6 was announced (nodes empty)
    stale = {t: orjson.dumps(p) for t, p in old.configs(6, 1).items()}
    foreign_bridge = rec.ha(base="other")
    foreign = {t: orjson.dumps(p) for t, p in foreign_bridge.configs(6, 1).items()}
    # a config under our level that names another bridge state (written by hand, or a clash)
    hand = (
        "homeassistant/sensor/accelbridge/6_extra/config",
        orjson.dumps({"availability": [{"topic": "x/bridge/state"}]}),
    )
    for topic, payload in [*stale.items(), *foreign.items(), hand, ("homeassistant/sensor/accelbridge/5_x/config",
                                                                     rec.retained["homeassistant/sensor/accelbridge/5_x/config"])]:  # fmt: skip
        ha.on_config(topic, payload)
    assert sorted(rec.cleared) == sorted(stale) and ha.removed == len(stale)


def test_the_summary_is_published_at_rate_hz_of_sample_time() -> None:
    rec = Recorder()
    ha = rec.ha(rate_hz=2.0)
    z = (0.0, 0.0, 0.0)
    for k in range(1000):  # 10 s at 100 Hz
        ha.on_estimate(
            Estimate(5, 1000.0 + k * 0.01, k, "filtered", (1.0, 2.0, 3.0), (3.0, 4.0, 0.0), z, (0.1,) * 3, k > 500, 7)
        )
        ha.on_estimate(Estimate(5, 1000.0 + k * 0.01, k, "smoothed", z, z, z, z, False, 7))  # not these
    assert len(rec.published) == 20 and {t for t, _ in rec.published} == {"accelbridge/5/ha"}
    last = orjson.loads(rec.published[-1][1])
    assert (
        last["speed"] == 5.0
        and last["rest"] is True
        and last["x"] == 1.0
        and last["uncertainty"] == pytest.approx(0.1732, abs=1e-4)
    )


def test_config_section() -> None:
    cfg = config_mod.parse({"homeassistant": {"enabled": True, "nodes": [3], "rate_hz": 0.5}}).homeassistant
    assert cfg.enabled and cfg.nodes == {3} and cfg.rate_hz == 0.5 and cfg.discovery_prefix == "homeassistant"
    assert not config_mod.parse({}).homeassistant.enabled
    with pytest.raises(ConfigError, match=r"homeassistant\.nodes"):
        config_mod.parse({"homeassistant": {"nodes": [0]}})
    with pytest.raises(ConfigError, match=r"homeassistant\.rate_hz"):
        config_mod.parse({"homeassistant": {"rate_hz": 100}})


def test_with_claims_a_node_is_announced_once_owned_and_withdrawn_when_lost() -> None:
    """Claims: the configs wait for the claim; a lost claim clears those whose retained copy names
    this bridge, leaves the winner's, and a clear of ours read back after we won announces again."""
    rec, owned, forgotten = Recorder(), set(), []
    cfg = HomeAssistantConfig(enabled=True)
    ha = HomeAssistant(cfg, base="accelbridge", set_retained=rec.retained.__setitem__, clear_retained=rec.cleared.append,
                       publish=lambda t, p: rec.published.append((t, p)), bridge_state="accelbridge/bridge/a/state",
                       owns=owned.__contains__, forget=forgotten.append)  # fmt: skip
    ha.node_state(3, {"version": 1})
    ha.node_state(4, {"version": 1})
    assert rec.retained == {} and ha.stats()["announced"] == 0  # not ours yet
    z = (0.0, 0.0, 0.0)
    ha.on_estimate(Estimate(3, 1000.0, 1, "filtered", z, z, z, (0.1,) * 3, False, 7))
    assert rec.published == []  # no summary of a node not ours
    owned |= {3, 4}
    ha.owned(3)
    ha.owned(4)
    assert len(rec.retained) == 14 and ha.stats()["announced"] == 2
    for topic, payload in rec.retained.items():  # read back: ours, naming our own bridge state
        assert orjson.loads(payload)["availability"][0]["topic"] == "accelbridge/bridge/a/state"
        ha.on_config(topic, payload)
    winner = {
        **orjson.loads(next(iter(rec.retained.values()))),
        "availability": [{"topic": "accelbridge/bridge/b/state"}],
    }
    node4 = [t for t in rec.retained if "/4_" in t]
    ha.on_config(node4[0], orjson.dumps(winner))  # b announced one of node 4's before we lost it
    owned -= {3, 4}
    ha.lost(3)
    ha.lost(4)
    assert sorted(forgotten) == sorted(rec.retained)  # none of them republished on a reconnect
    assert sorted(rec.cleared) == sorted(set(rec.retained) - {node4[0]})  # b's config is left alone
    assert ha.stats() == {"announced": 0, "removed": 0, "withdrawn": 13}
    owned.add(3)
    ha.owned(3)
    rec.cleared.clear()
    topic = next(t for t in rec.retained if "/3_" in t)
    del rec.retained[topic]
    ha.on_config(topic, b"")  # a loser's clear that landed after our config
    assert topic in rec.retained
