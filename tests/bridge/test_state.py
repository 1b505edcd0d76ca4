"""Where state goes: the user's state directory by default, never beside the (packaged) config;
the pre-0.3 default beside the config file is found, used and moved, with one line."""

from __future__ import annotations

import json
import os
import pathlib

import pytest

from bridge import config as config_mod
from bridge.cli.demo import EXAMPLE_CONFIG
from bridge.state import demo_state_dir, settle, user_state_dir
from tests.support import REPO, cli, unavailable

CAL = {"zero_g_counts": [512.0, 512.0, 512.0], "counts_per_g": [204.8, 204.8, 204.8]}
MINIMAL = '[mqtt]\nenabled = false\n[[sources]]\ntype = "can"\ninterface = "virtual"\nchannel = "state-test"\n'


@pytest.mark.parametrize(
    ("env", "platform", "expect"),
    [
        ({"HOME": "/h", "XDG_STATE_HOME": "/x"}, "linux", "/x/accelbridge"),
        ({"HOME": "/h", "XDG_STATE_HOME": "rel"}, "linux", "/h/.local/state/accelbridge"),  # relative: ignored
        ({"HOME": "/h"}, "linux", "/h/.local/state/accelbridge"),
        ({"HOME": "/h"}, "freebsd14", "/h/.local/state/accelbridge"),
        ({"HOME": "/h", "XDG_STATE_HOME": "/x"}, "darwin", "/h/Library/Application Support/accelbridge"),
        ({"HOME": "/h", "LOCALAPPDATA": "/l"}, "win32", "/l/accelbridge/state"),
    ],
)
def test_the_platform_convention(env: dict[str, str], platform: str, expect: str) -> None:
    assert user_state_dir(env, platform) == pathlib.Path(expect)


def test_the_default_is_the_user_state_dir_never_beside_the_config() -> None:
    for cfg in (
        config_mod.parse({}),
        config_mod.load(EXAMPLE_CONFIG),
        config_mod.load(REPO / "config" / "bridge.example.toml"),
    ):
        assert cfg.state_dir == user_state_dir()
        assert not cfg.state_dir.is_relative_to(EXAMPLE_CONFIG.parent)
    assert config_mod.load(EXAMPLE_CONFIG).legacy_state_dir == EXAMPLE_CONFIG.parent / ".accelbridge-state"
    # the demo's simulated boards keep their calibrations apart from a run's real ones
    assert demo_state_dir(config_mod.load(EXAMPLE_CONFIG)).state_dir == user_state_dir() / "demo"
    given = config_mod.parse({"bridge": {"state_dir": "/srv/s"}})
    assert demo_state_dir(given).state_dir == pathlib.Path("/srv/s") and given.legacy_state_dir is None


def _legacy(tmp_path: pathlib.Path) -> config_mod.Config:
    (tmp_path / "etc" / ".accelbridge-state").mkdir(parents=True)
    (tmp_path / "etc" / ".accelbridge-state" / "node-1.rest.json").write_text(json.dumps(CAL))
    path = tmp_path / "etc" / "bridge.toml"
    path.write_text(MINIMAL)
    cfg = config_mod.load(path)
    return config_mod.Config(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
                                "state_dir": tmp_path / "xdg" / "accelbridge"})  # fmt: skip


def test_an_old_state_dir_is_moved_with_one_line(tmp_path: pathlib.Path) -> None:
    cfg = _legacy(tmp_path)
    lines: list[str] = []
    assert settle(cfg, lines.append, move=False) == cfg  # --check: says, moves nothing
    assert (cfg.legacy_state_dir / "node-1.rest.json").is_file() and not cfg.state_dir.exists()  # type: ignore[operator]
    assert lines == [f"state: run will move {cfg.legacy_state_dir} (the default before 0.3) to {cfg.state_dir}"]
    lines.clear()
    settled = settle(cfg, lines.append)
    assert settled.state_dir == cfg.state_dir
    assert json.loads((cfg.state_dir / "node-1.rest.json").read_text()) == CAL
    assert not cfg.legacy_state_dir.exists()  # type: ignore[union-attr]
    assert lines == [f"state: moved {cfg.legacy_state_dir} (the default before 0.3) to {cfg.state_dir}"]
    lines.clear()
    assert settle(cfg, lines.append) == cfg and lines == []  # nothing left to move: silent


def test_an_empty_new_dir_takes_the_old_one(tmp_path: pathlib.Path) -> None:
    cfg = _legacy(tmp_path)
    cfg.state_dir.mkdir(parents=True)
    settle(cfg, [].append)
    assert (cfg.state_dir / "node-1.rest.json").is_file()  # not state_dir/.accelbridge-state/...


def test_with_state_in_both_places_the_old_one_is_used_where_it_is(tmp_path: pathlib.Path) -> None:
    cfg = _legacy(tmp_path)
    cfg.state_dir.mkdir(parents=True)
    (cfg.state_dir / "node-2.rest.json").write_text(json.dumps(CAL))
    lines: list[str] = []
    assert settle(cfg, lines.append).state_dir == cfg.legacy_state_dir
    assert sorted(p.name for p in cfg.state_dir.iterdir()) == ["node-2.rest.json"]  # neither merged nor lost
    assert len(lines) == 1 and "holds state too; set bridge.state_dir to choose" in lines[0]


def test_an_old_dir_that_cannot_move_is_used_where_it_is(tmp_path: pathlib.Path) -> None:
    cfg = _legacy(tmp_path)
    (tmp_path / "xdg").write_text("a file where the new directory's parent would go\n")
    lines: list[str] = []
    assert settle(cfg, lines.append).state_dir == cfg.legacy_state_dir
    assert len(lines) == 1 and "cannot move it to" in lines[0] and "set bridge.state_dir to choose" in lines[0]
    assert (cfg.legacy_state_dir / "node-1.rest.json").is_file()  # type: ignore[operator]


@pytest.mark.parametrize("other_fs", [False, True])
def test_an_old_dir_that_is_a_link_is_used_where_it_is(tmp_path: pathlib.Path, other_fs: bool) -> None:
    """A link the user made (relative, as `ln -s ../cal .accelbridge-state` makes) would name
    nothing once moved: it is used where it is, and nothing it points at moves or is lost."""
    cfg = _legacy(tmp_path)
    legacy = cfg.legacy_state_dir
    assert legacy is not None
    (tmp_path / "cal").mkdir()
    (legacy / "node-1.rest.json").rename(tmp_path / "cal" / "node-1.rest.json")
    legacy.rmdir()
    legacy.symlink_to(pathlib.Path("..") / "cal")
    if other_fs:  # shutil.move copies a link across file systems as the same (relative) text
        shm = pathlib.Path("/dev/shm")
        if not shm.is_dir():
            unavailable("no /dev/shm")
        cfg = config_mod.Config(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
                                    "state_dir": shm / f"accelbridge-test-{os.getpid()}" / "state"})  # fmt: skip
    try:
        lines: list[str] = []
        settled = settle(cfg, lines.append)
        assert json.loads((settled.state_dir / "node-1.rest.json").read_text()) == CAL
        assert settled.state_dir == legacy and legacy.is_symlink()
        assert len(lines) == 1 and "is a link" in lines[0] and "set bridge.state_dir to choose" in lines[0]
    finally:
        if other_fs:
            import shutil

            shutil.rmtree(cfg.state_dir.parent, ignore_errors=True)


def test_run_says_where_state_is_and_moves_the_old_one(tmp_path: pathlib.Path) -> None:
    etc = tmp_path / "etc"
    (etc / ".accelbridge-state").mkdir(parents=True)
    (etc / ".accelbridge-state" / "node-1.rest.json").write_text(json.dumps(CAL))
    (etc / "bridge.toml").write_text(MINIMAL)
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "xdg")}
    new = tmp_path / "xdg" / "accelbridge"
    check = cli("run", "--config", str(etc / "bridge.toml"), "--check", env=env)
    assert check.returncode == 0, check
    assert check.stdout.strip().endswith(f"state in {new})"), check.stdout
    assert check.stderr.strip().splitlines() == [
        f"accelbridge run: state: run will move {etc / '.accelbridge-state'} (the default before 0.3) to {new}"]  # fmt: skip
    assert not new.exists()
    run = cli("run", "--config", str(etc / "bridge.toml"), "--duration", "0.5", env=env)
    assert run.returncode == 0, run
    moved = [line for line in run.stderr.splitlines() if "state: moved" in line]
    assert len(moved) == 1 and f"{etc / '.accelbridge-state'} (the default before 0.3) to {new}" in moved[0]
    assert any(f"state in {new}" in line for line in run.stderr.splitlines()), run.stderr
    assert (new / "node-1.rest.json").is_file() and not (etc / ".accelbridge-state").exists()


def test_a_refused_config_moves_nothing(tmp_path: pathlib.Path) -> None:
    etc = tmp_path / "etc"
    (etc / ".accelbridge-state").mkdir(parents=True)
    (etc / ".accelbridge-state" / "node-1.rest.json").write_text(json.dumps(CAL))
    (etc / "blocker").write_text("")
    (etc / "bridge.toml").write_text(MINIMAL + '[record]\npath = "blocker/x.log"\n')
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "xdg")}
    run = cli("run", "--config", str(etc / "bridge.toml"), "--duration", "0.5", env=env)
    assert run.returncode == 2 and "record.path: cannot write in" in run.stderr, run
    assert (etc / ".accelbridge-state" / "node-1.rest.json").is_file() and not (tmp_path / "xdg").exists()
