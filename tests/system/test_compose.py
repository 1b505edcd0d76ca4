"""docker-compose.yml cannot run here (no Docker): check that it parses, that every command it
runs is a valid `accelbridge` command line, that the files it relies on exist and validate, and
that the image installs the extras those commands and configurations need."""

from __future__ import annotations

import pathlib
import re
import shlex
import tomllib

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


PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def _pip(verb: str) -> list[str]:
    """The requirement arguments of the Dockerfile's `pip <verb>` (its RUN lines, continuations joined)."""
    text = (REPO / "Dockerfile").read_text().replace("\\\n", " ")
    found = []
    for line in text.splitlines():
        if line.startswith("RUN "):
            for command in line[4:].split("&&"):
                words = shlex.split(command)
                at = next((i for i in range(len(words) - 1) if words[i] == "pip" and words[i + 1] == verb), None)
                if at is not None:
                    skip_next = False
                    for word in words[at + 2 :]:
                        if skip_next:
                            skip_next = False
                        elif word in ("--wheel-dir", "--find-links", "-w", "-f"):
                            skip_next = True
                        elif not word.startswith("-"):
                            found.append(word)
    return found


def _extras(requirement: str) -> set[str]:
    m = re.fullmatch(r"[^\[]*\[([^\]]*)\]", requirement)
    return {x.strip() for x in m.group(1).split(",")} if m else set()


def _needed(argv: list[str]) -> set[str]:
    """The extras a compose service's command needs: the demo's live page, or what its config turns on."""
    args = build_parser().parse_args(argv)
    need: set[str] = set()
    if args.command == "demo" and not args.no_web:
        need.add("web")
    if getattr(args, "config", None) is not None:
        cfg = config_mod.load(REPO / pathlib.Path(str(args.config)).relative_to("/app"))
        if cfg.web.enabled:
            need.add("web")
        if cfg.foxglove.enabled or cfg.mcap is not None:
            need.add("foxglove")
    return need


def test_the_image_installs_the_extras_its_services_need() -> None:
    built, installed = _pip("wheel"), _pip("install")
    assert len(built) == 1 and len(installed) == 1, (built, installed)
    assert built[0].startswith("."), built  # the project, from the build stage's copy
    assert installed[0].split("[")[0] == PYPROJECT["project"]["name"], installed
    extras = _extras(installed[0])
    assert _extras(built[0]) == extras  # the wheels of every dependency the install takes are built
    assert extras <= set(PYPROJECT["project"]["optional-dependencies"]), extras
    needed = set().union(*(_needed(svc["command"]) for svc in BUILT.values()))
    assert "web" in needed  # bridge.compose.toml turns the live page on
    assert needed <= extras, f"the image lacks {needed - extras}"
    assert "--no-index" in (REPO / "Dockerfile").read_text()  # the runtime stage installs what was built


def test_the_page_is_published_on_loopback_where_the_config_serves_it() -> None:
    args = build_parser().parse_args(BUILT["bridge"]["command"])
    cfg = config_mod.load(REPO / pathlib.Path(str(args.config)).relative_to("/app"))
    assert cfg.web.enabled and cfg.web.host == "0.0.0.0"  # inside the container, for the port mapping
    assert f"127.0.0.1:{cfg.web.port}:{cfg.web.port}" in BUILT["bridge"].get("ports", [])
