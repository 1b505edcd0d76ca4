"""docker-compose.yml cannot run here (no Docker): check that it parses, that every command it
runs is a valid `accelbridge` command line, and that the files it relies on exist and validate."""

from __future__ import annotations

import pathlib
import re

import pytest
import yaml

from bridge import config as config_mod
from bridge.cli import build_parser
from tests.support import REPO

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
BUILT = {name: svc for name, svc in COMPOSE["services"].items() if "build" in svc}


def test_services_are_there() -> None:
    assert {"mosquitto", "bridge"} <= set(COMPOSE["services"])
    assert any(svc["command"][0] == "sim" for svc in BUILT.values())


@pytest.mark.parametrize("name", sorted(BUILT))
def test_every_command_parses(name: str) -> None:
    argv = BUILT[name]["command"]
    args = build_parser().parse_args(argv)  # exits (SystemExit) on an unknown subcommand or option
    assert args.command == argv[0]
    if getattr(args, "config", None) is not None:
        local = REPO / pathlib.Path(str(args.config)).relative_to("/app")
        cfg = config_mod.load(local)
        hosts = {s.options and dict(s.options).get("host") for s in cfg.sources if s.type == "can"}
        hosts |= {re.sub(r"socket://([^:]+):.*", r"\1", s.port or "") for s in cfg.sources if s.type == "uart"}
        assert hosts <= set(COMPOSE["services"]), hosts  # sources point at compose services
        assert cfg.mqtt.host in COMPOSE["services"]


def test_dockerfile_copies_what_exists_and_what_the_build_needs() -> None:
    copied: set[str] = set()
    for line in (REPO / "Dockerfile").read_text().splitlines():
        if line.startswith("COPY ") and "--from=" not in line:  # (--from: a file of an earlier stage)
            for src in line.split()[1:-1]:
                assert (REPO / src).exists(), src
                copied.add(src)
    # the build runs setup.py (the compiled estimator) over every package pyproject.toml names
    assert {"pyproject.toml", "setup.py", "README.md", "protocol", "bridge", "device_sim"} <= copied, copied


def test_only_loopback_is_published() -> None:
    for svc in COMPOSE["services"].values():
        for port in svc.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), port
