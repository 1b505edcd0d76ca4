"""Configuration: every bad key or value is refused naming the key path; the CLI exits 2, no traceback."""

from __future__ import annotations

import pathlib

import pytest

from bridge import config as config_mod
from bridge.errors import ConfigError
from tests.support import REPO, cli


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"mqtt": {"qos": 3}}, "mqtt.qos: must be 0, 1 or 2"),
        ({"mqtt": {"url": "http://x"}}, "mqtt.url"),
        ({"mqtt": {"colour": "red"}}, "mqtt.colour"),
        ({"mqtt": {"base_topic": "a/#"}}, "mqtt.base_topic"),
        ({"mqtt": {"password_env": "ACCELBRIDGE_SURELY_UNSET"}}, "mqtt.password_env"),
        ({"mqtt": {"ca_file": "/nonexistent.pem", "url": "mqtts://h"}}, "mqtt.ca_file"),
        ({"pipeline": {"qc": -1.0}}, "pipeline.qc"),
        ({"pipeline": {"qc": "big"}}, "pipeline.qc"),
        ({"sources": [{"type": "x"}]}, "sources[0].type"),
        ({"sources": [{"type": "uart"}]}, "sources[0].port"),
        ({"sources": [{"type": "can", "interface": "udp_multicast"}]}, "sources[0].interface"),
        ({"sources": [{"type": "can", "name": "a"}, {"type": "can", "name": "a"}]}, "sources[1].name"),
        ({"sources": [{"type": "can", "speed": 1}]}, "sources[0].speed"),
        ({"nodes": {"200": {}}}, "nodes.200"),
        ({"nodes": {"\u00b2": {}}}, "nodes."),
        ({"nodes": {"default": {"counts_per_g": [1, 2]}}}, "nodes.default.counts_per_g"),
        ({"commands": {"allow": ["nuke"]}}, "commands.allow"),
        ({"commands": {"nodes": [300]}}, "commands.nodes"),
        ({"record": {"path": "x.txt"}}, "record.path"),
        ({"bridge": {"log_level": "loud"}}, "bridge.log_level"),
        ({"surprise": 1}, "surprise"),
    ],
)
def test_bad_values_name_the_key(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_mod.parse(data)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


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
def test_cli_exits_2_with_one_line(tmp_path: pathlib.Path, toml: str, expect: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    for argv in (["run", "--config", str(path)], ["replay", "x.log", "--config", str(path)]):
        result = cli(*argv)
        assert result.returncode == 2, result
        assert expect in result.stderr
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--config", "/nonexistent.toml"],
        ["run"],
        ["nosuch"],
        ["sim", "--node", "0"],
        ["sim", "--scenario", "nosuch", "--transport", "file", "--out", "/tmp/x.log"],
        ["sim", "--transport", "file", "--out", "/tmp/x.txt"],
        ["sim", "--node", "1", "--node", "2", "--adc-trace", "/tmp/x.adc", "--transport", "file", "--out", "/tmp/x.log"],
        ["sim", "--duration", "1", "--adc-trace", "/nonexistent/x.adc", "--transport", "file", "--out", "/tmp/x.log"],
        ["sim", "--play", "/nonexistent.log"],
        ["sim", "--play", "/nonexistent.log", "--truth", "/tmp/t.csv"],
        ["evaluate", "--set", "nosuch=1", "--rates", "10", "--seeds", "1"],
        ["demo", "--duration", "-1"],
        ["replay", "/nonexistent.log"],
        ["decode", "/nonexistent.log"],
    ],
)
def test_user_mistakes_exit_2(argv: list[str]) -> None:
    result = cli(*argv)
    assert result.returncode == 2, result
    assert "Traceback" not in result.stderr
    assert result.stderr.strip()


def test_check_validates_without_running() -> None:
    result = cli("run", "--config", str(REPO / "config" / "bridge.example.toml"), "--check")
    assert result.returncode == 0 and "ok" in result.stdout
