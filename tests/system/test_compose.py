"""docker-compose.yml cannot run here (no Docker): check that it parses, that every command it
runs is a valid `accelbridge` command line, that the files it relies on exist and validate, and
that the image installs the extras those commands and configurations need."""

from __future__ import annotations

import json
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


# --- the image, read statically (no Docker here): what each stage does, against what uses it ---


def _stages() -> list[list[str]]:
    """The Dockerfile's stages, each as its instruction lines (continuations joined)."""
    text = re.sub(r"\\\n\s*", " ", (REPO / "Dockerfile").read_text())
    stages: list[list[str]] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("FROM "):
            stages.append([])
        stages[-1].append(line)
    return stages


def _instr(stage: list[str], name: str) -> list[str]:
    return [line[len(name) + 1 :].strip() for line in stage if line.startswith(name + " ")]


def test_the_image_runs_the_console_script_of_the_wheel_it_built() -> None:
    build, runtime = _stages()
    project = PYPROJECT["project"]
    assert build[0].split()[-1] == "build"  # FROM ... AS build
    # the build stage makes the wheel with the compiled estimator required; the runtime installs it
    assert any("CI=1" in r and "pip wheel" in r and "/wheels" in r for r in _instr(build, "RUN")), build
    assert any(c.startswith("--from=build /wheels") for c in _instr(runtime, "COPY")), runtime
    assert any("pip install" in r and "/wheels" in r for r in _instr(runtime, "RUN")), runtime
    (entry,) = _instr(runtime, "ENTRYPOINT")
    assert json.loads(entry) == ["accelbridge"] and "accelbridge" in project["scripts"]
    (cmd,) = _instr(runtime, "CMD")
    with pytest.raises(SystemExit) as shown:  # the default command: --help, exit 0
        build_parser().parse_args(json.loads(cmd))
    assert shown.value.code == 0
    # the base image's Python is one the project supports
    minimum = project["requires-python"].removeprefix(">=")
    for stage in (build, runtime):
        version = re.search(r"python:(\d+\.\d+)", stage[0])
        assert version is not None and tuple(map(int, version[1].split("."))) >= tuple(map(int, minimum.split(".")))


def test_the_compose_config_is_where_the_image_puts_it_and_its_state_dir_is_the_volume() -> None:
    _, runtime = _stages()
    (workdir,) = _instr(runtime, "WORKDIR")
    argv = COMPOSE["services"]["bridge"]["command"]
    path = pathlib.PurePosixPath(argv[argv.index("--config") + 1])
    copied = {pathlib.PurePosixPath(workdir) / c.split()[-1] / pathlib.PurePosixPath(c.split()[0]).name
              for c in _instr(runtime, "COPY") if not c.startswith("--from=")}  # fmt: skip
    assert path in copied, (path, copied)
    cfg = config_mod.load(REPO / path.relative_to(workdir))
    state = str(cfg.state_dir)
    mounts = {v.split(":")[1] for v in COMPOSE["services"]["bridge"].get("volumes", [])}
    assert state in mounts, (state, mounts)  # calibrations outlive the container
    # ... and the image's user can write there: made and given to it before USER
    (user,) = _instr(runtime, "USER")
    run = " ".join(_instr(runtime, "RUN"))
    assert f"mkdir -p {state}" in run and f"chown {user} {state}" in run, run
    assert runtime.index(f"USER {user}") > max(i for i, line in enumerate(runtime) if line.startswith("RUN "))


def test_each_simulator_listens_where_the_bridge_connects() -> None:
    cfg = config_mod.load(REPO / "config" / "bridge.compose.toml")
    wanted: dict[str, int] = {}
    for s in cfg.sources:
        if s.type == "can":
            opts = dict(s.options or {})
            wanted[str(opts["host"])] = int(opts["port"])
        else:
            host, port = re.fullmatch(r"socket://([^:]+):(\d+)", s.port or "").groups()  # type: ignore[union-attr]
            wanted[host] = int(port)
    for name, port in wanted.items():
        args = build_parser().parse_args(COMPOSE["services"][name]["command"])
        assert args.port == port, (name, args.port, port)
        assert args.host == "0.0.0.0", name  # another container connects: loopback alone would refuse it
